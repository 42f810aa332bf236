"""Actuation: the force controller, its limits, the lifecycle and the safe state (DESIGN §7).

Lifecycle: ``configured`` (drive disabled) → ``arm`` → ``armed`` (drive enabled, holding the
initial tension) → ``start`` → ``running`` (following the live force reference) → ``stop`` →
``stopped`` (hold the minimum tension for ``service.safe_hold``, then disable). A force
reference older than ``service.staleness`` on the rig clock, an estimation that stops
delivering, or ``estop`` drive it to ``safe`` within one loop period: hold the minimum tension
(or, with no fresh wheel angle, the motor where it is), then disable. Every sample it publishes
the measured loop latency: the round trip of the newest force reference (its arrival on the
rig clock minus the ``t`` it echoes) and the age of the reference in use (the ``t`` of the state
being actuated minus the echoed ``t``), a steady whole number of periods chosen by
:class:`rthm.loop.ReferenceBuffer`.
"""

from __future__ import annotations

import math
import time

from rthm.blocks.horizon import HorizonEstimator
from rthm.bus import Service, main_for
from rthm.loop import Actuation, Estimate, ReferenceBuffer, initial_tension

LAST_WORDS_GRACE = 0.2  # s between the forced disable and the forced exit
IDLE_WAKE = 0.01  # s: the longest the loop waits with no estimate (control, staleness)


