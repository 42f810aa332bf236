"""Polynomial predictor (9.6) against independent numpy.polyfit extrapolation and closed forms."""

from typing import Any

import numpy as np
import pytest

from rthm.blocks.predictor import (
    PolynomialPredictor,
    SampleHistory,
    polynomial_weights,
    predict_general,
)

DT = 0.02


def horizons(samples: int) -> list[float]:
    """0, fractions of dt, a few dt, and several windows ahead [s]."""
    window = (samples - 1) * DT
    return [0.0, 0.1 * DT, 0.5 * DT, DT, 2.3 * DT, 0.046, window, 2 * window, 3 * window]


# Tolerances against polyfit: 1e-9 absolute for predictions of order 1; far extrapolations
# (degree 5, three windows ahead) reach 1e4-1e5, where both fits agree to ~1e-12 relative.
ABS, REL = 1e-9, 1e-11


def polyfit_extrapolation(t: np.ndarray, y: np.ndarray, t_target: float, degree: int) -> float:
    """Independent reference: polyfit on t shifted by t[-1] and scaled by the span."""
    span = t[-1] - t[0]
    coeffs = np.polyfit((t - t[-1]) / span, y, degree)
    return float(np.polyval(coeffs, (t_target - t[-1]) / span))


@pytest.mark.parametrize("degree", [1, 2, 3, 4, 5])
def test_weights_match_polyfit(degree: int) -> None:
    rng = np.random.default_rng(1000 + degree)
    for samples in range(degree + 1, 41):
        t = np.arange(samples) * DT
        y = rng.standard_normal(samples)
        for horizon in horizons(samples):
            predictor = PolynomialPredictor(
                degree=degree, samples=samples, horizon=horizon, dt=DT
            )
            expected = polyfit_extrapolation(t, y, t[-1] + horizon, degree)
            assert predictor.predict(y) == pytest.approx(expected, abs=ABS, rel=REL), (
                degree,
                samples,
                horizon,
            )


@pytest.mark.parametrize("degree", [1, 2, 3, 4, 5])
def test_general_matches_polyfit_with_jitter(degree: int) -> None:
    rng = np.random.default_rng(2000 + degree)
    for samples in range(degree + 1, 41):
        t = 3.7 + np.cumsum(DT * rng.uniform(0.6, 1.4, samples))  # jittered sample times
        y = rng.standard_normal(samples)
        for horizon in horizons(samples):
            expected = polyfit_extrapolation(t, y, t[-1] + horizon, degree)
            got = predict_general(t, y, t[-1] + horizon, degree)
            assert got == pytest.approx(expected, abs=ABS, rel=REL), (degree, samples, horizon)


def test_general_equals_fixed_rate_weights_on_uniform_times() -> None:
    rng = np.random.default_rng(3)
    t = 12.0 + np.arange(6) * DT
    y = rng.standard_normal(6)
    predictor = PolynomialPredictor(degree=3, samples=6, horizon=0.046, dt=DT)
    assert predict_general(t, y, t[-1] + 0.046, 3) == pytest.approx(predictor.predict(y), abs=1e-12)


@pytest.mark.parametrize("fit_degree", [0, 1, 2, 3, 4, 5])
def test_reproduces_polynomials_of_degree_up_to_n(fit_degree: int) -> None:
    rng = np.random.default_rng(fit_degree)
    for degree in range(fit_degree + 1):
        for samples in (fit_degree + 1, fit_degree + 4, 30):
            coeffs = rng.standard_normal(degree + 1)
            t = 5.0 + np.arange(samples) * DT
            t_jitter = t + rng.uniform(-0.3, 0.3, samples) * DT
            for horizon in horizons(samples):
                predictor = PolynomialPredictor(
                    degree=fit_degree, samples=samples, horizon=horizon, dt=DT
                )
                exact = np.polyval(coeffs, t[-1] + horizon - 5.0)
                got = predictor.predict(np.polyval(coeffs, t - 5.0))
                assert got == pytest.approx(exact, abs=1e-10, rel=1e-10)
                exact = np.polyval(coeffs, t_jitter[-1] + horizon - 5.0)
                got = predict_general(
                    t_jitter, np.polyval(coeffs, t_jitter - 5.0), t_jitter[-1] + horizon, fit_degree
                )
                assert got == pytest.approx(exact, abs=1e-10, rel=1e-10)


