"""``rthm bench latency``: the quick mode end to end, its outputs, and the loss accounting.

Timing targets are figures the benchmark prints; nothing here asserts them.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from rthm.logs.writer import LogWriter
from rthm.tools.bench_latency import (
    RIG,
    STATE_VALUES,
    Children,
    count_logged,
    logger_loss,
    main,
    percentiles,
)
from rthm.transport import messages

P_KEYS = {"n", "p50", "p90", "p99", "p999", "max", "mean"}


def _strict_json(text: str) -> Any:
    def reject(name: str) -> None:
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=reject)


@pytest.mark.zenoh
def test_quick_mode_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One quick run (one test, so that pytest -n runs it once), checked three ways."""
    code = main(argparse.Namespace(out=str(tmp_path), quick=True))
    quick = {"code": code, "out": tmp_path, "printed": capsys.readouterr().out}
    _files_are_written(quick)
    _json_has_finite_percentiles_and_the_documented_structure(quick)
    _logger_loss_is_what_the_mcap_holds(quick)


def _check_percentiles(p: dict[str, Any], n: int | None = None) -> None:
    assert set(p) == P_KEYS
    assert p["n"] > 0 if n is None else p["n"] == n
    values = [p[k] for k in ("p50", "p90", "p99", "p999", "max")]
    assert all(isinstance(v, float) and math.isfinite(v) for v in values)
    assert values == sorted(values)


def _files_are_written(quick: dict[str, Any]) -> None:
    assert quick["code"] == 0
    out: Path = quick["out"]
    for name in ("latency.json", "latency.md", "latency.png"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "latency.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "latency.md").read_text()
    assert "| measurement | n | p50 [ms]" in md and "| logger load |" in md
    for line in md.splitlines()[-4:]:  # one summary line per target
        assert line.endswith(("met", "NOT met")), line
    assert md.strip() in quick["printed"]


def _json_has_finite_percentiles_and_the_documented_structure(quick: dict[str, Any]) -> None:
    figures = _strict_json((quick["out"] / "latency.json").read_text())
    assert figures["quick"] is True
    assert {"quick", "plan", "host", "hop", "loop", "logger", "targets", "wall"} <= set(figures)

    hop = figures["hop"]
    n = figures["plan"]["hop_n"]
    for path in ("rthm", "raw"):
        _check_percentiles(hop[path])
        assert hop[path]["n"] <= n
        assert hop["sent"][path] == n + figures["plan"]["hop_warmup"]
    for part in ("encode", "inbox_put"):
        _check_percentiles(hop["codec_in_run"][part])
        assert hop["codec"][part] > 0
    for part in ("raw_patch", "raw_parse"):
        _check_percentiles(hop["codec_in_run"][part])
    assert hop["ratio"]["p50"] == pytest.approx(hop["rthm"]["p50"] / hop["raw"]["p50"])
    assert set(hop["inbox"]) == {"received", "bad", "gaps", "stale", "future"}

    loops = figures["loop"]
    assert [(lp["rate"], lp["layout"], lp["priority"]) for lp in loops] == [
        (rate, layout, priority) for rate, _, layout, priority in figures["plan"]["loops"]]
    assert [lp["layout"] for lp in loops] == ["separate", "colocated"]  # the quick plan
    for lp in loops:
        _check_percentiles(lp["latency"], lp["answered"])
        _check_percentiles(lp["lateness"])
        assert lp["answered"] + lp["unanswered"] == lp["samples"] > 0
        assert lp["period"] == pytest.approx(1.0 / lp["rate"])
        assert set(lp["gaps"]) == {"estimation/state", "actuation/predicted",
                                   "sensing/motor_cmd"}
        assert all(isinstance(g, int) and g >= 0 for g in lp["gaps"].values())
        assert lp["overruns"] >= 0
        assert lp["logger"]["window"]["state"] == lp["logger"]["state_logged"]
        assert set(lp["conflated"]) == {"estimation", "actuation"}
        assert all(isinstance(v, int) for v in lp["conflated"].values())
        assert lp["logger"]["state_published"] == lp["samples"]
        assert 0 <= lp["logger"]["state_logged"] <= lp["samples"]
        assert all(Path(f).exists() for f in lp["logger"]["files"])

    assert set(figures["targets"]) == {"hop_ratio_p50", "loop_100hz", "loop_1000hz_colocated",
                                       "logger_lost"}
    assert figures["targets"]["loop_1000hz_colocated"]["target"] == 0.0015
    assert figures["targets"]["loop_100hz"]["target"] == pytest.approx(0.01)
    for t in figures["targets"].values():
        assert set(t) == {"value", "target", "met", "summary"} and isinstance(t["met"], bool)
        assert t["summary"] in quick["printed"]


def _logger_loss_is_what_the_mcap_holds(quick: dict[str, Any]) -> None:
    lg = _strict_json((quick["out"] / "latency.json").read_text())["logger"]
    keys = [f"rthm/{RIG}/bench/s{i:02d}" for i in range(lg["streams"])]
    assert sorted(lg["published"]) == keys
    counts: Counter[str] = Counter()
    for path in lg["files"]:  # independent of rthm: mcap's own reader
        with open(path, "rb") as f:
            for _, channel, _ in make_reader(f).iter_messages(log_time_order=False):
                counts[channel.topic] += 1
    for key in keys:
        assert lg["published"][key] > 0
        assert counts[key] == lg["logged"][key] == lg["published"][key] - lg["lost"][key]
        assert lg["duplicates"][key] >= 0
    assert lg["published_total"] == sum(lg["published"].values())
    assert lg["logged_total"] == sum(counts[k] for k in keys)
    assert lg["lost_total"] == lg["published_total"] - lg["logged_total"]
    assert lg["planned"] == lg["streams"] * round(lg["rate"] * lg["duration"])
    assert isinstance(lg["dropped"], int) and lg["dropped"] >= 0


def test_loss_accounting_on_a_log_with_known_holes(tmp_path: Path) -> None:
    a, b, c = (f"rthm/{RIG}/bench/s{i:02d}" for i in range(3))
    received = {a: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9], b: [0, 1, 4, 5, 5, 9], c: []}
    with LogWriter(tmp_path / "run", drain_interval=0.0) as writer:
        for key, seqs in received.items():
            for k, seq in enumerate(seqs):
                payload = messages.encode("state", seq=seq, t=0.001 * seq, **STATE_VALUES)
                assert writer.enqueue(key, payload, 10**9 + k)
    counts = count_logged(writer.files, [a, b, c])
    assert counts == {a: {"logged": 10, "distinct": 10}, b: {"logged": 6, "distinct": 5},
                      c: {"logged": 0, "distinct": 0}}
    loss = logger_loss({a: 10, b: 10, c: 4}, counts)
    assert loss["lost"] == {a: 0, b: 4, c: 4}  # b: 6 logged of 10, one of them twice
    assert loss["duplicates"] == {a: 0, b: 1, c: 0}
    assert (loss["published_total"], loss["logged_total"], loss["lost_total"]) == (24, 16, 8)


