"""Sensing: raw frames → calibrated measurements. Owns the loop clock and period: it sleeps
to absolute deadlines and counts overruns (STYLE 7)."""

from __future__ import annotations

import math
import time
from typing import Any

from rthm.bus import Deadlines, Service, main_for
from rthm.loop import Sensing
from rthm.rig.interface import SensorFrame
from rthm.rig.virtual import calibration_of


class SensingService(Service):
    name = "sensing"
    SAMPLE_OFFSET = 0.0015  # s after the grid instant: the frame of that instant has arrived
    FRAME_WAIT = 0.25  # of a period: how long a late frame of the grid instant is waited for

    def setup(self) -> None:
        self.publisher("state")
        self.frames = self.subscribe("sense")
        self._version = 0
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
        version, raw = self.frames.take(self._version)
        if raw is not None and raw["t"] < instant - 1e-6:
            # the rig's frame of this instant is late (scheduling): wait a little for it, so
            # the sample stays on the grid rather than one stream period early
            version, raw = self._wait_for_frame(instant, version, raw)
        if raw is None:
            self.counters["stale_frames"] += 1
            return True
        self._version = version
        m = self.sensing.measure(SensorFrame(
            t=raw["t"], counter=raw["counter"], encoder_count=raw["encoder_count"],
            us_echo=raw["us_echo"], bridge_voltage=raw["bridge_voltage"],
            motor_position=raw["motor_position"],
        ))
        self.publish("state", m.t, theta_e=m.theta_e, x_us=m.x_us, force_meas=m.force_meas,
                     theta_M=m.theta_M, period=self.period)
        self.counters["overruns"] = self.ticks.overruns
        return True

    def _wait_for_frame(self, instant: float, version: int,
                        raw: dict[str, Any]) -> tuple[int, dict[str, Any]]:
        """(version, newest frame) once one at or after ``instant`` is in, or after
        FRAME_WAIT."""
        give_up = time.monotonic() + self.FRAME_WAIT * self.period
        while raw["t"] < instant - 1e-6:
            left = give_up - time.monotonic()
            if left <= 0 or self.stop.is_set():
                self.counters["late_frames"] += 1
                break
            newer_version, newer = self.frames.wait(version, timeout=left)
            if newer is not None:
                version, raw = newer_version, newer
        return version, raw

    def status(self) -> dict[str, object]:
        lateness = getattr(self, "ticks", None)
        late = lateness.lateness[-200:] if lateness else []
        return {"period": self.config.loop.period,
                "lateness_max": max(late) if late else 0.0}


def main(argv: list[str] | None = None) -> int:
    return main_for(SensingService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
