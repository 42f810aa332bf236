"""The model-based predictor (predictor.kind = kalman): the filter and its prediction against
closed forms, against the polynomial on noisy samples, and the predictors' registry."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg

from rthm.blocks.kalman import KalmanPredictor, MassModel
from rthm.blocks.predictor import polynomial_weights
from rthm.cases import resolve
from rthm.config import ConfigError
from rthm.runtime import mil, predictors

M, K, R, KW, XREF, T0 = 1.84, 20.098, 0.05, 5000.0, 0.1, 2.0
B = 2 * 0.0003 * math.sqrt(K * M)
DT, H = 0.02, 0.046


def model(**over: float) -> MassModel:
    args = {"m_P": M, "k_P": K, "b_P": B, "r": R, "k_wire": KW, "x_ref": XREF, "T0": T0}
    args.update(over)
    return MassModel(**args)


def free_motion(t: np.ndarray, tension: float, x0: float, v0: float) -> np.ndarray:
    """x(t) of m ẍ = −k x − b ẋ + T for a constant T: the damped oscillator's closed form
    about T/k."""
    wn = math.sqrt(K / M)
    zeta = B / (2 * math.sqrt(K * M))
    wd = wn * math.sqrt(1 - zeta**2)
    xs = tension / K
    a = x0 - xs
    c = (v0 + zeta * wn * a) / wd
    return xs + np.exp(-zeta * wn * t) * (a * np.cos(wd * t) + c * np.sin(wd * t))


def test_the_discrete_model_is_the_exponential_of_the_augmented_matrix() -> None:
    m = model()
    phi, gamma = m.discrete(DT)
    a = np.array([[0, 1], [-K / M, -B / M]])
    np.testing.assert_allclose(phi, scipy.linalg.expm(a * DT), rtol=1e-12)
    # Γ = ∫₀^T e^{Aτ} dτ · B, from A⁻¹(Φ − I)B
    np.testing.assert_allclose(gamma, np.linalg.solve(a, phi - np.eye(2)) @ [0, 1 / M],
                               rtol=1e-9)
    assert m.discrete(DT) is m.discrete(DT)  # cached


def test_the_wire_stretch_is_undone_both_ways() -> None:
    m = model()
    x = m.position(0.3, 5.0)
    assert x == pytest.approx(XREF + R * 0.3 - 3.0 / KW, abs=1e-15)
    assert m.wheel_angle(x, 5.0) == pytest.approx(0.3, abs=1e-13)


def test_on_a_noise_free_free_motion_the_prediction_is_the_closed_form() -> None:
    """A constant tension, the mass released off its equilibrium: after the filter has
    converged, the prediction h ahead is the closed form's θ_w there, to the micro-radian."""
    tension = 6.0
    t = np.arange(0, 20, DT)
    x = free_motion(t, tension, x0=0.25, v0=0.0)
    m = model()
    theta = np.array([m.wheel_angle(xi, tension) for xi in x])
    f = KalmanPredictor(m, force_noise=0.01, position_noise=1e-6)
    state = f.initial_state(0.0, theta[0], tension)
    errors = []
    for k in range(1, t.size):
        state = f.step(state, t[k], theta[k], tension)
        if t[k] > 5.0:
            truth = m.wheel_angle(float(free_motion(np.array([t[k] + H]), tension, 0.25,
                                                    0.0)[0]), tension)
            errors.append(f.predict(state, H) - truth)
    assert np.max(np.abs(errors)) < 1e-6
    # the velocity estimate is the closed form's too
    v_true = (free_motion(np.array([t[-1] + 1e-6]), tension, 0.25, 0.0)[0]
              - free_motion(np.array([t[-1] - 1e-6]), tension, 0.25, 0.0)[0]) / 2e-6
    assert state.s[1] == pytest.approx(v_true, abs=1e-5)


