"""Identification recovers the virtual rig's parameters from data the rig produces (virtual time).

The data come from the virtual rig (held tensions, a motor step) and the model-in-the-loop
runner (free decay, following-mode decay), never from the fitting models themselves; the DDE
solver is checked separately against its characteristic equation.
"""

from __future__ import annotations

import argparse
import cmath
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from rthm.cases import resolve
from rthm.config import ConfigError, RigConfig
from rthm.results.analysis import analysis_summary
from rthm.results.output import write_csv, write_run
from rthm.rig.virtual import VirtualRig
from rthm.runtime import mil
from rthm.tools import identify
from rthm.tools.identify_cli import add_parser

NO_FRICTION = ["rig.friction_coulomb=0", "rig.friction_viscous=0"]


# -- data from the virtual rig -------------------------------------------------------------
class HeldTensions:
    """The wire held fixed (mass clamped) at a series of tensions, sampled every rig.dt."""

    def __init__(self, levels: np.ndarray, *, hold: float = 1.0, seed: int = 3) -> None:
        rp = RigConfig(mass_fixed=True)
        self.rig_params = rp
        rig = VirtualRig(rp, seed=seed, duration=hold * levels.size + 1.0, tension=2.0)
        rig.enable()
        cal = rig.calibration
        n_hold = round(hold / rp.dt)
        voltage, tension, motor, wheel, level = [], [], [], [], []
        t = 0.0
        step = 0
        for i, force in enumerate(levels):
            # spring law at rest: θ_M = θ_w + F·r/k_s (8.1)
            rig.command(rig.state.theta_w + force * rp.r / rp.k_s, t)
            for k in range(n_hold):
                frame = rig.read(t)
                if k >= n_hold // 2:  # settled: the wheel-on-wire mode (~42 Hz) has decayed
                    voltage.append(frame.bridge_voltage)
                    tension.append(rig.state.tension)
                    motor.append(frame.motor_position)
                    wheel.append(cal.wheel_angle(frame.encoder_count))
                    level.append(i)
                step += 1
                t = step * rp.dt
                rig.advance(t)
        self.voltage, self.tension = np.array(voltage), np.array(tension)
        self.motor, self.wheel = np.array(motor), np.array(wheel)
        self.level = np.array(level)
        self.wheel_start = 0.0

    def per_level(self, values: np.ndarray) -> np.ndarray:
        return np.array([values[self.level == i].mean() for i in np.unique(self.level)])


@pytest.fixture(scope="module")
def held() -> HeldTensions:
    return HeldTensions(np.linspace(1.0, 15.0, 8))


