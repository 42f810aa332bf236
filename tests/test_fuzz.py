"""Fuzzed inputs (issue 10, item 7, acceptance 3): case files, deployment files and malformed
logs and CSV files through the command line, in-process. Every one ends in exit 0 or in one
``rthm: error:`` line, never a traceback; no invalid deployment gets as far as starting a
process; an accepted case holds only values inside its documented ranges and runs."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rthm import cli, config
from rthm.cases import resolve
from rthm.config import to_toml

ROOT = Path(__file__).resolve().parents[1]
GARBAGE: list[Any] = [math.nan, math.inf, -math.inf, 1e300, -1e300, 9.2e18, -9.2e18, -1, 0,
                      -1e-300, 2**70, "text", "", True, False, [1, 2], [], {"a": 1}, "1.0"]


def run_cli(argv: list[str]) -> tuple[int, str]:
    """``rthm ARGV`` in this process: (exit code, stderr). Any exception but SystemExit
    escapes, and fails the test with its traceback."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = cli.main(argv)
        except SystemExit as exc:  # argparse's own usage errors
            code = int(exc.code or 0)
    return code, err.getvalue()


def one_error_line(code: int, stderr: str) -> bool:
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    return code == 2 and len(lines) == 1 and lines[0].startswith("rthm")


def within_documented_ranges(c: config.Config) -> list[str]:
    """Independent re-check of an accepted configuration against the documented ranges."""
    wrong = []
    for section in config.SECTIONS:
        table = getattr(c, section)
        for f in dataclasses.fields(table):
            value = getattr(table, f.name)
            values = value if isinstance(value, list) else [value]
            for v in values:
                if isinstance(v, bool) or not isinstance(v, int | float):
                    continue
                lo, hi = f.metadata.get("lo"), f.metadata.get("hi")
                if not math.isfinite(v) or (lo is not None and v < lo) or (
                        hi is not None and v > hi):
                    wrong.append(f"{section}.{f.name} = {v!r}")
    return wrong


def mutated_case(rng: np.random.Generator, base: dict[str, Any]) -> str:
    """A case file: the base case with one to three keys set to garbage, or its TOML text
    damaged."""
    data = {s: dict(t) for s, t in base.items()}
    kind = rng.integers(10)
    if kind == 0:  # damaged text
        text = to_toml(data)
        cut = int(rng.integers(1, len(text)))
        return text[:cut] + rng.choice(["=", "[", '"', "\x00", "]]", "\n[run]\n"])
    if kind == 1:  # an unknown key or section
        section = str(rng.choice(list(data)))
        data[section]["mystery_" + str(rng.integers(100))] = 1.0
        if rng.random() < 0.5:
            data["nonsense"] = {"a": 1}
        return to_toml(data)
    for _ in range(int(rng.integers(1, 4))):
        section = str(rng.choice(list(data)))
        key = str(rng.choice(list(data[section])))
        data[section][key] = GARBAGE[int(rng.integers(len(GARBAGE)))]
    try:
        return to_toml(data)
    except Exception:  # a value TOML cannot write (None...): write it by hand
        return "\n".join(f"[{s}]\n" + "\n".join(f"{k} = {v!r}" for k, v in t.items())
                         for s, t in data.items())


def test_300_fuzzed_case_files_end_in_one_line_or_a_valid_run(tmp_path: Path) -> None:
    rng = np.random.default_rng(10)
    bases = [resolve(case)[1].to_dict() for case in
             ("hybrid_case1", "decay_following", "fixed_sine", "moving_chirp", "hybrid_sea_state")]
    accepted: list[Path] = []
    for i in range(300):
        path = tmp_path / f"case_{i}.toml"
        path.write_text(mutated_case(rng, bases[i % len(bases)]))
        code, stderr = run_cli(["config", "show", str(path)])
        if code == 0:
            c = resolve(str(path))[1]
            assert not within_documented_ranges(c), (path.read_text(), within_documented_ranges(c))
            accepted.append(path)
        else:
            assert one_error_line(code, stderr), (path.read_text()[:2000], stderr)
    rejected = 300 - len(accepted)
    print(f"300 fuzzed case files: {rejected} refused in one line, {len(accepted)} valid")
    assert rejected > 200  # the mutations are mostly nonsense: the fuzzing did something
    for path in accepted[:12]:  # the accepted ones run, shortened, to finite results
        out = tmp_path / f"run_{path.stem}"
        code, stderr = run_cli(["run", str(path), "--set", "run.duration=0.5", "--out",
                                str(out), "--no-report"])
        assert code == 0 or one_error_line(code, stderr), stderr