def test_on_noisy_samples_the_model_predicts_better_than_the_polynomial() -> None:
    """White measurement noise on the wheel angle of the mass's free motion: the thesis'
    cubic over 6 samples amplifies it by the norm of its weights; the filter averages it with
    the model. Both see the same samples."""
    rng = np.random.default_rng(3)
    tension = 6.0
    t = np.arange(0, 60, DT)
    m = model()
    x = free_motion(t, tension, x0=0.25, v0=0.0)
    theta = np.array([m.wheel_angle(xi, tension) for xi in x])
    sigma = 2e-4  # rad: 10 µm of the mass
    noisy = theta + sigma * rng.standard_normal(t.size)
    truth = np.interp(t + H, t, theta)
    w = polynomial_weights(3, 6, H, DT)
    poly = np.array([w @ noisy[k - 5:k + 1] for k in range(5, t.size)])
    f = KalmanPredictor(m, force_noise=0.05, position_noise=R * sigma)
    state = f.initial_state(0.0, noisy[0], tension)
    kal = []
    for k in range(1, t.size):
        state = f.step(state, t[k], noisy[k], tension)
        kal.append(f.predict(state, H))
    keep = slice(500, -10)
    e_poly = (poly - truth[5:])[keep]
    e_kal = (np.array(kal) - truth[1:])[keep]
    rms_poly, rms_kal = float(np.sqrt(np.mean(e_poly**2))), float(np.sqrt(np.mean(e_kal**2)))
    # the polynomial: the noise times the norm of its weights (and a little model error)
    assert rms_poly == pytest.approx(sigma * float(np.linalg.norm(w)), rel=0.1)
    print(f"noisy samples: prediction error rms, polynomial {rms_poly:.2e}, "
          f"kalman {rms_kal:.2e} rad")
    assert rms_kal < 0.5 * rms_poly, (rms_kal, rms_poly)


def test_a_missing_angle_is_a_prior_and_a_missing_tension_holds_the_last() -> None:
    m = model()
    f = KalmanPredictor(m, force_noise=0.1, position_noise=1e-5)
    s0 = f.initial_state(0.0, 0.0, 4.0)
    prior = f.step(s0, DT, math.nan, 4.0)
    phi, gamma = m.discrete(DT)
    np.testing.assert_allclose(prior.s, phi @ s0.s + gamma * 4.0)
    assert prior.P[0, 0] > s0.P[0, 0]  # no measurement: more uncertain
    held = f.step(s0, DT, 0.0, math.nan)
    assert held.tension == 4.0
    with pytest.raises(ValueError, match="increasing time"):
        f.step(held, DT, 0.0, 4.0)
    with pytest.raises(ValueError, match="horizon"):
        f.predict(held, -0.01)
    with pytest.raises(ValueError, match="force_noise"):
        KalmanPredictor(m, force_noise=0.0, position_noise=1e-5)
    with pytest.raises(ValueError, match="m_P"):
        model(m_P=0.0)


def test_the_registry_names_every_choice_and_refuses_an_unknown_one() -> None:
    from rthm.config import PredictorConfig

    kind = next(f for f in dataclasses.fields(PredictorConfig) if f.name == "kind")
    assert set(predictors.PREDICTORS) == set(kind.metadata["choices"])
    _, cfg = resolve("hybrid_case1")
    odd = dataclasses.replace(cfg, predictor=dataclasses.replace(cfg.predictor, kind="spline"))
    with pytest.raises(ValueError, match=r"unknown predictor\.kind 'spline'"):
        predictors.build(odd, 0.1)
    with pytest.raises(ConfigError, match=r"predictor\.kind"):
        resolve("hybrid_case1", ["predictor.kind=spline"])


@pytest.mark.parametrize(("case", "extra"), [("fixed_chirp", []),
                                             ("hybrid_case1", ["run.mode=free_decay",
                                                               "rig.x0=0.05"])])
def test_the_model_is_refused_where_the_wheel_does_not_follow_the_mass(
        case: str, extra: list[str]) -> None:
    _, cfg = resolve(case)
    if case == "fixed_chirp":
        assert cfg.rig.mass_fixed
    with pytest.raises(ConfigError, match=r"predictor\.kind = kalman"):
        resolve(case, [*extra, "predictor.kind=kalman"])


