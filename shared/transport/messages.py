"""Every stream's schema, in one place: key expressions, fields, units, ranges; encode/decode.

Key expressions are ``rthm/<rig>/<stream>``. A payload is a msgpack map with ``v`` (schema
version), ``seq`` (per-publisher counter, +1 per message), ``t`` (sample time on the rig clock
[s]: the time of the sensor sample the message derives from) and the stream's fields.
Decoding validates types, finiteness and ranges; a bad payload raises :class:`DecodeError`,
which an :class:`Inbox` counts, logs at most once per interval, and drops, keeping the last
good value. docs/messages.md is generated from :data:`STREAMS`.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import msgpack

VERSION = 1
BIG = 1e9  # magnitude bound of any numeric field unless a tighter range is given
MAX_TEXT = 200  # longest string field
REANCHOR = 50  # messages refused in a row after which a receiver without the rig clock
#                re-learns the sender's clock from them
MAX_GAP = 100_000  # a seq jump larger than this counts as one gap

log = logging.getLogger("rthm.transport.messages")


class DecodeError(ValueError):
    """A payload that does not match its stream's schema."""


@dataclass(frozen=True)
class Field:
    name: str
    kind: type  # float, int, bool or str
    unit: str
    doc: str
    lo: float = -BIG
    hi: float = BIG
    choices: tuple[str, ...] = ()


@dataclass(frozen=True)
class Stream:
    name: str
    publisher: str
    doc: str
    fields: tuple[Field, ...]
    reliable: bool  # congestion control BLOCK (True) or DROP (False); see docs/messages.md

    def key(self, rig: str) -> str:
        return f"rthm/{rig}/{self.name}"


def _f(name: str, unit: str, doc: str, lo: float = -BIG, hi: float = BIG) -> Field:
    return Field(name, float, unit, doc, lo, hi)


STATES = ("configured", "armed", "running", "stopped", "safe")