class ActuationService(Service):
    name = "actuation"
    state: str

    def setup(self) -> None:
        c = self.config
        self.publisher("motor_cmd")
        self.publisher("latency")
        self.inputs = self.subscribe("predicted", triggers=True)
        self.control_wakes = self.inputs  # an estop wakes the loop even with no estimates
        self.refs = self.subscribe("force_ref", history=256)
        self.buffer = ReferenceBuffer(c.loop.period, window=c.predictor.latency_window)
        self._version = 0
        self.actuation = Actuation(c)
        self.hold_force = initial_tension(c)
        self.smoother = HorizonEstimator(dt=c.loop.period, window=c.predictor.latency_window,
                                         max_rate=c.predictor.latency_rate)
        self.smooth_state = self.smoother.initial_state()
        self.est: Estimate | None = None
        self.est_at = -math.inf  # rig time the last estimate arrived
        self.command = math.nan
        self.enabled = False
        self.final = False  # set by the shutdown: the drive stays disabled
        self.safe_since: float | None = None
        self.safe_step_at = -math.inf  # rig time of the last step of the safe sequence
        self.reason = ""
        for k in ("safe_entries", "stale_refs", "stale_inputs"):
            self.counters[k] = 0

    # -- lifecycle -------------------------------------------------------------------------
    def on_control(self, command: str) -> None:
        if command == "arm" and self.state == "configured" and self.est is not None:
            self.actuation.enable(self.est.theta_M)
            self.command = self.est.theta_M
            self.enabled = True
            self.state = "armed"
        elif command == "start" and self.state == "armed":
            self.state = "running"
        elif command == "stop" and self.state in ("armed", "running"):
            self._enter_safe("stopped", "stop")
        elif command == "estop":
            self._enter_safe("safe", "estop")

    def _enter_safe(self, state: str, reason: str) -> None:
        if self.state in ("safe", "stopped"):
            return  # already holding: a repeated stop/estop must not postpone the disable
        self.counters["safe_entries"] += 1
        self.state = state
        self.reason = reason
        self.safe_since = self.clock.now()

    # -- loop ------------------------------------------------------------------------------
    def _take_estimate(self, timeout: float) -> bool:
        """Wait up to ``timeout`` for a new estimate; True if one came."""
        if timeout > 0:
            version, msg = self.inputs.wait(self._version, timeout=timeout)
        else:
            version, msg = self.inputs.take(self._version)
        if msg is None:
            return False
        self._version = version
        self.est = Estimate(
            t=msg["t"], theta_w=msg["theta_w"], theta_w_pred=msg["theta_w_pred"],
            x_P_hat=msg["x_P_hat"], x_pred=msg["x_pred"], force_hat=msg["force_hat"],
            force_meas=msg["force_meas"], theta_M=msg["theta_M"], horizon=msg["horizon"],
            horizon_sub=msg["horizon_sub"],
        )
        self.est_at = self.clock.now()
        return True

    def wait(self) -> None:
        """Until a new estimate, or the moment the newest estimate or reference goes stale
        (so the safe state follows within a period of the limit even when nothing arrives),
        at most IDLE_WAKE; half a period while the safe sequence runs. In a group the
        estimation's publication runs the step itself, with no wake-up here."""
        if self.state in ("safe", "stopped"):
            timeout = self.config.loop.period / 2
        else:
            due = self.est_at if self.state in ("armed", "running") else math.inf
            newest = self.buffer.newest
            if self.state == "running" and newest is not None:
                due = min(due, newest[0], newest[1])  # echoed t, arrival
            timeout = min(max(due + self.settings.staleness - self.clock.now(), 0.0) + 1e-4,
                          IDLE_WAKE, self.settings.staleness)
        self.inputs.wait(self._version, timeout=timeout)

    def loop_once(self) -> bool:
        fresh = self._take_estimate(0.0)
        now = self.clock.now()
        limit = self.settings.staleness
        for ref_msg, arrived in self.refs.drain():
            if ref_msg["t"] > now + limit:  # echoes a sample time from the future: refuse it
                self.counters["future_refs"] = self.counters.get("future_refs", 0) + 1
                continue
            self.buffer.add(ref_msg["t"], arrived - self.clock.epoch, ref_msg["force_ref"])
        if self.state == "running":
            newest = self.buffer.newest
            # stale by its echoed sample time or by its arrival: either way, not fresh
            if newest is None or now - newest[0] > limit or now - newest[1] > limit:
                self.counters["stale_refs"] += 1
                self._enter_safe("safe", "stale force reference")
        if self.state in ("running", "armed") and now - self.est_at > limit:
            self.counters["stale_inputs"] += 1
            self._enter_safe("safe", "no estimate")
        if not fresh and self.state not in ("safe", "stopped"):
            return True
        self._actuate(now, fresh=fresh)
        return not (self.state in ("safe", "stopped") and not self.enabled
                    and self.reason in ("stop", "estop"))

    def _actuate(self, now: float, *, fresh: bool) -> None:
        est = self.est
        if est is None:
            return
        ref = self.buffer.at(est.t) if self.state == "running" else None
        force_ref = force_ff = math.nan
        if self.state == "armed":
            force_ref = force_ff = self.hold_force
            self.command = self.actuation.step(est, force_ref, force_ff)
        elif self.state == "running":
            assert ref is not None
            force_ref = ref.force
            force_ff = self.actuation.feedforward_reference(force_ref)
            self.command = self.actuation.step(est, force_ref, force_ff)
        elif self.state in ("safe", "stopped") and self.enabled:
            assert self.safe_since is not None
            if not fresh and now - self.safe_step_at < self.config.loop.period:
                return  # one step of the rate-limited sequence per period, however woken
            self.safe_step_at = now
            measured = est if now - self.est_at <= self.settings.staleness else None
            base = self.command if math.isfinite(self.command) else est.theta_M
            self.command = self.actuation.safe_command(measured, base)
            if now - self.safe_since >= self.settings.safe_hold:
                self.enabled = False
        elif not math.isfinite(self.command):
            self.command = est.theta_M
        self._publish_command(est.t, force_ref, force_ff)
        newest = self.buffer.newest
        if self.state == "running" and ref is not None and newest is not None and fresh:
            age = est.t - ref.t_echo
            round_trip = newest[1] - newest[0]
            if 0.0 <= age < 10.0 and -10.0 < round_trip < 10.0:
                self.smooth_state, smoothed = self.smoother.step(self.smooth_state, age)
                self.publish("latency", est.t, latency=round_trip, age=age,
                             latency_smoothed=smoothed)

    def _publish_command(self, t: float, force_ref: float = math.nan,
                         force_ff: float = math.nan) -> None:
        def finite(v: float) -> float:
            return v if math.isfinite(v) and abs(v) < 1e4 else 0.0

        if self.final:
            self.enabled = False
        self.publish("motor_cmd", t, angle=self.command, enabled=self.enabled,
                     state=self.state, force_ref=finite(force_ref), force_ff=finite(force_ff))

    def make_safe(self) -> None:
        """Shutdown: hold the minimum tension for a moment, then disable the drive."""
        if not getattr(self, "enabled", False) or self.est is None:
            return
        self._enter_safe("stopped", "shutdown")
        deadline = time.monotonic() + min(self.settings.safe_hold, self.settings.stop_timeout / 2)
        try:
            while time.monotonic() < deadline and self.enabled:
                # hold against the newest wheel angle while the estimation still delivers
                fresh = self._take_estimate(self.config.loop.period)
                self._actuate(self.clock.now(), fresh=fresh)
        finally:
            # the last word is always a disable, whatever failed before it; from here on no
            # command (not even one of a loop thread that has not ended) enables the drive
            self.final = True
            self.enabled = False
            if not (math.isfinite(self.command) and abs(self.command) < 1e6):
                self.command = self.est.theta_M
            self._publish_command(self.est.t)

    def last_words(self) -> None:
        """A second signal: no hold; the drive is told to disable before the process goes."""
        if not getattr(self, "enabled", False) or self.est is None:
            return
        self.stop.set()  # no new step, from this loop or a group member's thread
        # let a step under way finish, so that its command cannot follow the disable; never
        # wait long (the interrupted thread may be the one holding the lock)
        locked = self.step_lock.acquire(timeout=LAST_WORDS_GRACE / 4)
        if locked:
            self.step_lock.release()
        self.final = True
        self.enabled = False
        if not (math.isfinite(self.command) and abs(self.command) < 1e6):
            self.command = self.est.theta_M
        self._publish_command(self.est.t)
        # put() only queues the message: give Zenoh's transmit thread a moment to send it
        # before the process is forced out (without this the disable was lost now and then)
        time.sleep(LAST_WORDS_GRACE)

    def status(self) -> dict[str, object]:
        return {"reason": getattr(self, "reason", ""),
                "enabled": getattr(self, "enabled", False),
                "latency": getattr(getattr(self, "smooth_state", None), "latency", 0.0),
                "references": dict(self.buffer.counts) if hasattr(self, "buffer") else {}}


def main(argv: list[str] | None = None) -> int:
    return main_for(ActuationService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
