"""Tools for the raw MCAP logs of :mod:`rthm.logs.writer`: recover, read, export (DESIGN §6).

- :func:`recover` repairs a segment whose writer was killed (no summary or footer, maybe a torn
  last record): it keeps every complete record up to the first truncated or corrupt one and
  writes a valid MCAP. The ``mcap`` package has no recover of its own.
- :func:`read_log` reads one or several segments, in the order given, into per-key arrays.
- :func:`export` writes MATLAB ``.mat``, Parquet, CSV or JSON-encoded MCAP (for Foxglove and
  Lichtblick, which cannot decode msgpack).

Export layout, in the output directory ``DIR`` (default: the directory of the first file), with
``<stem>`` the first file's name without ``.mcap`` and without a segment suffix ``_000``:

====================  ==========================================================================
``mat``               ``DIR/<stem>.mat``: one struct per stream, e.g. ``state``, ``health_sensing``
``parquet``           ``DIR/<stem>_parquet/<stream>.parquet``: one table per stream
``csv``               ``DIR/<stem>_csv/<stream>.csv``: one file per stream, header line of names
``mcap-json``         ``DIR/<stem>.json.mcap``: every message as JSON, a JSON schema per channel
====================  ==========================================================================

Tables have the columns ``log_time`` [ns, receive time], ``publish_time`` [ns, payload ``t``],
``sequence`` (MCAP sequence = ``seq`` mod 2³²), then the payload fields in order of first
appearance (``v``, ``seq``, ``t``, …; a field missing from a message is NaN). Stream and field
names are made valid MATLAB identifiers: ``rthm/lab1/state`` → ``state``,
``rthm/lab1/health/sensing`` → ``health_sensing``, ``rthm/_log/gaps`` → ``log_gaps``; if two rigs
share a stream name the rig is kept (``lab1_state``). A payload field named like one of the three
time columns is renamed ``payload_<name>``. Where the log holds a rig's test start (the first
``start`` an orchestrating launcher put on ``rthm/<rig>/control``, of the run the logger wrote
into the log's metadata: :func:`test_start`), every table of that rig with a float payload
``t`` gets a last column ``t_test`` = ``t`` − that start [s], the time of the report and of
``timeseries.*`` (they differ when an operator started the test at the console), and the start
itself is ``test_start`` in ``mat`` (a struct by rig if the log has several) and
``rthm.test_start`` in Parquet's metadata. In
``mcap-json``, messages that are not a msgpack map are left out and non-finite floats become
``null``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import os
import re
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgpack
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from rthm.config import ConfigError
from rthm.logs.writer import GAPS_KEY, split_key

MAGIC = bytes((137, 77, 67, 65, 80, 48, 13, 10))
FORMATS = ("mat", "parquet", "csv", "mcap-json")
TIME_COLUMNS = ("log_time", "publish_time", "sequence")
_FOOTER_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, crc
_KNOWN_OPCODES = {int(op) for op in Opcode}
_MATLAB_NAME_MAX = 63

PathLike = str | os.PathLike[str]


# --- files -------------------------------------------------------------------------------


def _paths(path_or_paths: PathLike | Iterable[PathLike]) -> list[Path]:
    if isinstance(path_or_paths, str | os.PathLike):
        return [Path(path_or_paths)]
    paths = [Path(p) for p in path_or_paths]
    if not paths:
        raise ConfigError("no log file given")
    return paths


def check_file(path: Path, *, complete: bool) -> None:
    """One clear ConfigError line if ``path`` is missing, unreadable, not MCAP or unfinished."""
    if not path.exists():
        raise ConfigError(f"log file {path} not found")
    if not path.is_file():
        raise ConfigError(f"log file {path} is not a file")
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
            size = f.seek(0, os.SEEK_END)
            tail = b""
            if size >= 2 * len(MAGIC) + _FOOTER_SIZE:
                f.seek(size - len(MAGIC) - _FOOTER_SIZE)
                tail = f.read()
    except OSError as exc:
        raise ConfigError(f"cannot read log file {path}: {exc.strerror or exc}") from exc
    if head != MAGIC:
        raise ConfigError(f"log file {path} is not an MCAP file")
    if complete and not (tail[:1] == bytes([Opcode.FOOTER]) and tail[-len(MAGIC):] == MAGIC):
        raise ConfigError(f"log file {path} has no MCAP footer (logger killed?): "
                          f"run `rthm log recover {path}` first")


@contextlib.contextmanager
def _reading(path: Path) -> Iterator[IO[bytes]]:
    """Open a finished MCAP; turn read errors into one ConfigError line naming the file."""
    check_file(path, complete=True)
    with open(path, "rb") as f:
        try:
            yield f
        except (McapError, struct.error, EOFError, ValueError, KeyError, IndexError,
                zstandard.ZstdError, UnicodeDecodeError, OverflowError, MemoryError,
                RuntimeError) as exc:  # lz4 raises RuntimeError
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"log file {path} is corrupt ({type(exc).__name__}: {exc}); "
                              f"`rthm log recover {path}` keeps what is readable") from None


def _decode(data: bytes) -> Any:
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception:  # malformed payloads are counted, not raised
        return None


# --- recover -----------------------------------------------------------------------------


@dataclass(frozen=True)
class RecoverReport:
    """What :func:`recover` kept.

    ``valid_bytes`` of ``total_bytes`` were read as complete records; ``complete`` is True if
    the source had its data-end or footer record (nothing was lost); ``stopped`` says where and
    why reading stopped. ``orphans`` are messages whose channel record was never seen.
    """

    source: Path
    out: Path
    messages: int
    channels: int
    schemas: int
    metadata: int
    attachments: int
    chunks: int
    orphans: int
    valid_bytes: int
    total_bytes: int
    complete: bool
    stopped: str


def default_recover_path(path: PathLike) -> Path:
    """``run_000.mcap`` → ``run_000.recovered.mcap``."""
    path = Path(path)
    name = path.name[:-5] if path.name.endswith(".mcap") else path.name
    return path.with_name(f"{name}.recovered.mcap")


def _parse_record(opcode: int, body: bytes) -> list[McapRecord]:
    """Records of one top-level record body (a chunk gives its inner records, CRC checked)."""
    stream = ReadDataStream(io.BytesIO(body))
    record: McapRecord
    if opcode == Opcode.CHUNK:
        chunk = Chunk.read(stream)
        return list(breakup_chunk(chunk, validate_crc=True))
    if opcode == Opcode.MESSAGE:
        record = Message.read(stream, len(body))
    elif opcode == Opcode.CHANNEL:
        record = Channel.read(stream)
    elif opcode == Opcode.SCHEMA:
        record = Schema.read(stream)
    elif opcode == Opcode.METADATA:
        record = Metadata.read(stream)
    elif opcode == Opcode.ATTACHMENT:
        record = Attachment.read(stream)
    elif opcode == Opcode.HEADER:
        record = Header.read(stream)
    else:
        return []  # indexes, statistics, data end, footer, private records: nothing to keep
    return [record]


class _Copier:
    """Re-writes schemas, channels, messages, metadata and attachments into a new MCAP."""

    def __init__(self, writer: Writer) -> None:
        self.writer = writer
        self.schemas: dict[int, int] = {}
        self.channels: dict[int, int] = {}
        self.messages = self.metadata = self.attachments = self.orphans = 0

    def add(self, record: McapRecord) -> None:
        w = self.writer
        if isinstance(record, Schema):
            if record.id not in self.schemas:
                self.schemas[record.id] = w.register_schema(record.name, record.encoding,
                                                            record.data)
        elif isinstance(record, Channel):
            if record.id not in self.channels:
                schema_id = 0 if record.schema_id == 0 else self.schemas.get(record.schema_id)
                if schema_id is None:
                    raise McapError(f"channel {record.topic} refers to an unknown schema")
                self.channels[record.id] = w.register_channel(
                    topic=record.topic, message_encoding=record.message_encoding,
                    schema_id=schema_id, metadata=dict(record.metadata))
        elif isinstance(record, Message):
            channel_id = self.channels.get(record.channel_id)
            if channel_id is None:
                self.orphans += 1
                return
            w.add_message(channel_id, log_time=record.log_time, data=record.data,
                          publish_time=record.publish_time, sequence=record.sequence)
            self.messages += 1
        elif isinstance(record, Metadata):
            w.add_metadata(record.name, dict(record.metadata))
            self.metadata += 1
        elif isinstance(record, Attachment):
            w.add_attachment(create_time=record.create_time, log_time=record.log_time,
                             name=record.name, media_type=record.media_type, data=record.data)
            self.attachments += 1


def recover(path: PathLike, out: PathLike | None = None) -> RecoverReport:
    """Repair an MCAP whose writer was killed: keep every complete record, write a valid file.

    Reads the records in order (opcode u8, length u64, body), stops at the first record that is
    truncated, has an unknown opcode or does not parse (a chunk must match its CRC), and writes
    the schemas, channels, messages (payload bytes, log/publish times and sequence untouched),
    metadata and attachments read so far to ``out`` (default ``<name>.recovered.mcap``), with
    a summary and footer. A finished file is copied whole.
    """
    src = Path(path)
    dst = Path(out) if out is not None else default_recover_path(src)
    check_file(src, complete=False)
    if dst.resolve() == src.resolve():
        raise ConfigError(f"recover would overwrite its source {src}: choose another --out")
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    total = src.stat().st_size
    offset = valid = len(MAGIC)
    complete = False
    chunks = 0
    stopped = "end of file"
    with open(src, "rb") as f, open(tmp, "wb") as g:
        f.read(len(MAGIC))
        writer = Writer(g, compression=CompressionType.ZSTD)
        copier = _Copier(writer)
        started = False
        while True:
            head = f.read(9)
            if not head:
                break
            if len(head) < 9:
                stopped = f"truncated record header at byte {offset}"
                break
            opcode, length = struct.unpack("<BQ", head)
            name = Opcode(opcode).name if opcode in _KNOWN_OPCODES else f"0x{opcode:02x}"
            if opcode not in _KNOWN_OPCODES and opcode < 0x80:  # 0x80-0xff: private records
                stopped = f"invalid opcode {name} at byte {offset}"
                break
            if length > total - offset - 9:
                stopped = f"truncated {name} record at byte {offset}"
                break
            body = f.read(length)
            try:
                records = _parse_record(opcode, body)
            except Exception as exc:  # any parse failure marks the end of the usable data
                stopped = f"corrupt {name} record at byte {offset}: {exc}"
                break
            if not started:
                header = records[0] if records and isinstance(records[0], Header) else None
                library = header.library if header else "unknown"
                writer.start(profile=header.profile if header else "",
                             library=f"{library}; recovered by rthm")
                started = True
            try:
                for record in records:
                    copier.add(record)
            except McapError as exc:
                stopped = f"corrupt {name} record at byte {offset}: {exc}"
                break
            chunks += opcode == Opcode.CHUNK
            offset += 9 + length
            valid = offset
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                complete = True
                stopped = f"{name.lower().replace('_', ' ')} record at byte {offset - 9 - length}"
                break
        if not started:
            writer.start(profile="", library="recovered by rthm")
        writer.add_metadata("rthm_recover", {
            "source": src.name, "complete": str(complete).lower(), "valid_bytes": str(valid),
            "total_bytes": str(total), "stopped": stopped})
        writer.finish()
        g.flush()
        os.fsync(g.fileno())
    os.replace(tmp, dst)
    return RecoverReport(
        source=src, out=dst, messages=copier.messages, channels=len(copier.channels),
        schemas=len(copier.schemas), metadata=copier.metadata, attachments=copier.attachments,
        chunks=chunks, orphans=copier.orphans, valid_bytes=valid, total_bytes=total,
        complete=complete, stopped=stopped)


# --- read --------------------------------------------------------------------------------


@dataclass(frozen=True)
class StreamData:
    """All messages of one key expression, in file order.

    ``log_time`` and ``publish_time`` [ns] and ``sequence`` are int64 arrays; ``fields`` maps
    each payload field to a numpy array (bool, int64 or float64; NaN where a message lacks the
    field) or, for fields that are not numeric (strings, arrays, maps), a list (None where
    absent). ``undecodable`` counts messages that are not a msgpack map.
    """

    key: str
    log_time: np.ndarray
    publish_time: np.ndarray
    sequence: np.ndarray
    fields: dict[str, np.ndarray | list[Any]] = field(default_factory=dict)
    undecodable: int = 0

    def __len__(self) -> int:
        return len(self.log_time)


_MISSING = object()


def _column(values: list[Any]) -> np.ndarray | list[Any]:
    present = [v for v in values if v is not _MISSING]
    full = len(present) == len(values)
    if full and all(isinstance(v, bool) for v in present):
        return np.array(values, dtype=bool)
    if all(isinstance(v, int | float) for v in present):
        if full and all(isinstance(v, int) for v in present):
            with contextlib.suppress(OverflowError):
                return np.array(values, dtype=np.int64)
        return np.array([math.nan if v is _MISSING else float(v) for v in values])
    return [None if v is _MISSING else v for v in values]


class _Accumulator:
    def __init__(self) -> None:
        self.log_time: list[int] = []
        self.publish_time: list[int] = []
        self.sequence: list[int] = []
        self.payloads: list[dict[str, Any] | None] = []
        self.bad_headers = 0  # messages whose times no int64 holds: damaged, left out

    def add(self, message: Message) -> None:
        if not all(0 <= v < 2**63 for v in (message.log_time, message.publish_time,
                                            message.sequence)):
            self.bad_headers += 1
            return
        self.log_time.append(message.log_time)
        self.publish_time.append(message.publish_time)
        self.sequence.append(message.sequence)
        obj = _decode(message.data)
        self.payloads.append({str(k): v for k, v in obj.items()} if isinstance(obj, dict)
                             else None)

    def result(self, key: str) -> StreamData:
        names: dict[str, None] = {}
        for p in self.payloads:
            if p is not None:
                names.update(dict.fromkeys(p))
        fields = {name: _column([_MISSING if p is None else p.get(name, _MISSING)
                                 for p in self.payloads]) for name in names}
        return StreamData(
            key=key,
            log_time=np.array(self.log_time, dtype=np.int64),
            publish_time=np.array(self.publish_time, dtype=np.int64),
            sequence=np.array(self.sequence, dtype=np.int64),
            fields=fields,
            undecodable=sum(p is None for p in self.payloads) + self.bad_headers,
        )


def read_log(path_or_paths: PathLike | Iterable[PathLike]) -> dict[str, StreamData]:
    """Read one or several finished segments (in the order given) with mcap's reader.

    Returns ``{key expression: StreamData}``, keys in order of first appearance; messages keep
    the order of the files (the order the logger received them).
    """
    acc: dict[str, _Accumulator] = {}
    for path in _paths(path_or_paths):
        with _reading(path) as f:
            for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
                acc.setdefault(channel.topic, _Accumulator()).add(message)
    return {key: a.result(key) for key, a in acc.items()}


def read_valid(path_or_paths: PathLike | Iterable[PathLike]
               ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, int]]:
    """Every message of the segments (in the order given) that passes its stream's schema, as
    columns per stream name: floats, and the text fields as arrays of strings.

    The logger stores payloads untouched, malformed ones included: they are counted per
    stream (the second map) and left out here, exactly as the services drop them. Keys of
    another shape (status, tokens) are skipped. A segment the logger could not finish
    (killed, a full disk) is read up to its last complete record, recovered into a temporary
    file first as ``rthm log recover`` does; a corrupt one is one ConfigError line.
    """
    import tempfile

    from rthm.transport import messages

    rows: dict[str, list[dict[str, Any]]] = {}
    bad: dict[str, int] = {}
    for original in _paths(path_or_paths):
        with tempfile.TemporaryDirectory(prefix="rthm-recover-") as scratch:
            path = original
            try:
                check_file(original, complete=True)
            except ConfigError:
                path = recover(original, Path(scratch) / original.name).out
            with _reading(path) as f:
                for _, channel, message in make_reader(f).iter_messages():
                    try:
                        stream = messages.stream_of(channel.topic)
                    except messages.DecodeError:
                        continue
                    if stream not in messages.STREAMS or channel.topic.count("/") != 2:
                        continue
                    try:
                        rows.setdefault(stream, []).append(messages.decode(stream, message.data))
                    except messages.DecodeError:
                        bad[stream] = bad.get(stream, 0) + 1
    columns: dict[str, dict[str, np.ndarray]] = {}
    for stream, msgs in rows.items():
        fields = messages.STREAMS[stream].fields
        names = ["t", *(f.name for f in fields if f.kind is not str)]
        columns[stream] = {n: np.array([float(m[n]) for m in msgs]) for n in names}
        for f in fields:
            if f.kind is str:
                columns[stream][f.name] = np.array([m[f.name] for m in msgs])
    return columns, bad


def read_metadata(path_or_paths: PathLike | Iterable[PathLike]) -> list[tuple[str, dict[str, str]]]:
    """``(name, entries)`` of every metadata record of the finished segments, in file order."""
    out: list[tuple[str, dict[str, str]]] = []
    for path in _paths(path_or_paths):
        with _reading(path) as f:
            out.extend((m.name, dict(m.metadata)) for m in make_reader(f).iter_metadata())
    return out


# --- names -------------------------------------------------------------------------------


def matlab_name(text: str) -> str:
    """A valid MATLAB identifier: ``health/sensing`` → ``health_sensing``."""
    name = re.sub(r"[^0-9A-Za-z_]", "_", text).strip("_")
    if not name or not name[0].isalpha():
        name = "s_" + name
    return name[:_MATLAB_NAME_MAX]


def stream_names(keys: Iterable[str]) -> dict[str, str]:
    """Export name of each key: the stream part, with the rig kept where two rigs collide."""
    keys = list(keys)

    def base(key: str) -> str:
        if key == GAPS_KEY:
            return "log_gaps"
        return matlab_name(split_key(key)[1])

    counts: dict[str, int] = {}
    for key in keys:
        counts[base(key)] = counts.get(base(key), 0) + 1
    names: dict[str, str] = {}
    used: set[str] = set()
    for key in keys:
        name = base(key)
        if counts[name] > 1:
            rig, stream = split_key(key)
            name = matlab_name(f"{rig}_{stream}" if rig else stream)
        unique, n = name, 2
        while unique in used:
            unique = f"{name[:_MATLAB_NAME_MAX - 4]}_{n}"
            n += 1
        used.add(unique)
        names[key] = unique
    return names


def first_start(t: Sequence[Any] | np.ndarray, command: Sequence[Any], source: Sequence[Any],
                runs: Sequence[Any] | None, run: str = "") -> float | None:
    """The earliest ``t`` of a ``start`` that an orchestrating launcher (source
    ``orchestrator@…``) put on ``control``, of run ``run`` when given (the logger keeps the
    starts of another run, which the services refused, too); None if there is none. The one
    rule of the test's start, for the launcher's report (:func:`rthm.launcher.collect.
    test_start`), the exports and the replay."""
    best = math.inf
    for i, (c, src) in enumerate(zip(command, source, strict=True)):
        if c != "start" or not (isinstance(src, str) and src.startswith("orchestrator@")):
            continue
        if run and (runs is None or runs[i] != run):
            continue
        try:
            ti = float(t[i])
        except (TypeError, ValueError):
            continue
        if math.isfinite(ti) and ti < best:
            best = ti
    return best if math.isfinite(best) else None


def test_start(streams: dict[str, StreamData], run: str = "") -> dict[str, float]:
    """Each rig's test start in the log [s, rig time]: :func:`first_start` on
    ``rthm/<rig>/control``. An operator at the console starts the test when ready, so test
    time 0 is there, not at the rig clock's 0 (the report's and ``timeseries.*``'s time)."""
    starts: dict[str, float] = {}
    for key, stream in streams.items():
        parts = key.split("/")
        if len(parts) != 3 or parts[0] != "rthm" or parts[2] != "control":
            continue
        t, command, source, runs = (stream.fields.get(n) for n in ("t", "command", "source",
                                                                     "run"))
        if t is None or not isinstance(command, list) or not isinstance(source, list):
            continue
        start = first_start(t, command, source, runs if isinstance(runs, list) else None, run)
        if start is not None:
            starts[parts[1]] = start
    return starts


