"""The virtual rig in the loop against closed forms and the thesis' orderings (virtual time)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from rthm.cases import resolve
from rthm.results.analysis import delay_damping
from rthm.runtime import mil

QUIET = [
    "rig.bridge_noise=0", "rig.us_noise=0", "rig.us_outlier_prob=0", "rig.vib_amplitudes=[0,0]",
]
NO_FRICTION = ["rig.friction_coulomb=0", "rig.friction_viscous=0"]


@pytest.mark.parametrize("m_P", [1.84, 1.0])  # Table A.1
@pytest.mark.parametrize("h", [0.001, 0.002, 0.005])
def test_ideal_actuator_decay_gives_delay_damping(m_P: float, h: float) -> None:
    """Following-mode decay with a pure dead time h: added damping = (12.3) within 10 %.

    The loop runs at T = 0.5 ms, so its zero-order hold adds T/2 of delay; the motor's dead
    time is h − T/2 so that the whole loop's pure delay is h.
    """
    T = 0.0005
    _, cfg = resolve("decay_following", [
        *QUIET, *NO_FRICTION, f"rig.m_P={m_P}", "rig.motor_lag=0", "rig.motor_resolution=0",
        f"rig.motor_dead_time={h - T / 2}", "rig.motor_speed_max=100", "rig.dt=0.0001",
        f"loop.period={T}", "loop.computation_delay=0", "predictor.horizon=0",
        "run.duration=25", "rig.x0=0.02",
    ])
    result = mil.run(cfg)
    decay = result.kpis["decay"]
    f0 = math.sqrt(cfg.rig.k_P / m_P) / (2 * math.pi)
    expected = delay_damping(h=h, k_s=cfg.rig.k_s, r=cfg.rig.r, m_P=m_P, f0=f0)
    added = decay["zeta"] - cfg.rig.zeta_P
    assert added == pytest.approx(expected, rel=0.10)
    # the wheel rides with the mass: it adds J_w/r² to the moving mass, nothing else
    m_eff = m_P + cfg.rig.J_w / cfg.rig.r**2
    assert decay["f0"] == pytest.approx(f0 * math.sqrt(m_P / m_eff), rel=0.01)


def _fixed_mass_mse(scale: float, frequency: float = 1.0) -> float:
    """Feedforward alone on the fixed mass with every delay of the loop scaled by ``scale``."""
    period = max(0.001, round(0.02 * scale, 3))
    _, cfg = resolve("fixed_sine", [
        *QUIET, *NO_FRICTION, "predictor.horizon=0", f"load.frequency={frequency}",
        f"rig.motor_dead_time={0.019 * scale}", f"rig.motor_lag={0.013 * scale}",
        f"loop.period={period}", f"loop.computation_delay={min(0.004 * scale, period / 2)}",
        "run.duration=10",
    ])
    return float(mil.run(cfg).kpis["force_mse"])


def test_feedforward_mse_vanishes_with_the_delays() -> None:
    """(8.2) alone tracks the force on a fixed mass; its error is the loop's delay (12.1)."""
    mse = [_fixed_mass_mse(s) for s in (1.0, 0.5, 0.25, 0.1, 0.0)]
    assert all(a > b for a, b in itertools.pairwise(mse)), mse
    assert mse[-1] < 2e-3 * mse[0]
    assert mse[3] < 0.03 * mse[0]  # the error of a delay D goes as D² (12.2)
    # with delay D the error of a sine is 2A²sin²(ωD/2) (A = 1.5 N): check the delay scale
    omega = 2 * math.pi * 1.0
    delay = 2 * math.asin(math.sqrt(mse[0] / (2 * 1.5**2))) / omega
    assert 0.040 < delay < 0.055  # T/2 + 4 + 19 ms + the lag's phase delay


@pytest.mark.parametrize(
    ("frequency", "best_h"), [(0.1, 0.05), (0.5, 0.05), (1.0, 0.05), (2.0, 0.04), (3.0, 0.035)]
)
def test_prediction_with_the_right_horizon_lowers_the_mse(frequency: float, best_h: float) -> None:
    """Table 12.1's ordering: at each frequency the thesis' best h beats no prediction."""
    def mse(h: float) -> float:
        _, cfg = resolve("fixed_sine", [
            f"load.frequency={frequency}", f"predictor.horizon={h}", "run.duration=30",
        ])
        return float(mil.run(cfg).kpis["force_mse"])

    assert mse(best_h) < 0.8 * mse(0.0)


def test_hybrid_with_an_ideal_rig_reproduces_the_baseline() -> None:
    """With every delay, noise and friction removed, the hybrid test is the coupled system."""
    _, cfg = resolve("hybrid_case1", [
        *QUIET, *NO_FRICTION, "rig.motor_lag=0", "rig.motor_dead_time=0", "rig.dt=0.0005",
        "loop.period=0.001", "loop.computation_delay=0", "predictor.horizon=0",
        "rig.motor_speed_max=100", "rig.motor_resolution=0", "run.duration=60",
    ])
    result = mil.run(cfg)
    # the wheel's inertia (0.075 kg of 1.84) is the one thing the baseline does not have
    assert result.kpis["x_P_nrmse"] < 0.02
    assert result.kpis["x_N_nrmse"] < 0.01


