"""Estimation: observers and the predictor on every new measurement.

The local path's horizon is the actuator delay: the rig's online measurement (the
``actuator`` stream) with ``predictor.horizon_source = "measured"``, starting from
``predictor.horizon``; ``predictor.horizon`` itself with ``"typed"``. The substructure's input
is predicted by that plus the loop latency the actuation measures (the ``latency`` stream),
smoothed; ``predictor.adaptive = false`` turns the adaptation off, leaving ``horizon +
predictor.fixed_latency``.
"""

from __future__ import annotations

from rthm.cases import initial_tension
from rthm.rig.interface import rest_position
from rthm.runtime.loop import Estimation, Measurement
from rthm.transport import messages
from rthm.transport.bus import Service, main_for

FUTURE_TOLERANCE = 1.0  # s: an actuator message dated further ahead of the state is refused


class EstimationService(Service):
    name = "estimation"

    def setup(self) -> None:
        c = self.config
        self.publisher("predicted")
        self.states = self.subscribe("state", triggers=True)
        self.latency = self.subscribe("latency")
        # every message, not the latest by t: one dated far ahead (a foreign publisher, a
        # wrong clock) must not shadow the rig's own
        self.actuator = self.subscribe("actuator", history=64, keep_older=True)
        # the local horizon follows the rig's measured actuator delay unless it is typed in
        self.follow_delay = c.predictor.horizon_source == "measured"
        self.delay: float | None = None  # the newest measured actuator delay [s]
        self._version = 0
        self._lat_version = 0
        x_ref = rest_position(c.rig, initial_tension(c), attached=c.run.mode != "free_decay")
        self.estimation = Estimation(c, x_ref=x_ref, adaptive=c.predictor.adaptive)
        self.state = "running"

    def wait(self) -> None:
        self.states.wait(self._version, timeout=0.1)

    def loop_once(self) -> bool:
        version, msg = self.states.take(self._version)
        if msg is None:
            return True
        self._version = version
        lat_version, lat = self.latency.take(self._lat_version)
        if lat is not None:
            self._lat_version = lat_version
            self.estimation.update_latency(lat["age"])
        if self.follow_delay:
            for act, _ in self.actuator.drain():
                if act["t"] > msg["t"] + FUTURE_TOLERANCE:
                    self.counters["future_actuator"] = \
                        self.counters.get("future_actuator", 0) + 1
                    continue
                if act["windows"] > 0:  # before the first window it is only the guess
                    self.delay = act["delay"]
            if self.delay is not None:
                self.estimation.set_actuator_delay(self.delay)  # bounded, rate-limited
        e = self.estimation.step(messages.as_dataclass(Measurement, msg))
        self.publish("predicted", e.t, **messages.values_of("predicted", e))
        return True

    def status(self) -> dict[str, object]:
        est = getattr(self, "estimation", None)
        return {"latency_estimate": est.latency_state.latency if est else 0.0,
                "irregular_predictions": est.irregular if est else 0}


def main(argv: list[str] | None = None) -> int:
    return main_for(EstimationService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
