"""Sensing: raw frames → calibrated measurements. Owns the loop clock and period: it sleeps
to absolute deadlines and counts overruns (STYLE 7)."""

from __future__ import annotations

import collections
import math
import time
from typing import Any

from rthm.rig.interface import SensorFrame, calibration_of
from rthm.runtime.loop import Sensing
from rthm.transport.bus import Deadlines, Service, main_for


class SensingService(Service):
    name = "sensing"
    SAMPLE_OFFSET = 0.0015  # s after the grid instant: the frame of that instant has arrived
    FRAME_WAIT = 0.25  # of a period: how long a late frame of the grid instant is waited for

    def setup(self) -> None:
        self.publisher("state")
        self.frames = self.subscribe("sense", history=64)
        self.recent: collections.deque[dict[str, Any]] = collections.deque(maxlen=64)
        self._version = 0
        self.last_t = -math.inf
        self.sensing = Sensing(calibration_of(self.config.rig))
        self.period = T = self.config.loop.period
        # tick on the loop period's grid of the rig clock, a little after the rig's frame of
        # that instant: the samples are then exactly one period apart, as the predictor's
        # fixed weights (9.6) assume
        self.ticks = Deadlines(self.clock, T, start=math.ceil(self.clock.now() / T) * T
                               + self.SAMPLE_OFFSET)
        self.counters["stale_frames"] = 0
        self.counters["late_frames"] = 0
        self.state = "running"

    def loop_once(self) -> bool:
        instant = self.ticks.wait(self.stop) - self.SAMPLE_OFFSET
        if self.stop.is_set():
            return False
        self._collect()
        if not self.recent or self.recent[-1]["t"] < instant - 1e-6:
            # the rig's frame of this instant is late (scheduling): wait a little for it, so
            # the sample stays on the grid rather than one stream period early
            self._wait_for_frame(instant)
        raw = self._frame_at(instant)
        if raw is None:
            self.counters["stale_frames"] += 1
            return True
        self.last_t = raw["t"]
        m = self.sensing.measure(SensorFrame(
            t=raw["t"], counter=raw["counter"], encoder_count=raw["encoder_count"],
            us_echo=raw["us_echo"], bridge_voltage=raw["bridge_voltage"],
            motor_position=raw["motor_position"],
        ))
        self.publish("state", m.t, theta_e=m.theta_e, x_us=m.x_us, force_meas=m.force_meas,
                     theta_M=m.theta_M, period=self.period)
        self.counters["overruns"] = self.ticks.overruns
        return True

    def _collect(self) -> None:
        self._version, _ = self.frames.take(self._version)  # what wait() counts from
        for msg, _ in self.frames.drain():
            if not self.recent or msg["t"] > self.recent[-1]["t"]:
                self.recent.append(msg)

    def _frame_at(self, instant: float) -> dict[str, Any] | None:
        """The newest frame at or before ``instant`` (when woken late, the frame of the grid
        instant, not a newer one), newer than the last sample; else the oldest newer one."""
        chosen = None
        for msg in reversed(self.recent):
            if msg["t"] <= self.last_t:
                break
            chosen = msg
            if msg["t"] <= instant + 1e-6:
                break
        return chosen

    def _wait_for_frame(self, instant: float) -> None:
        """Collect frames until one at or after ``instant`` is in, or FRAME_WAIT passes."""
        give_up = time.monotonic() + self.FRAME_WAIT * self.period
        while not self.recent or self.recent[-1]["t"] < instant - 1e-6:
            left = give_up - time.monotonic()
            if left <= 0 or self.stop.is_set():
                self.counters["late_frames"] += 1
                return
            _, newer = self.frames.wait(self._version, timeout=left)
            if newer is not None:
                self._collect()

    def status(self) -> dict[str, object]:
        lateness = getattr(self, "ticks", None)
        late = lateness.lateness[-200:] if lateness else []
        return {"period": self.config.loop.period,
                "lateness_max": max(late) if late else 0.0,
                "overrun_at": list(lateness.overrun_at) if lateness else []}


def main(argv: list[str] | None = None) -> int:
    return main_for(SensingService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
