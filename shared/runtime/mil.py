"""Model-in-the-loop runner: the loop of Fig. 5.3 on virtual time, deterministic.

Each control tick ``k`` at ``t_k = k·T`` (T = ``loop.period``):

1. the rig backend is sampled (raw frame) and calibrated (7.2);
2. observers: encoder-slip bias (11.3) → θ̂_w, force observer (10.3) → F̂;
3. the predictor extrapolates θ̂_w by the horizon h (9.6), and by h + the measured latency for
   the substructure's input;
4. the reference: a load case (force tracking, decay) or the numerical substructure driven by
   the predicted physical position (hybrid), across a modelled network link;
5. the supervisor (:mod:`rthm.runtime.supervisor`, the actuation service's own) runs the lifecycle,
the
   staleness checks and the safe sequence around the force controller (8.2 + 8.3), whose motor
   target is sent at ``t_k + computation_delay``;
6. the rig's physics advances to ``t_{k+1}``.

The run is armed at t = 0 and started at the first tick a force reference is in (at once in the
load-case modes). Scheduled events (:class:`Event`) rehearse what the distributed test does on a
stop, an e-stop, a dead network link or an estimation that stops delivering: the supervisor
takes the same decisions at the same samples, and once it has disabled the drive the run ends
there, its KPIs computed on what it recorded and ``kpis["ended"]`` naming the cause (as the
launcher's report of an incomplete run does).

The stages are those of :mod:`rthm.runtime.loop`, which the distributed services wrap one each.

The fully numerical baseline is simulated alongside, and KPIs are computed at the end.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np

from rthm.blocks.actuator_delay import ActuatorDelayEstimator
from rthm.blocks.network import DelayLine
from rthm.cases import initial_tension, load_signal
from rthm.config import Config
from rthm.rig.interface import MotorBackend
from rthm.rig.virtual import VirtualRig
from rthm.runtime.evaluate import UNITS, baseline_signals, compute_kpis
from rthm.runtime.loop import (
    Estimation,
    NumericalSubstructure,
    ReferenceBuffer,
    Sensing,
    horizon_band,
    on_model_time,
)
from rthm.runtime.result import RunResult
from rthm.runtime.supervisor import SAFE_HOLD, STALENESS, Supervisor

# what an Event can do: a lifecycle command to the supervisor, or a fault of the loop
EVENT_KINDS = {
    "stop": "the operator's stop",
    "estop": "an e-stop",
    "link-down": "the network link to the substructure dies (both ways; what is in flight is "
                 "lost)",
    "estimates-lost": "the estimation stops delivering to the actuation",
}


@dataclass(frozen=True)
class Event:
    """Something that happens to a MIL run at rig time ``t`` [s] (see ``EVENT_KINDS``)."""

    kind: str
    t: float

    def __post_init__(self) -> None:
        if self.kind not in EVENT_KINDS:
            raise ValueError(f"event {self.kind!r} is not known (one of "
                             f"{', '.join(EVENT_KINDS)})")
        if not (math.isfinite(self.t) and self.t >= 0):
            raise ValueError(f"event {self.kind} at t={self.t!r}: the time must be ≥ 0 s")


def parse_event(text: str) -> Event:
    """``KIND@SECONDS`` (e.g. ``link-down@12.5``) → :class:`Event`; ValueError if malformed."""
    kind, sep, at = text.partition("@")
    if not sep:
        raise ValueError(f"event {text!r}: expected KIND@SECONDS, e.g. estop@10")
    try:
        t = float(at)
    except ValueError:
        raise ValueError(f"event {text!r}: {at!r} is not a time in seconds") from None
    return Event(kind.strip(), t)


def run(
    config: Config,
    *,
    case: str = "run",
    progress: Callable[[float], None] | None = None,
    motor: MotorBackend | Callable[[VirtualRig], MotorBackend] | None = None,
    events: Sequence[Event] = (),
    staleness: float = STALENESS,
    safe_hold: float = SAFE_HOLD,
) -> RunResult:
    """Run one model-in-the-loop test and return its signals, baseline and KPIs.

    ``motor`` sends the motor commands through another backend instead of the virtual rig's own
    motor, e.g. the FAULHABER driver talking to an emulator that moves this rig's motor model:
    a backend, or a factory called with the run's virtual rig (the emulator's callbacks need
    it). The runner enables it where it would enable the rig, commands it at
    ``t_k + computation_delay`` and disables it (``DI``) at the end; its owner closes it, which
    also disables it on any other exit path.

    ``events`` happen at their times (see :class:`Event`); ``staleness`` and ``safe_hold`` are
    the supervisor's, as ``service.staleness`` and ``service.safe_hold`` are the actuation
    service's.
    """
    wall0 = time.perf_counter()
    c = config
    mode = c.run.mode
    T = c.loop.period
    n = round(c.run.duration / T)
    t = np.arange(n) * T
    k_P = c.rig.k_P
    tension0 = initial_tension(c)
    rig = VirtualRig(
        c.rig, seed=c.run.seed, duration=c.run.duration + 1.0, tension=tension0,
        attached=mode != "free_decay",
    )
    drive = _motor_backend(motor, rig)
    x_ref = rig.initial_position  # the encoder is referenced to the known start position
    sensing = Sensing(rig.calibration)
    estimation = Estimation(c, x_ref=x_ref, adaptive=c.predictor.adaptive)
    sub = NumericalSubstructure(c, x_P0=x_ref)
    supervisor = Supervisor(c, staleness=staleness, safe_hold=safe_hold)
    # the actuator's equivalent delay, measured from commanded vs read-back motor angle (as
    # the rig service measures it); the local horizon follows it unless it is typed in
    delay_meter = ActuatorDelayEstimator(initial=min(c.predictor.horizon, 0.2),
                                         lag=c.rig.motor_lag)
    measured = c.predictor.horizon_source == "measured"
    drive_on = False
    pending = sorted(events, key=lambda e: e.t)
    link_up = estimates_flow = True
    safe_at = math.nan
    end = n

    net_rng = np.random.default_rng(np.random.SeedSequence(c.run.seed).spawn(6)[5])
    up = DelayLine(c.network.delay, c.network.jitter, c.network.loss, net_rng)
    down = DelayLine(c.network.delay, c.network.jitter, c.network.loss, net_rng)

    names = [
        "force_ref", "force_ff", "force_meas", "force_hat", "force_true", "theta_w",
        "theta_w_pred", "theta_M_cmd", "theta_M", "x_P", "x_P_hat", "x_us", "horizon",
        "actuator_delay",
    ]
    if mode == "hybrid":
        names += ["x_N", "F_ext", "latency", "age", "horizon_sub"]
    sig = {"t": t}
    sig.update({name: np.full(n, np.nan) for name in names})

    force_ref, ref_t = tension0, 0.0
    # the substructure's outputs as the rig side receives them: (t_model, x_N, F_ext)
    outputs: list[tuple[float, float, float]] = []
    refs = ReferenceBuffer(T, window=c.predictor.latency_window)
    report_every = max(1, n // 200)
    for k in range(n):
        tk = k * T
        m = sensing.measure(rig.read(tk))
        if drive_on:
            delay_meter.position(tk, m.theta_M)
        metered = delay_meter.update(tk)
        delay = metered.delay
        if measured and metered.valid > 0:  # before the first window it is only the guess
            estimation.set_actuator_delay(delay)
        est = estimation.step(m)
        if k == 0 and mode != "free_decay":
            supervisor.estimate(est, tk)
            if supervisor.control("arm", tk):
                drive.enable()
                drive_on = True
        while pending and pending[0].t <= tk + 1e-9:  # after the arm: a stop at 0 stops
            event = pending.pop(0)
            if event.kind == "link-down":
                link_up = False
            elif event.kind == "estimates-lost":
                estimates_flow = False
            else:
                supervisor.control(event.kind, tk)
        if estimates_flow:
            supervisor.estimate(est, tk)
        if mode == "hybrid":
            # state → substructure → force reference, across the modelled link
            if link_up:
                up.send(tk, est)
            for arrival, e in up.receive_timed(tk):
                if not link_up or (sub.last_t is not None and e.t <= sub.last_t):
                    continue  # lost with the link; stale or duplicate: the newest wins
                out = sub.step(e.t, e.x_pred, e.horizon_sub)
                down.send(arrival, (e.t, out))
            for arrival, (t_echo, out) in down.receive_timed(tk):
                if link_up:
                    refs.add(t_echo, arrival, out.force, None)
                    outputs.append((out.t_model, out.x_N, out.F_ext))
            # started once a reference is in, as the launcher starts a test whose references
            # flow while it is armed; with none by the staleness limit, started all the same
            # (the supervisor then finds it stale, as the service would)
            if supervisor.state == "armed" and (refs.newest is not None or tk >= staleness):
                supervisor.control("start", tk)
            newest = refs.newest
            supervisor.watch(tk, None if newest is None else (newest[0], newest[1]))
            chosen = refs.at(tk) if supervisor.state == "running" else None
            if chosen is not None:
                ref_t, force_ref = chosen.t_echo, chosen.force
            newest = refs.newest
            age = tk - ref_t  # on the rig clock: state time minus the echoed time
            estimation.update_latency(age)
            sig["latency"][k] = newest[1] - newest[0] if newest is not None else math.nan
            sig["age"][k] = age
            sig["horizon_sub"][k] = est.horizon_sub
            force_ff = force_ref
        elif mode in ("force_tracking", "decay"):
            if supervisor.state == "armed":
                supervisor.control("start", tk)
            supervisor.watch(tk, (tk, tk))  # the load case is computed right here
            force_ref = sub.step(tk, est.x_pred, est.horizon_sub).force
            force_ff = math.nan  # the supervisor's stage predicts it (12.1.3)
        else:
            force_ref = force_ff = math.nan

        cmd = math.nan
        if mode != "free_decay":
            out = supervisor.step(tk, fresh=estimates_flow, force_ref=force_ref,
                                  force_ff=force_ff if mode == "hybrid" else None)
            if out is not None:
                force_ref, force_ff = out.force_ref, out.force_ff
                if out.state in ("safe", "stopped") and math.isnan(safe_at):
                    safe_at = tk
                if out.enabled:
                    cmd = out.angle
                    drive.command(cmd, tk + c.loop.computation_delay)
                    delay_meter.command(tk, cmd, tk + c.loop.computation_delay)
                elif drive_on:
                    drive.disable()  # the end of the safe sequence (DESIGN §7)
                    drive_on = False
            else:
                force_ref = force_ff = math.nan

        st = rig.state
        sig["force_ref"][k] = force_ref
        sig["force_ff"][k] = force_ff
        sig["force_meas"][k] = m.force_meas
        sig["force_hat"][k] = est.force_hat
        sig["force_true"][k] = st.tension
        sig["theta_w"][k] = est.theta_w
        sig["theta_w_pred"][k] = est.theta_w_pred
        sig["theta_M_cmd"][k] = cmd
        sig["theta_M"][k] = m.theta_M
        sig["x_P"][k] = st.x
        sig["x_P_hat"][k] = est.x_P_hat
        sig["x_us"][k] = m.x_us
        sig["horizon"][k] = est.horizon
        sig["actuator_delay"][k] = delay
        if supervisor.state in ("safe", "stopped") and not supervisor.enabled:
            end = k + 1  # the drive is off: the test ends here, as the distributed one does
            break
        rig.advance(tk + T)
        if progress is not None and (k % report_every == 0 or k == n - 1):
            progress((k + 1) / n)

    if motor is not None:
        drive.disable()  # DESIGN §7: the drive ends disabled
    if end < n:
        t = t[:end]
        sig = {name: v[:end] for name, v in sig.items()}
        if progress is not None:
            progress(1.0)
    if mode == "hybrid":  # at the model time each output stands for
        model = np.array(outputs).reshape(-1, 3)
        if model.size:
            sig["x_N"] = on_model_time(t, model[:, 0], model[:, 1])
            sig["F_ext"] = on_model_time(t, model[:, 0], model[:, 2])
        else:  # no reference came back: the model never moved
            sig["x_N"] = np.full(t.size, sub.position())
    wall = time.perf_counter() - wall0
    baseline = baseline_signals(c, t, load_signal(c, t), k_P, tension0)
    result = RunResult(
        case=case, mode=mode, config=c.to_dict(), signals=sig,
        units={k: UNITS[k] for k in (*sig, *baseline) if k in UNITS}, baseline=baseline,
    )
    result.kpis = compute_kpis(result, k_P=k_P, rig=rig)
    dm = delay_meter.state
    result.kpis["actuator_delay"] = {
        "source": c.predictor.horizon_source, "delay": dm.delay, "raw": dm.raw,
        "correlation": dm.correlation, "windows": dm.valid, "rejected": dm.rejected,
        "band": list(horizon_band(c.predictor.horizon, c.predictor.horizon_band)),
    }
    result.kpis["supervisor"] = {
        "state": supervisor.state, "reason": supervisor.reason, "safe_at": safe_at,
        **supervisor.counters,
    }
    if end < n:
        result.kpis["ended"] = {"cause": supervisor.reason, "t": float(t[-1]),
                                "safe_at": safe_at}
    result.kpis["timing"] = {
        "wall_time": wall, "real_time_factor": c.run.duration / wall if wall > 0 else math.inf,
    }
    return result


def _motor_backend(
    motor: MotorBackend | Callable[[VirtualRig], MotorBackend] | None, rig: VirtualRig
) -> MotorBackend:
    """The backend the runner commands: the rig itself, ``motor``, or what ``motor(rig)`` gives."""
    if motor is None:
        return rig
    if hasattr(motor, "command"):
        return cast(MotorBackend, motor)
    return cast(Callable[[VirtualRig], MotorBackend], motor)(rig)
