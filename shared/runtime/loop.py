"""The four stages of the hybrid test loop (Fig. 5.3), each a composition of blocks.

The model-in-the-loop runner chains them in one process on virtual time; the distributed
services wrap one each (sensing, estimation, substructure, actuation). Both use these classes,
so there is one copy of every algorithm. Each stage holds its blocks' state and nothing else;
time is always an argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from rthm.blocks.calibration import SensorCalibration
from rthm.blocks.controller import ForceController, ForceControllerParams
from rthm.blocks.friction import FrictionCompensator, FrictionModel
from rthm.blocks.horizon import HorizonEstimator
from rthm.blocks.observers import BiasObserver, ForceObserver
from rthm.blocks.predictor import polynomial_weights
from rthm.blocks.scaling import FroudeScale
from rthm.cases import load_signal
from rthm.config import Config
from rthm.rig.interface import SensorFrame
from rthm.runtime import models, predictors


@dataclass(frozen=True)
class Measurement:
    """Calibrated sensor values of one sample (7.2)."""

    t: float
    theta_e: float  # encoder wheel angle [rad]
    x_us: float  # ultrasound position [m]
    force_meas: float  # force ring [N]
    theta_M: float  # motor angle read back [rad]


class Sensing:
    """Raw frame → SI measurements through the rig's calibration."""

    def __init__(self, calibration: SensorCalibration) -> None:
        self.calibration = calibration

    def measure(self, frame: SensorFrame) -> Measurement:
        cal = self.calibration
        return Measurement(
            t=frame.t,
            theta_e=cal.wheel_angle(frame.encoder_count),
            x_us=cal.position(frame.us_echo),
            force_meas=cal.force(frame.bridge_voltage),
            theta_M=frame.motor_position,
        )


@dataclass(frozen=True)
class Estimate:
    t: float
    theta_w: float  # wheel angle estimate [rad]
    theta_w_pred: float  # predicted by ``horizon`` [rad]
    x_P_hat: float  # physical mass position estimate [m]
    x_pred: float  # predicted by ``horizon_sub`` (the substructure's input) [m]
    force_hat: float  # force observer (10.3) [N]
    force_meas: float  # [N]
    theta_M: float  # [rad]
    horizon: float  # [s]
    horizon_sub: float  # [s]


def horizon_band(typed: float, band: float) -> tuple[float, float]:
    """The local horizon's bounds [s]: the typed ``predictor.horizon`` ± ``predictor.
    horizon_band``, not below 0 (where a measured actuator delay can take it)."""
    return max(0.0, typed - band), typed + band


