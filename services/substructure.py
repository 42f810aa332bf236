"""Substructure: the numerical model (with Froude scaling), stepped once per predicted
sample from the test's start (the ``t`` of the start command: test time 0), held at rest
before it; its force reference echoes the sample time ``t`` it was computed from, so the rig
side measures the whole loop latency on its own clock (DESIGN §4)."""

from __future__ import annotations

from rthm.cases import initial_tension
from rthm.rig.interface import rest_position
from rthm.runtime.loop import NumericalSubstructure
from rthm.transport.bus import Service, main_for


class SubstructureService(Service):
    name = "substructure"

    def setup(self) -> None:
        c = self.config
        self.publisher("force_ref")
        self.inputs = self.subscribe("predicted")
        self._version = 0
        x_P0 = rest_position(c.rig, initial_tension(c), attached=c.run.mode != "free_decay")
        self.model = NumericalSubstructure(c, x_P0=x_P0)
        self.state = "running"

    def loop_once(self) -> bool:
        version, msg = self.inputs.wait(self._version, timeout=0.1)
        if msg is None:
            return True
        self._version = version
        if self.model.last_t is not None and msg["t"] <= self.model.last_t:
            return True
        t0 = self.start_t
        if t0 is None or msg["t"] < t0:
            # before the test: the model waits at rest (an operator may hold the armed rig for
            # minutes); its first step is the test's first sample, at load time 0
            out = self.model.hold(msg["t"], msg["x_pred"])
        else:
            # its first step runs the model from the start to the sample's model time
            out = self.model.step(msg["t"], msg["x_pred"], msg["horizon_sub"], t0=t0,
                                  catch_up=True)
        # x_N and F_ext stand for the model's time t + horizon_sub (SubstructureOutput)
        self.publish("force_ref", msg["t"], force_ref=out.force, x_N=out.x_N,
                     F_ext=out.F_ext if out.F_ext == out.F_ext else 0.0)
        return True


def main(argv: list[str] | None = None) -> int:
    return main_for(SubstructureService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
