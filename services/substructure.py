"""Substructure: the numerical model (with Froude scaling), stepped once per predicted
sample from the test's model time 0 (rig time 0 on the launcher's own timeline; the start
command's ``t`` for an operator's start), held at rest before it; its force reference echoes
the sample time ``t`` it was computed from, so the rig side measures the whole loop latency on
its own clock (DESIGN §4)."""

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
        self._t0: float | None = None if self.settings.start_on_command else 0.0
        self.state = "running"

    def _origin(self) -> float | None:
        """The rig time of model time 0 (None: not known yet). On the launcher's own
        timeline it is rig time 0, known before the start command arrives, so that the model
        leads the rig by its horizon from the first reference on, however late the command
        comes; a start at another t (or an operator's, ``start_on_command``) puts it there,
        from rest again."""
        start = self.start_t
        if start is None:
            return None if self.settings.start_on_command else 0.0
        if self._t0 is not None and abs(start - self._t0) > 0.5 * self.config.loop.period:
            self.model.reset()
        self._t0 = start
        return start

    def loop_once(self) -> bool:
        version, msg = self.inputs.wait(self._version, timeout=0.1)
        if msg is None:
            return True
        self._version = version
        if self.model.last_t is not None and msg["t"] <= self.model.last_t:
            return True
        t0 = self._origin()
        if t0 is None or msg["t"] + msg["horizon_sub"] < t0:
            # before the test's model time 0: the model waits at rest (an operator may hold
            # the armed rig for minutes)
            out = self.model.hold(msg["t"], msg["x_pred"])
        else:
            # its first step runs the model from rest at model time 0 to the sample's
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