def test_closed_form_weights() -> None:
    # Linear through two points, one step ahead: 2 y[-1] − y[-2].
    np.testing.assert_allclose(polynomial_weights(1, 2, DT, DT), [-1.0, 2.0], atol=1e-14)
    # Degree 0 is the window mean, whatever the horizon.
    np.testing.assert_allclose(polynomial_weights(0, 5, 0.3, DT), np.full(5, 0.2), atol=1e-15)
    # Horizon 0 with m = n + 1 interpolates: the newest sample.
    np.testing.assert_allclose(polynomial_weights(3, 4, 0.0, DT), [0, 0, 0, 1], atol=1e-13)


def test_frequency_response() -> None:
    predictor = PolynomialPredictor(degree=3, samples=6, horizon=0.046, dt=DT)
    freqs = np.array([0.0, 0.05, 0.1, 0.5, 1.0, 3.0])
    response = predictor.frequency_response(freqs)
    assert response[0] == pytest.approx(1.0, abs=1e-12)
    # Definition: prediction of a sampled complex exponential, relative to its newest sample.
    t = np.arange(6) * DT
    for f, h in zip(freqs, response, strict=True):
        signal = np.exp(2j * np.pi * f * t)
        assert predictor.weights @ signal / signal[-1] == pytest.approx(h, abs=1e-12)
    # Close to the ideal e^{jωh} at low frequency (error O(ω^{n+1})).
    ideal = np.exp(2j * np.pi * freqs * 0.046)
    assert np.abs(response[:3] - ideal[:3]).max() < 1e-6
    assert np.abs(response[:5] - ideal[:5]).max() < 0.01  # up to 1 Hz


def test_with_horizon_returns_new_predictor() -> None:
    predictor = PolynomialPredictor(degree=3, samples=6, horizon=0.0, dt=DT)
    later = predictor.with_horizon(0.046)
    assert predictor.horizon == 0.0
    assert later.horizon == 0.046
    np.testing.assert_allclose(later.weights, polynomial_weights(3, 6, 0.046, DT))
    assert later == PolynomialPredictor(degree=3, samples=6, horizon=0.046, dt=DT)
    with pytest.raises(ValueError):
        predictor.weights[0] = 1.0  # read-only


def test_sample_history_and_warm_up() -> None:
    predictor = PolynomialPredictor(degree=1, samples=3, horizon=DT, dt=DT)
    history = SampleHistory(3)
    assert not history.full
    predictions = []
    for value in [1.0, 2.0, 3.0, 5.0]:
        history = history.push(value)
        predictions.append(predictor.predict(history.values))
    assert history.full
    assert history.values == (2.0, 3.0, 5.0)
    np.testing.assert_array_equal(history.array(), [2.0, 3.0, 5.0])
    # Warm-up: newest value until full, then the fit (line through 1,2,3 → 4; 2,3,5 → 6.333…).
    assert predictions == pytest.approx([1.0, 2.0, 4.0, 19.0 / 3.0])
    assert SampleHistory(3).push(1.0) == SampleHistory(3, (1.0,))


