"""Stream schemas: round trip, every kind of malformed payload rejected, docs in sync."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest

from rthm.transport import messages

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from fuzz_client import INPUT_STREAMS, malformed, valid  # noqa: E402


@pytest.mark.parametrize("stream", sorted(messages.STREAMS))
def test_round_trip(stream: str) -> None:
    msg = valid(stream)
    fields = {k: v for k, v in msg.items() if k not in ("v", "seq", "t")}
    payload = messages.encode(stream, seq=7, t=12.5, **fields)
    back = messages.decode(stream, payload)
    assert back == {**msg, "seq": 7, "t": 12.5}


@pytest.mark.parametrize("stream", INPUT_STREAMS)
def test_every_malformed_kind_is_rejected_and_the_last_good_value_kept(stream: str) -> None:
    inbox = messages.Inbox(stream, log_interval=1e9)
    good = valid(stream)
    inbox.put(msgpack.packb(good))
    rng = np.random.default_rng(3)
    for i in range(1000):
        inbox.put(malformed(stream, i, rng))
    counters = inbox.counters()
    assert counters["bad"] == 1000 and counters["received"] == 1
    assert inbox.latest() == good


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e300, "1.0", None, True])
def test_encode_refuses_what_decode_would_drop(bad: object) -> None:
    fields = {k: v for k, v in valid("motor_cmd").items() if k not in ("v", "seq", "t")}
    fields["angle"] = bad
    with pytest.raises(ValueError, match=r"motor_cmd\.angle"):
        messages.encode("motor_cmd", seq=0, t=0.0, **fields)


def test_numpy_floats_are_numbers() -> None:
    fields = {k: v for k, v in valid("state").items() if k not in ("v", "seq", "t")}
    fields["force_meas"] = np.float64(4.9)
    assert messages.decode("state", messages.encode("state", seq=0, t=0.0, **fields))


def test_inbox_counts_gaps_and_ignores_older_samples() -> None:
    inbox = messages.Inbox("latency")
    base = valid("latency")
    for seq, t in ((0, 1.0), (1, 1.02), (4, 1.08), (5, 1.04)):
        inbox.put(msgpack.packb({**base, "seq": seq, "t": t}))
    counters = inbox.counters()
    assert counters["gaps"] == 2 and counters["stale"] == 1
    latest = inbox.latest()
    assert latest is not None and latest["t"] == 1.08


def test_a_message_dated_ahead_of_the_receivers_rig_clock_is_refused_and_counted() -> None:
    """The receiver judges freshness on its own clock: a foreign message dated 5 s ahead is
    refused, so the real stream goes on being taken (before, one such message was the
    newest t for 5 s and every real message after it was 'older')."""
    now = [10.0]
    inbox = messages.Inbox("motor_cmd", now=lambda: now[0], future=0.25, log_interval=1e9)
    base = valid("motor_cmd")
    inbox.put(msgpack.packb({**base, "seq": 0, "t": 9.98}))
    inbox.put(msgpack.packb({**base, "seq": 1, "t": 15.0, "angle": 9.9}))  # the stranger
    inbox.put(msgpack.packb({**base, "seq": 2, "t": 10.2}))  # inside the tolerance: taken
    now[0] = 10.02
    inbox.put(msgpack.packb({**base, "seq": 3, "t": 10.0}))  # older than the newest: stale
    now[0] = 10.5
    inbox.put(msgpack.packb({**base, "seq": 4, "t": 10.48}))
    counters = inbox.counters()
    assert counters["future"] == 1 and counters["stale"] == 1
    latest = inbox.latest()
    assert latest is not None and latest["t"] == 10.48 and latest["angle"] == base["angle"]


def test_without_the_rig_clock_ahead_is_judged_against_the_senders_clock_as_seen() -> None:
    """A host without the rig clock (the model host) judges t against the sender's clock
    as it has seen it run: the largest t − arrival so far, carried forward on its own clock.
    A message dated ahead of that is refused; latency that varies is not 'ahead'."""
    arrival = [100.0]
    inbox = messages.Inbox("predicted", clock=lambda: arrival[0], future=0.25,
                           log_interval=1e9)
    base = valid("predicted")
    for k in range(50):  # the sender's t runs with the receiver's clock, 20-80 ms late
        arrival[0] = 100.0 + 0.02 * k + (0.06 if k % 7 == 0 else 0.0)
        inbox.put(msgpack.packb({**base, "seq": k, "t": 3.0 + 0.02 * k}))
    assert inbox.counters()["future"] == 0
    arrival[0] += 0.001
    inbox.put(msgpack.packb({**base, "seq": 50, "t": 3.0 + 0.02 * 49 + 5.0}))  # 5 s ahead
    assert inbox.counters()["future"] == 1
    latest = inbox.latest()
    assert latest is not None and latest["t"] == pytest.approx(3.98)


def test_message_docs_are_in_sync() -> None:
    documented = (ROOT / "docs" / "messages.md").read_text()
    assert documented == messages.documentation() + "\n", "run `make docs` to regenerate"


def test_a_late_first_message_does_not_starve_a_stream_without_the_rig_clock() -> None:
    """The first message came 2 s late (the offset learnt from it is too low): the on-time
    ones after it look 'ahead'; after REANCHOR of them in a row the receiver re-learns the
    sender's clock and takes the stream again."""
    arrival = [100.0]
    inbox = messages.Inbox("predicted", clock=lambda: arrival[0], future=0.25,
                           log_interval=1e9)
    base = valid("predicted")
    inbox.put(msgpack.packb({**base, "seq": 0, "t": 1.0}))  # sent at 98 s, arrives at 100 s
    for k in range(1, 200):
        arrival[0] = 100.0 + 0.02 * k
        inbox.put(msgpack.packb({**base, "seq": k, "t": 3.0 + 0.02 * k}))  # on time
    assert inbox.counters()["future"] == messages.REANCHOR - 1
    latest = inbox.latest()
    assert latest is not None and latest["seq"] == 199
    gaps = inbox.counters()["gaps"]
    inbox.put(msgpack.packb({**base, "seq": 2**63, "t": 7.0}))
    assert inbox.counters()["gaps"] == gaps + 1  # a forged seq jump counts once