STREAMS: dict[str, Stream] = {
    s.name: s
    for s in (
        Stream("sense", "rig", "raw sensor frame, as hardware gives it (counts, echo, volts)", (
            Field("counter", int, "-", "sample counter of the sensor front-end", 0, 2**63),
            Field("encoder_count", int, "-", "wheel encoder count since zeroing", -2**62, 2**62),
            _f("us_echo", "s", "ultrasound echo time, there and back", 0.0, 1.0),
            _f("bridge_voltage", "V", "force-ring bridge voltage", -100.0, 100.0),
            _f("motor_position", "rad", "motor output-shaft angle read back", -1e6, 1e6),
        ), reliable=True),
        Stream("truth", "rig", "virtual rig only: true physical state, for KPIs", (
            _f("x_P", "m", "physical mass position", -10.0, 10.0),
            _f("tension", "N", "wire tension", 0.0, 1e4),
            _f("theta_M", "rad", "true motor angle", -1e6, 1e6),
            _f("cmd_delay", "s", "rig time at which the newest motor command arrived minus the "
               "sample time it carries (sample → motor target)", -10.0, 10.0),
        ), reliable=False),
        Stream("drive", "rig", "hardware only: the motion controller's newest acknowledged "
               "target; `t` is the sample time of the motor command it carried", (
            _f("cmd_delay", "s", "acknowledgement of the target (LA + M answered) on the rig "
               "clock minus `t` (sample → target at the controller)", -10.0, 10.0),
            _f("batch_time", "s", "write to last answer of that command batch (LA, M, POS) on "
               "the serial line", 0.0, 10.0),
            _f("position", "rad", "motor output-shaft angle read back (POS)", -1e6, 1e6),
            _f("position_age", "s", "age of that read-back when published", -10.0, 10.0),
        ), reliable=False),
        Stream("actuator", "rig", "the actuator's equivalent delay (sample → motor angle: "
               "hold, line, dead time and lag near the motion's frequency), measured online "
               "from commanded vs read-back motor angle (rthm.blocks.actuator_delay), 10 Hz", (
            _f("delay", "s", "the published estimate (smoothed, rate-limited); the typed-in "
               "`predictor.horizon` until the first window is accepted", 0.0, 0.2),
            _f("raw", "s", "the latest accepted window's estimate (0: none yet)", 0.0, 0.2),
            _f("correlation", "-", "its normalised cross-correlation (0: none yet)", -1.0, 1.0),
            Field("windows", int, "-", "windows accepted so far", 0, 2**62),
            Field("rejected", int, "-", "windows with too little motion or a poor fit", 0,
                  2**62),
        ), reliable=True),  # 10 Hz, and the horizon follows it: never dropped
        Stream("state", "sensing", "calibrated measurements at the loop period", (
            _f("theta_e", "rad", "encoder wheel angle", -1e6, 1e6),
            _f("x_us", "m", "ultrasound position of the mass", -10.0, 10.0),
            _f("force_meas", "N", "force ring through F = aV + b", -1e3, 1e3),
            _f("theta_M", "rad", "motor angle read back", -1e6, 1e6),
            _f("period", "s", "loop period in use", 1e-5, 10.0),
        ), reliable=True),
        Stream("predicted", "estimation", "observer estimates and predictions", (
            _f("theta_w", "rad", "wheel angle estimate (bias-corrected encoder)", -1e6, 1e6),
            _f("theta_w_pred", "rad", "wheel angle predicted by `horizon`", -1e6, 1e6),
            _f("x_P_hat", "m", "physical mass position estimate", -10.0, 10.0),
            _f("x_pred", "m", "position predicted by `horizon_sub` (substructure input)",
               -10.0, 10.0),
            _f("force_hat", "N", "force observer estimate (10.3)", -1e3, 1e3),
            _f("force_meas", "N", "measured force", -1e3, 1e3),
            _f("theta_M", "rad", "motor angle read back", -1e6, 1e6),
            _f("horizon", "s", "predictor horizon of the local path (actuator delay)", 0.0, 10.0),
            _f("horizon_sub", "s", "horizon of the substructure path (+ loop latency)", 0.0,
               10.0),
        ), reliable=True),
        Stream("force_ref", "substructure", "numerical substructure output; `t` echoes the "
               "`t` of the `predicted` sample it was computed from", (
            _f("force_ref", "N", "force of the numerical substructure on the physical mass",
               -1e4, 1e4),
            _f("x_N", "m", "numerical mass position (model scale) at the model's time "
               "t + horizon_sub of the sample t", -1e6, 1e6),
            _f("F_ext", "N", "external force on the numerical mass (model scale) at the "
               "model's time t + horizon_sub", -1e6, 1e6),
        ), reliable=True),
        Stream("motor_cmd", "actuation", "motor angle target for the motion controller", (
            _f("angle", "rad", "absolute output-shaft target", -1e6, 1e6),
            Field("enabled", bool, "-", "drive enabled"),
            Field("state", str, "-", "actuation lifecycle state", choices=STATES),
            _f("force_ref", "N", "reference force in use", -1e4, 1e4),
            _f("force_ff", "N", "reference used by the feedforward", -1e4, 1e4),
        ), reliable=True),
        Stream("latency", "actuation", "whole-loop latency measured on the rig clock", (
            _f("latency", "s", "round trip: arrival time of the newest force reference on the "
               "rig clock minus the t it echoes", -10.0, 10.0),
            _f("age", "s", "effective delay of the reference in use: t of the state actuated "
               "now minus the t it echoes (whole loop periods)", -10.0, 10.0),
            _f("latency_smoothed", "s", "robustly smoothed `age`, fed to the horizon", 0.0,
               10.0),
        ), reliable=True),
        Stream("control", "launch", "lifecycle commands to every service", (
            Field("command", str, "-", "arm, start, stop or estop",
                  choices=("arm", "start", "stop", "estop")),
            Field("source", str, "-", "who sent it: `orchestrator@HOST` for the launcher"),
            Field("run", str, "-", "run id the orchestrating launcher chose; services of its "
                  "host refuse an arm or start of another run (stop and estop always count)"),
        ), reliable=True),
    )
}