def motor_step_record(
    step: float, *, every: int = 1, t_step: float = 0.1, duration: float = 0.4
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A motor step on the virtual rig (mass clamped), sampled every ``every`` rig steps."""
    rp = RigConfig(mass_fixed=True)
    rig = VirtualRig(rp, seed=5, duration=duration + 1.0, tension=2.0)
    rig.enable()
    start = rig.state.theta_M
    target = start
    times, commands, angles = [], [], []
    for k in range(round(duration / rp.dt)):
        t = k * rp.dt
        if abs(t - t_step) < 0.5 * rp.dt:
            target = start + step
            rig.command(target, t)
        if k % every == 0:
            times.append(t)
            commands.append(target)
            angles.append(rig.read(t).motor_position)
        rig.advance((k + 1) * rp.dt)
    return np.array(times), np.array(commands), np.array(angles)


# -- force ring (7.2.3) --------------------------------------------------------------------
def test_force_ring_recovers_the_calibration_from_known_loads(held: HeldTensions) -> None:
    """Known loads (held tensions), bridge voltage averaged per load: a, b within 1 % (7.2)."""
    rp = held.rig_params
    fit = identify.force_ring(held.per_level(held.voltage), held.per_level(held.tension))
    assert fit.a == pytest.approx(rp.force_cal_a, rel=0.01)
    assert fit.b == pytest.approx(rp.force_cal_b, rel=0.01)
    assert abs(fit.a - rp.force_cal_a) < 5 * fit.a_se
    assert abs(fit.b - rp.force_cal_b) < 5 * fit.b_se
    assert fit.n == 8 and fit.residual_rms < 0.01
    # every sample, noise and vibrations included: still within 1 %
    raw = identify.force_ring(held.voltage, held.tension)
    assert raw.a == pytest.approx(rp.force_cal_a, rel=0.01)
    assert raw.b == pytest.approx(rp.force_cal_b, rel=0.01)
    assert raw.residual_rms == pytest.approx(0.08, rel=0.3)  # bridge noise + vibrations


# -- clock spring (6.1.3) ------------------------------------------------------------------
@pytest.mark.parametrize("through_origin", [False, True])
def test_spring_stiffness_from_deflection_with_the_wire_held(
    held: HeldTensions, through_origin: bool
) -> None:
    """k_s from θ_M (read back) − θ_w (encoder) against the true tension: within 2 %."""
    rp = held.rig_params
    fit = identify.spring_stiffness(
        held.motor - held.wheel, held.tension, rp.r, through_origin=through_origin
    )
    assert fit.k_s == pytest.approx(rp.k_s, rel=0.02)
    assert fit.k_s_se < 0.002 * rp.k_s


def test_spring_stiffness_needs_the_wheel_angle(held: HeldTensions) -> None:
    """Ignoring θ_w adds the wire's stretch to the spring: k_s/(1 + k_s/(k_wire r²)) instead."""
    rp = held.rig_params
    fit = identify.spring_stiffness(held.motor - held.wheel_start, held.tension, rp.r)
    series = rp.k_s / (1.0 + rp.k_s / (rp.k_wire * rp.r**2))  # spring and wire in series
    assert fit.k_s == pytest.approx(series, rel=0.01)
    assert fit.k_s < 0.98 * rp.k_s


def test_spring_stiffness_from_the_calibrated_force(held: HeldTensions) -> None:
    """As the thesis did it: the force ring's reading (7.2) instead of the true tension."""
    rp = held.rig_params
    force = rp.force_cal_a * held.voltage + rp.force_cal_b
    fit = identify.spring_stiffness(held.motor - held.wheel, force, rp.r)
    assert fit.k_s == pytest.approx(rp.k_s, rel=0.02)


# -- free decay (A.1-A.2) ------------------------------------------------------------------
@pytest.mark.parametrize(
    ("zeta_P", "duration", "column"),
    [(0.0003, 120.0, "x_P"), (0.01, 40.0, "x_P"), (0.0003, 120.0, "x_us"), (0.01, 40.0, "x_us")],
)
def test_free_decay_recovers_the_physical_substructure(
    zeta_P: float, duration: float, column: str
) -> None:
    """f0 within 1 %, ζ within 10 %, k within 2 %, b within 10 % (A.1-A.2).

    ``x_us`` is the ultrasound sensor with its noise and its outliers (7.2.1).
    """
    _, cfg = resolve("free_decay", [f"rig.zeta_P={zeta_P}", f"run.duration={duration}"])
    s = mil.run(cfg).signals
    rp = cfg.rig
    fit = identify.free_decay(s["t"], s[column], rp.m_P)
    f0 = math.sqrt(rp.k_P / rp.m_P) / (2.0 * math.pi)
    assert fit.f0 == pytest.approx(f0, rel=0.01)
    assert fit.zeta == pytest.approx(zeta_P, rel=0.10)
    assert fit.k == pytest.approx(rp.k_P, rel=0.02)
    assert fit.b == pytest.approx(2.0 * zeta_P * math.sqrt(rp.k_P * rp.m_P), rel=0.10)
    assert fit.f_d == pytest.approx(f0 * math.sqrt(1.0 - zeta_P**2), rel=0.01)
    assert abs(fit.zeta - zeta_P) < 4 * fit.zeta_se + 1e-6
    assert fit.n_peaks >= 0.9 * duration * f0
    if column == "x_us":
        assert fit.n_outliers > 0  # the echoes off nearby objects were found and left out


# -- motor step (9.2.1) --------------------------------------------------------------------
@pytest.mark.parametrize(
    ("step", "speed_max", "every"),
    [(0.05, None, 1), (0.2, 5.0, 1), (0.05, None, 20)],
)
def test_motor_step_recovers_dead_time_and_lag(
    step: float, speed_max: float | None, every: int
) -> None:
    """Dead time and lag of the virtual motor, sampled at 1 ms or at the 20 ms loop period."""
    rp = RigConfig()
    t, cmd, angle = motor_step_record(step, every=every)
    fit = identify.motor_step(t, cmd, angle, speed_max=speed_max)
    assert fit.dead_time == pytest.approx(rp.motor_dead_time, abs=0.001)
    assert fit.lag == pytest.approx(rp.motor_lag, rel=0.10)
    assert fit.step_time == pytest.approx(0.1)
    assert fit.final - fit.initial == pytest.approx(step, rel=0.01)


def test_motor_step_dead_time_within_a_period_despite_the_slew_limit() -> None:
    """A 0.2 rad step reaches the 5 rad/s slew limit; the plain model still finds the dead time
    within one control period, and is told apart from the slew-limited one by its residual."""
    t, cmd, angle = motor_step_record(0.2)
    plain = identify.motor_step(t, cmd, angle)
    limited = identify.motor_step(t, cmd, angle, speed_max=RigConfig().motor_speed_max)
    assert plain.dead_time == pytest.approx(RigConfig().motor_dead_time, abs=0.02)
    assert limited.residual_rms < 0.1 * plain.residual_rms


# -- the DDE (9.7) -------------------------------------------------------------------------
def _dominant_root(h: float, *, m: float, k_P: float, zeta_P: float, k_s: float,
                   r: float) -> complex:
    """Root of s² + 2ζω0 s + ω0² + a(1 − e^(−sh)) = 0 near the undelayed one (Newton)."""
    w0, a = math.sqrt(k_P / m), k_s / (r**2 * m)
    s = complex(-zeta_P * w0, w0 * math.sqrt(1.0 - zeta_P**2))
    for _ in range(60):
        f = s * s + 2 * zeta_P * w0 * s + w0 * w0 + a * (1.0 - cmath.exp(-s * h))
        s -= f / (2 * s + 2 * zeta_P * w0 + a * h * cmath.exp(-s * h))
    return s


@pytest.mark.parametrize("h", [0.0, 0.002, 0.006, 0.015])
def test_simulated_dde_decays_at_its_characteristic_root(h: float) -> None:
    """Decay rate and frequency of simulate_dde = the DDE's characteristic root (0.2 %)."""
    p = {"m": 1.915, "k_P": 20.098, "zeta_P": 0.0003, "k_s": 0.3499, "r": 0.05}
    t = np.arange(0.0, 40.0, 0.02)
    x = identify.simulate_dde(t, h=h, F0=2.0, x0=0.15, **p)
    root = _dominant_root(h, **p)
    fit = identify.free_decay(t, x, p["m"], rel_floor=1e-3)
    sigma = fit.zeta * 2.0 * math.pi * fit.f0
    assert sigma == pytest.approx(-root.real, rel=0.002)
    assert 2.0 * math.pi * fit.f_d == pytest.approx(root.imag, rel=0.002)
    assert fit.equilibrium == pytest.approx(2.0 / p["k_P"], abs=1e-6)  # x_eq = F0/k_P


def test_simulated_dde_without_delay_is_the_damped_oscillator() -> None:
    p = {"m": 1.84, "k_P": 20.098, "zeta_P": 0.02, "k_s": 0.3499, "r": 0.05}
    t = np.arange(0.0, 10.0, 0.01)
    x = identify.simulate_dde(t, h=0.0, x0=0.05, **p)
    w0 = math.sqrt(p["k_P"] / p["m"])
    sigma, wd = p["zeta_P"] * w0, w0 * math.sqrt(1.0 - p["zeta_P"] ** 2)
    exact = 0.05 * np.exp(-sigma * t) * (np.cos(wd * t) + sigma / wd * np.sin(wd * t))
    np.testing.assert_allclose(x, exact, atol=1e-8)


# -- loop delay from a following-mode decay (9.4) ------------------------------------------
def _loop_delay(horizon: float, extra: tuple[str, ...] = ()) -> tuple[identify.DelayFit, float]:
    """DDE fit of a MIL following-mode decay, and the closed-form net delay of that loop."""
    _, cfg = resolve("decay_following", [f"predictor.horizon={horizon}", *extra])
    s = mil.run(cfg).signals
    rp = cfg.rig
    fit = identify.loop_delay_from_decay(
        s["t"], s["x_P"], m=rp.m_P + rp.J_w / rp.r**2, k_P=rp.k_P, zeta_P=rp.zeta_P,
        k_s=rp.k_s, r=rp.r, F0=cfg.load.offset,
    )
    # T/2 + computation + dead time + the lag's phase delay at f0, minus the prediction
    return fit, float(analysis_summary(cfg.to_dict())["net_delay"])


# the tests of the module's one set of fits: one worker computes it
SHARED_RUNS = pytest.mark.xdist_group("identify-delay-fits")


@pytest.fixture(scope="module")
def delay_fits() -> dict[str, tuple[identify.DelayFit, float]]:
    return {
        "predicted": _loop_delay(0.04),
        "unpredicted": _loop_delay(0.0),
        "predicted, no friction": _loop_delay(0.04, tuple(NO_FRICTION)),
    }


@SHARED_RUNS
@pytest.mark.parametrize("case", ["predicted", "unpredicted"])
def test_loop_delay_is_the_net_delay_after_prediction(
    delay_fits: dict[str, tuple[identify.DelayFit, float]], case: str
) -> None:
    """With h = 0.04 s the DDE sees ≈ 0.046 − 0.04 = 0.006 s; without prediction ≈ 0.046 s."""
    fit, expected = delay_fits[case]
    assert fit.h == pytest.approx(expected, abs=0.005)
    assert not fit.at_bound and 0.0 < fit.h_se < 0.001
    assert fit.equilibrium == pytest.approx(2.0 / RigConfig().k_P, abs=0.002)


@SHARED_RUNS
def test_loop_delay_difference_is_the_prediction_horizon(
    delay_fits: dict[str, tuple[identify.DelayFit, float]],
) -> None:
    """What the wheel's friction adds (lumped into h) cancels: h(0) − h(0.04 s) = 0.04 s."""
    with_prediction, _ = delay_fits["predicted"]
    without, _ = delay_fits["unpredicted"]
    assert without.h - with_prediction.h == pytest.approx(0.04, abs=0.002)


@SHARED_RUNS
def test_loop_delay_without_friction_is_the_closed_form(
    delay_fits: dict[str, tuple[identify.DelayFit, float]],
) -> None:
    fit, expected = delay_fits["predicted, no friction"]
    friction, _ = delay_fits["predicted"]
    assert fit.h == pytest.approx(expected, abs=0.002)
    assert friction.h > fit.h  # friction damps too: the DDE counts it as delay


def test_loop_delay_refuses_an_oscillation_that_does_not_decay() -> None:
    """h = 0.06 s predicts past the ≈ 0.046 s delay: a net advance, which (9.7) cannot take
    (the virtual rig settles into a limit cycle)."""
    _, cfg = resolve("decay_following", ["predictor.horizon=0.06"])
    assert float(analysis_summary(cfg.to_dict())["net_delay"]) < 0.0
    s = mil.run(cfg).signals
    rp = cfg.rig
    with pytest.raises(ConfigError, match="does not decay"):
        identify.loop_delay_from_decay(
            s["t"], s["x_P"], m=rp.m_P, k_P=rp.k_P, zeta_P=rp.zeta_P, k_s=rp.k_s, r=rp.r
        )


# -- bad input -----------------------------------------------------------------------------
_T = np.arange(200) * 0.02
_NOISE = np.random.default_rng(0).standard_normal(200)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: identify.force_ring([1.0, 2.0], [3.0, 4.0]), "too few samples"),
        (lambda: identify.force_ring([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]), "do not vary"),
        (lambda: identify.force_ring([1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0]), "same length"),
        (lambda: identify.force_ring([1.0, np.nan, 3.0], [1.0, 2.0, 3.0]), "finite"),
        (lambda: identify.spring_stiffness([0.1, 0.2, 0.3], [1.0, 2.0, 3.0], -0.05), "r must"),
        (lambda: identify.free_decay(_T, np.ones(200), 1.0), "no oscillation"),
        (lambda: identify.free_decay(_T, np.exp(-_T), 1.0), "no oscillation"),
        (lambda: identify.free_decay(_T, _NOISE, 1.0), "no oscillation"),
        (lambda: identify.free_decay(_T[:10], _NOISE[:10], 1.0), "too few samples"),
        (lambda: identify.free_decay(_T**2, _NOISE, 1.0), "constant step"),
        (lambda: identify.motor_step(_T, np.ones(200), _NOISE), "no step"),
        (lambda: identify.motor_step(_T, np.sin(_T), _NOISE), "one step"),
        (lambda: identify.motor_step(_T, _T > 1.0, np.zeros(200)), "did not follow"),
        (lambda: identify.loop_delay_from_decay(_T, np.ones(200), m=1.0, k_P=20.0,
                                                zeta_P=0.0, k_s=0.35, r=0.05), "constant"),
        (lambda: identify.loop_delay_from_decay(_T, _NOISE, m=1.0, k_P=20.0, zeta_P=0.0,
                                                k_s=0.35, r=0.05, bounds=(0.1, 0.0)), "bounds"),
    ],
)
def test_bad_input_raises_one_clear_line(call: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        call()  # type: ignore[operator]
    assert "\n" not in str(info.value)


# -- configuration file --------------------------------------------------------------------
def test_write_rig_config_creates_and_updates_keeping_other_tables(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    identify.write_rig_config(path, {"k_s": 0.35})
    assert tomllib.loads(path.read_text()) == {"rig": {"k_s": 0.35}}
    path.write_text('[run]\nmode = "decay"\n\n[rig]\nk_s = 0.35\nr = 0.05\nx0 = 0.05\n')
    identify.write_rig_config(path, {"k_s": 0.3501, "motor_lag": 0.012,
                                     "predictor.horizon": 0.047})
    data = tomllib.loads(path.read_text())
    assert data["run"] == {"mode": "decay"}
    assert data["rig"] == {"k_s": 0.3501, "r": 0.05, "x0": 0.05, "motor_lag": 0.012}
    assert data["predictor"] == {"horizon": 0.047}
    _, cfg = resolve(str(path))  # a valid rthm configuration
    assert cfg.rig.k_s == 0.3501 and cfg.predictor.horizon == 0.047


@pytest.mark.parametrize(
    ("updates", "message"),
    [({"k_z": 1.0}, "unknown key rig.k_z"), ({"k_s": -1.0}, "rig.k_s must be > 0"),
     ({"nope.k": 1.0}, "unknown section")],
)
def test_write_rig_config_rejects_bad_keys_and_leaves_the_file(
    tmp_path: Path, updates: dict[str, float], message: str
) -> None:
    path = tmp_path / "rig.toml"
    path.write_text("[rig]\nk_s = 0.35\n")
    with pytest.raises(ConfigError, match=message):
        identify.write_rig_config(path, updates)
    assert path.read_text() == "[rig]\nk_s = 0.35\n"


# -- command line --------------------------------------------------------------------------
def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="rthm")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["identify", *argv])
    return int(args.func(args))


