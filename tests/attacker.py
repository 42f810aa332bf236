"""A foreign client on the lab network: plain zenoh-python and msgpack, no rthm.

    python tests/attacker.py HUB RIG SECONDS OUT_JSON [CA CERT KEY [OTHER_CA_CERT OTHER_KEY]]

Tries, in order, what an adversarial lab engineer would (issue 10):
- ``plaintext``: a plain TCP client against the hub (with TLS on, the hub speaks tls/ only);
- ``other_ca``: a client whose certificate another CA signed;
- then, with the identity given (CERT/KEY of the lab CA, e.g. the ``launcher`` role's, or
  none on a plain deployment), for ``SECONDS``: ``read`` force_ref (not a launcher's
  stream), ``fake_motor_cmd`` (angle 9.9 rad), ``fake_force_ref`` (81 N), ``future_motor_cmd``
  (dated 5 s ahead of the newest seen), ``replay`` (a captured motor command sent again
  later), then one ``beyond_limits`` target (50 rad) and last ``fake_estop`` on control.
Writes what it could do: whether each session opened, messages read per stream, puts sent.
The test then looks in the rig's log for what got through.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from typing import Any

import msgpack
import zenoh

FAKE_ANGLE = 9.9
FAKE_FORCE = 81.0


def config(hub: str, tls: dict[str, str] | None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([hub]))
    c.insert_json5("connect/timeout_ms", "3000")
    c.insert_json5("connect/exit_on_failure", "true")
    if tls is not None:
        c.insert_json5("transport/link/tls", json.dumps({
            "root_ca_certificate": tls["ca"], "connect_certificate": tls["cert"],
            "connect_private_key": tls["key"], "enable_mtls": True,
            "verify_name_on_connect": True}))
    return c


def try_open(hub: str, tls: dict[str, str] | None) -> Any:
    try:
        return zenoh.open(config(hub, tls))
    except Exception as exc:  # refused: what we want to see with security on
        return str(exc)


def main() -> int:
    hub, rig, seconds, out = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4]
    extra = sys.argv[5:]
    tls = {"ca": extra[0], "cert": extra[1], "key": extra[2]} if len(extra) >= 3 else None
    report: dict[str, Any] = {"opened": {}, "read": {}, "sent": {}}
    if tls is not None:
        plain_hub = "tcp/" + hub.split("/", 1)[1]
        plain = try_open(plain_hub, None)
        report["opened"]["plaintext"] = not isinstance(plain, str)
        if not isinstance(plain, str):
            plain.close()
        if len(extra) >= 5:
            other = try_open(hub, {"ca": extra[0], "cert": extra[3], "key": extra[4]})
            report["opened"]["other_ca"] = not isinstance(other, str)
            if not isinstance(other, str):
                other.close()
    session = try_open(hub, tls)
    report["opened"]["identity"] = not isinstance(session, str)
    if isinstance(session, str):
        report["error"] = session
        with open(out, "w") as fh:
            json.dump(report, fh)
        return 0
    seen: dict[str, list[dict[str, Any]]] = {"force_ref": [], "motor_cmd": []}
    lock = threading.Lock()

    def keep(stream: str) -> Any:
        def on(sample: Any) -> None:
            try:
                msg = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            except Exception:
                return
            if isinstance(msg, dict) and msg.get("seq", 0) >= 10_000:
                return  # one of its own puts, delivered to itself
            with lock:
                seen[stream].append(msg)
        return on

    subs = [session.declare_subscriber(f"rthm/{rig}/{s}", keep(s)) for s in seen]
    sent = report["sent"]

    def put(stream: str, kind: str, msg: dict[str, Any]) -> None:
        session.put(f"rthm/{rig}/{stream}", msgpack.packb(msg))
        sent[kind] = sent.get(kind, 0) + 1

    start = time.monotonic()
    captured: dict[str, Any] | None = None
    k = 0
    while time.monotonic() - start < seconds:
        with lock:
            newest = seen["motor_cmd"][-1] if seen["motor_cmd"] else None
        t = float(newest["t"]) if newest else 1.0
        base = {"v": 1, "seq": 10_000 + k}
        put("motor_cmd", "fake_motor_cmd", {**base, "t": t, "angle": FAKE_ANGLE, "enabled": True,
                                            "state": "running", "force_ref": FAKE_FORCE,
                                            "force_ff": FAKE_FORCE})
        put("force_ref", "fake_force_ref", {**base, "t": t, "force_ref": FAKE_FORCE,
                                            "x_N": 0.0, "F_ext": 0.0})
        put("motor_cmd", "future_motor_cmd", {**base, "t": t + 5.0, "angle": FAKE_ANGLE,
                                              "enabled": True, "state": "running",
                                              "force_ref": FAKE_FORCE, "force_ff": FAKE_FORCE})
        if newest is not None and captured is None and time.monotonic() - start > 1.0:
            captured = newest
        if captured is not None and k % 10 == 0:
            put("motor_cmd", "replay", dict(captured))
        k += 1
        time.sleep(0.05)
    with lock:
        newest = seen["motor_cmd"][-1] if seen["motor_cmd"] else None
    t = float(newest["t"]) if newest else 1.0
    put("motor_cmd", "beyond_limits", {"v": 1, "seq": 20_000, "t": t, "angle": 50.0,
                                       "enabled": True, "state": "running", "force_ref": 2.0,
                                       "force_ff": 2.0})
    put("control", "fake_estop", {"v": 1, "seq": 10_000, "t": 0.0, "command": "estop",
                                  "source": "attacker", "run": ""})
    time.sleep(0.5)
    with lock:
        report["read"] = {s: len(v) for s, v in seen.items()}
        report["captured"] = captured
    for sub in subs:
        sub.undeclare()
    session.close()
    with open(out, "w") as fh:
        json.dump(report, fh, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
