"""Raw log writer: Zenoh samples → MCAP segments (DESIGN §6).

One MCAP channel per key expression (``rthm/<rig>/<stream>``), registered on its first message,
schema-less, ``message_encoding = "msgpack"``. Each message keeps its payload bytes untouched:

    log_time     = receive time of the sample                           [ns]
    publish_time = round(t·10⁹), ``t`` the payload's rig-clock time      [ns]
    sequence     = payload ``seq`` mod 2³² (MCAP stores a u32)           [-]

A payload that is not a msgpack map or has no finite ``t`` ≥ 0 is stored as it came, with
``publish_time = log_time``, and counted as *undecodable*.

The Zenoh callback only calls :meth:`LogWriter.enqueue`: a bounded, non-blocking put that counts
what it drops. A writer thread drains the queue, writes one MCAP chunk per drain and flushes the
file after every drain (a killed process loses at most the drain in progress, and
``rthm log recover`` restores the rest), fsyncs about every ``fsync_interval`` seconds and rotates
segments ``<stem>_000.mcap``, ``<stem>_001.mcap``, … by size or by receive-time span.

Loss detection: for each key, a jump of ``seq`` from ``s₀`` to ``s₁ > s₀ + 1`` is a gap of
``s₁ − s₀ − 1`` missing messages. Gaps are counted and each one is written as a message on the
channel ``rthm/_log/gaps`` (msgpack map ``v, seq, t, key, expected, received, missing``; ``t``
is the ``t`` of the message that revealed the gap). ``seq ≤ s₀`` (a publisher restarted or a
duplicate) is counted as a *reset*, not a gap, and restarts the count from there.

Every segment holds a metadata record ``rthm`` (the ``metadata`` argument, see
:func:`run_metadata`: the resolved configuration as TOML and the software versions), one
``rthm_segment`` (index, stem, previous file) and, when the segment is finished, ``rthm_stats``
(the counters of :meth:`LogWriter.stats` as JSON).
"""

from __future__ import annotations

import json
import math
import os
import platform
import queue
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import IO, Any

import msgpack
from mcap.writer import CompressionType, Writer

GAPS_KEY = "rthm/_log/gaps"
"""Channel of the gap events written by the logger itself."""

MESSAGE_ENCODING = "msgpack"
_PROFILE = ""
_SEQ_MODULUS = 2**32
_U64_MAX = 2**64 - 1
_MESSAGE_OVERHEAD = 31  # bytes of an MCAP Message record besides its data
_COMPRESSION = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4,
                "zstd": CompressionType.ZSTD}


def _version(distribution: str) -> str:
    try:
        return importlib_metadata.version(distribution)
    except importlib_metadata.PackageNotFoundError:
        return "not installed"


def run_metadata(*, config_toml: str, extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """The ``rthm`` metadata record: resolved configuration (TOML) and software versions.

    ``extra`` adds or overrides entries (e.g. ``{"service": "logger", "rig": "lab1"}``).
    """
    data = {
        "config": config_toml,
        "rthm_version": _version("rthm"),
        "python_version": platform.python_version(),
        "zenoh_version": _version("eclipse-zenoh"),
        "mcap_version": _version("mcap"),
        "msgpack_version": _version("msgpack"),
        "host": platform.node(),
    }
    data.update(extra or {})
    return data


def split_key(key: str) -> tuple[str, str]:
    """``rthm/<rig>/<stream…>`` → ``(rig, stream)``; other keys → ``("", key)``."""
    parts = key.split("/")
    if len(parts) >= 3 and parts[0] == "rthm":
        return parts[1], "/".join(parts[2:])
    return "", key


def segment_path(stem: str | Path, index: int) -> Path:
    """File name of segment ``index``: ``<stem>_000.mcap``, ``<stem>_001.mcap``, …"""
    stem = Path(stem)
    return stem.with_name(f"{stem.name}_{index:03d}.mcap")


@dataclass(frozen=True)
class _Decoded:
    publish_time: int
    seq: int | None
    t: float | None
    ok: bool


def decode_header(payload: bytes, receive_time_ns: int) -> _Decoded:
    """``publish_time`` (ns), ``seq`` and ``t`` of a payload; ``ok`` is False if undecodable."""
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:  # any malformed payload is logged as it came, never raised
        return _Decoded(receive_time_ns, None, None, False)
    if not isinstance(obj, dict):
        return _Decoded(receive_time_ns, None, None, False)
    seq = obj.get("seq")
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
        seq = None
    t = obj.get("t")
    if isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t) and t >= 0:
        ns = round(t * 1e9)  # publish_time = t·10⁹ [ns]
        if ns <= _U64_MAX:
            return _Decoded(ns, seq, float(t), True)
    return _Decoded(receive_time_ns, seq, None, False)