def test_default_rig_damps_the_physical_peak_more_in_case_ii() -> None:
    """Ch. 13: the 0.52 Hz peak is smaller in the hybrid test than in the baseline, more so
    in Case II (f0_N = 0.2 Hz) than in Case I (0.1 Hz)."""
    ratios = []
    for case in ("hybrid_case1", "hybrid_case2"):
        _, cfg = resolve(case)
        ratios.append(mil.run(cfg).kpis["psd_ratio_high_mode"])
    assert ratios[0] < 1.0
    assert ratios[1] < ratios[0]


def test_following_mode_decay_regimes_of_the_default_rig() -> None:
    """12.1.2: without prediction the delay damps the decay heavily — over-damped for the
    1.0 kg mass (Fig. 12.8), ζ ≈ (12.3) at the loop's equivalent delay for 1.84 kg — damped
    at h = 0.046 s, unstable (the actuator's damping negative) at 0.055 s."""
    def decay(h: float, m: float) -> dict[str, object]:
        _, cfg = resolve("decay_following", [f"predictor.horizon={h}", f"rig.m_P={m}",
                                             "run.duration=60"])
        return dict(mil.run(cfg).kpis["decay"])

    assert decay(0.0, 1.0)["regime"] == "over-damped"
    heavy = decay(0.0, 1.84)
    f0 = math.sqrt(20.098 / 1.84) / (2 * math.pi)
    expected = delay_damping(h=0.046, k_s=0.3499, r=0.05, m_P=1.84, f0=f0)  # ≈ 0.53
    assert heavy["zeta_estimate"] == pytest.approx(expected, rel=0.15)
    assert decay(0.046, 1.84)["regime"] == "damped"
    assert decay(0.055, 1.84)["regime"] == "unstable"


def test_network_dead_time_shows_as_loop_latency() -> None:
    """A modelled link of d each way comes back as a measured round trip of 2d; the reference
    is used at the first tick after it arrives (its age, a whole number of periods)."""
    _, cfg = resolve("hybrid_case1", ["network.delay=0.015", "run.duration=10"])
    result = mil.run(cfg)
    np.testing.assert_allclose(result.signals["latency"][10:], 0.03)
    np.testing.assert_allclose(result.signals["age"][10:], 0.04)  # next tick after 30 ms
    assert result.kpis["latency_mean"] == pytest.approx(0.03, abs=0.002)
    # the substructure's input is predicted by the horizon plus that age, once it has adapted
    assert result.signals["horizon_sub"][-1] == pytest.approx(cfg.predictor.horizon + 0.04)


def test_jitter_and_loss_keep_the_loop_finite_and_newest_first() -> None:
    _, cfg = resolve("hybrid_case1", [
        "network.delay=0.01", "network.jitter=0.01", "network.loss=0.2", "run.duration=20",
    ])
    result = mil.run(cfg)
    age = result.signals["age"][50:]
    assert np.all(age >= 0.0)
    assert age.max() > 0.04  # losses show up as older references held
    assert result.kpis["all_finite"]


def test_bias_observer_gates_ultrasound_outliers() -> None:
    """With the HC-SR04's outliers (7.2.1) the gated bias observer costs almost nothing;
    without the gate each outlier kicks the wheel-angle estimate."""
    def mse(*sets: str) -> float:
        _, cfg = resolve("moving_sine", ["run.duration=60", *sets])
        return float(mil.run(cfg).kpis["force_mse"])

    off = mse()
    gated = mse("observer.bias_enabled=true")
    ungated = mse("observer.bias_enabled=true", "observer.us_gate=0")
    assert gated < 1.3 * off
    assert ungated > 5 * gated



def test_bias_observer_removes_encoder_slip() -> None:
    """11.3: the encoder loses 0.2 % of the motion while the wheel winds in. The drift is an
    error in θ_w, so the feedforward (8.2) deflects the spring by it: a force error of
    k_s·b/r. The bias observer pulls θ̂_w back to the drift-free ultrasound."""
    sets = ["run.duration=120", "rig.encoder_slip=0.002", "rig.encoder_slip_zone=[0.0, 6.28]",
            "rig.encoder_slip_direction=1", "rig.us_outlier_prob=0"]

    def run(*extra: str) -> tuple[float, float]:
        _, cfg = resolve("moving_sine", [*sets, *extra])
        result = mil.run(cfg)
        err = result.signals["x_P_hat"] - result.signals["x_P"]
        return float(np.mean(np.abs(err[-1500:]))), float(result.kpis["force_mse"])

    drift, mse = run()
    drift_obs, mse_obs = run("observer.bias_enabled=true", "observer.bias_gain=0.5")
    assert drift > 0.005  # millimetres per minute accumulate
    assert drift_obs < 0.1 * drift
    assert mse_obs < 0.1 * mse