HEALTH_PREFIX = "health"  # liveliness tokens rthm/<rig>/health/<service>
STATUS_PREFIX = "status"  # queryables rthm/<rig>/status/<service>
CONFIG_PREFIX = "config"  # queryables rthm/<rig>/config/<service>


def stream_of(key: str) -> str:
    """``rthm/<rig>/<stream>`` → ``<stream>``."""
    parts = key.split("/", 2)
    if len(parts) != 3 or parts[0] != "rthm":
        raise DecodeError(f"not an rthm key expression: {key!r}")
    return parts[2]


_FLOAT, _INT, _BOOL, _STR = 0, 1, 2, 3


def _plan(stream: Stream) -> tuple[tuple[str, int, float, float, tuple[str, ...]], ...]:
    code = {float: _FLOAT, int: _INT, bool: _BOOL, str: _STR}
    return tuple((f.name, code[f.kind], f.lo, f.hi, f.choices) for f in stream.fields)


_PLANS = {name: _plan(s) for name, s in STREAMS.items()}
_isfinite = math.isfinite


def message(stream: str, *, seq: int, t: float, **values: Any) -> dict[str, Any]:
    """The validated message map of ``stream`` (ValueError naming the field otherwise).
    :func:`pack` gives its payload; in-process receivers take the map itself
    (:meth:`Inbox.put_message`) and must not change it."""
    plan = _PLANS[stream]
    if len(values) != len(plan):
        known = {p[0] for p in plan}
        missing = sorted(known - set(values))
        if missing:
            raise ValueError(f"{stream}.{missing[0]} missing")
        raise ValueError(f"{stream}: unknown fields {sorted(set(values) - known)}")
    msg: dict[str, Any] = {"v": VERSION, "seq": seq, "t": t}
    msg.update(values)
    try:
        _validate(stream, msg)
    except DecodeError as exc:
        raise ValueError(str(exc)) from None
    return msg


_D = TypeVar("_D")


def values_of(stream: str, obj: Any) -> dict[str, Any]:
    """The payload fields of ``stream`` taken from the same-named attributes of ``obj`` (a
    runtime dataclass: an Estimate for ``predicted``), for :func:`message`; an attribute
    ``obj`` lacks is an AttributeError naming it."""
    return {f.name: getattr(obj, f.name) for f in STREAMS[stream].fields}


def as_dataclass(cls: type[_D], msg: Mapping[str, Any]) -> _D:
    """A runtime dataclass (a Measurement from ``state``, an Estimate from ``predicted``) from a
    decoded message: each of its fields is the message's field of that name (KeyError naming
    one the stream lacks)."""
    return cls(**{f.name: msg[f.name] for f in dataclasses.fields(cls)})  # type: ignore[arg-type]


_packers = threading.local()  # a msgpack Packer is not thread-safe: one per thread


def pack(msg: Mapping[str, Any]) -> bytes:
    """The msgpack payload of a map from :func:`message` (strings as str, binaries as bin).
    Each thread reuses its own Packer: msgpack.packb builds one, with its buffer, per call."""
    try:
        packer = _packers.packer
    except AttributeError:
        packer = _packers.packer = msgpack.Packer(use_bin_type=True)
    payload: bytes = packer.pack(msg)
    return payload


def encode(stream: str, *, seq: int, t: float, **values: Any) -> bytes:
    """Validate and pack one message of ``stream``."""
    return pack(message(stream, seq=seq, t=t, **values))