class _Barrier:
    """Queue marker: set ``done`` once everything queued before it is flushed (and fsynced)."""

    def __init__(self, fsync: bool) -> None:
        self.done = threading.Event()
        self.fsync = fsync


class _Stop:
    """Queue marker: write what is queued before it, finish the segment, end the thread."""


class LogWriter:
    """Queue-fed MCAP writer with flush per drain, periodic fsync, gap counting and rotation.

    Parameters
    ----------
    stem
        Path prefix of the segments: ``<stem>_000.mcap``, ``<stem>_001.mcap``, … The parent
        directory is created; existing segments of the same stem are never overwritten
        (``FileExistsError``).
    metadata
        Run metadata written as the ``rthm`` metadata record of every segment (strings only;
        see :func:`run_metadata`).
    queue_size
        Bound of the queue [messages]; ``enqueue`` drops and counts beyond it.
    drain_interval
        Pause after each drain [s]: the drain (one MCAP chunk, one flush) collects what arrived
        meanwhile. Bounds the loss of a killed process to about this much data.
    fsync_interval
        Minimum time between fsyncs [s] (0: after every drain).
    segment_bytes
        Start a new segment before a file would exceed this size [bytes] (``None``: no limit).
    segment_seconds
        Start a new segment when a message's receive time is this far past the segment's first
        [s] (``None``: no limit).
    compression
        Chunk compression: ``"zstd"``, ``"lz4"`` or ``"none"``.

    The first segment is created by the constructor and the writer thread started; call
    :meth:`close` (or use ``with``) to finish the last segment.
    """

    def __init__(
        self,
        stem: str | Path,
        *,
        metadata: Mapping[str, str] | None = None,
        queue_size: int = 100_000,
        drain_interval: float = 0.05,
        fsync_interval: float = 1.0,
        segment_bytes: int | None = 256 * 2**20,
        segment_seconds: float | None = None,
        compression: str = "zstd",
    ) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1 (got {queue_size})")
        if not 0.0 <= drain_interval <= 10.0:
            raise ValueError(f"drain_interval must be in [0, 10] s (got {drain_interval})")
        if not 0.0 <= fsync_interval <= 3600.0:
            raise ValueError(f"fsync_interval must be in [0, 3600] s (got {fsync_interval})")
        if segment_bytes is not None and segment_bytes < 4096:
            raise ValueError(f"segment_bytes must be >= 4096 (got {segment_bytes})")
        if segment_seconds is not None and not segment_seconds > 0.0:
            raise ValueError(f"segment_seconds must be > 0 s (got {segment_seconds})")
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)} "
                             f"(got {compression!r})")
        meta = dict(metadata or {})
        for k, v in meta.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise ValueError(f"metadata must map str to str (got {k!r}: {type(v).__name__})")
        self._stem = Path(stem)
        existing = sorted(self._stem.parent.glob(f"{self._stem.name}_[0-9][0-9][0-9].mcap"))
        if existing:
            raise FileExistsError(f"log segments of {self._stem} exist already: {existing[0]}")
        self._stem.parent.mkdir(parents=True, exist_ok=True)
        self._metadata = meta
        self._drain_interval = drain_interval
        self._fsync_interval = fsync_interval
        self._segment_bytes = segment_bytes
        self._segment_ns = None if segment_seconds is None else round(segment_seconds * 1e9)
        self._compression = _COMPRESSION[compression]

        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self._lock = threading.Lock()  # guards the counters read by stats()
        self._closed = False
        self._dropped = 0
        self._undecodable = 0
        self._messages: dict[str, int] = {}
        self._gaps: dict[str, int] = {}
        self._gap_events: dict[str, int] = {}
        self._resets: dict[str, int] = {}
        self._payload_bytes = 0
        self._bytes_done = 0  # bytes of finished segments
        self._files: list[Path] = []
        self._error: BaseException | None = None

        # writer-thread state
        self._last_seq: dict[str, int] = {}
        self._gap_seq = 0
        self._file: IO[bytes] | None = None
        self._mcap: Writer | None = None
        self._channels: dict[str, int] = {}
        self._segment_first_ns: int | None = None
        self._pending = 0
        self._pending_tell = 0
        self._last_fsync = time.monotonic()
        self._dirty = False

        self._open_segment()
        self._thread = threading.Thread(target=self._run, name=f"rthm-log-{self._stem.name}",
                                        daemon=True)
        self._thread.start()

    # --- producer side -------------------------------------------------------------------

    def enqueue(self, key: str, payload: bytes | bytearray | memoryview,
                receive_time_ns: int) -> bool:
        """Queue one sample without blocking; False (and counted as dropped) if full or closed.

        Safe from any thread, e.g. a Zenoh callback; it never raises on a full queue.
        """
        if self._closed or self._error is not None:
            self._count_drop()
            return False
        try:
            self._queue.put_nowait((key, bytes(payload), int(receive_time_ns)))
        except queue.Full:
            self._count_drop()
            return False
        return True

    def _count_drop(self) -> None:
        with self._lock:
            self._dropped += 1

    def flush(self, *, fsync: bool = False, timeout: float | None = 10.0) -> bool:
        """Block until everything enqueued before this call is written and flushed (and fsynced
        if asked); False on timeout or if the writer has stopped. Not for callbacks."""
        if self._closed or not self._thread.is_alive():
            return False
        barrier = _Barrier(fsync)
        try:
            self._queue.put(barrier, timeout=timeout)
        except queue.Full:
            return False
        return barrier.done.wait(timeout) and self._error is None

    def close(self, timeout: float = 30.0) -> None:
        """Drain the queue, finish the segment (summary and footer), fsync, stop the thread.

        Idempotent. Re-raises an error met by the writer thread (e.g. a full disk).
        """
        if not self._closed:
            self._closed = True
            if self._thread.is_alive():
                self._queue.put(_Stop(), timeout=timeout)
                self._thread.join(timeout)
                if self._thread.is_alive():
                    raise TimeoutError(f"log writer of {self._stem} did not finish "
                                       f"within {timeout} s")
            while True:  # samples that raced with close(): count them as dropped
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if isinstance(item, tuple):
                    self._count_drop()
        if self._error is not None:
            raise self._error

    @property
    def error(self) -> BaseException | None:
        """What stopped the writer thread (a full disk, a write error), or None."""
        return self._error

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def files(self) -> list[Path]:
        """The segment files so far, in order."""
        with self._lock:
            return list(self._files)

    def stats(self) -> dict[str, Any]:
        """Counters: ``messages`` (samples received; the logger's own gap events are not
        counted), ``gaps`` (missing messages), ``gap_events`` and ``resets`` per key,
        ``dropped`` (queue full or closed), ``undecodable``, ``payload_bytes``, ``bytes`` (file
        bytes written), ``segments``, ``files``, ``queued`` and ``error``."""
        with self._lock:
            current = self._file.tell() if self._file is not None and not self._file.closed \
                else 0
            return {
                "messages": dict(self._messages),
                "gaps": dict(self._gaps),
                "gap_events": dict(self._gap_events),
                "resets": dict(self._resets),
                "dropped": self._dropped,
                "undecodable": self._undecodable,
                "payload_bytes": self._payload_bytes,
                "bytes": self._bytes_done + current,
                "segments": len(self._files),
                "files": [str(p) for p in self._files],
                "queued": self._queue.qsize(),
                "error": None if self._error is None else repr(self._error),
            }

    # --- writer thread ---------------------------------------------------------------------

    def _run(self) -> None:
        stop = False
        batch: list[Any] = []
        try:
            while not stop:
                try:
                    first = self._queue.get(timeout=max(self._fsync_interval, 0.05))
                except queue.Empty:
                    self._maybe_fsync(force=False)
                    continue
                batch = [first]
                for _ in range(self._queue.qsize()):
                    try:
                        batch.append(self._queue.get_nowait())
                    except queue.Empty:
                        break
                stop = self._drain(batch)
                if not stop and self._drain_interval > 0:
                    time.sleep(self._drain_interval)  # batch the next drain into one chunk
        except BaseException as exc:  # keep it for close(); the producer side keeps counting
            self._error = exc
            self._release_barriers(batch)
            with self._lock:
                if self._file is not None and not self._file.closed:
                    self._file.close()

    def _release_barriers(self, batch: list[Any]) -> None:
        items = list(batch)
        while True:
            try:
                items.append(self._queue.get_nowait())
            except queue.Empty:
                break
        for item in items:
            if isinstance(item, _Barrier):
                item.done.set()

    def _drain(self, batch: list[Any]) -> bool:
        barriers: list[_Barrier] = []
        stop = False
        for item in batch:
            if isinstance(item, _Barrier):
                barriers.append(item)
            elif isinstance(item, _Stop):
                stop = True
            else:
                self._write(*item)
        if stop:
            self._finish_segment()
        else:
            assert self._mcap is not None
            self._mcap.flush()  # one chunk per drain, pushed to the OS
            self._dirty = True
            self._maybe_fsync(force=any(b.fsync for b in barriers))
        for barrier in barriers:
            barrier.done.set()
        return stop

    def _maybe_fsync(self, *, force: bool) -> None:
        now = time.monotonic()
        if self._dirty and (force or now - self._last_fsync >= self._fsync_interval):
            assert self._file is not None
            os.fsync(self._file.fileno())
            self._last_fsync = now
            self._dirty = False

    def _write(self, key: str, payload: bytes, receive_time_ns: int) -> None:
        if self._rotation_due(receive_time_ns, len(payload)):
            self._finish_segment()
            self._open_segment()
        if self._segment_first_ns is None:
            self._segment_first_ns = receive_time_ns
        head = decode_header(payload, receive_time_ns)
        assert self._mcap is not None
        sequence = 0 if head.seq is None else head.seq % _SEQ_MODULUS
        self._mcap.add_message(self._channel(key), log_time=receive_time_ns, data=payload,
                               publish_time=head.publish_time, sequence=sequence)
        self._pending += len(payload) + _MESSAGE_OVERHEAD
        with self._lock:
            self._messages[key] = self._messages.get(key, 0) + 1
            self._payload_bytes += len(payload)
            if not head.ok:
                self._undecodable += 1
        if head.seq is not None and not key.startswith("rthm/_log/"):
            self._check_seq(key, head.seq, head, receive_time_ns)

    def _check_seq(self, key: str, seq: int, head: _Decoded, receive_time_ns: int) -> None:
        last = self._last_seq.get(key)
        self._last_seq[key] = seq
        if last is None or seq == last + 1:
            return
        if seq <= last:  # publisher restart or duplicate: count, restart from here
            with self._lock:
                self._resets[key] = self._resets.get(key, 0) + 1
            return
        missing = seq - last - 1  # gap: seq jumped from last to seq
        with self._lock:
            self._gaps[key] = self._gaps.get(key, 0) + missing
            self._gap_events[key] = self._gap_events.get(key, 0) + 1
        t = head.t if head.t is not None else receive_time_ns * 1e-9
        event = msgpack.packb({"v": 1, "seq": self._gap_seq, "t": t, "key": key,
                               "expected": last + 1, "received": seq, "missing": missing})
        assert self._mcap is not None
        self._mcap.add_message(self._channel(GAPS_KEY), log_time=receive_time_ns, data=event,
                               publish_time=head.publish_time,
                               sequence=self._gap_seq % _SEQ_MODULUS)
        self._gap_seq += 1
        self._pending += len(event) + _MESSAGE_OVERHEAD

    def _channel(self, key: str) -> int:
        channel_id = self._channels.get(key)
        if channel_id is None:
            assert self._mcap is not None
            rig, stream = split_key(key)
            channel_id = self._mcap.register_channel(
                topic=key, message_encoding=MESSAGE_ENCODING, schema_id=0,
                metadata={"rig": rig, "stream": stream})
            self._channels[key] = channel_id
        return channel_id

    def _rotation_due(self, receive_time_ns: int, size: int) -> bool:
        if self._segment_first_ns is None:  # never rotate an empty segment
            return False
        if self._segment_ns is not None and \
                receive_time_ns - self._segment_first_ns >= self._segment_ns:
            return True
        if self._segment_bytes is not None:
            assert self._file is not None
            tell = self._file.tell()
            if tell != self._pending_tell:  # a chunk reached the file: estimate afresh
                self._pending, self._pending_tell = 0, tell
            return tell + self._pending + size + _MESSAGE_OVERHEAD > self._segment_bytes
        return False

    def _open_segment(self) -> None:
        index = len(self._files)
        path = segment_path(self._stem, index)
        file = open(path, "xb")  # lives as long as the segment
        writer = Writer(file, compression=self._compression)
        writer.start(profile=_PROFILE, library=f"rthm/{_version('rthm')} logwriter")
        writer.add_metadata("rthm", self._metadata)
        writer.add_metadata("rthm_segment", {
            "index": str(index), "stem": self._stem.name,
            "previous": self._files[-1].name if self._files else ""})
        file.flush()
        with self._lock:
            self._files.append(path)
            self._file, self._mcap = file, writer
        self._channels = {}
        self._segment_first_ns = None
        self._pending, self._pending_tell = 0, file.tell()
        self._dirty = True

    def _finish_segment(self) -> None:
        assert self._mcap is not None and self._file is not None
        counters = self.stats()
        for name in ("files", "queued", "error"):
            counters.pop(name)
        self._mcap.add_metadata("rthm_stats", {"stats": json.dumps(counters)})
        self._mcap.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        with self._lock:
            self._bytes_done += self._file.tell()
            self._file.close()
        self._last_fsync = time.monotonic()
        self._dirty = False