class Estimation:
    """Observers (11.3, 10.3) and the predictor ``predictor.kind`` names
    (:mod:`rthm.runtime.predictors`; the thesis' polynomial, 9.6, by default) on the loop's
    samples.

    The local path (the feedforward's wheel angle) is predicted by the actuator delay
    ``horizon``; the substructure's input by ``horizon + L̂`` where L̂ is the measured loop
    latency, smoothed (DESIGN §4), or by ``horizon + predictor.fixed_latency`` when the
    horizon is fixed.
    """

    def __init__(self, config: Config, *, x_ref: float, adaptive: bool = True,
                 actuator_delay: float | None = None) -> None:
        c = config
        T = c.loop.period
        self.r = c.rig.r
        self.x_ref = x_ref
        self.bias_enabled = c.observer.bias_enabled
        self.force_obs = ForceObserver(k_s=c.rig.k_s, r=c.rig.r, cutoff=c.observer.force_cutoff,
                                       dt=T)
        self.bias_obs = BiasObserver(gain=c.observer.bias_gain, dt=T)
        self.us_gate = c.observer.us_gate / c.rig.r  # [rad]
        self.rejected = 0
        self.horizon = c.predictor.horizon if actuator_delay is None else actuator_delay
        self.typed_horizon = self.horizon
        self._horizon_exact = self.horizon
        self.horizon_band = c.predictor.horizon_band
        self.horizon_rate = c.predictor.horizon_rate
        self.predictor = predictors.build(c, x_ref)  # predictor.kind
        self.adaptive = adaptive
        self.fixed_latency = c.predictor.fixed_latency
        self.latency_filter = HorizonEstimator(
            dt=T, window=c.predictor.latency_window, max_rate=c.predictor.latency_rate
        )
        self.latency_state = self.latency_filter.initial_state()
        self.period = T
        self.f_state: float | None = None
        self.b_state: float | None = None

    @property
    def irregular(self) -> int:
        """Predictions made for samples off the period grid (a late or skipped one)."""
        return self.predictor.irregular

    def set_actuator_delay(self, delay: float) -> None:
        """Move the local horizon towards the actuator's measured equivalent delay [s]: by at
        most ``predictor.horizon_rate``·T a sample, never further than
        ``predictor.horizon_band`` from the typed ``predictor.horizon`` (what a foreign,
        biased or runaway measurement can do to the loop is bounded here, where it is used);
        rounded to 0.1 ms (the predictor's weights are cached per horizon). Not finite:
        ignored."""
        if not math.isfinite(delay):
            return
        lo, hi = horizon_band(self.typed_horizon, self.horizon_band)
        target = min(max(delay, lo), hi)
        step = self.horizon_rate * self.period
        self._horizon_exact += min(max(target - self._horizon_exact, -step), step)
        self.horizon = round(self._horizon_exact, 4)

    def update_latency(self, latency: float) -> float:
        self.latency_state, smoothed = self.latency_filter.step(self.latency_state, latency)
        return smoothed

    def step(self, m: Measurement) -> Estimate:
        if self.b_state is None:
            # the encoder is referenced to the known start position: no initial bias
            self.b_state = self.bias_obs.initial_state(theta_e=m.theta_e, theta_us=m.theta_e)
        if self.bias_enabled:
            theta_us = (m.x_us - self.x_ref) / self.r
            if self.us_gate > 0 and abs(theta_us - m.theta_e - self.b_state) > self.us_gate:
                # an ultrasound outlier (a nearby object, 7.2.1): the bias holds this sample
                theta_us = math.nan
                self.rejected += 1
            self.b_state, theta_w = self.bias_obs.step(self.b_state, theta_e=m.theta_e,
                                                       theta_us=theta_us)
        else:
            theta_w = m.theta_e
        if self.f_state is None:
            self.f_state = self.force_obs.initial_state(
                theta_M=m.theta_M, theta_w=theta_w, force_meas=m.force_meas
            )
        self.f_state, force_hat = self.force_obs.step(
            self.f_state, theta_M=m.theta_M, theta_w=theta_w, force_meas=m.force_meas
        )
        self.predictor.push(m.t, theta_w, force_hat)
        h = self.horizon
        h_sub = h + (self.latency_state.latency if self.adaptive else self.fixed_latency)
        warm = self.predictor.warm
        theta_pred = self.predictor.predict(h) if warm and h > 0 else theta_w
        theta_sub = self.predictor.predict(h_sub) if warm and h_sub > 0 else theta_w
        return Estimate(
            t=m.t, theta_w=theta_w, theta_w_pred=theta_pred, x_P_hat=self.x_ref + self.r * theta_w,
            x_pred=self.x_ref + self.r * theta_sub, force_hat=force_hat,
            force_meas=m.force_meas, theta_M=m.theta_M, horizon=h, horizon_sub=h_sub,
        )


@dataclass(frozen=True)
class SubstructureOutput:
    """One step of the numerical substructure, for the sample at ``t_sample``.

    The model is driven by the position predicted ``horizon_sub`` ahead, so what it computes
    stands for the model's time ``t_model = t_sample + horizon_sub``: the force F_N that the
    actuation is to apply then, the numerical mass's position then (the state the output came
    from, before the update) and the external force then. Logged against rig time, ``x_N``
    and ``F_ext`` are put at ``t_model`` (:func:`on_model_time`), where the coupled structure
    (the baseline) has them.
    """

    force: float  # F_N (5.2), the force reference [N]
    F_ext: float  # external force on the numerical mass at t_model (model scale) [N]; nan
    # outside hybrid mode
    x_N: float  # numerical mass position at t_model (model scale) [m]; outside hybrid mode
    # the state held
    t_model: float  # [s]


