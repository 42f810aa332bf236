"""Rig service: the rig backend in real time, speaking only what hardware speaks — raw sensor
frames out (``sense``), motor targets in (``motor_cmd``).

The backend is the deployment's ``[hardware]`` table's (:mod:`rthm.rig.hardware`): the
virtual rig's physics (no table), or the FAULHABER motion controller and the sensor front-end
on serial ports (real hardware, or ``rthm emulate rig``'s ptys). The service ticks every
``service.stream_period``: it applies the newest motor command (enable → ``activate``, disable
→ ``deactivate``, a target → ``write``), reads the sensors (``read``) and publishes the frame.

With the virtual rig it also publishes ``truth`` (true mass position and wire tension, for
KPIs; hardware has no such stream); with hardware, ``drive`` (each acknowledged target's
sample → controller delay and line time, and the position read back). On either it measures
the actuator's equivalent delay from the targets it applied (against the sample time each was
computed from) and the motor angle read back (against the time it was taken), and publishes
it on ``actuator`` at 10 Hz; the estimation's horizon follows it
(``predictor.horizon_source = "measured"``).

A backend that fails (a port that disappears, an error or no answer from the controller, a
front-end that goes silent) puts the service in its error state: the drive is told to disable,
the cause is the last line of the service's log, which the launcher prints, and the process
exits with code 1.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from concurrent.futures import ThreadPoolExecutor

from rthm.blocks.actuator_delay import ActuatorDelayEstimator, warm_up
from rthm.cases import initial_tension
from rthm.config import ConfigError
from rthm.rig.hardware import VIRTUAL, BackendError, RigBackend, hardware_from_dict, open_backend
from rthm.transport.bus import Deadlines, Service, main_for

# the interpreter's switch interval in the rig's process [s]: a thread that wants the lock (the
# loop, woken at its deadline) gets it within this of asking (Python's default is 5 ms)
SWITCH_INTERVAL = 0.0005

log = logging.getLogger("rthm.rig")


class _Stop(Exception):
    """The rig service ends the test: its cause."""


class RigService(Service):
    name = "rig"
    WATCHDOG = 1.0  # s without a motor command before the drive is disabled here

    def setup(self) -> None:
        c = self.config
        self.publisher("sense")
        self.commands = self.subscribe("motor_cmd")
        self._cmd_version = 0
        self.hardware = hardware_from_dict(self.settings.hardware) if self.settings.hardware \
            else VIRTUAL
        self.backend: RigBackend = open_backend(
            self.hardware, c, seed=c.run.seed, tension=initial_tension(c),
            attached=c.run.mode != "free_decay",
            clock=lambda monotonic: monotonic - self.clock.epoch)
        if self.hardware.backend == "virtual":
            self.publisher("truth")
        else:
            self.publisher("drive")
        self.publisher("actuator")
        # with the motor's identified lag, read-backs locked to the hold (9600 baud) are read
        # through it (rthm.blocks.actuator_delay); its window's search (0.4-1 ms every 0.5 s)
        # runs in a worker thread, off the loop's deadline, and the interpreter hands the loop
        # the lock within SWITCH_INTERVAL of its asking
        self._delay_worker = ThreadPoolExecutor(1, thread_name_prefix="rthm-actuator-delay")
        self._switch_interval = sys.getswitchinterval()  # process-wide: put back at close()
        sys.setswitchinterval(min(self._switch_interval, SWITCH_INTERVAL))
        self.delay_meter = ActuatorDelayEstimator(initial=min(c.predictor.horizon, 0.2),
                                                  lag=c.rig.motor_lag,
                                                  runner=self._delay_worker)
        warm_up(c.rig.motor_lag)  # numpy's first calls, not in the first window
        self._delay_published = -math.inf
        self._position_t = -math.inf
        try:
            self.backend.configure()
        except BackendError as exc:
            raise ConfigError(f"rig backend {self.hardware.backend}: {exc}") from None
        dt = c.rig.dt
        tick = self.settings.stream_period if self.hardware.backend == "virtual" \
            else self.hardware.poll_period
        period = max(dt, round(tick / dt) * dt)
        self.ticks = Deadlines(self.clock, period, start=math.floor(self.clock.now() / period)
                               * period)
        self.cmd_delay = 0.0
        self._acknowledged = -math.inf
        self._sample_of: dict[float, float] = {}  # arrival → sample time of recent commands
        self.enabled = False
        self._applied_at = -math.inf  # CLOCK_MONOTONIC of the last command taken
        self.latched = False  # the drive was disabled here: no enable for the rest of the run
        self.fault = ""
        self.state = "running"

    def loop_once(self) -> bool:
        t = self.ticks.wait(self.stop)
        if self.stop.is_set():
            return False
        try:
            self._apply_command()
            frame = self.backend.read(t)
        except BackendError as exc:
            return self._failed(str(exc))
        except _Stop as exc:
            return self._stopped(str(exc))
        self.publish("sense", t, counter=frame.counter, encoder_count=frame.encoder_count,
                     us_echo=frame.us_echo, bridge_voltage=frame.bridge_voltage,
                     motor_position=frame.motor_position)
        drive = self.backend.drive()
        acked = drive is not None and drive["acknowledged"] > self._acknowledged
        if acked:
            assert drive is not None
            self._acknowledged = drive["acknowledged"]
        self._measure_delay(t, frame.motor_position, drive, acked)
        truth = self.backend.truth()
        if truth is not None:
            self.publish("truth", t, cmd_delay=_finite(self.cmd_delay), **truth)
        if acked:
            assert drive is not None
            # the drive knows when the target reached the rig; the stream is stamped with the
            # sample time the actuation computed it from
            sample = self._sample_of.get(drive["t_cmd"], drive["t_cmd"])
            self.publish("drive", sample, cmd_delay=_finite(drive["acknowledged"] - sample),
                         batch_time=_finite(drive["batch_time"]), position=drive["position"],
                         position_age=_finite(t - drive["position_t"]))
        self.counters["overruns"] = self.ticks.overruns
        return True

    ACTUATOR_PERIOD = 0.1  # s between ``actuator`` publications

    def _measure_delay(self, t: float, position: float, drive: dict[str, float] | None,
                       acked: bool) -> None:
        """Feed the read-back (and, on hardware, a target the drive newly ``acked``) to the
        actuator-delay estimate; publish it at 10 Hz."""
        meter = self.delay_meter
        if self.enabled:
            if self.hardware.backend == "virtual":  # the frame's motor angle is the one at t
                meter.position(t, position)
            elif drive is not None:
                if acked:
                    # hardware: a target the controller took (the line may carry fewer than
                    # the loop sends), from the sample it was computed from
                    meter.command(self._sample_of.get(drive["t_cmd"], drive["t_cmd"]),
                                  drive["target"], drive["acknowledged"])
                if drive["position_t"] > self._position_t:
                    # the read-back at the instant the controller took it (none before the
                    # first acknowledged target; the frame's angle is an older POS)
                    self._position_t = drive["position_t"]
                    meter.position(drive["position_t"], drive["position"])
        est = meter.update(t)
        if t - self._delay_published >= self.ACTUATOR_PERIOD:
            self._delay_published = t
            # the stream's range is [0, 0.2] s, the estimator's search: never outside it
            self.publish("actuator", t, delay=min(max(est.delay, 0.0), 0.2),
                         raw=est.raw if 0.0 <= est.raw <= 0.2 else 0.0,
                         correlation=est.correlation if -1.0 <= est.correlation <= 1.0
                         else 0.0, windows=est.valid, rejected=est.rejected)

    def _refused(self, cmd: dict[str, object], arrived: float) -> str | None:
        """Why a command that would drive the motor is not taken, or None. The lowest layer
        checks for itself whatever reaches it (a foreign or corrupted publisher): a target
        beyond the hardware's soft limits, or dated ahead of this clock or older than the
        watchdog. A disable is always taken."""
        if not cmd["enabled"]:
            return None
        angle, t = float(cmd["angle"]), float(cmd["t"])  # type: ignore[arg-type]
        hw = self.hardware
        if not hw.angle_min <= angle <= hw.angle_max:
            return "beyond_limits"
        if self.settings.epoch <= 0.0:
            return None  # this host does not have the rig clock: times cannot be judged here
        if t > arrived + self.settings.future:
            return "future"
        if t < arrived - self.WATCHDOG:
            return "too_old"
        return None

    def _apply_command(self) -> None:
        backend = self.backend
        version, cmd = self.commands.take(self._cmd_version)
        if cmd is not None:
            self._cmd_version = version
            arrived = self.commands.received_at - self.clock.epoch  # rig time
            refused = self._refused(cmd, arrived)
            if refused is not None:
                key = f"refused_{refused}"
                self.counters[key] = self.counters.get(key, 0) + 1
                what = (f"motor target {cmd['angle']!r} rad beyond the soft limits "
                        f"[{self.hardware.angle_min:g}, {self.hardware.angle_max:g}]"
                        if refused == "beyond_limits" else
                        f"motor command dated {cmd['t']!r} s, {arrived - cmd['t']:.3f} s old")
                if self.enabled:
                    # the drive would freeze at its last target while the loop runs on: the
                    # test cannot go on valid, so it ends here, named (as the driver does)
                    raise _Stop(f"refused a {what}")
                if self.counters[key] == 1:
                    log.warning("rig: refused a %s (the drive is off)", what)
                cmd = None
        if cmd is not None:
            self._applied_at = time.monotonic()
            self.cmd_delay = arrived - cmd["t"]
            if cmd["enabled"] and not self.enabled:
                # enable only on the arm step (DESIGN §7), and never again after this service
                # disabled the drive on its own: a late command must not re-enable it
                if cmd["state"] != "armed" or self.latched:
                    self.counters["enable_refused"] = self.counters.get("enable_refused", 0) + 1
                    return
                backend.activate()
                self.enabled = True
            elif not cmd["enabled"] and self.enabled:
                backend.deactivate()
                self.enabled = False
                self.latched = True  # enabled once per run (DESIGN §7): no re-arm after it
                self.delay_meter.reset()  # the angle no longer follows the targets
            if cmd["enabled"]:
                backend.write(cmd["angle"], arrived)
                if self.hardware.backend == "virtual":  # the virtual drive takes it now
                    self.delay_meter.command(cmd["t"], cmd["angle"], arrived)
                self._sample_of[arrived] = cmd["t"]
                if len(self._sample_of) > 64:
                    del self._sample_of[next(iter(self._sample_of))]
        if self.enabled and time.monotonic() - self._applied_at > self.WATCHDOG:
            self.counters["watchdog"] = self.counters.get("watchdog", 0) + 1
            raise _Stop(f"no motor command taken for {self.WATCHDOG:g} s (watchdog)")

    def _stopped(self, cause: str) -> bool:
        """The rig's own interlock: disable the drive, say why, and end the service (exit 1:
        the launcher e-stops the test and names the cause)."""
        try:
            self.backend.deactivate()
        except BackendError as exc:
            log.error("rig: could not disable the drive: %s", exc)
        self.enabled = False
        self.latched = True  # never enabled again in this run
        self.fault = cause
        self.crashed = True
        self.state = "safe"
        log.error("rig: %s: drive disabled", cause)
        return False

    def _failed(self, cause: str) -> bool:
        """The backend's error state: the drive was told to disable; say why, and stop."""
        self.fault = cause
        self.enabled = False
        self.crashed = True  # the process exits non-zero and the launcher names the cause
        self.state = "safe"
        told = "DI written" if self.backend.disabled_on_error \
            else "DI could not be sent: the drive holds its last target"
        log.error("rig: hardware fault: %s (%s)", cause, told)
        return False

    def make_safe(self) -> None:
        backend = getattr(self, "backend", None)
        if backend is not None and backend.lifecycle != "error":
            try:
                backend.deactivate()
                if self.enabled:
                    log.warning("rig: drive disabled (shutdown)")
            except BackendError as exc:
                log.error("rig: could not disable the drive: %s", exc)
        self.enabled = False

    def last_words(self) -> None:
        """A second signal: the drive is told to disable before the process goes."""
        backend = getattr(self, "backend", None)  # None: the setup never got this far
        if backend is not None:
            backend.emergency_disable()

    def close(self) -> None:
        backend = getattr(self, "backend", None)
        if backend is not None:
            backend.close()
        worker = getattr(self, "_delay_worker", None)
        if worker is not None:
            self.delay_meter.stopped = True  # a loop still running (a group's late member)
            worker.shutdown(wait=False, cancel_futures=True)
            sys.setswitchinterval(self._switch_interval)

    def status(self) -> dict[str, object]:
        backend = getattr(self, "backend", None)
        return {"enabled": getattr(self, "enabled", False),
                "backend": backend.name if backend else "",
                "lifecycle": backend.lifecycle if backend else "unconfigured",
                "fault": getattr(self, "fault", ""),
                "backend_counters": dict(backend.counters) if backend else {},
                "overrun_at": list(getattr(getattr(self, "ticks", None), "overrun_at", []))}


def _finite(value: float) -> float:
    return value if math.isfinite(value) and abs(value) < 10.0 else 0.0


def main(argv: list[str] | None = None) -> int:
    return main_for(RigService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
