"""The wire never pushes, limits hold, nothing non-finite, in every built-in case and worse."""

from __future__ import annotations

import dataclasses
import math
import tracemalloc
from collections.abc import Callable

import numpy as np
import pytest

from rthm.cases import CASES, resolve
from rthm.config import Config, RigConfig
from rthm.rig.virtual import VirtualRig, calibration_of
from rthm.runtime import mil
from rthm.runtime.result import RunResult

#: Largest slack-wire fraction accepted in the aggressive run (≈ 10 % with seed 1: the
#: over-predicted wheel angle and the speed-limited motor let the wire go slack in the troughs).
SLACK_MAX = 0.15


def _slack_fraction(result: RunResult) -> float:
    """Fraction of samples at which the true wire tension is zero (the wire is slack)."""
    return float(np.mean(result.signals["force_true"] <= 0.0))


def _check_limits(result: RunResult, cfg: Config) -> None:
    s = result.signals
    assert result.kpis["all_finite"]
    for name, values in s.items():
        present = values[~np.isnan(values)]
        assert np.all(np.isfinite(present)), name
    if result.mode == "free_decay":
        return
    # the wire can only pull: its tension is never negative, sampled or between samples
    assert result.kpis["wire_tension_min"] >= 0.0
    assert np.all(s["force_true"] >= 0.0)
    # every command is finite and the spring force it implies, relative to the wheel angle it
    # was computed with, is inside [force_min, force_max] on every sample (DESIGN §7; the
    # window has priority over the slew limit)
    cmd = s["theta_M_cmd"]
    assert np.all(np.isfinite(cmd))
    implied = (cmd - s["theta_w_pred"]) * cfg.rig.k_s / cfg.rig.r
    assert implied.min() >= cfg.controller.force_min - 1e-9, implied.min()
    assert implied.max() <= cfg.controller.force_max + 1e-9, implied.max()
    # the slew limit holds wherever the window did not force a jump
    step = np.abs(np.diff(cmd))
    rate_ok = step <= cfg.controller.rate_max * cfg.loop.period * (1 + 1e-9)
    window_edge = (np.abs(implied[1:] - cfg.controller.force_min) < 1e-9) | (
        np.abs(implied[1:] - cfg.controller.force_max) < 1e-9
    )
    assert np.all(rate_ok | window_edge)
    # the motor never holds more torque than it has. The rig clamps θ_M to θ_w ± τ_max/k_s
    # before each physics step and the wheel then moves by ω_w·rig.dt, so a sample may show
    # that much more, plus the read-back quanta of encoder and motor.
    torque = cfg.rig.k_s * np.abs(s["theta_M"] - s["theta_w"])
    speed = np.abs(np.diff(s["theta_w"])) / cfg.loop.period
    speed = np.maximum(np.r_[speed, 0.0], np.r_[0.0, speed])  # each sample's neighbours
    quanta = 2 * math.pi / calibration_of(cfg.rig).counts_per_rev + cfg.rig.motor_resolution
    allowance = cfg.rig.k_s * (2.0 * speed * cfg.rig.dt + quanta)
    assert np.all(torque <= cfg.rig.motor_torque_max * (1 + 1e-6) + allowance)
    # the physical tension is not bounded by force_max: the mass's inertia can pull the wire
    # beyond it for a moment, up to what the motor can hold (motor_torque_max / r)
    assert result.kpis["wire_tension_max"] <= cfg.rig.motor_torque_max / cfg.rig.r + 1e-6


@pytest.mark.parametrize("case", sorted(CASES))
def test_built_in_cases_stay_within_limits(
    case: str, record_property: Callable[[str, object], None]
) -> None:
    _, cfg = resolve(case, ["run.duration=30"])
    result = mil.run(cfg, case=case)
    _check_limits(result, cfg)
    if result.mode != "free_decay":
        slack = _slack_fraction(result)
        record_property("slack_wire_fraction", slack)
        assert slack == 0.0  # the built-in cases keep the wire taut throughout


def test_aggressive_settings_stay_within_limits(
    record_property: Callable[[str, object], None],
) -> None:
    """Over-prediction, high gains and a violent sea state: bad control, safe commands."""
    _, cfg = resolve("hybrid_sea_state", [
        "run.duration=60", "predictor.horizon=0.12", "controller.kp=0.05", "controller.ki=0.5",
        "load.hs=30.0", "network.jitter=0.02", "network.loss=0.3",
    ])
    result = mil.run(cfg)
    _check_limits(result, cfg)
    # the over-predicted command lets the wire go slack at times: report it, and bound it
    slack = _slack_fraction(result)
    record_property("slack_wire_fraction", slack)
    assert slack < SLACK_MAX, f"the wire is slack {slack:.1%} of the time"


