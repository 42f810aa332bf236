"""The services a deployment can run: one registry line each.

Everything that needs to know the services reads this table:
- the bus (which names a process may run, the order a group makes them safe in);
- the security policy (what each role may subscribe to);
- the deployment check (which services a deployment must run, exactly once);
- the launcher's shutdown order.
What a service publishes is the stream table's (:data:`rthm.transport.messages.STREAMS`,
each stream's ``publisher``). A service's code is ``services/NAME.py``: a
:class:`rthm.transport.bus.Service` subclass with ``name = NAME`` and a ``main``.
"""

from __future__ import annotations

from dataclasses import dataclass

ALL = "**"  # reads every stream of the rig (the logger)


@dataclass(frozen=True)
class Role:
    """One service: its name, the streams it subscribes to (``control`` included, or
    :data:`ALL`), whether every deployment must run it, and its rank in the safe shutdown
    (the lowest is made safe and stopped first; the highest, the logger's, closes the log after
    everything else has stopped). A group (``rthm service a+b``) stops its members one by one
    in this order; the launcher, across processes, in three tiers: the actuation, then the
    ranks between (together), then the last."""

    name: str
    reads: tuple[str, ...]
    required: bool
    safety: int
    summary: str


SERVICES: dict[str, Role] = {r.name: r for r in (  # in the order of the loop
    Role("rig", ("motor_cmd", "control"), True, 40,
         "the rig backend: raw sensor frames out, motor targets in"),
    Role("sensing", ("sense", "control"), True, 30,
         "raw frames to SI measurements through the calibration (7.2)"),
    Role("estimation", ("state", "latency", "actuator", "control"), True, 20,
         "observers and the delay predictor (11.3, 10.3, 9.6)"),
    Role("substructure", ("predicted", "control"), True, 10,
         "the numerical substructure, Froude-scaled (5.1)"),
    Role("actuation", ("predicted", "force_ref", "control"), True, 0,
         "the force controller under its supervisor (8.2, 8.3, DESIGN §7)"),
    Role("logger", (ALL,), True, 100, "every stream into MCAP"),
)}

SERVICE_NAMES = tuple(SERVICES)
"""Every service name, in the order of the loop."""

SAFETY_ORDER = tuple(sorted(SERVICES, key=lambda name: SERVICES[name].safety))
"""The order services are made safe and stopped in: the motor first."""

REQUIRED = tuple(name for name, role in SERVICES.items() if role.required)
"""The services every deployment runs, each on exactly one host."""