def decode(stream: str, payload: bytes) -> dict[str, Any]:
    """Unpack and validate one message of ``stream``; raise :class:`DecodeError` if bad."""
    if stream not in _PLANS:
        raise DecodeError(f"unknown stream {stream!r}")
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several types for malformed input
        raise DecodeError(f"{stream}: not msgpack ({type(exc).__name__})") from None
    if not isinstance(msg, dict):
        raise DecodeError(f"{stream}: payload is not a map")
    _validate(stream, msg)
    return msg


def _validate(stream: str, msg: Mapping[str, Any]) -> None:
    """Types, finiteness and ranges of every field (one pass over a precomputed plan)."""
    if msg.get("v") != VERSION:
        raise DecodeError(f"{stream}: schema version {msg.get('v')!r}, expected {VERSION}")
    seq = msg.get("seq")
    if type(seq) is not int or not 0 <= seq <= 2**63:
        raise DecodeError(f"{stream}.seq: {seq!r} is not a sequence number")
    t: Any = msg.get("t")
    if (type(t) not in (float, int) and not isinstance(t, float)) or not _isfinite(t) \
            or not -BIG <= t <= BIG:
        raise DecodeError(f"{stream}.t: {t!r} is not a finite time")
    for name, code, lo, hi, choices in _PLANS[stream]:
        try:
            value = msg[name]
        except KeyError:
            raise DecodeError(f"{stream}.{name}: missing") from None
        kind = type(value)
        if code == _FLOAT:
            if kind is not float and kind is not int and (
                kind is bool or not isinstance(value, int | float)
            ):
                raise DecodeError(f"{stream}.{name}: not a number ({kind.__name__})")
            if not _isfinite(value):
                raise DecodeError(f"{stream}.{name}: not finite")
            if not lo <= value <= hi:
                raise DecodeError(f"{stream}.{name}: {value!r} outside [{lo:g}, {hi:g}]")
        elif code == _INT:
            if kind is not int:
                raise DecodeError(f"{stream}.{name}: not an integer ({kind.__name__})")
            if not lo <= value <= hi:
                raise DecodeError(f"{stream}.{name}: {value!r} outside [{lo:g}, {hi:g}]")
        elif code == _BOOL:
            if kind is not bool:
                raise DecodeError(f"{stream}.{name}: not a boolean")
        elif kind is not str or (choices and value not in choices):
            raise DecodeError(f"{stream}.{name}: {value!r} is not one of {choices}")
        elif len(value) > MAX_TEXT:
            raise DecodeError(f"{stream}.{name}: longer than {MAX_TEXT} characters")