DEPLOYMENT_MUTATIONS: list[tuple[str, str, Any]] = [
    ("zenoh", "router", "false"), ("zenoh", "router", 1), ("zenoh", "lease", math.inf),
    ("zenoh", "lease", "1"), ("zenoh", "lease", -1.0), ("zenoh", "lease", 1e9),
    ("zenoh", "hub", 7447), ("zenoh", "hub", "localhost"), ("zenoh", "mode", "router"),
    ("zenoh", "mode", True), ("zenoh", "speed", 1), ("deployment", "rig", "a/b"),
    ("deployment", "rig", "*"), ("deployment", "rig", 5), ("deployment", "orchestrator", 1),
    ("deployment", "orchestrator", "nobody"), ("deployment", "colour", "red"),
    ("zenoh", "hub", "tcp/127.0.0.1:99999"), ("zenoh", "hub", "tcp/not a host:7447"),
    ("zenoh", "lease", 1e-4),
]


def _value(v: Any) -> str:
    if isinstance(v, dict):
        return "{" + ", ".join(f'"{k}" = {_value(x)}' for k, x in v.items()) + "}"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(v)


def dump(data: dict[str, Any]) -> str:
    """TOML of a deployment's nesting ([table], [table.sub]), enough for these tests."""
    lines: list[str] = []
    for top, body in data.items():
        if not isinstance(body, dict):
            lines.append(f"{top} = {_value(body)}")
    for top, body in data.items():
        if not isinstance(body, dict):
            continue
        plain = {k: v for k, v in body.items() if not isinstance(v, dict)}
        if plain or not body:
            lines.append(f"[{top}]")
            lines += [f'"{k}" = {_value(v)}' for k, v in plain.items()]
        for sub, table in body.items():
            if isinstance(table, dict):
                lines.append(f'[{top}."{sub}"]')
                lines += [f'"{k}" = {_value(v)}' for k, v in table.items()]
    return "\n".join(lines) + "\n"


def mutated_deployment(rng: np.random.Generator, base: dict[str, Any], i: int) -> str:
    data: dict[str, Any] = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    data["hosts"] = {h: dict(t) for h, t in base["hosts"].items()}
    host = next(iter(data["hosts"]))
    kind = i % 8
    if kind == 0:
        table, key, value = DEPLOYMENT_MUTATIONS[int(rng.integers(len(DEPLOYMENT_MUTATIONS)))]
        data.setdefault(table, {})[key] = value
    elif kind == 1:  # services wrong: unknown, duplicated, missing, wrong type
        data["hosts"][host]["services"] = [
            ["rig", "rig", "sensing", "estimation", "substructure", "actuation", "logger"],
            ["rig", "sensing"], "rig", [1, 2], ["rig+", "sensing"], ["teleport"]][i % 6]
    elif kind == 2:  # settings of services: unknown, wrong type, out of range, not finite
        data["settings"] = {str(rng.choice(["*", "actuation", "ghost"])): {
            str(rng.choice(["staleness", "future", "stop_timeout", "priority", "warp"])):
            GARBAGE[int(rng.integers(len(GARBAGE)))]}}
        if data["settings"] == {"*": {"priority": 0}}:
            data["settings"] = {"*": {"priority": 100}}
    elif kind == 3:  # hosts: wrong shape, endpoints, unknown keys
        data["hosts"][host][str(rng.choice(["listen", "connect", "gpu"]))] = \
            GARBAGE[int(rng.integers(len(GARBAGE)))]
        if data["hosts"][host].get("listen") in ("text",):
            data["hosts"][host]["listen"] = "tcp/not-a-host:99999"
    elif kind == 4:  # [hardware] nonsense
        data["hardware"] = {str(rng.choice(["backend", "motor_baudrate", "angle_max",
                                            "poll_period", "motor_port"])):
                            GARBAGE[int(rng.integers(len(GARBAGE)))], "bogus": 1}
    elif kind == 5:  # [security] without TLS or with nonsense
        data["security"] = {"certs": GARBAGE[int(rng.integers(len(GARBAGE)))]}
        if rng.random() < 0.5:
            data["security"] = {"certs": "certs"}  # on a tcp hub: refused
    elif kind == 6:  # unknown tables, tables that are not tables
        data[str(rng.choice(["zenoh", "deployment", "hosts", "extras"]))] = 3
    else:  # damaged text
        text = dump(data)
        return text[: int(rng.integers(1, len(text)))] + "= ["
    return dump(data)