def test_predict_uses_last_samples_only() -> None:
    predictor = PolynomialPredictor(degree=2, samples=4, horizon=0.01, dt=DT)
    y = np.random.default_rng(5).standard_normal(10)
    assert predictor.predict(y) == predictor.predict(y[-4:])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"degree": 6, "samples": 6, "horizon": 0.0, "dt": DT},
            r"predictor\.degree must be < predictor\.samples \(got 6 >= 6\)",
        ),
        ({"degree": -1, "samples": 6, "horizon": 0.0, "dt": DT}, r"predictor\.degree"),
        ({"degree": 2.0, "samples": 6, "horizon": 0.0, "dt": DT}, r"predictor\.degree"),
        ({"degree": 2, "samples": 6.0, "horizon": 0.0, "dt": DT}, r"predictor\.samples"),
        ({"degree": 3, "samples": 6, "horizon": -0.01, "dt": DT}, r"predictor\.horizon"),
        ({"degree": 3, "samples": 6, "horizon": float("inf"), "dt": DT}, r"predictor\.horizon"),
        ({"degree": 3, "samples": 6, "horizon": float("nan"), "dt": DT}, r"predictor\.horizon"),
        ({"degree": 3, "samples": 6, "horizon": 0.0, "dt": 0.0}, r"predictor\.dt"),
        ({"degree": 3, "samples": 6, "horizon": 0.0, "dt": -DT}, r"predictor\.dt"),
    ],
)
def test_validation(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PolynomialPredictor(**kwargs)
    with pytest.raises(ValueError, match=message):
        polynomial_weights(**kwargs)


def test_general_validation() -> None:
    t = np.arange(4) * DT
    with pytest.raises(ValueError, match=r"predictor\.degree must be < predictor\.samples"):
        predict_general(t, np.zeros(4), 0.1, 4)
    with pytest.raises(ValueError, match="strictly increasing"):
        predict_general(t[::-1], np.zeros(4), 0.1, 1)
    with pytest.raises(ValueError, match="equal length"):
        predict_general(t, np.zeros(3), 0.1, 1)
    with pytest.raises(ValueError, match="t_target"):
        predict_general(t, np.zeros(4), float("nan"), 1)
    with pytest.raises(ValueError, match="history"):
        PolynomialPredictor(degree=1, samples=2, horizon=0.0, dt=DT).predict([])
    with pytest.raises(ValueError, match=r"predictor\.samples"):
        SampleHistory(0)


def test_estimation_predicts_on_the_actual_times_when_a_sample_is_late_or_missing() -> None:
    """A stalled host: one sample 8 ms late, the next one skipped. A cubic wheel motion is
    then still predicted exactly (degree-3 fit of a cubic) on both paths; the fixed weights,
    which take the samples as evenly spaced, would miss it by far."""
    from rthm.cases import resolve
    from rthm.runtime.loop import Estimation, Measurement

    _, cfg = resolve("hybrid_case1", ["observer.bias_enabled=false"])
    T = cfg.loop.period

    def theta(t: float) -> float:
        return 0.3 * t - 0.8 * t**2 + 0.5 * t**3

    def feed(est: Estimation, t: float) -> Any:
        return est.step(Measurement(t=t, theta_e=theta(t), x_us=0.24, force_meas=5.0,
                                    theta_M=0.7))

    est = Estimation(cfg, x_ref=0.24)
    for k in range(12):
        feed(est, k * T)
    assert est.irregular == 0
    feed(est, 12 * T + 0.008)  # late
    e = feed(est, 14 * T)  # 13·T skipped
    h, last = e.horizon, 14 * T
    assert est.irregular == 4  # two steps, both paths
    assert e.theta_w_pred == pytest.approx(theta(last + h), abs=1e-12)
    assert e.x_pred == pytest.approx(0.24 + cfg.rig.r * theta(last + e.horizon_sub), abs=1e-12)
    uniform = float(polynomial_weights(cfg.predictor.degree, cfg.predictor.samples, h, T)
                    @ est.predictor.history)
    assert abs(uniform - theta(last + h)) > 1e-4  # 1000× the fit's error and more
    regular = Estimation(cfg, x_ref=0.24)
    for k in range(30):  # on the grid: the fixed weights, bit for bit
        e = feed(regular, k * T)
    assert regular.irregular == 0
    assert e.theta_w_pred == float(polynomial_weights(
        cfg.predictor.degree, cfg.predictor.samples, h, T) @ regular.predictor.history)