class Inbox:
    """Latest good message of one stream, fed from a Zenoh callback.

    The callback only decodes, validates and stores (STYLE 8); the service loop reads
    :meth:`latest` without blocking, or waits for a new message with :meth:`wait`. Bad
    payloads are counted and logged at most once per ``log_interval`` seconds. ``seq`` gaps
    and out-of-order messages are counted; an older ``t`` never replaces a newer one.
    """

    def __init__(self, stream: str, *, log_interval: float = 5.0, history: int = 0,
                 clock: Callable[[], float] = time.monotonic, keep_older: bool = False,
                 now: Callable[[], float] | None = None, future: float = math.inf) -> None:
        self.stream = stream
        # freshness judged here, not by the sender: a message dated more than ``future`` [s]
        # ahead is refused and counted. ``now`` is the receiver's rig time where it has the
        # rig clock; elsewhere "ahead" is against the sender's clock as this receiver has seen
        # it run: the largest t − arrival of the messages taken so far (the least delayed
        # one's), carried forward on ``clock``. Either way one message dated far ahead can
        # no longer shadow every later one as the newest.
        self._now = now
        self._future = future
        self._offset = -math.inf  # max of t − arrival over the messages taken
        self._refused_in_row = 0
        self.future = 0
        # history: keep a message whose t is older than the latest's too (the consumer judges
        # t itself: one message dated far ahead must not shadow every later one)
        self._keep_older = keep_older
        self._clock = clock  # arrival times (a test's virtual clock; else CLOCK_MONOTONIC)
        self._history: collections.deque[tuple[dict[str, Any], float]] = collections.deque(
            maxlen=max(history, 1)
        )
        self._keep_history = history > 0
        self._lock = threading.Lock()
        self._new = threading.Condition(self._lock)
        self._latest: dict[str, Any] | None = None
        self._version = 0
        self.received = 0
        self.bad = 0
        self.gaps = 0
        self.stale = 0
        self._last_seq: int | None = None
        self._log_interval = log_interval
        self._last_log = -math.inf
        self._waiting = 0  # threads in wait(): put() notifies only when there are some
        self.received_at = -math.inf  # clock() of the last good message

    def put(self, payload: bytes, *, notify: bool = True) -> None:
        """Decode, validate and store ``payload`` (a Zenoh callback's); wake the waiters
        unless ``notify`` is False."""
        try:
            msg = decode(self.stream, payload)
        except DecodeError as exc:
            with self._lock:
                self.bad += 1
                now = time.monotonic()
                if now - self._last_log >= self._log_interval:
                    self._last_log = now
                    log.warning("dropped bad %s payload (%d so far): %s", self.stream, self.bad,
                                exc)
            return
        self.put_message(msg, notify=notify)

    def put_message(self, msg: dict[str, Any], *, notify: bool = True) -> None:
        """Store a message already validated by :func:`message` or :func:`decode` (the
        group's in-process delivery: no pack, no unpack); it is read-only from here on. With
        ``notify`` False the waiters are not woken: the caller runs the consumer's step
        itself, or calls :meth:`notify` if it could not."""
        with self._lock:  # the Condition's own lock (a Python-level __enter__ less)
            self.received += 1
            ahead = self._ahead(msg["t"]) if self._future < math.inf else 0.0
            if ahead > self._future and self._now is None \
                    and self._refused_in_row + 1 >= REANCHOR:
                # without the rig clock: a stream that is always "ahead" is the stream (its
                # first message came late and set the offset too low); take it from here
                self._offset = msg["t"] - self._clock()
                self._refused_in_row = 0
                ahead = 0.0
            if ahead > self._future:
                self._refused_in_row += 1
                self.future += 1
                now = time.monotonic()
                if now - self._last_log >= self._log_interval:
                    self._last_log = now
                    log.warning("refused a %s message dated %.3f s ahead (%d so far)",
                                self.stream, ahead, self.future)
                return
            self._refused_in_row = 0
            seq = msg["seq"]
            if self._last_seq is not None and seq > self._last_seq + 1:
                # a jump beyond any plausible loss (a sender restarted, or a forged seq)
                # counts as one gap
                self.gaps += 1 if seq - self._last_seq > MAX_GAP else seq - self._last_seq - 1
            if self._last_seq is None or seq > self._last_seq or seq == 0:
                self._last_seq = seq
            if self._latest is not None and msg["t"] < self._latest["t"]:
                self.stale += 1
                if self._keep_older and self._keep_history:
                    self._history.append((msg, self._clock()))
                return
            self._latest = msg
            self._version += 1
            self.received_at = self._clock()
            if self._keep_history:
                self._history.append((msg, self.received_at))
            if notify and self._waiting:
                self._new.notify_all()

    def _ahead(self, t: float) -> float:
        """How far ``t`` is ahead of the receiver's idea of the sender's present [s]; taking
        a message moves that idea forward (held lock)."""
        if self._now is not None:
            return t - self._now()
        offset = t - self._clock()
        if self._offset == -math.inf:
            self._offset = offset
        elif offset <= self._offset + self._future:
            self._offset = max(self._offset, offset)
        return offset - self._offset

    def notify(self) -> None:
        """Wake the waiters (after a ``notify=False`` store whose step was not taken)."""
        with self._lock:
            if self._waiting:
                self._new.notify_all()

    def latest(self) -> dict[str, Any] | None:
        with self._lock:
            return self._latest

    def drain(self) -> list[tuple[dict[str, Any], float]]:
        """Every good message since the last drain, with its arrival on ``clock``
        (only with ``history`` > 0; the oldest are dropped beyond that many)."""
        with self._lock:
            out = list(self._history)
            self._history.clear()
            return out

    def take(self, since: int) -> tuple[int, dict[str, Any] | None]:
        """(version, message) if a message newer than ``since`` is there, else (since, None)."""
        with self._lock:
            if self._version > since:
                return self._version, self._latest
            return since, None

    def wait(self, since: int, timeout: float) -> tuple[int, dict[str, Any] | None]:
        """Block until a message newer than version ``since`` arrives or ``timeout`` passes."""
        with self._new:
            if self._version <= since and timeout > 0:
                self._waiting += 1
                try:
                    self._new.wait(timeout)
                finally:
                    self._waiting -= 1
            if self._version > since:
                return self._version, self._latest
            return since, None

    def counters(self) -> dict[str, int]:
        with self._lock:
            return {"received": self.received, "bad": self.bad, "gaps": self.gaps,
                    "stale": self.stale, "future": self.future}