def log_run(paths: Sequence[Path]) -> str:
    """The run id the logger wrote into the log's metadata ('' for a log from before it did)."""
    for name, entries in read_metadata(paths):
        if name == "rthm" and entries.get("run"):
            return entries["run"]
    return ""


def _start_of(key: str, starts: dict[str, float]) -> float | None:
    parts = key.split("/")
    return starts.get(parts[1]) if len(parts) >= 3 and parts[0] == "rthm" else None


def table(stream: StreamData, t0: float | None = None) -> dict[str, np.ndarray | list[Any]]:
    """Columns of a stream for export: the three time columns, then the payload fields; with
    the test's start ``t0`` [s rig time], a last column ``t_test`` = payload ``t`` − t0."""
    cols: dict[str, np.ndarray | list[Any]] = {
        "log_time": stream.log_time, "publish_time": stream.publish_time,
        "sequence": stream.sequence}

    def put(col: str, values: np.ndarray | list[Any]) -> None:
        unique, n = col, 2
        while unique in cols:
            unique = f"{col}_{n}"
            n += 1
        cols[unique] = values

    for name, values in stream.fields.items():
        col = matlab_name(name)
        put(f"payload_{col}" if col in TIME_COLUMNS else col, values)
    t = stream.fields.get("t")
    if t0 is not None and isinstance(t, np.ndarray) and t.dtype.kind == "f":
        put("t_test", t - t0)
    return cols