def on_model_time(t: np.ndarray, t_model: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` computed for the model times ``t_model`` (in any order), at the rig times
    ``t``: linear between outputs, the first one held before them and the last after them; of
    outputs for one model time, the first. With no finite output, nan."""
    t_model = np.asarray(t_model, dtype=float)
    values = np.asarray(values, dtype=float)
    keep = np.isfinite(t_model) & np.isfinite(values)
    t_model, values = t_model[keep], values[keep]
    if t_model.size == 0:
        return np.full(np.shape(t), np.nan)
    order = np.argsort(t_model, kind="stable")
    t_model, values = t_model[order], values[order]
    first = np.concatenate(([True], np.diff(t_model) > 0.0))
    return np.interp(t, t_model[first], values[first])


class NumericalSubstructure:
    """The numerical substructure at the boundary: Froude scaling and fixed-step stepping.

    In force-tracking and decay modes it is the load case instead: the reference at the
    sample time.
    """

    def __init__(self, config: Config, *, x_P0: float) -> None:
        self.config = config
        self.mode = config.run.mode
        s = config.substructure
        self.period = config.loop.period
        self.scale = FroudeScale(s.scale)
        self.g = s.g
        # full scale, at the model's time step (4.1.5.1); substructure.kind picks the model
        self.model = models.build(s, config.loop.period * math.sqrt(s.scale))
        xf = self.scale.length(x_P0)
        Ff = self.scale.force(config.load.offset)
        self.x = models.rest_state(s, self.model, Ff, xf, self.g)
        self.rest = self.x.copy()
        self.last_t: float | None = None

    def position(self) -> float:
        """The numerical mass's position in the state held (after the last step) [m]."""
        return float(self.scale.length_to_model(float(self.x[0])))

    def load(self, t: float) -> float:
        return float(load_signal(self.config, np.array([t]))[0])

    def step(self, t_sample: float, x_pred: float, horizon_sub: float, *,
             t0: float = 0.0, catch_up: bool = False) -> SubstructureOutput:
        """The output for the sample at ``t_sample`` (:class:`SubstructureOutput`).

        Hybrid: the model advances one period per sample (several after a lost one, input
        held) driven by the predicted position, with F_ext taken ``horizon_sub`` ahead, and
        gives F_N = k_N(x_N − x_P) (5.2) in model scale. Other modes: the load case at
        ``t_sample``. ``t0`` is the rig time the test began at: the load's time is
        ``t_sample − t0`` (the returned ``t_model`` too).

        ``catch_up`` (the first step of a model held at rest until a start it learnt of only
        then): the model first runs from rest at model time 0 to ``t_model``, one step per
        period with the load of each step's own time and the position held, so that its
        output stands for ``t_model`` as a model that ran from the start would: the
        substructure's lead over the rig is there from the first reference on.
        """
        if self.mode != "hybrid":  # the model does not move: its state held
            return SubstructureOutput(self.load(t_sample - t0), math.nan, self.position(),
                                      t_sample - t0)
        t_model = t_sample - t0 + horizon_sub
        F_ext = self.load(t_model)
        steps = 1 if self.last_t is None else max(1, round((t_sample - self.last_t) /
                                                            self.period))
        u = np.array([self.scale.force(F_ext), self.scale.length(x_pred), self.g])
        y = np.zeros(1)
        x_N = self.position()
        if catch_up and self.last_t is None:
            # from rest at model time 0 up to t_model: k steps, then the output's step
            for k in range(max(0, round(t_model / self.period))):
                before = np.array([self.scale.force(self.load(k * self.period)),
                                   self.scale.length(x_pred), self.g])
                self.x, _ = self.model.step(self.x, before)
        for _ in range(steps):
            x_N = self.position()  # the state the output comes from
            self.x, y = self.model.step(self.x, u)
        self.last_t = t_sample
        return SubstructureOutput(float(self.scale.force_to_model(float(y[0]))), F_ext, x_N,
                                  t_model)

    def reset(self) -> None:
        """Back to rest, as before its first step (a test that began elsewhere than assumed)."""
        self.x = self.rest.copy()
        self.last_t = None

    def hold(self, t_sample: float, x_pred: float) -> SubstructureOutput:
        """The output for a sample before the test began: the model's state held where it
        is (at rest), its force on the predicted position; the load at the ``load.offset`` the
        rest state was found for (no step taken: the test's first sample is the model's first
        step)."""
        F_ext = self.config.load.offset
        if self.mode != "hybrid":
            return SubstructureOutput(F_ext, math.nan, self.position(), t_sample)
        u = np.array([self.scale.force(F_ext), self.scale.length(x_pred), self.g])
        _, y = self.model.step(self.x, u)
        self.last_t = None
        return SubstructureOutput(float(self.scale.force_to_model(float(y[0]))), F_ext,
                                  self.position(), t_sample)


@dataclass(frozen=True)
class Reference:
    """The force reference to act on for one state, from :meth:`ReferenceBuffer.at`."""

    t_echo: float  # the sample time it stands for [s]
    force: float  # [N]
    extra: Any  # what came with the nearest reference at or before ``t_echo``
    kind: str  # "exact", "interpolated", "extrapolated" or "held"


class ReferenceBuffer:
    """Force references by the sample time they echo; the one in use has a steady age.

    A reference computed from the sample at ``t`` arrives a round trip later. The actuation
    uses, for the state at ``t_k``, the reference for ``t_k − n·T``, where ``n`` is the
    smallest whole number of periods that covers the median round trip plus ``margin`` (0 when
    the reference comes back within the same tick, as in a co-located MIL run); it goes down
    again only when one period fewer covers it with ``hysteresis`` seconds more to spare (with
    too little, a round trip that rose once keeps the age a period longer for the rest of the
    run). A steady age is what the substructure's horizon (horizon + age) can compensate;
    taking whichever reference happens to be newest would switch between ages from tick to
    tick.

    References rarely echo exactly ``t_k − n·T`` on a real network: a state sampled off the
    period grid, or one late reference, would otherwise make the age jump by a period, and a
    force step of a period's worth of change excites the lightly damped physical mode. So the
    force is interpolated linearly between the references either side of ``t_k − n·T`` and,
    when the reference for it is late, extrapolated by the straight line through the newest
    reference and the newest one at least half a period older, for up to ``extrapolate``
    periods; beyond that the line's value there is held (its age then grows, and the
    staleness limit of the actuation takes over). The line through the newest two follows a
    smooth reference to second order in the lateness; holding the newest is only first order,
    and least-squares lines through more references lag behind a curving one.
    (``tests/test_reference_buffer.py`` checks the interpolation and the extrapolation.)
    """

    def __init__(self, period: float, *, window: int = 25, margin: float = 0.002,
                 capacity: int = 256, extrapolate: int = 5, hysteresis: float = 0.002) -> None:
        self.period = period
        self.hysteresis = hysteresis
        self.margin = margin
        self.capacity = capacity
        self.window = window
        self.extrapolate = extrapolate
        self.refs: list[tuple[float, float, float, Any]] = []  # (t_echo, arrival, force, extra)
        self.round_trips: list[float] = []
        self.periods = 0
        self.counts = {"exact": 0, "interpolated": 0, "extrapolated": 0, "held": 0}

    def add(self, t_echo: float, arrival: float, force: float, extra: Any = None) -> None:
        if self.refs and t_echo <= self.refs[-1][0]:
            return  # stale or duplicate: sample times only move forward
        self.refs.append((t_echo, arrival, force, extra))
        if len(self.refs) > self.capacity:
            del self.refs[: len(self.refs) - self.capacity]
        rt = max(0.0, arrival - t_echo)
        self.round_trips = [*self.round_trips, rt][-self.window:]
        ordered = sorted(self.round_trips)
        median = ordered[len(ordered) // 2]
        if median <= 1e-9:
            self.periods = 0
            return
        need = math.ceil((median + self.margin) / self.period)
        # up at once (the reference would not be there); down only with ``hysteresis`` to
        # spare, so a median hovering at a period boundary does not flip the age to and fro
        spare = math.ceil((median + self.margin + self.hysteresis) / self.period)
        if need > self.periods:
            self.periods = need
        elif spare < self.periods:
            self.periods = spare

    @property
    def newest(self) -> tuple[float, float, float, Any] | None:
        return self.refs[-1] if self.refs else None

    def at(self, t_state: float) -> Reference | None:
        """The reference to act on at ``t_state``, or None before the first one."""
        refs = self.refs
        if not refs:
            return None
        target = t_state - self.periods * self.period
        eps = 1e-9
        if target < refs[0][0] - eps:
            return self._pick("held", refs[0][0], refs[0][2], refs[0][3])
        newest = refs[-1]
        if target > newest[0] + eps:
            late = target - newest[0]
            # the slope over at least half a period: echoes a frame apart (a stalled rig)
            # would turn a few millinewtons of noise into newtons
            base = next((r for r in reversed(refs[:-1])
                         if r[0] <= newest[0] - 0.5 * self.period + eps), None)
            if base is None:
                return self._pick("held", newest[0], newest[2], newest[3])
            slope = (newest[2] - base[2]) / (newest[0] - base[0])
            limit = self.extrapolate * self.period
            if late > limit + eps:
                # beyond the limit the line's end is held (no step back to the newest)
                return self._pick("held", newest[0] + limit, newest[2] + slope * limit,
                                  newest[3])
            return self._pick("extrapolated", target, newest[2] + slope * late, newest[3])
        for i in range(len(refs) - 1, -1, -1):
            t0, _, f0, x0 = refs[i]
            if t0 <= target + eps:
                if abs(t0 - target) <= eps or i == len(refs) - 1:
                    return self._pick("exact", t0, f0, x0)
                t1, _, f1, _ = refs[i + 1]
                w = (target - t0) / (t1 - t0)
                return self._pick("interpolated", target, f0 + w * (f1 - f0), x0)
        raise AssertionError("unreachable: target lies after the oldest reference")

    def _pick(self, kind: str, t_echo: float, force: float, extra: Any) -> Reference:
        self.counts[kind] += 1
        return Reference(t_echo, float(force), extra, kind)


class Actuation:
    """Force controller (8.2 + 8.3) with the reference predictor of the load-case modes and,
    when ``controller.friction_*`` are set, the wheel's friction compensated in the
    feedforward (:mod:`rthm.blocks.friction`)."""

    def __init__(self, config: Config) -> None:
        c = config
        self.config = c
        self.controller = ForceController(
            ForceControllerParams(
                k_s=c.rig.k_s, r=c.rig.r, dt=c.loop.period, kp=c.controller.kp,
                ki=c.controller.ki, kd=c.controller.kd,
                derivative_tau=c.controller.derivative_tau, pid_limit=c.controller.pid_limit,
                force_min=c.controller.force_min, force_max=c.controller.force_max,
                rate_max=c.controller.rate_max,
            )
        )
        self.state: Any = None
        self.predict_reference = (
            c.run.mode in ("force_tracking", "decay") and c.predictor.predict_reference
            and c.predictor.horizon > 0
        )
        self.weights = polynomial_weights(c.predictor.degree, c.predictor.samples,
                                          c.predictor.horizon, c.loop.period)
        self.history = np.zeros(c.predictor.samples)
        self.count = 0
        friction = FrictionModel(coulomb=c.controller.friction_coulomb,
                                 viscous=c.controller.friction_viscous,
                                 speed=c.controller.friction_speed)
        self.friction = FrictionCompensator(friction, r=c.rig.r) if friction.active else None

    def enable(self, theta_M: float) -> None:
        self.state = self.controller.enable(self.controller.initial_state(theta_M),
                                            theta_M=theta_M)

    def feedforward_reference(self, force_ref: float) -> float:
        """The reference the feedforward uses: predicted by h in load-case modes (12.1.3)."""
        if not self.predict_reference:
            return force_ref
        self.history[:-1] = self.history[1:]
        self.history[-1] = force_ref
        self.count += 1
        if self.count < len(self.history):
            return force_ref
        return float(self.weights @ self.history)

    def step(self, est: Estimate, force_ref: float, force_ff: float) -> float:
        """Motor angle target [rad]: θ_M,ref = F_ff·r/k_s + θ̂_w(t+h) + PID (8.2, 8.3)."""
        if self.state is None:
            self.enable(est.theta_M)
        if self.friction is not None:  # τ̂_f(ω̂)/r: the spring delivers the friction too
            force_ff = force_ff + self.friction.force(est.t, est.theta_w_pred)
        self.state, command, _ = self.controller.step(
            self.state, force_ref=force_ref, force_ff=force_ff, theta_w=est.theta_w_pred,
            force_hat=est.force_hat,
        )
        return float(command)

    def safe_command(self, est: Estimate | None, theta_M: float) -> float:
        """Hold the minimum tension: θ_M = θ_w + F_min·r/k_s (DESIGN §7), rate-limited."""
        c = self.config
        if est is None or not math.isfinite(est.theta_w):
            return theta_M
        target = est.theta_w + c.controller.force_min * c.rig.r / c.rig.k_s
        step = c.controller.rate_max * c.loop.period
        return theta_M + min(max(target - theta_M, -step), step)
