"""The predictors by name: ``predictor.kind`` picks one from :data:`PREDICTORS`.

A predictor takes each sample's wheel angle θ_w (after the observers) and the tension the
force observer gives, and predicts θ_w a horizon after the newest sample: the actuation's
feedforward by the actuator delay, the substructure's input by that plus the loop latency
(:class:`rthm.runtime.loop.Estimation`, used alike by the MIL runner, the estimation service
and ``rthm replay``). Adding one: a class with the :class:`WheelPredictor` methods (its
algorithm a block in :mod:`rthm.blocks`), a builder here and one line in :data:`PREDICTORS`
(and its name in the choices of ``predictor.kind``).

- ``polynomial``: the thesis' least-squares polynomial through the last samples (9.6).
- ``kalman``: a Kalman filter on the physical mass's model, propagated over the horizon
  (:mod:`rthm.blocks.kalman`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol

import numpy as np

from rthm.blocks.kalman import KalmanPredictor, KalmanState, MassModel
from rthm.blocks.predictor import polynomial_weights, predict_general
from rthm.cases import initial_tension
from rthm.config import Config


class WheelPredictor(Protocol):
    """What :class:`~rthm.runtime.loop.Estimation` asks of a predictor."""

    irregular: int  # predictions made for samples off the period grid

    def push(self, t: float, theta_w: float, tension: float) -> None:
        """The sample at ``t``: the wheel angle [rad] and the tension [N]."""

    @property
    def warm(self) -> bool:
        """Enough samples to predict (before: the newest value is used)."""

    def predict(self, horizon: float) -> float:
        """θ_w ``horizon`` [s] after the newest sample [rad]."""


class _Weights:
    """Predictor weights per horizon, cached (the horizon changes seldom and slowly)."""

    def __init__(self, degree: int, samples: int, dt: float) -> None:
        self.degree, self.samples, self.dt = degree, samples, dt
        self._cache: dict[float, np.ndarray] = {}

    def __call__(self, horizon: float) -> np.ndarray:
        w = self._cache.get(horizon)
        if w is None:
            if len(self._cache) >= 4096:
                self._cache.clear()
            w = self._cache[horizon] = polynomial_weights(
                self.degree, self.samples, horizon, self.dt
            )
        return w


class Polynomial:
    """The thesis' predictor (9.6): the fixed weights while the window is on the period grid;
    a fit on the actual sample times when it is not (a sample taken late or skipped by a
    stalled host), which the fixed weights would read as evenly spaced and extrapolate
    wildly."""

    def __init__(self, *, degree: int, samples: int, period: float) -> None:
        self.degree, self.samples, self.period = degree, samples, period
        self.weights = _Weights(degree, samples, period)
        self.history = np.zeros(samples)
        self.times = np.zeros(samples)
        self.count = 0
        self.irregular = 0
        self._uneven_until = 0  # the window holds a step off the period grid up to this count

    def push(self, t: float, theta_w: float, tension: float) -> None:
        del tension  # the polynomial knows the angle only
        self.history[:-1] = self.history[1:]
        self.history[-1] = theta_w
        self.times[:-1] = self.times[1:]
        self.times[-1] = t
        self.count += 1
        if self.count > 1 and not abs(t - float(self.times[-2]) - self.period) \
                <= 1e-4 * self.period:
            # this step is off the grid until it leaves the window, samples - 1 steps later
            self._uneven_until = self.count + self.samples - 2

    @property
    def warm(self) -> bool:
        return self.count >= self.samples

    def predict(self, horizon: float) -> float:
        if self.samples < 2 or self.count > self._uneven_until:
            return float(self.weights(horizon) @ self.history)
        if not np.all(np.diff(self.times) > 0):
            return float(self.history[-1])  # times out of order: no extrapolation at all
        self.irregular += 1
        return predict_general(self.times, self.history, self.times[-1] + horizon, self.degree)


class Kalman:
    """The model's prediction (:mod:`rthm.blocks.kalman`) from the rig table's physical mass
    (``rig.m_P``, ``rig.k_P``, ``rig.zeta_P``: on hardware, what ``rthm identify`` fitted).

    The tension it is given (the force observer's, from the force ring) is what the
    prediction holds over the horizon, so a glitch of the force ring would move the motor: it
    is clipped to the force window ``[force_min, force_max]`` and moves by at most what the
    spring can change in a sample, ``2·(k_s/r)·(ω_M,max + |ẋ̂|/r)·Δt`` (the motor at its
    speed limit against the wheel at the mass's speed, twice over); a sample time that is not
    finite or comes back in time is left out.
    """

    def __init__(self, filter_: KalmanPredictor, *, period: float, warm_up: int,
                 force_window: tuple[float, float], spring: float, motor_speed: float) -> None:
        self.filter = filter_
        self.period = period
        self.warm_up = warm_up
        self.force_window = force_window
        self.spring = spring  # k_s/r [N/rad]
        self.motor_speed = motor_speed  # [rad/s]
        self.state: KalmanState | None = None
        self.count = 0
        self.irregular = 0
        self.limited = 0  # tensions clipped or rate-limited

    def _tension(self, tension: float, dt: float) -> float:
        if not math.isfinite(tension):
            return tension  # the filter holds the last one
        lo, hi = self.force_window
        limited = min(max(tension, lo), hi)
        if self.state is not None:
            speed = abs(float(self.state.s[1])) / self.filter.model.r
            step = 2.0 * self.spring * (self.motor_speed + speed) * dt
            last = self.state.tension
            limited = min(max(limited, last - step), last + step)
        if limited != tension:
            self.limited += 1
        return limited

    def push(self, t: float, theta_w: float, tension: float) -> None:
        if not math.isfinite(t):
            return
        self.count += 1
        if self.state is None:
            self.state = self.filter.initial_state(t, theta_w, self._tension(tension, 0.0))
            return
        if not t > self.state.t:
            return  # a sample out of order: the filter keeps its state
        dt = t - self.state.t
        if not abs(dt - self.period) <= 1e-4 * self.period:
            self.irregular += 1
        self.state = self.filter.step(self.state, t, theta_w, self._tension(tension, dt))

    @property
    def warm(self) -> bool:
        return self.count >= self.warm_up

    def predict(self, horizon: float) -> float:
        assert self.state is not None
        return self.filter.predict(self.state, horizon)


Builder = Callable[[Config, float], WheelPredictor]


def _polynomial(c: Config, x_ref: float) -> WheelPredictor:
    del x_ref
    return Polynomial(degree=c.predictor.degree, samples=c.predictor.samples,
                      period=c.loop.period)


def _kalman(c: Config, x_ref: float) -> WheelPredictor:
    p = c.rig
    b_P = 2.0 * p.zeta_P * math.sqrt(p.k_P * p.m_P)
    model = MassModel(m_P=p.m_P, k_P=p.k_P, b_P=b_P, r=p.r, k_wire=p.k_wire, x_ref=x_ref,
                      T0=initial_tension(c))
    filter_ = KalmanPredictor(model, force_noise=c.predictor.force_noise,
                              position_noise=c.predictor.position_noise)
    return Kalman(filter_, period=c.loop.period, warm_up=c.predictor.samples,
                  force_window=(c.controller.force_min, c.controller.force_max),
                  spring=p.k_s / p.r, motor_speed=p.motor_speed_max)


#: ``predictor.kind`` → builder ``(config, x_ref [m])``
PREDICTORS: dict[str, Builder] = {
    "polynomial": _polynomial,
    "kalman": _kalman,
}


def build(c: Config, x_ref: float) -> WheelPredictor:
    """The predictor ``predictor.kind`` names, for a mass at ``x_ref`` when θ_w = 0."""
    try:
        builder = PREDICTORS[c.predictor.kind]
    except KeyError:
        raise ValueError(f"unknown predictor.kind {c.predictor.kind!r} (known: "
                         f"{', '.join(sorted(PREDICTORS))})") from None
    return builder(c, x_ref)