# --- export ------------------------------------------------------------------------------


def _stem(path: Path) -> str:
    name = path.name[:-5] if path.name.endswith(".mcap") else path.stem
    return re.sub(r"_\d{3}$", "", name) or name


def _text(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, str):
        return value
    return json.dumps(_jsonable(value))


def _jsonable(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value).hex()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, bool | int | str) or value is None:
        return value
    return str(value)


def _export_mat(streams: dict[str, StreamData], path: Path,
                starts: dict[str, float]) -> list[Path]:
    from scipy import io as sio

    names = stream_names(streams)
    mat: dict[str, Any] = {}
    if len(starts) == 1:
        mat["test_start"] = next(iter(starts.values()))
    elif starts:  # one per rig
        mat["test_start"] = {matlab_name(rig): t0 for rig, t0 in starts.items()}
    for key, stream in streams.items():
        struct_: dict[str, Any] = {"key": key}
        for col, values in table(stream, _start_of(key, starts)).items():
            if isinstance(values, list):
                cell = np.empty(len(values), dtype=object)
                cell[:] = [_text(v) for v in values]
                struct_[col] = cell
            else:
                struct_[col] = values
        mat[names[key]] = struct_
    sio.savemat(path, mat, do_compression=True, long_field_names=True, oned_as="column")
    return [path]


