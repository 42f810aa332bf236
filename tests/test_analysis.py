"""Closed forms of rthm.results.analysis against direct evaluations and independent derivations."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from rthm.blocks.predictor import polynomial_weights
from rthm.config import RigConfig
from rthm.results.analysis import (
    SUMMARY_FIELDS,
    analysis_figures,
    analysis_summary,
    coupled_frequencies,
    delay_damping,
    force_tracking_response,
    predictor_error,
    wheel_mass_mode,
)

LAG = RigConfig().motor_lag  # the default rig's motor lag [s]

RIG = {"k_s": 0.3499, "r": 0.05, "m_P": 1.84}
LOOP = {
    "dead_time": 0.019,
    "lag": LAG,
    "sampling_period": 0.02,
    "computation_delay": 0.004,
    "k_s": 0.3499,
    "r": 0.05,
}


@pytest.mark.parametrize("h", [-0.01, 0.0, 0.001, 0.035, 0.046])
@pytest.mark.parametrize("f0", [0.526, 0.71])
def test_delay_damping_is_12_3(h: float, f0: float) -> None:
    m_P = RIG["m_P"]
    k = m_P * (2 * math.pi * f0) ** 2
    # second form of (12.3): ζ = h k_s / (2 r² √(k m))
    expected = h * RIG["k_s"] / (2 * RIG["r"] ** 2 * math.sqrt(k * m_P))
    assert delay_damping(h=h, f0=f0, **RIG) == pytest.approx(expected, rel=1e-12, abs=1e-15)


def test_delay_damping_equals_viscous_damper_of_9_7() -> None:
    # force error (k_s/r²)·h·ẋ is a damper c = h k_s/r²; ζ = c / (2 m ω0)
    h, f0 = 0.02, 0.526
    c = h * RIG["k_s"] / RIG["r"] ** 2
    zeta = c / (2 * RIG["m_P"] * 2 * math.pi * f0)
    assert delay_damping(h=h, f0=f0, **RIG) == pytest.approx(zeta, rel=1e-12)


@pytest.mark.parametrize(
    ("m_P", "k_P", "m_N", "k_N"),
    [(1.84, 20.1, 0.5, 0.197), (1.84, 20.1, 0.5, 0.79), (1.0, 19.9, 2.0, 5.0), (1, 1, 1, 1)],
)
def test_coupled_frequencies_match_quadratic_in_omega_squared(
    m_P: float, k_P: float, m_N: float, k_N: float
) -> None:
    # det(K − λM) = m_P m_N λ² − (m_N (k_P + k_N) + m_P k_N) λ + k_P k_N = 0
    a = m_P * m_N
    b = -(m_N * (k_P + k_N) + m_P * k_N)
    c = k_P * k_N
    disc = math.sqrt(b * b - 4 * a * c)
    lam = sorted([(-b - disc) / (2 * a), (-b + disc) / (2 * a)])
    expected = np.sqrt(lam) / (2 * math.pi)
    got = coupled_frequencies(m_P=m_P, k_P=k_P, m_N=m_N, k_N=k_N)
    assert got.shape == (2,)
    assert got[0] <= got[1]
    np.testing.assert_allclose(got, expected, rtol=1e-12)


def test_wheel_mass_mode_thesis_10_4() -> None:
    # thesis: (1/2π)√((20 + 0.34/0.05²)/(1.84 + 0.15)) ≈ 1.4 Hz
    f = wheel_mass_mode(k_P=20.0, k_s=0.3499, r=0.05, m_P=1.84, m_w_eff=0.15)
    assert f == pytest.approx(1.4, abs=0.05)
    assert f == pytest.approx(math.sqrt((20 + 0.3499 / 0.0025) / 1.99) / (2 * math.pi), rel=1e-12)


@pytest.mark.parametrize(("degree", "samples"), [(1, 2), (1, 6), (2, 6), (3, 6), (3, 30)])
@pytest.mark.parametrize("horizon", [0.0, 0.035, 0.046])
def test_predictor_error_vanishes_at_low_frequency(
    degree: int, samples: int, horizon: float
) -> None:
    freqs = np.array([1e-1, 1e-2, 1e-3, 1e-4])
    gain, phase_error = predictor_error(
        degree=degree, samples=samples, horizon=horizon, dt=0.02, freqs=freqs
    )
    # exact for lines (degree ≥ 1): both errors fall at least like ω², 100× per decade
    for error in (np.abs(gain - 1.0), np.abs(phase_error)):
        assert np.all(error[1:] <= error[:-1] / 50 + 1e-13)
        assert error[-1] < 1e-8


@pytest.mark.parametrize(("degree", "samples"), [(1, 2), (1, 6), (3, 6), (5, 12)])
@pytest.mark.parametrize("horizon", [0.0, 0.046, 0.2])
def test_predictor_predicts_a_line_exactly(degree: int, samples: int, horizon: float) -> None:
    dt = 0.02
    t = 3.7 + np.arange(samples) * dt
    y = -0.4 + 2.5 * t
    w = polynomial_weights(degree, samples, horizon, dt)
    assert w @ y == pytest.approx(-0.4 + 2.5 * (t[-1] + horizon), rel=1e-12)


@pytest.mark.parametrize("f", [0.5, 2.0, 3.0])
def test_predictor_error_matches_filtered_sine(f: float) -> None:
    # apply the weights to a sampled sine and compare with gain·sin(ω(t+h) + error)
    degree, samples, horizon, dt = 3, 6, 0.046, 0.02
    w = polynomial_weights(degree, samples, horizon, dt)
    gain, phase_error = predictor_error(
        degree=degree, samples=samples, horizon=horizon, dt=dt, freqs=[f]
    )
    omega = 2 * np.pi * f
    phase = math.radians(float(phase_error[0]))
    for t_newest in (0.0, 0.13, 1.01):
        t = t_newest - (samples - 1 - np.arange(samples)) * dt
        predicted = w @ np.sin(omega * t)
        expected = gain[0] * math.sin(omega * (t_newest + horizon) + phase)
        assert predicted == pytest.approx(expected, abs=1e-12)


def test_predictor_error_keeps_shape_of_freqs() -> None:
    gain, phase = predictor_error(degree=3, samples=6, horizon=0.046, dt=0.02, freqs=1.0)
    assert gain.shape == () and phase.shape == ()


FREQS = np.array([0.01, 0.1, 0.5, 1.0, 3.0, 10.0])


def motor(f: np.ndarray) -> np.ndarray:
    s = 2j * np.pi * f
    delay = LOOP["dead_time"] + LOOP["computation_delay"] + LOOP["sampling_period"] / 2
    return np.exp(-s * delay) / (LOOP["lag"] * s + 1)


def test_force_tracking_without_pid_is_the_motor() -> None:
    t_ref, t_dist = force_tracking_response(FREQS, **LOOP)
    g = motor(FREQS)
    np.testing.assert_allclose(t_ref, g, rtol=1e-13)
    np.testing.assert_allclose(t_dist, LOOP["k_s"] / LOOP["r"] * (g - 1), rtol=1e-13)


def test_force_tracking_at_zero_frequency() -> None:
    t_ref, t_dist = force_tracking_response([0.0], **LOOP, kp=0.01, kd=0.001, derivative_tau=0.01)
    assert t_ref[0] == pytest.approx(1.0)
    assert t_dist[0] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="integral"):
        force_tracking_response([0.0], **LOOP, ki=0.1)


@pytest.mark.parametrize(
    "pid",
    [
        {"kp": 0.02},
        {"kp": 0.01, "ki": 0.5},
        {"kp": 0.01, "ki": 0.2, "kd": 0.001, "derivative_tau": 0.01},
        {"kd": 0.002, "derivative_tau": 0.005},
    ],
)
def test_force_tracking_with_pid_matches_numeric_loop_solve(pid: dict[str, float]) -> None:
    t_ref, t_dist = force_tracking_response(FREQS, **LOOP, **pid)
    k = LOOP["k_s"] / LOOP["r"]
    for i, f in enumerate(FREQS):
        s = 2j * np.pi * f
        g = motor(np.array([f]))[0]
        c = (
            pid.get("kp", 0.0)
            + pid.get("ki", 0.0) / s
            + pid.get("kd", 0.0) * s / (pid.get("derivative_tau", 0.0) * s + 1)
        )
        # unknowns [θ_M, F]:
        #   θ_M − G(F_ref r/k_s + θ_w + C(F_ref − F)) = 0  →  θ_M + G C F = G(r/k_s + C)F_ref + Gθ_w
        #   F − (k_s/r)(θ_M − θ_w) = 0                      →  −k θ_M + F = −k θ_w
        a = np.array([[1.0, g * c], [-k, 1.0]], dtype=complex)
        for inputs, expected in (((1.0, 0.0), t_ref[i]), ((0.0, 1.0), t_dist[i])):
            f_ref, theta_w = inputs
            rhs = np.array([g * (1 / k + c) * f_ref + g * theta_w, -k * theta_w], dtype=complex)
            _theta_m, force = np.linalg.solve(a, rhs)
            assert force == pytest.approx(expected, rel=1e-10, abs=1e-12)


def test_summary_of_thesis_defaults() -> None:
    s = analysis_summary({})
    json.dumps(s)  # plain values only
    assert set(s) == set(SUMMARY_FIELDS)
    # T/2 + computation + dead time = 10 + 4 + 19 ms; the thesis expected ≈ 35 ms (9.2.1.1)
    assert s["pure_delay"] == pytest.approx(0.033)
    f0 = math.sqrt(20.098 / 1.84) / (2 * math.pi)  # default k_P, m_P: 0.526 Hz (Table 13.1)
    omega0 = 2 * math.pi * f0
    h_eq = 0.033 + math.atan(omega0 * LAG) / omega0  # (9.1)
    assert s["equivalent_delay"] == pytest.approx(h_eq, rel=1e-12)
    assert s["damping_added_no_prediction"] == pytest.approx(
        delay_damping(h=h_eq, k_s=0.3499, r=0.05, m_P=1.84, f0=f0)
    )
    assert s["net_delay"] == pytest.approx(h_eq - 0.046)
    # the thesis decay in following mode was stable at h = 0.046 s and unstable at 0.047 s
    assert s["stable"] is True
    assert 0.045 < s["horizon_stability_limit"] < 0.0475
    at_limit = delay_damping(
        h=h_eq - s["horizon_stability_limit"], k_s=0.3499, r=0.05, m_P=1.84, f0=f0
    )
    assert at_limit == pytest.approx(-0.0003, rel=1e-9)
    k_P = 1.84 * omega0**2
    k_N = 0.5 * (2 * math.pi * 0.1) ** 2
    np.testing.assert_allclose(
        s["coupled_frequencies"], coupled_frequencies(m_P=1.84, k_P=k_P, m_N=0.5, k_N=k_N)
    )
    assert s["wheel_mass_mode"] == pytest.approx(
        wheel_mass_mode(k_P=k_P, k_s=0.3499, r=0.05, m_P=1.84, m_w_eff=1.875e-4 / 0.05**2)
    )
    assert s["predictor_freqs"] == [0.1, 0.5, 1.0, 2.0, 3.0]
    assert len(s["predictor_gain"]) == len(s["predictor_phase_error"]) == 5
    # no feedback: |T_ref| = 1/√(1 + (ω·lag)²) reaches −3 dB at ω = 1/lag
    assert s["tracking_bandwidth"] == pytest.approx(1 / (2 * math.pi * LAG), rel=1e-6)


def test_summary_reads_the_configuration() -> None:
    config = {
        "rig": {"m_P": 1.0, "k_P": 1.0 * (2 * math.pi * 0.71) ** 2},
        "network": {"delay": 0.005},
        "predictor": {"horizon": 0.06},
        "controller": {"kp": 0.01, "ki": 0.3},
        "substructure": {"f0_N": 0.2},
    }
    s = analysis_summary(config)
    # the network delays the substructure's reference, not the local θ_w path of (12.3)
    assert s["pure_delay"] == pytest.approx(0.033)
    assert s["network_round_trip"] == pytest.approx(2 * 0.005)
    assert s["horizon"] == 0.06
    assert s["damping_added"] == pytest.approx(
        delay_damping(h=s["equivalent_delay"] - 0.06, k_s=0.3499, r=0.05, m_P=1.0, f0=0.71)
    )
    assert s["stable"] is (s["damping_total"] > 0)
    bandwidth = s["tracking_bandwidth"]
    assert bandwidth is not None
    t_ref, _ = force_tracking_response([bandwidth], **LOOP, kp=0.01, ki=0.3, derivative_tau=0.01)
    assert abs(t_ref[0]) == pytest.approx(1 / math.sqrt(2), rel=1e-6)
    with pytest.raises(ValueError, match=r"predictor\.horizon"):
        analysis_summary({"predictor": {"horizon": "auto"}})


@pytest.mark.parametrize("delay", [0.0, 0.005, 0.05])
def test_network_delay_does_not_change_the_delay_damping(delay: float) -> None:
    """(12.3) is the local path's delay: the network only delays the substructure's reference,
    which the substructure's horizon (horizon + measured age) compensates."""
    local = analysis_summary({})
    s = analysis_summary({"network": {"delay": delay}})
    for key in ("pure_delay", "equivalent_delay", "net_delay", "damping_added",
                "damping_added_no_prediction", "damping_total", "stable",
                "horizon_stability_limit"):
        assert s[key] == local[key], key
    assert s["network_round_trip"] == pytest.approx(2 * delay)


def test_analysis_figures_are_written(tmp_path: Path) -> None:
    paths = analysis_figures({"controller": {"kp": 0.01, "ki": 0.2}}, tmp_path / "out")
    assert set(paths) == {"bode", "predictor", "damping"}
    for name, path in paths.items():
        assert path == tmp_path / "out" / f"{name}.png"
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert path.stat().st_size > 10_000


def test_summary_takes_a_full_scale_substructure_to_model_scale() -> None:
    # λ = 4: 32 kg → 0.5 kg (/λ³), 0.05 Hz → 0.1 Hz (·√λ), the model-scale defaults
    full = analysis_summary({"substructure": {"scale": 4.0, "m_N": 32.0, "f0_N": 0.05}})
    model = analysis_summary({})
    np.testing.assert_allclose(full["coupled_frequencies"], model["coupled_frequencies"])