def documentation() -> str:
    """Markdown reference of every stream (docs/messages.md)."""
    out = [
        "# Messages",
        "",
        "Generated from `rthm.transport.messages` (`rthm messages docs`); a test keeps it in sync.",
        "",
        "Every stream is published on the key expression `rthm/<rig>/<stream>`, where `<rig>`",
        "names the rig (several rigs and tests can share one Zenoh network). A payload is a",
        "[msgpack](https://msgpack.org) map with string keys:",
        "",
        "| key | type | unit | meaning |",
        "|---|---|---|---|",
        f"| `v` | int | - | schema version, currently {VERSION} |",
        "| `seq` | int | - | per-publisher counter, +1 per message; a jump is a lost message |",
        "| `t` | float | s | sample time on the rig clock of the sensor sample the message "
        "derives from |",
        "",
        "plus the fields below. Every numeric field must be finite and inside its range; a",
        "receiver drops (and counts) any payload that is not a map, has a missing or mistyped",
        "field, a non-finite or out-of-range value, or another schema version, and keeps the",
        "last good value. Extra keys are ignored, so a newer publisher can add fields.",
        "",
        "Congestion control: streams marked *reliable* are published with",
        "`CongestionControl.BLOCK` (the control path must not silently lose samples;",
        "receivers still count `seq` gaps), the others with `DROP` (diagnostics that may be",
        "shed under load).",
        "All use `express=True` to skip batching, which would add latency.",
        "",
        "Liveliness: every service declares the token `rthm/<rig>/health/<service>`; its status",
        "(state, rates, counters, latency) answers a query on `rthm/<rig>/status/<service>` as a",
        "msgpack map, and the configuration it runs with (`service`: its name, `settings`: the",
        "`[service]` and `[zenoh]` tables, `config`: the resolved case configuration, the tables",
        "of docs/configuration.md) a query on `rthm/<rig>/config/<service>`.",
        "",
    ]
    for s in STREAMS.values():
        out.append(f"## `rthm/<rig>/{s.name}`")
        out.append("")
        out.append(f"{s.doc}. Published by `{s.publisher}`; "
                   f"{'reliable' if s.reliable else 'best effort'}.")
        out.append("")
        out.append("| field | type | unit | range | meaning |")
        out.append("|---|---|---|---|---|")
        for f in s.fields:
            if f.kind in (bool, str):
                rng = " / ".join(f.choices) if f.choices else ""
            else:
                rng = f"[{f.lo:g}, {f.hi:g}]"
            out.append(f"| `{f.name}` | {f.kind.__name__} | {f.unit} | {rng} | {f.doc} |")
        out.append("")
    return "\n".join(out)