def _export_parquet(streams: dict[str, StreamData], folder: Path,
                    starts: dict[str, float]) -> list[Path]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for key, name in stream_names(streams).items():
        arrays = {}
        t0 = _start_of(key, starts)
        for col, values in table(streams[key], t0).items():
            try:
                arrays[col] = pa.array(values)
            except (pa.ArrowInvalid, pa.ArrowTypeError):
                arrays[col] = pa.array([None if v is None else _text(v) for v in values],
                                       type=pa.string())
        meta = {"rthm.key": key, "rthm.stream": name}
        if t0 is not None:
            meta["rthm.test_start"] = repr(t0)
        tab = pa.table(arrays).replace_schema_metadata(meta)
        path = folder / f"{name}.parquet"
        pq.write_table(tab, path)
        written.append(path)
    return written


def _csv_cell(value: Any) -> str:
    if isinstance(value, bool | np.bool_):
        return "1" if value else "0"
    if isinstance(value, float | np.floating):
        return repr(float(value))
    if isinstance(value, int | np.integer):
        return str(int(value))
    return _text(value)


def _export_csv(streams: dict[str, StreamData], folder: Path,
                starts: dict[str, float]) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for key, name in stream_names(streams).items():
        cols = table(streams[key], _start_of(key, starts))
        path = folder / f"{name}.csv"
        with open(path, "w", newline="") as f:
            out = csv.writer(f, lineterminator="\n")
            out.writerow(cols)
            for row in zip(*cols.values(), strict=True):
                out.writerow([_csv_cell(v) for v in row])
        written.append(path)
    return written


