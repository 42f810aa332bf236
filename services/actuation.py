"""Actuation: the force controller under its supervisor (DESIGN §7), on the rig clock.

The lifecycle, the staleness checks and the safe sequence are
:class:`rthm.runtime.supervisor.Supervisor`'s, the very block the model-in-the-loop runner uses;
this service only feeds it (estimates, force references, control commands, each with the rig time it
came at) and publishes what it commands. Every sample it also publishes the measured loop
latency: the round trip of the newest force reference (its arrival on the rig clock minus the
``t`` it echoes) and the age of the reference in use (the ``t`` of the state being actuated
minus the echoed ``t``), a steady whole number of periods chosen by
:class:`rthm.runtime.loop.ReferenceBuffer`.
"""

from __future__ import annotations

import math
import time

from rthm.blocks.horizon import HorizonEstimator
from rthm.runtime.loop import Estimate, ReferenceBuffer
from rthm.runtime.supervisor import MotorCommand, Supervisor
from rthm.transport import messages
from rthm.transport.bus import Service, main_for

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
        self.supervisor = Supervisor(c, staleness=self.settings.staleness,
                                     safe_hold=self.settings.safe_hold)
        self.smoother = HorizonEstimator(dt=c.loop.period, window=c.predictor.latency_window,
                                         max_rate=c.predictor.latency_rate)
        self.smooth_state = self.smoother.initial_state()
        self.counters.update(self.supervisor.counters)

    # the supervisor's view, for status, tests and the shutdown
    @property
    def est(self) -> Estimate | None:
        return self.supervisor.est if hasattr(self, "supervisor") else None

    @property
    def enabled(self) -> bool:
        return self.supervisor.enabled if hasattr(self, "supervisor") else False

    @property
    def reason(self) -> str:
        return self.supervisor.reason if hasattr(self, "supervisor") else ""

    def _sync(self) -> None:
        self.state = self.supervisor.state
        self.counters.update(self.supervisor.counters)

    # -- lifecycle -------------------------------------------------------------------------
    def on_control(self, command: str) -> None:
        self.supervisor.control(command, self.clock.now())
        self._sync()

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
        self.supervisor.estimate(messages.as_dataclass(Estimate, msg), self.clock.now())
        return True

    def _newest(self) -> tuple[float, float] | None:
        newest = self.buffer.newest
        return None if newest is None else (newest[0], newest[1])

    def wait(self) -> None:
        """Until a new estimate, or the moment the newest estimate or reference goes stale
        (so the safe state follows within a period of the limit even when nothing arrives),
        at most IDLE_WAKE; half a period while the safe sequence runs. In a group the
        estimation's publication runs the step itself, with no wake-up here."""
        due = self.supervisor.due(self.clock.now(), self._newest())
        timeout = min(due + 1e-4, IDLE_WAKE, self.settings.staleness)
        self.inputs.wait(self._version, timeout=timeout)

    def loop_once(self) -> bool:
        fresh = self._take_estimate(0.0)
        now = self.clock.now()
        for ref_msg, arrived in self.refs.drain():
            if ref_msg["t"] > now + self.settings.staleness:  # echoes a future sample time
                self.counters["future_refs"] = self.counters.get("future_refs", 0) + 1
                continue
            self.buffer.add(ref_msg["t"], arrived - self.clock.epoch, ref_msg["force_ref"])
        sup = self.supervisor
        sup.watch(now, self._newest())
        est = sup.est
        ref = self.buffer.at(est.t) if fresh and est is not None and sup.state == "running" \
            else None
        cmd = sup.step(now, fresh=fresh, force_ref=ref.force if ref is not None else math.nan)
        self._sync()
        if cmd is not None:
            self._publish_command(cmd)
        newest = self.buffer.newest
        if cmd is not None and cmd.state == "running" and ref is not None \
                and newest is not None and fresh and est is not None:
            age = est.t - ref.t_echo
            round_trip = newest[1] - newest[0]
            if 0.0 <= age < 10.0 and -10.0 < round_trip < 10.0:
                self.smooth_state, smoothed = self.smoother.step(self.smooth_state, age)
                self.publish("latency", est.t, latency=round_trip, age=age,
                             latency_smoothed=smoothed)
        return not sup.done

    def _publish_command(self, cmd: MotorCommand) -> None:
        def finite(v: float) -> float:
            return v if math.isfinite(v) and abs(v) < 1e4 else 0.0

        self.publish("motor_cmd", cmd.t, angle=cmd.angle, enabled=cmd.enabled,
                     state=cmd.state, force_ref=finite(cmd.force_ref),
                     force_ff=finite(cmd.force_ff))

    def make_safe(self) -> None:
        """Shutdown: hold the minimum tension for a moment, then disable the drive."""
        if not self.enabled or self.est is None:
            return
        sup = self.supervisor
        sup.enter_safe("shutdown", self.clock.now(), state="stopped")
        self._sync()
        deadline = time.monotonic() + min(self.settings.safe_hold, self.settings.stop_timeout / 2)
        try:
            while time.monotonic() < deadline and sup.enabled:
                # hold against the newest wheel angle while the estimation still delivers
                fresh = self._take_estimate(self.config.loop.period)
                cmd = sup.step(self.clock.now(), fresh=fresh)
                if cmd is not None:
                    self._publish_command(cmd)
        finally:
            # the last word is always a disable, whatever failed before it; from here on no
            # command (not even one of a loop thread that has not ended) enables the drive
            last = sup.finish()
            if last is not None:
                self._publish_command(last)

    def last_words(self) -> None:
        """A second signal: no hold; the drive is told to disable before the process goes."""
        if not self.enabled or self.est is None:
            return
        self.stop.set()  # no new step, from this loop or a group member's thread
        # let a step under way finish, so that its command cannot follow the disable; never
        # wait long (the interrupted thread may be the one holding the lock)
        locked = self.step_lock.acquire(timeout=LAST_WORDS_GRACE / 4)
        if locked:
            self.step_lock.release()
        last = self.supervisor.finish()
        if last is not None:
            self._publish_command(last)
        # put() only queues the message: give Zenoh's transmit thread a moment to send it
        # before the process is forced out (without this the disable was lost now and then)
        time.sleep(LAST_WORDS_GRACE)

    def status(self) -> dict[str, object]:
        return {"reason": self.reason, "enabled": self.enabled,
                "latency": getattr(getattr(self, "smooth_state", None), "latency", 0.0),
                "references": dict(self.buffer.counts) if hasattr(self, "buffer") else {}}


def main(argv: list[str] | None = None) -> int:
    return main_for(ActuationService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
