"""Model-based prediction of the physical mass: a Kalman filter on its identified model, and
propagation of that model over the horizon (the thesis' way on, §14.2: model-based observer
and predictor instead of polynomial extrapolation).

The physical substructure (the virtual rig's model, and what ``rthm identify`` fits on the
bench) is a mass on a spring pulled by the wire tension T, which the force ring measures:

    m_P·ẍ = −k_P·x − b_P·ẋ + T                                          (physical substructure)

With the state ``s = [x, ẋ]`` and the input ``u = T``: ``ṡ = A·s + B·u``,
``A = [[0, 1], [−k_P/m_P, −b_P/m_P]]``, ``B = [0, 1/m_P]``, discretised exactly for a tension
held over each step (zero-order hold: the exponential of the augmented matrix, as the
numerical substructure is, DESIGN §1): ``s_{k+1} = Φ·s_k + Γ·u_k``.

The wheel measures the mass through the wire, which stretches by T/k_wire: with the mass at
``x_ref`` when θ_w = 0 and the tension T0,

    x = x_ref + r·θ_w − (T − T0)/k_wire                                 (wire stretch)

(3 N more tension is 0.6 mm on the thesis rig's wire, as much as a 0.05 rad wheel motion at
the physical mode's amplitude in Case I would be over 5 % of its period). So each sample gives
the measured position ``y = x_ref + r·θ_w − (T − T0)/k_wire``.

Filter (one step per sample, the tension of the previous sample over the step):

    prior      s⁻ = Φ·s⁺ + Γ·u_{k−1},          P⁻ = Φ·P⁺·Φᵀ + Q
    gain       K  = P⁻·Hᵀ / (H·P⁻·Hᵀ + R),     H = [1, 0]
    posterior  s⁺ = s⁻ + K·(y_k − H·s⁻),       P⁺ = (I − K·H)·P⁻

Q is the discrete white-noise acceleration model: an unmodelled force of standard deviation
σ_F held over a step gives the acceleration σ_a = σ_F/m_P and
``Q = σ_a²·[[T⁴/4, T³/2], [T³/2, T²]]``; R = σ_x² for a position noise σ_x.

Prediction ``h`` ahead: the posterior propagated through the model with the newest tension
held, ``s(t_k + h) = Φ_h·s⁺ + Γ_h·u_k``, and the wheel angle that goes with it,
``θ_w = (x − x_ref + (T_k − T0)/k_wire)/r``. A polynomial through the last samples amplifies
their noise at high frequencies (a gain of 10 at 10 Hz for the thesis' cubic over 6 samples
at h = 46 ms, Fig. 9.5); the model's prediction follows the measured tension instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

H = np.array([1.0, 0.0])  # the position is measured


@dataclass(frozen=True, kw_only=True)
class MassModel:
    """The physical mass on its spring, seen by the wheel through the wire (module docstring).

    Parameters
    ----------
    m_P : physical mass [kg], > 0.
    k_P : its spring [N/m], ≥ 0.
    b_P : its damper [N s/m], ≥ 0.
    r : wheel radius [m], > 0.
    k_wire : the wire's axial stiffness [N/m], > 0 (inf: it does not stretch).
    x_ref : mass position at θ_w = 0 with the tension ``T0`` [m].
    T0 : that tension [N].
    """

    m_P: float
    k_P: float
    b_P: float
    r: float
    k_wire: float
    x_ref: float
    T0: float
    _cache: dict[float, tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name, value in (("m_P", self.m_P), ("r", self.r)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0 and finite (got {value!r})")
        for name, value in (("k_P", self.k_P), ("b_P", self.b_P)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be >= 0 and finite (got {value!r})")
        if not self.k_wire > 0:
            raise ValueError(f"k_wire must be > 0 (got {self.k_wire!r})")
        for name, value in (("x_ref", self.x_ref), ("T0", self.T0)):
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite (got {value!r})")

    def continuous(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of ṡ = A·s + B·T, s = [x, ẋ]."""
        m = self.m_P
        return (np.array([[0.0, 1.0], [-self.k_P / m, -self.b_P / m]]),
                np.array([0.0, 1.0 / m]))

    def discrete(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(Φ, Γ) for a step of ``dt`` ≥ 0 s with the tension held (cached per ``dt``)."""
        if not (math.isfinite(dt) and dt >= 0):
            raise ValueError(f"dt must be >= 0 and finite (got {dt!r})")
        hit = self._cache.get(dt)
        if hit is None:
            if len(self._cache) >= 4096:
                self._cache.clear()
            a, b = self.continuous()
            aug = np.zeros((3, 3))
            aug[:2, :2], aug[:2, 2] = a, b
            e = scipy.linalg.expm(aug * dt)
            hit = self._cache[dt] = (e[:2, :2], e[:2, 2])
        return hit

    def position(self, theta_w: float, tension: float) -> float:
        """The mass position the wheel angle and the tension give [m] (wire stretch)."""
        return self.x_ref + self.r * theta_w - (tension - self.T0) / self.k_wire

    def wheel_angle(self, x: float, tension: float) -> float:
        """The wheel angle of the mass at ``x`` under ``tension`` [rad]."""
        return (x - self.x_ref + (tension - self.T0) / self.k_wire) / self.r


@dataclass(frozen=True)
class KalmanState:
    t: float  # time of the newest sample [s]
    s: np.ndarray  # posterior [x, ẋ] [m, m/s]
    P: np.ndarray  # its covariance
    tension: float  # of the newest sample [N]


class KalmanPredictor:
    """The filter and the model's prediction (module docstring), on explicit time.

    Parameters
    ----------
    model : the physical mass.
    force_noise : σ_F, the unmodelled force's standard deviation [N], > 0 (wheel friction
        reaching the mass, a model a little off, the tension's own noise: the larger, the more
        the filter follows the samples and the less the model).
    position_noise : σ_x, the measured position's standard deviation [m], > 0.
    """

    def __init__(self, model: MassModel, *, force_noise: float, position_noise: float) -> None:
        for name, value in (("force_noise", force_noise), ("position_noise", position_noise)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"predictor.{name} must be > 0 and finite (got {value!r})")
        self.model = model
        self.sigma_a = force_noise / model.m_P
        self.R = position_noise**2

    def initial_state(self, t: float, theta_w: float, tension: float) -> KalmanState:
        """At rest where the sample puts it; the position as uncertain as a measurement, the
        speed as that over a second."""
        tension = tension if math.isfinite(tension) else self.model.T0
        x = self.model.position(theta_w, tension)
        return KalmanState(t=t, s=np.array([x, 0.0]), P=np.diag([self.R, self.R]),
                           tension=tension)

    def _q(self, dt: float) -> np.ndarray:
        return self.sigma_a**2 * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])

    def step(self, state: KalmanState, t: float, theta_w: float, tension: float) -> KalmanState:
        """The posterior after the sample at ``t`` (> the state's time). A wheel angle that is
        not finite gives a prior only; a tension that is not finite holds the last one."""
        dt = t - state.t
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"samples must come in increasing time (got {t!r} after "
                             f"{state.t!r})")
        step = round(dt, 6)  # to the µs: a clock's jitter hits a bounded set of cached steps
        phi, gamma = self.model.discrete(step)
        s = phi @ state.s + gamma * state.tension
        P = phi @ state.P @ phi.T + self._q(step)
        tension = tension if math.isfinite(tension) else state.tension
        if math.isfinite(theta_w):
            y = self.model.position(theta_w, tension)
            K = P[:, 0] / (P[0, 0] + self.R)
            s = s + K * (y - s[0])
            # Joseph form, (I − K·H)·P⁻·(I − K·H)ᵀ + K·R·Kᵀ: symmetric and positive whatever
            # the rounding (the short form P⁻ − K·H·P⁻ loses it when R is small)
            I_KH = np.eye(2) - np.outer(K, H)
            P = I_KH @ P @ I_KH.T + self.R * np.outer(K, K)
            P = 0.5 * (P + P.T)
        return KalmanState(t=t, s=s, P=P, tension=tension)

    def predict(self, state: KalmanState, horizon: float) -> float:
        """θ_w at the state's time + ``horizon`` (≥ 0), the newest tension held."""
        if not (math.isfinite(horizon) and horizon >= 0):
            raise ValueError(f"horizon must be >= 0 and finite (got {horizon!r})")
        phi, gamma = self.model.discrete(horizon)
        x = float(phi[0] @ state.s + gamma[0] * state.tension)
        return self.model.wheel_angle(x, state.tension)