def _json_type(value: Any) -> dict[str, str]:
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int | float):
        return {"type": "number"}
    if isinstance(value, str | bytes):
        return {"type": "string"}
    if isinstance(value, list | tuple):
        return {"type": "array"}
    if isinstance(value, dict):
        return {"type": "object"}
    return {}


def _export_mcap_json(paths: Sequence[Path], path: Path) -> list[Path]:
    tmp = path.with_name(path.name + ".tmp")
    channels: dict[str, int] = {}
    with open(tmp, "wb") as g:
        writer = Writer(g, compression=CompressionType.ZSTD)
        writer.start(profile="", library="rthm export mcap-json")
        for src in paths:
            with _reading(src) as f:
                reader = make_reader(f)
                for meta in reader.iter_metadata():
                    writer.add_metadata(meta.name, dict(meta.metadata))
                for _, channel, message in reader.iter_messages(log_time_order=False):
                    obj = _decode(message.data)
                    if not isinstance(obj, dict):
                        continue
                    obj = _jsonable(obj)
                    channel_id = channels.get(channel.topic)
                    if channel_id is None:
                        name = stream_names([channel.topic])[channel.topic]
                        schema = {"title": name, "type": "object",
                                  "properties": {k: _json_type(v) for k, v in obj.items()}}
                        schema_id = writer.register_schema(
                            name=name, encoding="jsonschema", data=json.dumps(schema).encode())
                        channel_id = writer.register_channel(
                            topic=channel.topic, message_encoding="json", schema_id=schema_id,
                            metadata=dict(channel.metadata))
                        channels[channel.topic] = channel_id
                    writer.add_message(channel_id, log_time=message.log_time,
                                       data=json.dumps(obj, allow_nan=False).encode(),
                                       publish_time=message.publish_time,
                                       sequence=message.sequence)
        writer.finish()
    os.replace(tmp, path)
    return [path]