def _prediction_error(kind: str) -> float:
    _, cfg = resolve("hybrid_case1", ["run.duration=60", f"predictor.kind={kind}",
                                      "predictor.horizon_source=typed"])
    s = mil.run(cfg).signals
    t, h = s["t"], cfg.predictor.horizon
    truth = np.interp(t + h, t, s["theta_w"])
    keep = (t > 5.0) & (t < t[-1] - h)
    return float(np.sqrt(np.mean((s["theta_w_pred"] - truth)[keep] ** 2)))


def test_in_mil_case_one_the_model_predicts_the_wheel_better_than_the_polynomial() -> None:
    """The wheel angle predicted by the typed horizon against the one it then had, over a
    Case I run on the virtual rig: the model's prediction (with the observed tension) is
    closer than the thesis' polynomial's (measured: 4.3e-4 against 9.4e-4 rad rms)."""
    poly, kal = _prediction_error("polynomial"), _prediction_error("kalman")
    print(f"Case I, 60 s: wheel-angle prediction error rms, polynomial {poly:.3e} rad, "
          f"kalman {kal:.3e} rad")
    assert kal < 0.75 * poly


# -- friction compensation (rthm.blocks.friction) -------------------------------------------
def test_the_friction_torque_is_coulomb_smoothed_plus_viscous() -> None:
    from rthm.blocks.friction import FrictionModel

    f = FrictionModel(coulomb=0.001, viscous=2e-4, speed=0.05)
    assert f.torque(0.0) == 0.0
    assert f.torque(1.0) == pytest.approx(0.001 * math.tanh(20.0) + 2e-4, rel=1e-12)
    assert f.torque(-1.0) == pytest.approx(-f.torque(1.0), rel=1e-12)
    assert f.torque(0.05) == pytest.approx(0.001 * math.tanh(1.0) + 1e-5, rel=1e-12)
    assert f.torque(math.nan) == 0.0
    assert not FrictionModel(coulomb=0.0, viscous=0.0, speed=0.05).active
    with pytest.raises(ValueError, match="speed"):
        FrictionModel(coulomb=0.001, viscous=0.0, speed=0.0)


def test_the_compensation_is_the_torque_at_the_predicted_speed_over_the_radius() -> None:
    from rthm.blocks.friction import FrictionCompensator, FrictionModel

    model = FrictionModel(coulomb=0.001, viscous=2e-4, speed=0.05)
    comp = FrictionCompensator(model, r=0.05)
    assert comp.force(0.0, 0.10) == 0.0  # no speed yet
    assert comp.force(0.02, 0.11) == pytest.approx(model.torque(0.5) / 0.05, rel=1e-12)
    assert comp.force(0.04, 0.11) == 0.0  # at rest
    assert comp.force(0.04, 0.12) == 0.0  # out of order: restarts
    assert comp.force(0.06, math.nan) == 0.0
    assert comp.force(0.08, 0.12) == 0.0  # after a gap: no speed from across it
    assert comp.force(0.10, 0.118) == pytest.approx(model.torque(-0.1) / 0.05, rel=1e-12)


def _decay_damping(horizon: float, *extra: str) -> float:
    _, cfg = resolve("decay_following", ["predictor.horizon_source=typed",
                                         f"predictor.horizon={horizon}", *extra])
    return float(mil.run(cfg).kpis["decay"]["zeta"])