def test_a_slack_wire_carries_no_force() -> None:
    """Drive the motor back far enough that the wire goes slack: tension is zero, not negative."""
    _, cfg = resolve("decay_following")
    rig = VirtualRig(dataclasses.replace(cfg.rig, x0=0.0), seed=1, duration=2.0, tension=2.0)
    rig.enable()
    rig.command(-1.0, 0.0)  # unwind the spring well past zero torque
    tensions = []
    for k in range(1, 200):
        rig.advance(k * 0.01)
        tensions.append(rig.state.tension)
    assert min(tensions) == 0.0
    assert rig.min_tension == 0.0
    assert all(t >= 0.0 for t in tensions)


def test_the_virtual_motor_refuses_a_non_finite_command() -> None:
    _, cfg = resolve("decay_following")
    rig = VirtualRig(cfg.rig, seed=1, duration=1.0)
    rig.enable()
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError, match="finite"):
            rig.command(bad, 0.0)


def test_disabled_motor_ignores_commands() -> None:
    _, cfg = resolve("decay_following")
    rig = VirtualRig(cfg.rig, seed=1, duration=1.0)
    before = rig.state.theta_M
    rig.command(before + 0.5, 0.0)
    rig.advance(0.5)
    assert rig.state.theta_M == before


# -- the virtual rig's vibration: generated in blocks, independent of the run's length ---------
def _vibration(rig: VirtualRig, until: float, every: float = 0.02) -> np.ndarray:
    """Force-ring readings at ``every`` of a rig at rest: 2 N plus the vibration [N]."""
    cal = rig.calibration
    out = []
    for k in range(round(until / every)):
        rig.advance(k * every)
        out.append(cal.force(rig.read(k * every).bridge_voltage))
    return np.array(out)


def _quiet_rig(**overrides: object) -> RigConfig:
    return dataclasses.replace(RigConfig(), bridge_noise=0.0, **overrides)


def test_vibration_does_not_depend_on_the_run_length() -> None:
    """Same seed, same read times: the first 10 s are the same for a 10 s and a 100 s rig."""
    short = _vibration(VirtualRig(_quiet_rig(), seed=3, duration=10.0), 10.0)
    long = _vibration(VirtualRig(_quiet_rig(), seed=3, duration=100.0), 10.0)
    np.testing.assert_array_equal(short, long)
    assert np.std(short - 2.0) == pytest.approx(math.hypot(0.06, 0.04), rel=0.3)


@pytest.mark.parametrize("block", [1, 997, 65536])
def test_vibration_does_not_depend_on_the_block_size(block: int) -> None:
    reference = _vibration(VirtualRig(_quiet_rig(), seed=3), 10.0)
    blocked = _vibration(VirtualRig(_quiet_rig(), seed=3, vibration_block=block), 10.0)
    np.testing.assert_array_equal(reference, blocked)


@pytest.mark.parametrize("zeta", [0.02, 0.3])
def test_vibration_filter_gives_scipys_lfilter_bit_for_bit(zeta: float) -> None:
    """The rig's AR(2) resonator (written out so that the rig service does not import
    scipy.signal) against scipy.signal.lfilter from a non-zero state: the same bits."""
    from scipy import signal

    from rthm.rig.virtual import _ar2_filter

    rho, c = math.exp(-zeta * 110.0 * 1e-3), math.cos(110.0 * 1e-3)
    den = [1.0, -2.0 * rho * c, rho**2]
    e = np.random.default_rng(7).standard_normal(5000) * 0.03
    z = np.array([0.013, -0.011])
    y, z_end = _ar2_filter(e, den, z)
    y_ref, z_ref = signal.lfilter([1.0], den, e, zi=z)
    np.testing.assert_array_equal(y, y_ref)
    np.testing.assert_array_equal(z_end, z_ref)


def test_vibration_memory_does_not_grow_with_the_duration() -> None:
    """A 20 000 s rig holds one block of vibration, not 20 million samples per resonator."""
    tracemalloc.start()
    try:
        rig = VirtualRig(RigConfig(), seed=1, duration=20000.0)
        rig.read(0.0)
        rig.advance(0.1)
        rig.read(0.1)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 20e6  # bytes; pre-drawing the whole run took 0.73 GB
