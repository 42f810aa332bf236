"""Raw MCAP logging: writer, gaps, rotation, recovery after a kill, exports (DESIGN §6).

Every file is checked with mcap's own reader (``make_reader``), not only with rthm's.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from scipy import io as sio

from rthm.config import ConfigError
from rthm.logs.tools import add_parser, export, read_log, read_metadata, recover, stream_names
from rthm.logs.writer import GAPS_KEY, LogWriter, run_metadata, segment_path

T0_NS = 1_700_000_000_000_000_000  # receive times: a made-up wall clock [ns]
STATE = "rthm/lab1/state"
FORCE = "rthm/lab1/force_ref"
HEALTH = "rthm/lab1/health/sensing"
CONFIG_TOML = '[run]\nmode = "hybrid"\nduration = 20.0\n'


def pack(**fields: Any) -> bytes:
    return msgpack.packb({"v": 1, **fields})


def sample_log() -> list[tuple[str, bytes, int]]:
    """Three streams; ``state`` misses seq 10-14 and 20 (6 messages in 2 gaps)."""
    msgs: list[tuple[str, bytes, int]] = []
    state_seqs = [*range(10), *range(15, 20), 21]
    for i, seq in enumerate(state_seqs):
        t = 0.02 * seq
        msgs.append((STATE, pack(seq=seq, t=t, x_P=math.sin(t), v_P=-1.5 * seq,
                                 overruns=seq // 3, valid=seq % 2 == 0), T0_NS + 1000 * i))
    for seq in range(12):
        msgs.append((FORCE, pack(seq=seq, t=0.02 * seq, F_ref=2.0 + 0.1 * seq),
                     T0_NS + 500 + 1000 * seq))
    for seq in range(4):
        msgs.append((HEALTH, pack(seq=seq, t=1.0 * seq, status=["ok", "slow"][seq % 2],
                                  cpu=0.25 * seq), T0_NS + 700 + 1000 * seq))
    return msgs


def write(stem: Path, msgs: list[tuple[str, bytes, int]], **kwargs: Any) -> LogWriter:
    kwargs.setdefault("drain_interval", 0.0)
    with LogWriter(stem, metadata=run_metadata(config_toml=CONFIG_TOML), **kwargs) as writer:
        for key, payload, recv in msgs:
            assert writer.enqueue(key, payload, recv)
    return writer


def mcap_messages(path: Path) -> list[tuple[str, bytes, int, int, int]]:
    with open(path, "rb") as f:
        return [(c.topic, m.data, m.log_time, m.publish_time, m.sequence)
                for _, c, m in make_reader(f).iter_messages(log_time_order=False)]


def expected_record(key: str, payload: bytes, recv: int) -> tuple[str, bytes, int, int, int]:
    obj = msgpack.unpackb(payload)
    return key, payload, recv, round(obj["t"] * 1e9), obj["seq"]


def test_messages_round_trip_through_mcaps_reader(tmp_path: Path) -> None:
    msgs = sample_log()
    bad = [(FORCE, b"\xc1\x00", T0_NS + 10**6),
           (FORCE, pack(seq=12, t=math.nan), T0_NS + 2 * 10**6)]
    writer = write(tmp_path / "run", msgs + bad)
    assert writer.files == [tmp_path / "run_000.mcap"]
    got = [m for m in mcap_messages(writer.files[0]) if m[0] != GAPS_KEY]
    want = [expected_record(*m) for m in msgs]
    # undecodable payloads are stored untouched with publish_time = receive time
    want += [(FORCE, b"\xc1\x00", T0_NS + 10**6, T0_NS + 10**6, 0),
             (FORCE, bad[1][1], T0_NS + 2 * 10**6, T0_NS + 2 * 10**6, 12)]
    assert sorted(got) == sorted(want)
    for key in (STATE, FORCE, HEALTH):  # per stream, file order is arrival order
        assert [m for m in got if m[0] == key] == [m for m in want if m[0] == key]

    with open(writer.files[0], "rb") as f:
        reader = make_reader(f)
        channels = reader.get_summary().channels.values()  # type: ignore[union-attr]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert {c.message_encoding for c in channels} == {"msgpack"}
    assert meta["rthm"]["config"] == CONFIG_TOML
    for name in ("rthm_version", "python_version", "zenoh_version", "mcap_version"):
        assert meta["rthm"][name]
    assert meta["rthm_segment"]["index"] == "0"
    assert json.loads(meta["rthm_stats"]["stats"])["undecodable"] == 2

    stats = writer.stats()
    assert stats["messages"] == {STATE: 16, FORCE: 14, HEALTH: 4}  # received samples
    assert stats["undecodable"] == 2 and stats["dropped"] == 0 and stats["segments"] == 1
    assert stats["bytes"] == writer.files[0].stat().st_size


def test_seq_gaps_are_counted_exactly_and_recorded(tmp_path: Path) -> None:
    msgs = sample_log()
    msgs.append((FORCE, pack(seq=3, t=9.0, F_ref=0.0), T0_NS + 10**7))  # publisher restart
    writer = write(tmp_path / "run", msgs)
    stats = writer.stats()
    assert stats["gaps"] == {STATE: 6}
    assert stats["gap_events"] == {STATE: 2}
    assert stats["resets"] == {FORCE: 1}
    gaps = read_log(writer.files)[GAPS_KEY]
    assert gaps.fields["key"] == [STATE, STATE]
    np.testing.assert_array_equal(gaps.fields["expected"], [10, 20])
    np.testing.assert_array_equal(gaps.fields["received"], [15, 21])
    np.testing.assert_array_equal(gaps.fields["missing"], [5, 1])
    np.testing.assert_array_equal(gaps.fields["t"], [0.02 * 15, 0.02 * 21])
    np.testing.assert_array_equal(gaps.sequence, [0, 1])


@pytest.mark.parametrize("limit", [{"segment_seconds": 0.1}, {"segment_bytes": 8192}])
def test_rotation_gives_valid_segments_read_back_in_order(tmp_path: Path,
                                                          limit: dict[str, Any]) -> None:
    rng = np.random.default_rng(3)
    msgs = [(key, pack(seq=i, t=0.001 * i, noise=rng.standard_normal(20).tolist()),
             T0_NS + 10**6 * i) for i in range(1000) for key in (STATE, FORCE)]
    writer = write(tmp_path / "rot", msgs, compression="none", **limit)
    files = writer.files
    assert len(files) >= 5
    assert files == [segment_path(tmp_path / "rot", i) for i in range(len(files))]
    assert sorted(tmp_path.glob("rot_*.mcap")) == files
    total = 0
    for i, path in enumerate(files):
        got = mcap_messages(path)  # each segment is a finished MCAP
        total += len(got)
        with open(path, "rb") as f:
            meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
        assert meta["rthm"]["config"] == CONFIG_TOML
        assert meta["rthm_segment"]["index"] == str(i)
        if "segment_seconds" in limit:
            span = got[-1][2] - got[0][2]
            assert span < 0.1e9
    assert total == len(msgs)
    streams = read_log(files)
    for key in (STATE, FORCE):
        np.testing.assert_array_equal(streams[key].fields["seq"], np.arange(1000))
        np.testing.assert_array_equal(streams[key].log_time, T0_NS + 10**6 * np.arange(1000))
        np.testing.assert_array_equal(streams[key].publish_time, 10**6 * np.arange(1000))
    assert writer.stats()["gaps"] == {}


KILL_SCRIPT = """
import os, signal, sys
import msgpack
from rthm.logs.writer import LogWriter
stem, n, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]
w = LogWriter(stem, metadata={"config": "x = 1"}, drain_interval=0.0, fsync_interval=0.0)
def send(i):
    w.enqueue("rthm/k/state", msgpack.packb({"v": 1, "seq": i, "t": 0.01 * i, "x": i / 7}),
              10**18 + 10**6 * i)