def test_with_the_friction_compensated_the_decay_shows_the_delay_and_the_mass_alone() -> None:
    """The following-mode decay (12.1.2) on the virtual rig with its own wheel friction:
    plain, the friction damps the mass many times its own ζ_P; with the rig's Coulomb and
    viscous friction compensated, what is left is the mass's ζ_P and the delay's added damping
    (12.3): linear in the horizon with the slope k_s/(2 r² ω0 m_P), ζ_P near the loop's
    equivalent delay (44.9 ms in MIL, docs/virtual-rig.md)."""
    comp = ("controller.friction_coulomb=0.001", "controller.friction_viscous=2e-4")
    _, cfg = resolve("decay_following")
    p = cfg.rig
    omega0 = math.sqrt(p.k_P / p.m_P)
    slope = p.k_s / (2 * p.r**2 * omega0 * p.m_P)  # dζ/dh of (12.3) [1/s]
    plain = _decay_damping(0.045)
    lo, hi = _decay_damping(0.044, *comp), _decay_damping(0.045, *comp)
    print(f"decay_following: ζ {plain:.4f} plain, {hi:.4f} compensated at h = 45 ms "
          f"(ζ_P {p.zeta_P}); compensated slope {(lo - hi) / 0.001:.2f} /s, (12.3) "
          f"{slope:.2f} /s")
    assert plain > 20 * p.zeta_P  # the friction's damping, uncompensated
    assert abs(hi - p.zeta_P) < 0.002
    assert (lo - hi) / 0.001 == pytest.approx(slope, rel=0.2)


def _free_motion_samples(seconds: float, jitter: float = 0.0, seed: int = 5) -> tuple[
        np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(0, seconds, DT) + jitter * rng.uniform(-1, 1, round(seconds / DT))
    t[0] = 0.0
    m = model()
    theta = np.array([m.wheel_angle(x, 6.0) for x in free_motion(t, 6.0, x0=0.25, v0=0.0)])
    return t, theta


def test_a_force_ring_glitch_barely_moves_the_prediction() -> None:
    """One sample of 500 N (a glitch of the force ring): held over the horizon, the filter's
    tension would move the prediction by radians; clipped to the force window and to what the
    spring can change in a sample, it moves it by hundredths at most."""
    _, cfg = resolve("hybrid_case1", ["predictor.kind=kalman"])
    x_ref = model().x_ref
    t, theta = _free_motion_samples(12.0)
    spike = 400

    def predictions(glitch: float, *, guarded: bool) -> np.ndarray:
        p = predictors.build(cfg, x_ref)
        assert isinstance(p, predictors.Kalman)
        out = []
        for k in range(t.size):
            tension = glitch if k == spike else 6.0
            if guarded:
                p.push(t[k], theta[k], tension)
            else:  # the filter alone, as it would be without the guard
                p.state = (p.filter.initial_state(t[k], theta[k], tension) if p.state is None
                           else p.filter.step(p.state, t[k], theta[k], tension))
                p.count += 1
            out.append(p.predict(H))
        return np.array(out)

    clean = predictions(6.0, guarded=True)
    raw = predictions(500.0, guarded=False)
    guarded = predictions(500.0, guarded=True)
    print(f"a 500 N glitch: prediction moved by {np.max(np.abs(raw - clean)):.3f} rad "
          f"unguarded, {np.max(np.abs(guarded - clean)):.4f} rad guarded")
    assert np.max(np.abs(raw - clean)) > 1.0
    assert np.max(np.abs(guarded - clean)) < 0.03


def test_at_the_smallest_position_noise_the_filter_stays_positive_and_accurate() -> None:
    """predictor.position_noise at its lower bound, 2 minutes of samples with ±1 ms of clock
    jitter: the covariance stays symmetric positive (the Joseph form) and the prediction stays
    on the closed form."""
    m = model()
    f = KalmanPredictor(m, force_noise=0.5, position_noise=1e-7)
    t, theta = _free_motion_samples(120.0, jitter=0.001)
    state = f.initial_state(t[0], theta[0], 6.0)
    worst = 0.0
    for k in range(1, t.size):
        state = f.step(state, t[k], theta[k], 6.0)
        assert np.all(np.linalg.eigvalsh(state.P) > 0) and state.P[0, 1] == state.P[1, 0]
        if t[k] > 100.0:
            truth = m.wheel_angle(float(free_motion(np.array([t[k] + H]), 6.0, 0.25, 0.0)[0]),
                                  6.0)
            worst = max(worst, abs(f.predict(state, H) - truth))
    assert worst < 1e-4, worst
    with pytest.raises(ConfigError, match=r"predictor\.position_noise"):
        resolve("hybrid_case1", ["predictor.position_noise=1e-9"])