def test_percentiles() -> None:
    p = percentiles([float(k) for k in range(101)])
    assert p == {"n": 101, "p50": 50.0, "p90": 90.0, "p99": 99.0, "p999": pytest.approx(99.9),
                 "max": 100.0, "mean": 50.0}
    empty = percentiles([])
    assert empty["n"] == 0 and all(math.isnan(empty[k]) for k in P_KEYS - {"n"})


def test_children_are_ended_by_pid_when_the_benchmark_fails(tmp_path: Path) -> None:
    from rthm.tools.bench_latency import _free_port

    hub = f"tcp/127.0.0.1:{_free_port()}"
    with pytest.raises(RuntimeError, match="boom"), Children(tmp_path) as kids:
        kids.spawn("subscriber", "hop_subscriber", listen=[hub], connect=[], rig=RIG,
                   epoch=time.monotonic(), key_rthm=f"rthm/{RIG}/state",
                   key_raw=f"rthm/{RIG}/raw_state", expected=10**9, timeout=600.0)
        kids.wait_ready("subscriber")
        raise RuntimeError("boom")
    proc = kids.procs["subscriber"]
    assert proc.poll() == 0  # ended by SIGTERM, gracefully: session closed, result written
    assert _strict_json((tmp_path / "subscriber.result.json").read_text())["rthm"] == []


def test_a_child_that_fails_is_reported_with_its_log(tmp_path: Path) -> None:
    with Children(tmp_path) as kids:
        kids.spawn("nobody", "no_such_role")
        with pytest.raises(RuntimeError, match=r"exited \(2\) before it was ready"):
            kids.wait_ready("nobody", timeout=60.0)
        assert "unknown child role" in kids.tail("nobody")
