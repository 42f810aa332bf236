"""Injected network delay between the substructure and the rig side (rthm launch + DelayProxy).

Case I runs distributed on loopback as two launchers of one deployment: the rig host's launcher
is the Zenoh router with rig, sensing, estimation, actuation and logger as its clients; the
model host's substructure (and its launcher) reach the router only through a
:class:`rthm.tools.delayproxy.DelayProxy` in this process.

``make test`` runs one run of 34 s whose delay is stepped 0 → 10 → 25 ms each way at run time
(the step of the load at ``STEP_AT``), beside other launches: the force reference's round trip
grows by twice the injected delay within the run (to ``BEHAVIOUR``: a delay applied one way
only, or not at all, is off by 10-25 ms), and the substructure's horizon follows the measured
age. The same run's figure to 1 ms is a benchmark.

The wall-clock figures across separate runs are a benchmark (marker ``bench``, ``make bench``:
``pytest -m bench -s tests/test_delay_injection.py``; about 5 minutes): six runs of 34 s with
0, 10 and 25 ms each way (25 ms four times: adaptive and fixed horizon, twice), and the stepped
run with nothing beside it; their targets are the asserts (the stepped run's extra round trip
to 1 ms, round trip + 2 × delay to ``RUN_SCATTER`` across runs, the horizon at
``horizon + age``, the adaptive horizon's x_P NRMSE below the fixed one's). The figures are
printed and written to ``delay_injection.json`` in the test's temporary directory.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_distributed import LOOP_PRIORITY, QUALITY_PRIORITY

from rthm.cases import resolve

pytestmark = pytest.mark.zenoh
# the tests that share the stepped run: one worker, one run. Its loop runs above the other
# launches' (STEPPED_PRIORITY) and below those that judge the loop's quality, with its logger
# just below it: at the others' priority and with the logger on the normal scheduler, beside
# two launches its round trip rose to 150-440 ms for a second and the actuation went safe on
# a stale reference
STEPPED = pytest.mark.xdist_group("delay-stepped")
STEPPED_PRIORITY = (LOOP_PRIORITY + QUALITY_PRIORITY) // 2

RTHM = [sys.executable, "-m", "rthm.cli"]
DURATION = 34.0  # s of rig time per run
STARTUP = 12.0  # s the services get before rig time 0
DELAYS = (0.0, 0.010, 0.025)  # s each way
STEP = 10.0  # s per delay in the run whose delay is stepped at run time
WINDOW = 8.0  # s: each block's round trip is the median of its last WINDOW seconds
# s of the stepped run's first block (no added delay): the software part of the round trip
# settles over a run's first ~10 s (seen: 7.5 ms in its first second, 6.5 ms at 6 s, 5.5-6 ms
# later), so the reference block starts after that
FIRST_BLOCK = 14.0
# s: round-trip difference allowed between separate runs. The software part of the round trip
# (5-7 ms here) wanders by about ±1 ms over seconds and differs by up to ~1.5 ms from one run
# to the next on this 2-core host; within one run it is common to all blocks.
RUN_SCATTER = 0.002
# s: make test's bound on the stepped run's extra round trip, beside two other launches
BEHAVIOUR = 0.005
# s: Case I's 3 N step comes at this rig time, not at t = 0 as in (13.1)-(13.2). A step at the
# first sample cannot be brought forward by any horizon (the numerical model cannot act before
# the test starts), so its effect on the rig would lag by the whole loop delay whatever the
# horizon; a step after the start is what shows latency compensation.
STEP_AT = 2.0


def _fifo_allowed(priority: int) -> bool:
    from rthm.tools.bench_latency import fifo_allowed

    return fifo_allowed(priority)


PRIORITY = 20 if _fifo_allowed(20) else 0  # SCHED_FIFO where the system grants it


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def descendants(pid: int) -> list[int]:
    """PIDs of every process below ``pid`` (the services a launcher started)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = (Path("/proc") / entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def end(proc: subprocess.Popen[str]) -> None:
    """End a launcher this test started, and the services it started, by PID."""
    if proc.poll() is not None:
        return
    below = descendants(proc.pid)
    proc.send_signal(signal.SIGINT)  # the launcher terminates its services on the way out
    try:
        proc.wait(15.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    for pid in below:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def write_deployment(path: Path, *, rig: str, hub: str, model_connect: str) -> Path:
    path.write_text(
        f'[deployment]\nrig = "{rig}"\norchestrator = "rig"\n'
        f'[zenoh]\nmode = "client"\nhub = "{hub}"\nrouter = true\nlease = 1.0\n'
        '[hosts.rig]\nservices = ["rig", "sensing", "estimation", "actuation", "logger"]\n'
        f'[hosts.model]\nservices = ["substructure"]\nconnect = "{model_connect}"\n'
    )
    return path


def diagnostics(out: Path, proc: subprocess.Popen[str], stderr: str) -> str:
    logs = "".join(f"\n--- {p.name}\n{p.read_text(errors='replace')[-1500:]}"
                   for p in sorted((out / "logs").glob("*.log")))
    return f"exit {proc.returncode}; stderr:\n{stderr[-3000:]}{logs}"


@dataclass
class Run:
    delay: float
    fixed: bool
    kpis: dict[str, Any]
    series: dict[str, np.ndarray]
    wall: float
    proxy_bytes: tuple[int, int]
    proxy_late: dict[str, float]


# the proxy in a process of its own at the loop's real-time priority: in the test's worker,
# beside other launches' real-time services, its thread once stalled past the staleness limit
PROXY = """
import json, sys, threading, time
from pathlib import Path
from rthm.tools.delayproxy import DelayProxy
from rthm.transport.bus import read_epoch
router, delay, epoch_file = int(sys.argv[1]), float(sys.argv[2]), Path(sys.argv[3])
schedule = json.loads(sys.argv[4])
stop = threading.Event()
with DelayProxy(("127.0.0.1", 0), ("127.0.0.1", router), delay=delay) as proxy:
    def switch():
        epoch = None
        while epoch is None and not stop.wait(0.05):
            epoch = read_epoch(epoch_file, "")
        for t, d in schedule:
            if epoch is None or stop.wait(max(0.0, epoch + t - time.monotonic())):
                return
            proxy.delay = d
    threading.Thread(target=switch, daemon=True).start()
    print(proxy.port, flush=True)
    sys.stdin.read()  # until the test closes it
    stop.set()
    print(json.dumps({"bytes": [proxy.bytes_up, proxy.bytes_down], "late": proxy.lateness()}))
"""


def start_proxy(router: int, delay: float, epoch_file: Path,
                schedule: tuple[tuple[float, float], ...],
                priority: int) -> tuple[subprocess.Popen[str], int]:
    """A :class:`DelayProxy` to ``router`` in its own process; ``schedule`` changes its delay
    at the given rig times (read from ``epoch_file`` once the launcher writes it)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", PROXY, str(router), repr(delay), str(epoch_file),
         json.dumps(schedule)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
        preexec_fn=(lambda: os.sched_setscheduler(0, os.SCHED_FIFO,
                                                  os.sched_param(priority)))
        if priority else None)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.strip().isdigit():
        proc.kill()
        raise AssertionError(f"the proxy did not start: {line}{proc.communicate()[1]}")
    return proc, int(line)


def stop_proxy(proc: subprocess.Popen[str]) -> dict[str, Any]:
    """The proxy's bytes moved and lateness, once it has ended."""
    try:
        out, err = proc.communicate(input="", timeout=15.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    assert proc.returncode == 0, err
    return dict(json.loads(out.strip().splitlines()[-1]))


def run_case(tmp: Path, tag: str, delay: float, *, fixed: float | None = None,
             duration: float = DURATION, schedule: tuple[tuple[float, float], ...] = (),
             priority: int = PRIORITY) -> Run:
    """One Case I run through a proxy adding ``delay`` each way; ``schedule`` changes the
    delay at the given rig times: ((t, delay), ...); ``fixed``: the horizon fixed at
    ``predictor.horizon`` + this latency instead of adapting; the loop, the substructure and
    the proxy at SCHED_FIFO ``priority`` (0: the normal scheduler)."""
    router = free_port()
    out_rig, out_model = tmp / f"{tag}_rig", tmp / f"{tag}_model"
    t0 = time.monotonic()
    proxy, proxy_port = start_proxy(router, delay, out_rig / "services" / "epoch.json",
                                    schedule, priority)
    try:
        dep = write_deployment(tmp / f"{tag}.toml", rig=f"delay{os.getpid()}",
                               hub=f"tcp/127.0.0.1:{router}",
                               model_connect=f"tcp/127.0.0.1:{proxy_port}")
        common = ["--case", "hybrid_case1", "--duration", str(duration), "--startup",
                  str(STARTUP), "--no-report", "--set", f"load.t0={STEP_AT!r}"]
        if fixed is not None:  # both hosts: the launcher refuses a host of another config
            common += ["--set", f"predictor.fixed_latency={fixed!r}",
                       "--set", "predictor.adaptive=false"]
        sets: list[str] = []
        if priority:
            # the rig-side loop at a real-time priority: a stalled host (the logger's fsync,
            # the other tests' leftovers) otherwise jolts the 0.52 Hz mode now and then
            sets += [a for s in ("rig", "sensing", "estimation", "actuation")
                     for a in ("--service-set", f"{s}.priority={priority}")]
            # the logger, whose reliable streams the loop's publishers wait for, just below
            sets += ["--service-set", f"logger.priority={priority - 5}"]
        rig = subprocess.Popen([*RTHM, "launch", str(dep), "--host", "rig", "--out",
                                str(out_rig), *common, *sets],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        model: subprocess.Popen[str] | None = None
        try:
            # at once: the model launcher's client retries its connection for 5 s, and starting
            # both together leaves the whole start-up window to the services' imports
            # the substructure too: on its own host it would not compete with the rig side
            # for these 2 cores, and here that contention is largest with no added delay
            # (the reply comes back while the rig side is busy), which made the measured
            # extra round trip come out 0.3-1.3 ms short of twice the injected delay
            model_sets = ["--service-set", f"substructure.priority={priority}"] if priority \
                else []
            model = subprocess.Popen([*RTHM, "launch", str(dep), "--host", "model", "--out",
                                      str(out_model), *common, *model_sets],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            _, rig_err = rig.communicate(timeout=STARTUP + duration + 90.0)
            _, model_err = model.communicate(timeout=30.0)
        finally:
            for p in (model, rig):
                if p is not None:
                    end(p)
        assert rig.returncode == 0 and model.returncode == 0, (
            f"rig launcher: {diagnostics(out_rig, rig, rig_err)}\n"
            f"model launcher: {diagnostics(out_model, model, model_err)}")
    finally:
        figures = stop_proxy(proxy)
    bytes_moved = (int(figures["bytes"][0]), int(figures["bytes"][1]))
    late = {k: float(v) for k, v in figures["late"].items()}
    kpis = json.loads((out_rig / "kpis.json").read_text())
    table = np.genfromtxt(out_rig / "timeseries.csv", delimiter=",", names=True)
    series = {k: np.asarray(table[k], dtype=float)
              for k in ("t", "latency", "age", "horizon", "horizon_sub", "x_P", "F_ext")}
    return Run(delay, fixed is not None, kpis, series, time.monotonic() - t0, bytes_moved, late)


def step_starts() -> list[float]:
    """Rig times at which the stepped run switches to each of DELAYS [s]."""
    return [0.0] + [FIRST_BLOCK + i * STEP for i in range(len(DELAYS) - 1)]


def step_medians(run: Run) -> list[float]:
    """Median round trip over the last WINDOW seconds of each block of the stepped run [s]."""
    t, lat = run.series["t"], run.series["latency"]
    ends = [*step_starts()[1:], FIRST_BLOCK + (len(DELAYS) - 1) * STEP]
    return [float(np.median(lat[(t >= end - WINDOW) & (t < end)])) for end in ends]


@pytest.fixture(scope="module")
def stepped(tmp_path_factory: pytest.TempPathFactory) -> Run:
    """One run whose delay each way is stepped through DELAYS at run time."""
    run = run_case(tmp_path_factory.mktemp("delay_stepped"), "steps", 0.0,
                   duration=FIRST_BLOCK + STEP * (len(DELAYS) - 1),
                   schedule=tuple(zip(step_starts(), DELAYS, strict=True)),
                   priority=STEPPED_PRIORITY)
    steps = step_medians(run)
    print(f"\none run, delay stepped at {step_starts()} s (median of each block's last "
          f"{WINDOW:g} s):")
    for d, m in zip(DELAYS, steps, strict=True):
        print(f"{1e3 * d:6.0f} ms  round trip {1e3 * m:6.2f} ms  extra {1e3 * (m - steps[0]):6.2f}"
              " ms")
    return run


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Run]:
    tmp = tmp_path_factory.mktemp("delay_injection")
    results = {f"{d:g}": run_case(tmp, f"d{round(d * 1e3)}", d) for d in DELAYS}
    # fixed at its zero-injection value: the age the run without added delay measured
    zero_age = results["0"].kpis["latency"]["age_median"]
    results["0.025_fixed"] = run_case(tmp, "d25_fixed", 0.025, fixed=zero_age)
    # a second adaptive/fixed pair: single wall-clock runs scatter by ~20 % in x_P NRMSE
    results["0.025_b"] = run_case(tmp, "d25_b", 0.025)
    results["0.025_fixed_b"] = run_case(tmp, "d25_fixed_b", 0.025, fixed=zero_age)
    base = results["0"].kpis["latency"]["median"]
    figures: dict[str, Any] = {"duration": DURATION, "runs": []}
    print("\ninjected  fixed  round trip  extra    age   horizon_sub(end)  x_P NRMSE  "
          "proxy late  wall")
    for r in results.values():
        lat = r.kpis["latency"]
        row = {
            "injected_each_way": r.delay, "fixed_horizon": r.fixed,
            "round_trip_median": lat["median"], "round_trip_p90": lat["p90"],
            "extra_round_trip": lat["median"] - base, "age_median": lat["age_median"],
            "horizon": float(r.series["horizon"][-1]),
            "horizon_sub_final": float(r.series["horizon_sub"][-1]),
            "x_P_nrmse": r.kpis["x_P_nrmse"], "wall_time": r.wall,
            "proxy_bytes_up": r.proxy_bytes[0], "proxy_bytes_down": r.proxy_bytes[1],
            "proxy_late_median": r.proxy_late["median"], "proxy_late_max": r.proxy_late["max"],
        }
        figures["runs"].append(row)
        print(f"{1e3 * r.delay:6.0f} ms  {'yes' if r.fixed else 'no':>5}  "
              f"{1e3 * lat['median']:7.2f} ms  {1e3 * row['extra_round_trip']:5.2f} ms  "
              f"{1e3 * lat['age_median']:3.0f} ms  {1e3 * row['horizon_sub_final']:8.1f} ms  "
              f"{r.kpis['x_P_nrmse']:13.4f}  {1e3 * r.proxy_late['median']:7.2f} ms  "
              f"{r.wall:4.0f} s")
    path = tmp / "delay_injection.json"
    path.write_text(json.dumps(figures, indent=2) + "\n")
    print(f"figures: {path}")
    return results


@STEPPED
@pytest.mark.parametrize("delay", DELAYS[1:])
def test_round_trip_grows_by_twice_the_delay_stepped_in_one_run(stepped: Run,
                                                                delay: float) -> None:
    """The software part of the round trip is common to the blocks of one run; beside other
    launches it wanders by a few ms."""
    steps = step_medians(stepped)
    assert steps[DELAYS.index(delay)] - steps[0] == pytest.approx(2 * delay, abs=BEHAVIOUR)


@STEPPED
def test_the_logged_external_force_is_the_load_at_its_own_time(stepped: Run) -> None:
    """The log puts F_ext at the model time it was computed for (the sample time plus the
    substructure's horizon, 65-115 ms here): the load case at every row but at most one, the
    row beside the step that interpolation puts between the levels."""
    from rthm.cases import load_signal

    _, cfg = resolve("hybrid_case1", [f"load.t0={STEP_AT!r}"])
    t = stepped.series["t"]
    err = np.abs(stepped.series["F_ext"] - load_signal(cfg, t))
    wrong = np.flatnonzero((err > 1e-6) & (t > 1.0))
    assert wrong.size <= 1, t[wrong]
    assert all(abs(t[i] - STEP_AT) <= cfg.loop.period + 1e-9 for i in wrong)


@pytest.mark.bench
@pytest.mark.parametrize("delay", DELAYS[1:])
def test_round_trip_grows_by_twice_the_stepped_delay_to_1_ms(stepped: Run, delay: float) -> None:
    """To 1 ms with nothing beside it. (Before the sensing waited for the frame of its grid
    instant, samples taken one 4 ms frame early added 4 ms steps to the round trip.)"""
    steps = step_medians(stepped)
    assert steps[DELAYS.index(delay)] - steps[0] == pytest.approx(2 * delay, abs=1e-3)


@STEPPED
def test_the_substructure_horizon_follows_the_stepped_delay(stepped: Run) -> None:
    """At the end of the last block (25 ms each way): the substructure's horizon is the
    predictor's plus the smoothed age of the reference in use, which covers the round trip."""
    s = stepped.series
    last = s["t"] >= s["t"][-1] - WINDOW
    age = float(np.median(s["age"][last]))
    assert age >= 2 * DELAYS[-1]
    offset = s["horizon_sub"] - s["horizon"]
    assert float(np.median(offset[last])) == pytest.approx(age, abs=1e-3)


@pytest.mark.bench
@pytest.mark.parametrize("delay", DELAYS[1:])
def test_round_trip_grows_by_twice_the_injected_delay(runs: dict[str, Run], delay: float) -> None:
    """Across separate runs to ``RUN_SCATTER`` (separate runs differed by 3–9 ms before the
    sensing waited for the frame of its grid instant)."""
    base = runs["0"].kpis["latency"]["median"]
    measured = runs[f"{delay:g}"].kpis["latency"]["median"]
    assert measured - base == pytest.approx(2 * delay, abs=RUN_SCATTER)


@pytest.mark.bench
@pytest.mark.parametrize("delay", DELAYS)
def test_substructure_horizon_settles_at_horizon_plus_age(runs: dict[str, Run],
                                                          delay: float) -> None:
    r = runs[f"{delay:g}"]
    s = r.series
    period = resolve("hybrid_case1", [])[1].loop.period
    last = s["t"] >= s["t"][-1] - 10.0  # the last 10 s
    age = float(np.median(s["age"][last]))
    # the reference in use is a whole number of periods old, covering the round trip
    # (ReferenceBuffer: margin 2 ms; sample times come on the rig's 4 ms frame grid)
    round_trip = r.kpis["latency"]["median"]
    assert round_trip <= age <= round_trip + period + 0.002 + 0.004
    offset = s["horizon_sub"] - s["horizon"]  # the estimator's smoothed age
    assert float(np.median(offset[last])) == pytest.approx(age, abs=1e-3)
    assert offset[-1] == pytest.approx(age, abs=0.0045)  # final value, within one frame


@pytest.mark.bench
def test_fixed_horizon_stays_at_its_zero_injection_value(runs: dict[str, Run]) -> None:
    s = runs["0.025_fixed"].series
    zero_age = runs["0"].kpis["latency"]["age_median"]
    assert zero_age > 0
    assert np.allclose(s["horizon_sub"], s["horizon"] + zero_age)
    assert np.allclose(s["horizon_sub"][-1], runs["0"].series["horizon_sub"][-1], atol=1e-3)
    assert np.median(s["age"]) >= 2 * 0.025  # the delay was there; only the horizon ignored it


@pytest.mark.bench
def test_adaptive_horizon_tracks_the_baseline_better_than_a_fixed_one(
        runs: dict[str, Run]) -> None:
    """At 25 ms each way, two pairs of runs: the mean x_P NRMSE against the numerical baseline
    is lower with the adaptive horizon (horizon + measured age, 106 ms) than with the horizon
    fixed at its zero-injection value (horizon + the 0 ms run's age, 66 ms). MIL of the same
    runs (deterministic): 0.0160 adaptive, 0.0202 fixed, 0.0160 with no added delay."""
    adaptive = [runs[k].kpis["x_P_nrmse"] for k in ("0.025", "0.025_b")]
    fixed = [runs[k].kpis["x_P_nrmse"] for k in ("0.025_fixed", "0.025_fixed_b")]
    assert np.all(np.isfinite(adaptive + fixed))
    assert np.mean(adaptive) < np.mean(fixed), (adaptive, fixed)


def test_deployment_files_route_the_model_host_through_its_connect_endpoint(
        tmp_path: Path) -> None:
    import tomllib

    from rthm.config import ConfigError
    from rthm.launcher.deployment import load_deployment
    from rthm.launcher.launch import service_file

    root = Path(__file__).resolve().parents[1]
    dep = load_deployment(root / "deploy" / "local-delay.toml")
    assert dep.router and dep.mode == "client" and dep.orchestrator == "rig"
    assert dep.hosts["model"].connect == "tcp/127.0.0.1:7448"
    assert dep.hosts["rig"].connect is None
    config = resolve("hybrid_case1", [])[1]
    for host, service, endpoint in (("model", "substructure", "tcp/127.0.0.1:7448"),
                                    ("rig", "actuation", dep.hub)):
        path = service_file(tmp_path, service, dep, dep.hosts[host], config, 0.0, {})
        zenoh_table = tomllib.loads(path.read_text())["zenoh"]
        assert zenoh_table["connect"] == [endpoint] and zenoh_table["mode"] == "client"
    two = load_deployment(root / "deploy" / "two-host.toml")
    assert two.router and set(two.hosts) == {"rig", "model"}
    assert two.hosts["model"].services == ("substructure",)
    bad = tmp_path / "bad.toml"
    bad.write_text((root / "deploy" / "local-delay.toml").read_text()
                   .replace('connect = "tcp/127.0.0.1:7448"', "connect = 7448"))
    with pytest.raises(ConfigError, match=r"hosts\.model\.connect"):
        load_deployment(bad)
