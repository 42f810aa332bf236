"""The hybrid loop as separate OS processes over Zenoh on loopback (rthm launch).

These tests start real processes and run on wall-clock time; they assert outcomes (the loop
closed, the physics agrees with MIL, faults end in the safe state), never timing figures.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from rthm.blocks import kpis
from rthm.cases import resolve
from rthm.logs.tools import read_log
from rthm.runtime import mil
from rthm.tools.bench_latency import fifo_allowed
from rthm.transport import messages as messages_module
from rthm.transport.bus import read_epoch

ROOT = Path(__file__).resolve().parents[1]
RTHM = [sys.executable, "-m", "rthm.cli"]
pytestmark = [pytest.mark.zenoh]
LOOP_PRIORITY = 20 if fifo_allowed(45) else 0  # 45: the emulated hardware of a QUALITY run
"""The loop's services at SCHED_FIFO where the system grants it (root, CAP_SYS_NICE), as on a
rig host: `make test` runs launches side by side, and the tests beside one must not disturb the
loop it checks."""
QUALITY_PRIORITY = 40 if LOOP_PRIORITY else 0
"""The loop of a test that judges its quality (the motion against MIL or the baseline) runs
above every other test's loop, and such tests run one at a time (:data:`QUALITY`)."""
QUALITY = pytest.mark.xdist_group("quality")


def launcher_at(priority: int) -> Callable[[], None] | None:
    """``preexec_fn`` for an ``rthm launch`` whose loop runs at ``priority``: the launcher at
    the logger's level (``priority`` − 5). It hosts the Zenoh hub or router that the loop's
    messages pass through: at normal priority, beside other tests' SCHED_FIFO launches, it
    went 130-240 ms without a turn and the loop with it (a 186 ms latency spike in CI)."""
    if not priority:
        return None
    return lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority - 5))


def loop_priority(priority: int = LOOP_PRIORITY) -> list[str]:
    """``rthm launch`` options: the loop's services at ``priority``, the logger (whose reliable
    streams the loop's publishers wait for) just below (none if 0)."""
    if not priority:
        return []
    return [*(a for s in ("rig", "sensing", "estimation", "actuation", "substructure")
              for a in ("--service-set", f"{s}.priority={priority}")),
            "--service-set", f"logger.priority={priority - 5}"]