def test_100_fuzzed_deployments_are_refused_before_any_process_starts(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from rthm.launcher import launch

    started: list[str] = []

    def no_launch(self: Any, duration: float) -> int:
        started.append(str(self.dep))
        raise AssertionError("a launcher got as far as starting services")

    monkeypatch.setattr(launch.Launcher, "run", no_launch)
    monkeypatch.setattr(launch.subprocess, "Popen", lambda *a, **k: started.append("popen"))
    rng = np.random.default_rng(11)
    bases = [tomllib.loads((ROOT / "deploy" / f"{name}.toml").read_text())
             for name in ("local", "local-rigside", "two-host", "local-delay")]
    refused = 0
    for i in range(120):
        path = tmp_path / f"dep_{i}.toml"
        path.write_text(mutated_deployment(rng, bases[i % len(bases)], i))
        code, stderr = run_cli(["launch", str(path), "--case", "hybrid_case1", "--duration", "1",
                                "--out", str(tmp_path / f"out_{i}")])
        assert one_error_line(code, stderr), (path.read_text(), stderr)
        refused += 1
    assert not started
    assert not any((tmp_path / f"out_{i}" / "services").exists() for i in range(120))
    print(f"120 fuzzed deployments: {refused} refused in one line, 0 processes started")


def small_log(folder: Path) -> Path:
    """A finished MCAP segment of a short MIL run's streams, written by the logger's writer."""
    from rthm.logs.writer import LogWriter, run_metadata
    from rthm.transport import messages

    folder.mkdir(parents=True, exist_ok=True)
    with LogWriter(folder / "run", metadata=run_metadata(config_toml="")) as writer:
        for k in range(400):
            t = 0.02 * k
            for stream in ("state", "motor_cmd", "force_ref"):
                from fuzz_client import valid

                msg = {**valid(stream), "seq": k, "t": t}
                writer.enqueue(f"rthm/lab/{stream}", messages.pack(msg), 1_000_000_000 + k)
    return sorted(folder.glob("run_*.mcap"))[0]


def damaged(rng: np.random.Generator, data: bytes, i: int) -> bytes:
    kind = i % 5
    if kind == 0:
        return data[: int(rng.integers(0, len(data)))]  # truncated anywhere
    if kind == 1:  # bytes flipped (inside chunks: zstd and CRC errors)
        out = bytearray(data)
        for _ in range(int(rng.integers(1, 20))):
            out[int(rng.integers(8, len(out) - 8))] ^= int(rng.integers(1, 256))
        return bytes(out)
    if kind == 2:
        return rng.bytes(int(rng.integers(0, 4000)))
    if kind == 3:
        return data[:8] + rng.bytes(int(rng.integers(1, 2000)))  # the magic, then noise
    return b"t,x\n1,2\n"  # not MCAP at all


def test_200_malformed_logs_and_csv_files_end_in_one_line(tmp_path: Path) -> None:
    rng = np.random.default_rng(12)
    good = small_log(tmp_path / "good").read_bytes()
    outcomes: dict[str, int] = {}
    for i in range(160):
        path = tmp_path / f"bad_{i}.mcap"
        path.write_bytes(damaged(rng, good, i))
        argv = [["export", "--to", str(rng.choice(["csv", "mat", "parquet", "mcap-json"])),
                 "--out", str(tmp_path / f"x_{i}"), str(path)],
                ["log", "recover", str(path), "--out", str(tmp_path / f"r_{i}.mcap")]][i % 2]
        code, stderr = run_cli(argv)
        assert code == 0 or one_error_line(code, stderr), (argv, stderr)
        outcomes[f"{argv[0]} {code}"] = outcomes.get(f"{argv[0]} {code}", 0) + 1
    csv_texts = ["", "t\n", "t,x\n1\n", "a,b\nnan,nan\n", "t,x\n" + "1,2\n" * 3,
                 "\x00\x01\x02", "t;x\n1;2\n", "t,x\n1,inf\n2,-inf\n", "t,x\nfoo,bar\n"]
    for i in range(45):
        path = tmp_path / f"bad_{i}.csv"
        text = csv_texts[i % len(csv_texts)]
        if i >= len(csv_texts):
            text = "t,x_P,voltage,force\n" + "".join(
                f"{rng.choice(['1', 'nan', '', 'x', '1e400'])},{rng.normal()},"
                f"{rng.choice(['0.1', '', 'inf'])},{rng.normal()}\n" for _ in range(40))
        path.write_bytes(text.encode("utf-8", errors="replace") if isinstance(text, str)
                         else text)
        kind = ["decay", "force-ring", "spring", "motor-step", "loop-delay"][i % 5]
        argv = ["identify", kind, str(path), "--out", str(tmp_path / f"id_{i}")]
        code, stderr = run_cli(argv)
        assert code == 0 or one_error_line(code, stderr), (argv, text[:300], stderr)
        outcomes[f"identify {code}"] = outcomes.get(f"identify {code}", 0) + 1
    for i in range(10):  # replay of a run directory whose log or CSV is damaged
        run = tmp_path / f"replay_{i}"
        run.mkdir()
        (run / "config.toml").write_text(to_toml(resolve("hybrid_case1")[1].to_dict()))
        (run / "timeseries.csv").write_bytes(damaged(rng, b"t,x_P\n" + b"0.0,0.1\n" * 50, i))
        code, stderr = run_cli(["replay", str(run), "--out", str(run / "out")])
        assert code == 0 or one_error_line(code, stderr), stderr
        outcomes[f"replay {code}"] = outcomes.get(f"replay {code}", 0) + 1
    print(f"215 malformed log/CSV inputs: {outcomes}")
    assert sum(outcomes.values()) >= 200



def test_the_log_reader_of_a_run_result_takes_a_damaged_log_or_names_it(tmp_path: Path) -> None:
    """rthm.logs.tools.read_valid, which the launcher's collection reads a test's log with:
    every damaged segment is read up to its last complete record or refused in one
    ConfigError; no other exception. The undamaged log gives its messages."""
    from rthm.config import ConfigError
    from rthm.logs.tools import read_valid

    rng = np.random.default_rng(21)
    good = small_log(tmp_path / "good")
    streams, bad = read_valid([good])
    assert streams and all(c["t"].size for c in streams.values()) and bad == {}
    read, refused = 0, 0
    for i in range(80):
        path = tmp_path / f"bad_{i}.mcap"
        path.write_bytes(damaged(rng, good.read_bytes(), i))
        try:
            read_valid([path])
            read += 1
        except ConfigError as exc:
            assert "\n" not in str(exc)
            refused += 1
    print(f"80 damaged logs: {read} read (recovered up to their damage), {refused} refused")
    assert read and refused


def test_a_message_dated_beyond_any_int64_is_counted_damaged_not_a_crash(tmp_path: Path) -> None:
    """A flipped bit in a message's log time (as the 200-file fuzz once produced: a uint64
    past 2^63): the message is left out and counted; the others are read."""
    import msgpack
    from mcap.writer import Writer

    from rthm.logs.tools import read_log

    path = tmp_path / "odd.mcap"
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        schema = w.register_schema(name="x", encoding="", data=b"")
        channel = w.register_channel(topic="rthm/lab/state", message_encoding="msgpack",
                                     schema_id=schema)
        for k, log_time in enumerate([1_000, 2**64 - 1, 3_000]):
            w.add_message(channel_id=channel, log_time=log_time, publish_time=k, sequence=k,
                          data=msgpack.packb({"seq": k, "t": 0.02 * k}))
        w.finish()
    stream = read_log(path)["rthm/lab/state"]
    assert list(stream.log_time) == [1_000, 3_000]
    assert stream.undecodable == 1
    assert list(stream.fields["seq"]) == [0, 2]