def test_cli_decay_from_a_run_directory(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    name, cfg = resolve("free_decay", ["run.duration=60", "rig.zeta_P=0.01"])
    run = tmp_path / "run"
    write_run(mil.run(cfg, case=name), run, report=False)
    rig_file = tmp_path / "rig.toml"
    assert _cli(["decay", str(run), "--position", "x_us", "--write-config", str(rig_file)]) == 0
    printed = capsys.readouterr().out
    assert "f0   = 0.526" in printed and "±" in printed
    result = json.loads((run / "identify_decay.json").read_text())
    assert result["kind"] == "decay"
    assert result["result"]["zeta"] == pytest.approx(0.01, rel=0.1)
    assert (run / "identify_decay.png").stat().st_size > 0
    rig = tomllib.loads(rig_file.read_text())["rig"]
    assert rig["k_P"] == pytest.approx(cfg.rig.k_P, rel=0.02) and rig["m_P"] == cfg.rig.m_P


def test_cli_loop_delay_writes_the_horizon(tmp_path: Path) -> None:
    name, cfg = resolve("decay_following", ["predictor.horizon=0.04", "run.duration=20"])
    run = tmp_path / "run"
    write_run(mil.run(cfg, case=name), run, report=False)
    out = tmp_path / "out"
    rig_file = tmp_path / "rig.toml"
    assert _cli(["loop-delay", str(run), "--out", str(out), "--write-config", str(rig_file)]) == 0
    result = json.loads((out / "identify_loop_delay.json").read_text())
    assert result["equivalent_delay"] == pytest.approx(0.046, abs=0.005)
    horizon = tomllib.loads(rig_file.read_text())["predictor"]["horizon"]
    assert horizon == pytest.approx(result["equivalent_delay"])
    assert (out / "identify_loop_delay.png").stat().st_size > 0


def test_cli_force_ring_spring_and_motor_step_from_csv(
    tmp_path: Path, held: HeldTensions
) -> None:
    rp = held.rig_params
    calib = tmp_path / "calibration.csv"
    write_csv(calib, {"voltage": held.per_level(held.voltage),
                      "force": held.per_level(held.tension)})
    assert _cli(["force-ring", str(calib)]) == 0
    ring = json.loads((tmp_path / "identify_force_ring.json").read_text())["result"]
    assert ring["a"] == pytest.approx(rp.force_cal_a, rel=0.01)

    spring = tmp_path / "spring.csv"
    write_csv(spring, {"theta_M": held.motor, "theta_w": held.wheel, "force_true": held.tension})
    assert _cli(["spring", str(spring), "--force", "force_true", "--radius", "0.05"]) == 0
    k_s = json.loads((tmp_path / "identify_spring.json").read_text())["result"]["k_s"]
    assert k_s == pytest.approx(rp.k_s, rel=0.02)

    t, cmd, angle = motor_step_record(0.05)
    step = tmp_path / "step.csv"
    write_csv(step, {"t": t, "theta_M_cmd": cmd, "theta_M": angle})
    assert _cli(["motor-step", str(step), "--out", str(tmp_path / "m")]) == 0
    motor = json.loads((tmp_path / "m" / "identify_motor_step.json").read_text())["result"]
    assert motor["dead_time"] == pytest.approx(rp.motor_dead_time, abs=0.001)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["decay", "{tmp}/missing.csv", "--mass", "1"], "no such file"),
        (["decay", "{tmp}/data.csv", "--mass", "1", "--position", "x_us"], "no column 'x_us'"),
        (["decay", "{tmp}/data.csv"], "--mass is needed"),
        (["decay", "{tmp}/data.csv", "--mass", "1", "--end", "0.1"], "too few samples"),
        (["loop-delay", "{tmp}/data.csv", "--mass", "1"], "--radius is needed"),
    ],
)
def test_cli_bad_input(tmp_path: Path, argv: list[str], message: str) -> None:
    write_csv(tmp_path / "data.csv", {"t": _T, "x_P": np.sin(2.0 * _T)})
    with pytest.raises(ConfigError, match=message):
        _cli([a.replace("{tmp}", str(tmp_path)) for a in argv])