def free_port() -> int:
    """A TCP port nobody listens on right now (tests run concurrently: never a fixed one)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def deployment(tmp: Path, port: int, rig: str = "lab") -> Path:
    path = tmp / "deploy.toml"
    path.write_text(
        f'[deployment]\nrig = "{rig}"\norchestrator = "local"\n'
        f'[zenoh]\nmode = "peer"\nhub = "tcp/127.0.0.1:{port}"\nrouter = false\nlease = 1.0\n'
        '[hosts.local]\nservices = ["rig", "sensing", "estimation", "substructure", '
        '"actuation", "logger"]\nlisten = "tcp/127.0.0.1:0"\n'
    )
    return path


def launch(tmp: Path, port: int, out: Path, duration: float, *extra: str,
           priority: int = LOOP_PRIORITY) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*RTHM, "launch", str(deployment(tmp, port)), "--case", "hybrid_case1", "--duration",
         str(duration), "--startup", "30", "--out", str(out), *loop_priority(priority), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def service_pid(name: str, out: Path) -> int | None:
    """PID of the service process this test's launcher started (matched by its config path)."""
    marker = f"rthm.services.{name}"
    config = str(out / "services" / f"{name}.toml")
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmdline = (Path("/proc") / entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        args = [a.decode(errors="replace") for a in cmdline]
        if marker in args and config in args:
            return int(entry)
    return None


def wait_for_rig_time(out: Path, t: float, timeout: float = 60.0) -> None:
    """Wait until the rig clock passed ``t`` (from the epoch the launcher gives its host's
    services once every service is up)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        epoch = read_epoch(out / "services" / "epoch.json", "")
        if epoch is not None:
            while time.monotonic() - epoch < t:
                time.sleep(0.05)
            return
        time.sleep(0.05)
    raise TimeoutError("the launcher never gave the epoch")


@pytest.fixture(scope="module")
def case_one(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """One distributed Case I run, with a stranger's client listening to every stream."""
    tmp = tmp_path_factory.mktemp("case1")
    out = tmp / "run"
    port = free_port()
    stranger_out = tmp / "stranger.json"
    stranger = subprocess.Popen([
        sys.executable, str(ROOT / "tests" / "stranger_client.py"),
        str(ROOT / "docs" / "messages.md"), f"tcp/127.0.0.1:{port}", "lab", "60",
        str(stranger_out),
    ])
    proc = launch(tmp, port, out, 30.0, priority=QUALITY_PRIORITY)
    stdout, stderr = proc.communicate(timeout=240)
    stranger.wait(timeout=120)
    return {"code": proc.returncode, "stdout": stdout, "stderr": stderr, "out": out,
            "stranger": json.loads(stranger_out.read_text())}


@QUALITY
def test_case_one_runs_distributed_and_reports(case_one: dict[str, object]) -> None:
    assert case_one["code"] == 0, case_one["stderr"]
    out = case_one["out"]
    assert isinstance(out, Path)
    assert f"report: {out / 'report.html'}" in str(case_one["stdout"])
    k = json.loads((out / "kpis.json").read_text())
    assert k["samples"]["logged"] >= 0.98 * k["samples"]["expected"]
    assert k["all_finite"] is True
    # piped, the launcher still says what it does: the start-up, then a line every 10 s
    err = str(case_one["stderr"])
    assert "waiting for 6 services on local" in err and "every service is up after" in err
    assert "rthm launch: t 10 / 30 s, running, loop latency" in err, err
    assert "\r" not in err  # no terminal status line in a pipe
    # every service was its own process and wrote its own log
    logs = {p.stem for p in (out / "logs").glob("*.log")}
    assert logs == {"rig", "sensing", "estimation", "substructure", "actuation", "logger"}


@QUALITY
def test_a_strangers_client_decodes_every_stream(case_one: dict[str, object]) -> None:
    summary = case_one["stranger"]
    assert isinstance(summary, dict)
    assert summary["n_problems"] == 0, summary["problems"]
    documented = set(summary["documented"])
    assert documented == {"sense", "truth", "drive", "actuator", "state", "predicted",
                          "force_ref", "motor_cmd", "latency", "control"}
    # the virtual rig publishes truth; only hardware publishes drive
    assert set(summary["counts"]) == documented - {"drive"}, summary["counts"]


@QUALITY
def test_distributed_agrees_with_mil_at_the_measured_latency(case_one: dict[str, object]) -> None:
    """Acceptance: MIL configured with the latency the distributed run measured gives the
    same physical mass motion (NRMSE of x_P below 5 %)."""
    out = case_one["out"]
    assert isinstance(out, Path)
    k = json.loads((out / "kpis.json").read_text())
    round_trip = k["latency"]["median"]
    command_delay = k["command_delay"]["median"]
    _, cfg = resolve("hybrid_case1", [
        "run.duration=30", f"network.delay={round_trip / 2}",
        f"loop.computation_delay={min(command_delay, 0.0199)}",
    ])
    sim = mil.run(cfg)
    dist = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    n = min(dist.size, sim.signals["t"].size)
    nrmse = kpis.nrmse(sim.signals["x_P"][:n], dist["x_P"][:n])
    print(f"distributed vs MIL (round trip {1e3 * round_trip:.1f} ms, command delay "
          f"{1e3 * command_delay:.1f} ms): x_P NRMSE {nrmse:.4f}")
    assert nrmse < 0.05


@QUALITY
def test_the_log_exports_open_in_other_tools(case_one: dict[str, object], tmp_path: Path) -> None:
    import pyarrow.parquet as pq
    from mcap.reader import make_reader
    from scipy import io as sio

    from rthm.cli import main

    out = case_one["out"]
    assert isinstance(out, Path)
    files = sorted((out / "log").glob("run_*.mcap"))
    assert files
    for fmt in ("mat", "parquet", "csv", "mcap-json"):
        assert main(["export", *map(str, files), "--to", fmt, "--out", str(tmp_path)]) == 0
    mat = sio.loadmat(next(tmp_path.glob("*.mat")), squeeze_me=True, struct_as_record=False)
    assert "state" in mat
    table = pq.read_table(next(tmp_path.rglob("predicted.parquet")))
    assert table.num_rows > 1000 and "x_pred" in table.column_names
    with open(next(tmp_path.glob("*.json.mcap")), "rb") as fh:
        topics = {ch.topic for _, ch, _ in make_reader(fh).iter_messages()}
    assert "rthm/lab/motor_cmd" in topics


def test_killing_the_substructure_drives_actuation_safe(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = launch(tmp_path, free_port(), out, 30.0, "--no-report")
    try:
        wait_for_rig_time(out, 4.0)
        pid = service_pid("substructure", out)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        killed_at = time.monotonic()
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    # the launcher names the dead service (or the actuation's safe state it caused)
    assert "substructure" in stderr or "stale force reference" in stderr
    # from the log: the last force reference, then the actuation's safe state
    streams = read_log(sorted((out / "log").glob("run_*.mcap")))
    refs = streams["rthm/lab/force_ref"]
    cmds = streams["rthm/lab/motor_cmd"]
    last_ref = float(np.max(refs.fields["t"]))
    states = list(cmds.fields["state"])
    t_cmd = np.asarray(cmds.fields["t"], dtype=float)
    first_safe = next(i for i, s in enumerate(states) if s == "safe")
    from rthm.transport.bus import ServiceSettings

    staleness = ServiceSettings().staleness
    period = 0.02
    # the sample times are rig time; the reference is stale once 'staleness' has passed
    assert t_cmd[first_safe] - last_ref <= staleness + 2 * period
    angles = np.asarray(cmds.fields["angle"], dtype=float)
    assert np.all(np.isfinite(angles))
    enabled = np.asarray(cmds.fields["enabled"], dtype=bool)
    assert not enabled[-1]  # held the minimum tension, then disabled
    del killed_at


def test_killing_the_logger_leaves_a_recoverable_file(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    from rthm.logs.tools import recover

    out = tmp_path / "run"
    proc = launch(tmp_path, free_port(), out, 30.0, "--no-report")
    try:
        wait_for_rig_time(out, 4.0)
        pid = service_pid("logger", out)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0 and "logger" in stderr
    segment = sorted((out / "log").glob("run_*.mcap"))[-1]
    report = recover(segment)
    with open(report.out, "rb") as fh:
        messages = list(make_reader(fh).iter_messages())
    assert len(messages) == report.messages > 1000
    # every reliable stream's sequence numbers are contiguous up to the last flush: nothing
    # lost before it (a best-effort stream, `truth`, may lose a message under load by design:
    # DESIGN §5, CongestionControl.DROP)
    by_topic: dict[str, list[int]] = {}
    for _, channel, message in messages:
        by_topic.setdefault(channel.topic, []).append(message.sequence)
    checked = 0
    for topic, seqs in by_topic.items():
        stream = messages_module.stream_of(topic)
        if stream not in messages_module.STREAMS:
            continue  # the writer's own records (a best-effort stream's gaps)
        if stream == "control" or not messages_module.STREAMS[stream].reliable:
            continue
        checked += 1
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), topic
    assert checked >= 6  # sense, state, predicted, force_ref, motor_cmd, latency, ...


def test_malformed_payloads_on_every_input_stream_are_counted_and_harmless(
    tmp_path: Path,
) -> None:
    """10,000 malformed payloads per input stream into a running Case I: no service crashes,
    each service counts every one it received, and no bad value reaches the motor."""
    out = tmp_path / "run"
    port = free_port()
    fuzz_out = tmp_path / "fuzz.json"
    per_stream = 10_000
    fuzzer = subprocess.Popen([
        sys.executable, str(ROOT / "tests" / "fuzz_client.py"), f"tcp/127.0.0.1:{port}",
        "lab", str(per_stream), "0.5", str(fuzz_out),
    ])
    proc = launch(tmp_path, port, out, 25.0, "--no-report")
    try:
        _, stderr = proc.communicate(timeout=300)
        fuzzer.wait(timeout=120)
    finally:
        for p in (proc, fuzzer):
            if p.poll() is None:
                p.kill()
    assert proc.returncode == 0, stderr
    report = json.loads(fuzz_out.read_text())
    assert all(v == per_stream for v in report["sent"].values())
    statuses = report["statuses"]
    subscribed = {
        "rig": ["motor_cmd"], "sensing": ["sense"], "estimation": ["state", "latency"],
        "substructure": ["predicted"], "actuation": ["predicted", "force_ref"],
    }
    for service, streams in subscribed.items():
        assert service in statuses, f"{service} did not answer its status query"
        for stream in streams:
            counters = statuses[service]["inboxes"][stream]
            assert counters["bad"] == per_stream, (service, stream, counters)
    # the loop ran on: every motor command in the log is finite and inside the force window
    from rthm.logs.tools import read_valid

    streams, bad = read_valid(sorted((out / "log").glob("run_*.mcap")))
    assert all(bad[s] == per_stream for s in report["sent"])  # the logger kept them, untouched
    cmds = streams["motor_cmd"]
    preds = streams["predicted"]
    angles = cmds["angle"]
    assert np.all(np.isfinite(angles))
    good = cmds["state"] == "running"
    assert good.sum() > 1000
    by_t = dict(zip(preds["t"], preds["theta_w_pred"], strict=True))
    t_cmd = cmds["t"]
    implied = np.array([(a - by_t[t]) * 0.3499 / 0.05 for a, t in
                        zip(angles[good], t_cmd[good], strict=True) if t in by_t])
    assert implied.size > 1000
    assert implied.min() >= 0.5 - 1e-6 and implied.max() <= 20.0 + 1e-6
    k = json.loads((out / "kpis.json").read_text())
    assert k["all_finite"] is True


def test_a_hung_substructure_trips_the_staleness_limit(tmp_path: Path) -> None:
    """SIGSTOP: the process lives on and keeps its liveliness token until its lease expires;
    the actuation must not wait for that: its references go stale and it goes safe within one
    loop period after the staleness limit."""
    from rthm.logs.tools import read_valid
    from rthm.transport.bus import ServiceSettings

    out = tmp_path / "run"
    proc = launch(tmp_path, free_port(), out, 30.0, "--no-report")
    pid = None
    try:
        wait_for_rig_time(out, 4.0)
        pid = service_pid("substructure", out)
        assert pid is not None
        os.kill(pid, signal.SIGSTOP)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if pid is not None:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    assert "stale force reference" in stderr
    streams, _ = read_valid(sorted((out / "log").glob("run_*.mcap")))
    cmds = streams["motor_cmd"]
    first_safe = int(np.argmax(cmds["state"] == "safe"))
    assert cmds["state"][first_safe] == "safe"
    # the launcher's SIGTERM comes with a SIGCONT (a stopped process ends by its own
    # handler), so the substructure may finish the step it was stopped in, long after
    refs = np.asarray(streams["force_ref"]["t"], dtype=float)
    last_ref = float(np.max(refs[refs <= cmds["t"][first_safe]]))
    staleness, period = ServiceSettings().staleness, 0.02
    delay = cmds["t"][first_safe] - last_ref
    print(f"hung substructure: safe {1e3 * delay:.0f} ms after the last reference "
          f"(staleness {1e3 * staleness:.0f} ms)")
    assert staleness - period - 1e-6 <= delay <= staleness + period + 1e-6
    assert np.all(np.isfinite(cmds["angle"]))
    assert not cmds["enabled"][-1]
