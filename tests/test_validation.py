"""Configuration checks that involve more than one key: bad input fails at load, with one line
naming the keys, and what passes them runs (run length, KPI filter, modes, integration step,
references inside the force window, unreadable case files)."""

from __future__ import annotations

import dataclasses
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest

from rthm.cases import CASES, resolve
from rthm.config import MAX_DT_OMEGA, MIN_SAMPLES, ConfigError, RigConfig, load_toml
from rthm.rig.virtual import VirtualRig
from rthm.runtime import mil


@pytest.mark.parametrize(
    ("case", "overrides", "expected"),
    [
        # too short for the 4th-order zero-phase low-pass of the force KPIs (16 samples)
        ("hybrid_case1", ["run.duration=0.3"], "run.duration must be >= 16 loop periods = 0.32 s"),
        ("fixed_sine", ["loop.period=0.001", "loop.computation_delay=0", "run.duration=0.015"],
         "16 loop periods = 0.016 s"),
        # the 10 Hz KPI low-pass needs fs > 20 Hz
        ("hybrid_case1", ["loop.period=0.1"], "loop.period must be < 0.05 s"),
        ("hybrid_case1", ["loop.period=0.05"], "loop.period must be < 0.05 s"),
        # a decay from the rest position has nothing to decay (and a constant baseline)
        ("decay_following", ["rig.x0=0"], "rig.x0 must be non-zero in run.mode = decay"),
        ("free_decay", ["rig.x0=0"], "rig.x0 must be non-zero in run.mode = free_decay"),
        # gains and calibration
        ("hybrid_case1", ["controller.kp=-1"], "controller.kp must be >= 0 rad/N (got -1.0)"),
        ("hybrid_case1", ["controller.ki=-0.1"], "controller.ki must be >= 0"),
        ("hybrid_case1", ["controller.kd=-0.1"], "controller.kd must be >= 0"),
        ("hybrid_case1", ["rig.force_cal_a=0"], "rig.force_cal_a must be non-zero"),
        # semi-implicit Euler: rig.dt·ω < 0.5 for the wheel and for the mass
        ("hybrid_case1", ["rig.k_wire=1e7"], "rig.dt = 0.001 s is too long for the wheel"),
        ("hybrid_case1", ["rig.J_w=1e-9"], "rig.k_wire·rig.r² + rig.k_s)/rig.J_w)"),
        ("hybrid_case1", ["rig.m_P=0.001", "rig.k_P=0.02"], "too long for the mass"),
        ("free_decay", ["rig.m_P=0.0001", "rig.k_P=5000"], "√((rig.k_P)/rig.m_P)"),
        # a fixed mass only in force tracking
        ("hybrid_case1", ["rig.mass_fixed=true"], "rig.mass_fixed = true needs run.mode"),
        ("free_decay", ["rig.mass_fixed=true"], "run.mode = free_decay needs the physical mass"),
        ("decay_following", ["rig.mass_fixed=true"], "rig.mass_fixed = true needs run.mode"),
        # references the controller would clip
        ("fixed_sine", ["load.offset=0"], "load.offset − |load.amplitude| = -1.5 N, below"),
        ("fixed_chirp", ["load.amplitude=-3"], "load.offset − |load.amplitude| = 0 N, below"),
        ("fixed_sine", ["load.offset=19"], "load.offset + |load.amplitude| = 20.5 N, above"),
        ("decay_following", ["load.offset=0.2"], "load.offset = 0.2 N, below"),
        ("moving_sine", ["load.kind=step", "load.offset=0", "load.t0=1"], "load.offset = 0 N"),
        ("moving_sine", ["load.kind=step", "load.amplitude=-3", "load.t0=0"],
         "load.offset + load.amplitude = 0 N"),
        ("hybrid_case1", ["substructure.g=0"], "initial wire tension (the numerical bodies"),
        ("hybrid_case1", ["load.offset=-4.6"], "= 0.305 N (model scale) is below"),
        # force tracking on the moving mass with a load that does not vary
        ("moving_sine", ["load.kind=constant"], "needs a load that varies (got a constant 3 N)"),
        ("moving_sine", ["load.amplitude=0"], "needs a load that varies"),
        ("moving_sine", ["load.kind=jonswap", "load.hs=0"], "needs a load that varies"),
    ],
)
def test_bad_combinations_fail_at_load(case: str, overrides: list[str], expected: str) -> None:
    with pytest.raises(ConfigError) as err:
        resolve(case, overrides)
    message = str(err.value)
    assert expected in message
    assert "\n" not in message


