"""Publish malformed payloads on every input stream of a running deployment, then ask every
service for its counters.

    python tests/fuzz_client.py HUB RIG PER_STREAM START_DELAY OUT_JSON

It begins START_DELAY seconds after every service of the deployment says in its status that it
is set up (its subscriptions declared), so that each one sees every payload.

For each stream that a service subscribes to, PER_STREAM payloads cycle through: random bytes,
msgpack that is not a map, wrong types, NaN, ±inf, huge values, missing fields, a wrong schema
version, a bad sequence number. Afterwards it queries ``rthm/<rig>/status/*`` and writes the
replies' inbox counters with the number it sent per stream.
"""

from __future__ import annotations

import json
import math
import sys
import time

import msgpack
import numpy as np
import zenoh

from rthm.transport import messages

INPUT_STREAMS = ("sense", "state", "predicted", "force_ref", "motor_cmd", "latency")


SERVICES = ("rig", "sensing", "estimation", "substructure", "actuation", "logger")


def wait_until_set_up(session: zenoh.Session, rig: str, deadline: float) -> None:
    """Until every service's status says ``ready`` (TimeoutError at ``deadline``)."""
    while time.monotonic() < deadline:
        ready = set()
        for reply in session.get(f"rthm/{rig}/status/*", timeout=1.0,
                                 target=zenoh.QueryTarget.ALL):
            if reply.ok is not None:
                body = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
                if body.get("ready"):
                    ready.add(body["service"])
        if ready >= set(SERVICES):
            return
        time.sleep(0.1)
    raise TimeoutError("the services were never all set up")


def valid(stream: str) -> dict[str, object]:
    values: dict[str, object] = {}
    for f in messages.STREAMS[stream].fields:
        if f.kind is bool:
            values[f.name] = True
        elif f.kind is str:
            values[f.name] = f.choices[0] if f.choices else "x"
        elif f.kind is int:
            values[f.name] = 1
        else:
            values[f.name] = 0.5 * (max(f.lo, -1.0) + min(f.hi, 1.0))
    msg = msgpack.unpackb(messages.encode(stream, seq=1, t=1.0, **values), raw=False)
    assert isinstance(msg, dict)
    return msg


def malformed(stream: str, i: int, rng: np.random.Generator) -> bytes:
    base = valid(stream)
    names = [f.name for f in messages.STREAMS[stream].fields if f.kind is float]
    name = names[i % len(names)] if names else "t"
    kind = i % 10
    msg = dict(base)
    if kind == 0:
        return bytes(rng.integers(0, 256, size=int(rng.integers(0, 64)), dtype=np.uint8))
    if kind == 1:
        return msgpack.packb([1, 2, 3]) if i % 20 < 10 else msgpack.packb("state")
    if kind == 2:
        msg[name] = "not a number"
    elif kind == 3:
        msg[name] = math.nan
    elif kind == 4:
        msg[name] = math.inf if i % 20 < 10 else -math.inf
    elif kind == 5:
        msg[name] = 1e300
    elif kind == 6:
        del msg[name if name in msg else "t"]
    elif kind == 7:
        msg["v"] = 99
    elif kind == 8:
        msg["seq"] = -5 if i % 20 < 10 else 1.5
    else:
        msg["t"] = math.nan
    return msgpack.packb(msg)


def main() -> int:
    hub, rig, per_stream, start_delay, out = sys.argv[1:6]
    n = int(per_stream)
    rng = np.random.default_rng(7)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([hub]))
    session = None
    deadline = time.monotonic() + 90.0
    while session is None:
        try:
            session = zenoh.open(conf)
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    sent: dict[str, int] = {}
    with session:
        wait_until_set_up(session, rig, deadline)
        time.sleep(float(start_delay))
        pubs = {
            s: session.declare_publisher(f"rthm/{rig}/{s}",
                                         congestion_control=zenoh.CongestionControl.BLOCK)
            for s in INPUT_STREAMS
        }
        for i in range(n):
            for s, pub in pubs.items():
                pub.put(malformed(s, i, rng))
                sent[s] = sent.get(s, 0) + 1
            if i % 50 == 49:
                time.sleep(0.02)  # a few thousand messages a second: hostile, not a flood
        time.sleep(1.0)
        statuses = {}
        for reply in session.get(f"rthm/{rig}/status/*", timeout=3.0,
                                 target=zenoh.QueryTarget.ALL):
            if reply.ok is not None:
                body = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
                statuses[body["service"]] = body
        for pub in pubs.values():
            pub.undeclare()
    with open(out, "w") as fh:
        json.dump({"sent": sent, "statuses": statuses}, fh, indent=2, default=str)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