def test_runtime_dataclasses_map_to_and_from_their_streams_by_field_name() -> None:
    """The estimation's Measurement comes from ``state`` and its Estimate goes out as
    ``predicted`` (and back into the actuation's supervisor) by the stream table's field
    names: a field renamed on one side only fails here, not in a running loop."""
    import dataclasses

    from rthm.runtime.loop import Estimate, Measurement

    assert {f.name for f in dataclasses.fields(Measurement)} <= \
        {"t", *(f.name for f in messages.STREAMS["state"].fields)}
    assert {f.name for f in dataclasses.fields(Estimate)} == \
        {"t", *(f.name for f in messages.STREAMS["predicted"].fields)}
    est = Estimate(t=1.25, theta_w=0.1, theta_w_pred=0.2, x_P_hat=0.01, x_pred=0.02,
                   force_hat=5.0, force_meas=5.5, theta_M=0.3, horizon=0.046,
                   horizon_sub=0.066)
    msg = messages.message("predicted", seq=3, t=est.t, **messages.values_of("predicted", est))
    assert messages.as_dataclass(Estimate, messages.decode("predicted", messages.pack(msg))) \
        == est
    state = messages.message("state", seq=0, t=2.0, theta_e=0.5, x_us=0.1, force_meas=4.0,
                             theta_M=0.6, period=0.02)
    assert messages.as_dataclass(Measurement, state) == Measurement(
        t=2.0, theta_e=0.5, x_us=0.1, force_meas=4.0, theta_M=0.6)
    with pytest.raises(KeyError, match="theta_e"):
        messages.as_dataclass(Measurement, {"t": 0.0})


def test_a_run_signal_named_as_a_stream_field_has_that_fields_unit() -> None:
    """The runtime's signal units (timeseries.csv, the report) and the stream table agree
    wherever a name is shared: one name, one unit."""
    from rthm.runtime.evaluate import UNITS

    shared = 0
    for stream in messages.STREAMS.values():
        for f in stream.fields:
            if f.name in UNITS:
                shared += 1
                assert UNITS[f.name] == f.unit, (stream.name, f.name)
    assert shared >= 15