def export(paths: PathLike | Iterable[PathLike], fmt: str, out: PathLike | None = None
           ) -> list[Path]:
    """Export finished segments (in the order given) to ``fmt`` in directory ``out``.

    See the module docstring for the layout of each format. Returns the files written.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"export format must be one of {', '.join(FORMATS)} (got {fmt!r})")
    files = _paths(paths)
    for p in files:
        check_file(p, complete=True)
    folder = Path(out) if out is not None else files[0].parent
    folder.mkdir(parents=True, exist_ok=True)
    stem = _stem(files[0])
    if fmt == "mcap-json":
        return _export_mcap_json(files, folder / f"{stem}.json.mcap")
    streams = read_log(files)
    starts = test_start(streams, log_run(files))
    if fmt == "mat":
        return _export_mat(streams, folder / f"{stem}.mat", starts)
    if fmt == "parquet":
        return _export_parquet(streams, folder / f"{stem}_parquet", starts)
    return _export_csv(streams, folder / f"{stem}_csv", starts)


# --- command line ------------------------------------------------------------------------


def cmd_log_recover(args: argparse.Namespace) -> int:
    report = recover(args.file, args.out)
    state = "complete" if report.complete else f"stopped at {report.stopped}"
    print(f"{report.source}: {report.messages} messages on {report.channels} channels, "
          f"{report.metadata} metadata records, {report.valid_bytes} of {report.total_bytes} "
          f"bytes kept ({state}) -> {report.out}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    written = export(args.files, args.to, args.out)
    for path in written:
        print(f"wrote {path}")
    return 0


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``log recover FILE [--out]`` and ``export FILE… --to FMT [--out DIR]``."""
    sp = subparsers.add_parser("log", help="raw MCAP logs")
    log_sub = sp.add_subparsers(dest="log_command", required=True)
    rp = log_sub.add_parser("recover", help="repair a log whose writer was killed")
    rp.add_argument("file", metavar="FILE", help="MCAP segment without footer")
    rp.add_argument("--out", help="repaired file (default FILE.recovered.mcap)")
    rp.set_defaults(func=cmd_log_recover)

    ep = subparsers.add_parser("export", help="convert MCAP log segments to mat, parquet, csv "
                               "or JSON-encoded MCAP")
    ep.add_argument("files", nargs="+", metavar="FILE", help="segments, in order")
    ep.add_argument("--to", required=True, choices=FORMATS, help="output format")
    ep.add_argument("--out", metavar="DIR", help="output directory (default: beside FILE)")
    ep.set_defaults(func=cmd_export)