@pytest.mark.parametrize(
    ("case", "overrides"),
    [
        ("hybrid_case1", ["load.offset=-4.4"]),  # 0.505 N at rest: just above force_min
        ("fixed_sine", ["load.kind=step", "load.offset=0", "load.t0=0"]),  # on from t = 0
        ("fixed_sine", ["load.kind=step", "load.offset=2", "load.amplitude=-5", "load.t0=60"]),
        ("fixed_sine", ["load.offset=2", "load.amplitude=1.5"]),  # 0.5 N: on force_min
        ("fixed_sine", ["load.kind=constant", "load.offset=3"]),  # constant on the fixed mass
        ("moving_sine", ["load.kind=jonswap", "load.hs=1"]),  # random: no bound to check
        ("hybrid_case1", ["substructure.scale=4", "substructure.m_N=32"]),  # 0.5 kg in model
        ("decay_following", ["rig.x0=-0.01"]),
        ("hybrid_case1", ["controller.kp=0", "controller.ki=0", "controller.kd=0"]),
    ],
)
def test_valid_combinations_load(case: str, overrides: list[str]) -> None:
    resolve(case, overrides)


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("period", [0.001, 0.045])
def test_the_shortest_run_of_every_case_runs(case: str, period: float) -> None:
    """The minimum duration and the longest period pass validation, and they run: the KPIs
    (zero-phase low-pass, decay fit, PSDs) come out without an exception."""
    _, cfg = resolve(case, [
        f"loop.period={period}", f"run.duration={MIN_SAMPLES * period}",
        "loop.computation_delay=0.0005",
    ])
    result = mil.run(cfg)
    assert result.signals["t"].size == MIN_SAMPLES
    assert result.kpis["all_finite"]


def _suggested_dt(message: str) -> float:
    match = re.search(r"e\.g\. ([0-9.e+-]+) s$", message)
    assert match, message
    return float(match.group(1))


@pytest.mark.parametrize("override", ["rig.k_wire=1e7", "rig.J_w=1e-9", "rig.k_wire=2e5"])
def test_the_suggested_rig_dt_passes_and_divides_the_period(override: str) -> None:
    with pytest.raises(ConfigError) as err:
        resolve("hybrid_case1", [override])
    dt = _suggested_dt(str(err.value))
    _, cfg = resolve("hybrid_case1", [override, f"rig.dt={dt!r}"])
    wheel = math.sqrt((cfg.rig.k_wire * cfg.rig.r**2 + cfg.rig.k_s) / cfg.rig.J_w)
    assert cfg.rig.dt * wheel < MAX_DT_OMEGA
    assert cfg.rig.dt * wheel > 0.4 * MAX_DT_OMEGA  # a round step near the limit, not any
    ratio = cfg.loop.period / cfg.rig.dt
    assert ratio == pytest.approx(round(ratio), rel=1e-9)


def _peak_tension(rig_config: RigConfig, seconds: float) -> float:
    """Largest wire tension of a rig holding 2 N with the motor enabled [N]."""
    rig = VirtualRig(rig_config, seed=1, tension=2.0)
    rig.enable()
    rig.command(rig.state.theta_M, 0.0)
    rig.advance(seconds)
    return rig.max_tension


def test_the_integration_limit_separates_stable_from_unstable_physics() -> None:
    """k_wire = 1e7 N/m: at rig.dt = 1 ms (dt·ω ≈ 11.5, rejected) the explicit step explodes
    into kilonewtons; at the suggested rig.dt it holds the 2 N pretension."""
    stiff = dataclasses.replace(RigConfig(), k_wire=1e7, bridge_noise=0.0)
    assert _peak_tension(stiff, 0.2) > 1000.0
    with pytest.raises(ConfigError) as err:
        resolve("hybrid_case1", ["rig.k_wire=1e7"])
    dt = _suggested_dt(str(err.value))
    assert _peak_tension(dataclasses.replace(stiff, dt=dt), 0.2) == pytest.approx(2.0, abs=1e-6)


def test_the_stability_check_ignores_the_wire_when_it_is_detached() -> None:
    """free_decay has no wire on the mass: a stiff wire alone does not limit rig.dt."""
    resolve("free_decay", ["rig.k_wire=1e6"])
    with pytest.raises(ConfigError, match="too long for the wheel"):
        resolve("decay_following", ["rig.k_wire=1e6"])


def test_a_directory_is_not_a_case_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="is a directory, not a case file"):
        load_toml(tmp_path)
    with pytest.raises(ConfigError, match="is a directory"):
        resolve(str(tmp_path))


def test_a_case_file_that_is_not_utf8_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes('[load]\nkind = "step"  # Größe\n'.encode("latin-1"))
    with pytest.raises(ConfigError, match="not UTF-8") as err:
        load_toml(path)
    assert "\n" not in str(err.value)


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_an_unreadable_case_file_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "secret.toml"
    path.write_text("[run]\n")
    path.chmod(0)
    with pytest.raises(ConfigError, match="cannot read"):
        load_toml(path)


def test_the_minimum_load_bound_matches_the_load_signal() -> None:
    """The bound validated against force_min is the lowest value the load case takes."""
    from rthm.cases import load_signal

    for case, overrides in [
        ("fixed_sine", []), ("fixed_chirp", []), ("decay_following", []),
        ("moving_sine", ["load.kind=step", "load.offset=1", "load.amplitude=-0.5",
                         "load.t0=5"]),
    ]:
        _, cfg = resolve(case, [*overrides, "run.duration=20"])
        t = np.arange(round(cfg.run.duration / cfg.loop.period)) * cfg.loop.period
        lowest = float(load_signal(cfg, t).min())
        assert lowest >= cfg.controller.force_min
        # one step lower and the configuration is refused
        lower = cfg.load.offset - (lowest - cfg.controller.force_min) - 0.01
        with pytest.raises(ConfigError, match=r"below controller\.force_min"):
            resolve(case, [*overrides, "run.duration=20", f"load.offset={lower!r}"])