for i in range(n):
    send(i)
    if i % 100 == 99:
        assert w.flush()
assert w.flush()
for i in range(n, n + 300):  # in flight when the process dies
    send(i)
if mode == "exit":
    os._exit(3)
os.kill(os.getpid(), signal.SIGKILL)
"""


def kill_payload(i: int) -> bytes:
    return msgpack.packb({"v": 1, "seq": i, "t": 0.01 * i, "x": i / 7})


@pytest.mark.parametrize("mode", ["exit", "sigkill"])
def test_recover_keeps_everything_flushed_before_a_kill(tmp_path: Path, mode: str) -> None:
    n = 450
    proc = subprocess.run([sys.executable, "-c", KILL_SCRIPT, str(tmp_path / "k"), str(n), mode],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == (3 if mode == "exit" else -9), proc.stderr
    killed = tmp_path / "k_000.mcap"
    with pytest.raises(ConfigError, match="recover"):
        read_log(killed)
    report = recover(killed)
    assert report.out == tmp_path / "k_000.recovered.mcap"
    assert not report.complete
    assert n <= report.messages <= n + 300
    got = mcap_messages(report.out)
    assert len(got) == report.messages
    assert got == [("rthm/k/state", kill_payload(i), 10**18 + 10**6 * i, round(0.01 * i * 1e9), i)
                   for i in range(len(got))]
    assert read_metadata(report.out)[0] == ("rthm", {"config": "x = 1"})


def test_recover_a_file_truncated_inside_a_record(tmp_path: Path) -> None:
    sizes = []
    with LogWriter(tmp_path / "t", metadata={"config": ""}, drain_interval=0.0) as writer:
        for batch in range(4):
            for i in range(50 * batch, 50 * (batch + 1)):
                writer.enqueue(STATE, kill_payload(i), T0_NS + i)
            assert writer.flush()
            sizes.append(writer.files[0].stat().st_size)
    full = writer.files[0].read_bytes()
    want = [(STATE, kill_payload(i), T0_NS + i, round(0.01 * i * 1e9), i) for i in range(200)]

    for k in range(3):  # torn header of the chunk after flush k: keeps exactly flushes 0..k
        cut = tmp_path / f"cut{k}.mcap"
        cut.write_bytes(full[: sizes[k] + 20])
        report = recover(cut)
        assert report.messages == 50 * (k + 1) and report.valid_bytes == sizes[k]
        assert "truncated CHUNK" in report.stopped
        assert mcap_messages(report.out) == want[: 50 * (k + 1)]
    for cut_at in np.linspace(sizes[0] - 100, len(full) - 1, 25).astype(int):
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(full[:cut_at])
        report = recover(cut, tmp_path / "cut_fixed.mcap")
        assert report.messages >= 50 * sum(s <= cut_at for s in sizes)
        assert mcap_messages(report.out) == want[: report.messages]

    zeros = tmp_path / "zeros.mcap"  # zero-filled tail, as after a power loss
    zeros.write_bytes(full[: sizes[1]] + bytes(4096))
    report = recover(zeros)
    assert report.messages == 100 and "invalid opcode" in report.stopped

    whole = recover(writer.files[0], tmp_path / "whole.mcap")
    assert whole.complete and whole.messages == 200
    assert mcap_messages(whole.out) == want


def test_exports_give_back_the_logged_values(tmp_path: Path) -> None:
    msgs = sample_log()
    writer = write(tmp_path / "ex", msgs)
    streams = read_log(writer.files)
    state = [msgpack.unpackb(p) for k, p, _ in msgs if k == STATE]
    health = [msgpack.unpackb(p) for k, p, _ in msgs if k == HEALTH]
    x_P = np.array([m["x_P"] for m in state])
    assert streams[STATE].fields["x_P"].dtype == np.float64
    assert streams[STATE].fields["overruns"].dtype == np.int64
    assert streams[STATE].fields["valid"].dtype == bool
    assert streams[HEALTH].fields["status"] == [m["status"] for m in health]
    assert stream_names(streams) == {STATE: "state", FORCE: "force_ref",
                                     HEALTH: "health_sensing", GAPS_KEY: "log_gaps"}
    out = tmp_path / "out"

    [mat_path] = export(writer.files, "mat", out)
    assert mat_path == out / "ex.mat"
    mat = sio.loadmat(mat_path)
    np.testing.assert_array_equal(mat["state"]["x_P"][0, 0].ravel(), x_P)
    np.testing.assert_array_equal(mat["state"]["sequence"][0, 0].ravel(),
                                  [m["seq"] for m in state])
    np.testing.assert_array_equal(mat["state"]["log_time"][0, 0].ravel(),
                                  [r for k, _, r in msgs if k == STATE])
    assert [str(s[0]) for s in mat["health_sensing"]["status"][0, 0].ravel()] == ["ok", "slow"] * 2
    assert str(mat["health_sensing"]["key"][0, 0][0]) == HEALTH

    parquet = export(writer.files, "parquet", out)
    assert sorted(p.name for p in parquet) == ["force_ref.parquet", "health_sensing.parquet",
                                               "log_gaps.parquet", "state.parquet"]
    tab = pq.read_table(out / "ex_parquet" / "state.parquet")
    np.testing.assert_array_equal(tab.column("x_P").to_numpy(), x_P)
    assert tab.column("valid").to_pylist() == [m["valid"] for m in state]
    assert pq.read_table(out / "ex_parquet" / "health_sensing.parquet").column(
        "status").to_pylist() == ["ok", "slow"] * 2

    export(writer.files, "csv", out)
    table = np.genfromtxt(out / "ex_csv" / "state.csv", delimiter=",", names=True,
                          dtype=None, encoding="utf-8")
    assert (table.dtype.names or ())[:5] == ("log_time", "publish_time", "sequence", "v", "seq")
    np.testing.assert_array_equal(table["x_P"], x_P)
    np.testing.assert_array_equal(table["log_time"], [r for k, _, r in msgs if k == STATE])
    with open(out / "ex_csv" / "health_sensing.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["status"] for r in rows] == ["ok", "slow"] * 2
    assert [float(r["cpu"]) for r in rows] == [m["cpu"] for m in health]

    [json_path] = export(writer.files, "mcap-json", out)
    assert json_path == out / "ex.json.mcap"
    with open(json_path, "rb") as f:
        reader = make_reader(f)
        decoded: dict[str, list[Any]] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "json"
            assert schema is not None and schema.encoding == "jsonschema"
            assert json.loads(schema.data)["type"] == "object"
            decoded.setdefault(channel.topic, []).append(json.loads(message.data))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert decoded[STATE] == state and decoded[HEALTH] == health
    assert meta["rthm"]["config"] == CONFIG_TOML


def test_ten_streams_from_two_threads_lose_nothing(tmp_path: Path) -> None:
    keys = [f"rthm/lab1/s{j}" for j in range(10)]
    writer = LogWriter(tmp_path / "load", metadata={})

    def produce(own: list[str]) -> None:
        for i in range(1000):  # ~1 s: 10 x 1000 messages in all
            for key in own:
                writer.enqueue(key, pack(seq=i, t=0.001 * i, F=float(i)), time.time_ns())
            if i % 10 == 9:
                time.sleep(0.01)

    threads = [threading.Thread(target=produce, args=(keys[j::2],)) for j in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    writer.close()
    stats = writer.stats()
    assert stats["dropped"] == 0 and stats["undecodable"] == 0
    assert stats["messages"] == dict.fromkeys(keys, 1000)
    assert stats["gaps"] == {}
    streams = read_log(writer.files)
    for key in keys:
        np.testing.assert_array_equal(streams[key].sequence, np.arange(1000))


def test_enqueue_after_close_is_dropped_and_counted(tmp_path: Path) -> None:
    writer = write(tmp_path / "c", [])
    assert not writer.enqueue(STATE, pack(seq=0, t=0.0), T0_NS)
    assert writer.stats()["dropped"] == 1
    writer.close()  # idempotent
    with pytest.raises(FileExistsError):
        LogWriter(tmp_path / "c")


def test_cli_recover_and_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser(prog="rthm")
    add_parser(parser.add_subparsers(dest="command", required=True))
    writer = write(tmp_path / "cli", sample_log())
    torn = tmp_path / "torn.mcap"
    shutil.copyfile(writer.files[0], torn)
    with open(torn, "r+b") as f:
        f.truncate(os.path.getsize(torn) - 100)

    args = parser.parse_args(["log", "recover", str(torn), "--out", str(tmp_path / "fixed.mcap")])
    assert args.func(args) == 0
    assert "fixed.mcap" in capsys.readouterr().out
    assert len(read_log(tmp_path / "fixed.mcap")[STATE]) == 16

    args = parser.parse_args(["export", str(writer.files[0]), "--to", "csv", "--out",
                              str(tmp_path / "csv")])
    assert args.func(args) == 0
    assert (tmp_path / "csv" / "cli_csv" / "state.csv").exists()

    missing = tmp_path / "nope.mcap"
    for argv in (["export", str(missing), "--to", "mat"], ["log", "recover", str(missing)]):
        args = parser.parse_args(argv)
        with pytest.raises(ConfigError, match=f"{missing} not found"):
            args.func(args)
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("hello")
    args = parser.parse_args(["export", str(not_mcap), "--to", "parquet"])
    with pytest.raises(ConfigError, match="not an MCAP file"):
        args.func(args)


def test_exports_carry_test_time_where_an_operator_started_the_test(tmp_path: Path) -> None:
    """A console's start at rig time 7.3 s, after a foreign client's start and one of another
    run (the run the logger wrote into the metadata decides): the tables get t_test = t − 7.3,
    the .mat file test_start, per rig when the log has two; a log with no orchestrator's start
    gets no t_test."""
    control = STATE.replace("/state", "/control")
    msgs = [
        *sample_log(),
        (control, pack(seq=0, t=1.0, command="start", source="intruder@x", run="r1"),
         T0_NS + 1),
        # a launcher of another run (its start refused by the services, kept by the logger)
        (control, pack(seq=1, t=0.5, command="start", source="orchestrator@old", run="r0"),
         T0_NS + 2),
        (control, pack(seq=2, t=7.3, command="start", source="orchestrator@lab", run="r1"),
         T0_NS + 3),
        (control, pack(seq=3, t=9.0, command="start", source="orchestrator@lab", run="r1"),
         T0_NS + 4),
        # another rig in the same log, started at its own time
        ("rthm/lab2/control", pack(seq=0, t=2.0, command="start", source="orchestrator@lab",
                                   run="r1"), T0_NS + 5),
        ("rthm/lab2/state", pack(seq=0, t=2.5, x_P=0.1), T0_NS + 6)]
    with LogWriter(tmp_path / "op", drain_interval=0.0, metadata=run_metadata(
            config_toml=CONFIG_TOML, extra={"run": "r1"})) as writer:
        for key, payload, recv in msgs:
            assert writer.enqueue(key, payload, recv)
    out = tmp_path / "out"
    state_t = np.array([msgpack.unpackb(p)["t"] for k, p, _ in msgs if k == STATE])
    [mat_path] = export(writer.files, "mat", out)
    mat = sio.loadmat(mat_path)
    assert float(mat["test_start"]["lab1"][0, 0].ravel()[0]) == 7.3
    assert float(mat["test_start"]["lab2"][0, 0].ravel()[0]) == 2.0
    np.testing.assert_allclose(mat["lab1_state"]["t_test"][0, 0].ravel(), state_t - 7.3)
    np.testing.assert_allclose(mat["lab2_state"]["t_test"][0, 0].ravel(), [0.5])
    assert "t_test" not in mat["log_gaps"].dtype.names  # not a rig's stream
    export(writer.files, "csv", out)
    table = np.genfromtxt(out / "op_csv" / "lab1_state.csv", delimiter=",", names=True)
    np.testing.assert_allclose(table["t_test"], state_t - 7.3)
    export(writer.files, "parquet", out)
    tab = pq.read_table(out / "op_parquet" / "force_ref.parquet")
    assert tab.schema.metadata[b"rthm.test_start"] == b"7.3"
    assert tab.column("t_test").to_numpy()[0] == pytest.approx(-7.3)
    plain = write(tmp_path / "auto", sample_log())
    export(plain.files, "csv", out)
    with open(out / "auto_csv" / "state.csv", newline="") as f:
        assert "t_test" not in next(csv.reader(f))
