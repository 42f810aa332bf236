"""Hardware in the loop, rehearsed: ``rthm launch`` on the serial backend against
``rthm emulate rig`` (the FAULHABER and the sensor front-end on two ptys over one virtual-rig
physics in real time, the motion controller spending its line time at the baud rate).

The rig-side services talk only to the two ptys; the substructure is its own process. These
tests run real processes on wall-clock time and assert outcomes, not timing figures.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_distributed import LOOP_PRIORITY, QUALITY_PRIORITY, launcher_at, loop_priority

from rthm.blocks import kpis
from rthm.cases import resolve
from rthm.logs.tools import read_log
from rthm.runtime import mil

ROOT = Path(__file__).resolve().parents[1]
RTHM = [sys.executable, "-m", "rthm.cli"]
# after the three-at-a-time phase, two at a time (marker pty): the emulated serial lines are
# pseudo-terminals, whose bytes the kernel moves in worker threads of normal priority. Beside
# three other launches their delay grew by tens of ms whatever the priority of the emulator and
# the services: a timeout named another cause than the fault. Two launches side by side name
# every fault and agree with MIL as one does. The actuator-delay estimates against the
# emulator's truth (tests/test_actuator_delay.py) moved by 2-4 ms beside launches: their 2 ms
# target is a benchmark (make bench); make test runs one with a 5 ms bound, alone.
pytestmark = [pytest.mark.zenoh, pytest.mark.pty]
# the tests that share the module's one Case I run: one worker, one run, with nothing beside
# it (marker alone). Its x_P is judged against MIL: beside a fault test's launch (services and
# emulator at SCHED_FIFO) the kernel's pseudo-terminal workers, of normal priority, went
# without a turn now and then, and one CI run in six gave an NRMSE of 0.053 against 0.05
# where this run alone gives 0.014.
CASE_ONE = pytest.mark.xdist_group("hil-case-one")
STARTUP = 30.0  # s: the longest wait for the services (the test starts once they are up)


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def hardware_table(tmp: Path, **extra: object) -> str:
    lines = ["[hardware]", 'backend = "serial"', f'motor_port = "{tmp / "motor"}"',
             f'sensor_port = "{tmp / "sensor"}"', "motor_baudrate = 9600",
             "motor_run_baudrate = 115200"]
    lines += [f"{k} = {json.dumps(v)}" for k, v in extra.items()]
    return "\n".join(lines) + "\n"


def deployment(tmp: Path, port: int, **extra: object) -> Path:
    """deploy/local.toml with another hub port and a [hardware] table: nothing else."""
    text = (ROOT / "deploy" / "local.toml").read_text()
    text = text.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}")
    path = tmp / "hardware.toml"
    path.write_text(text + "\n" + hardware_table(tmp, **extra))
    return path


# Case I's run, which must finish: the emulated lines' timeouts at 0.5 s, not the rig's 0.1 and
# 0.2 s. Beside another launch's start-up (services at SCHED_FIFO opening their sessions), the
# kernel's pseudo-terminal workers, of normal priority, once went 0.2 s without a turn, and
# the front-end's frames with them: an artefact of the stand-in on a 2-core machine, not of a
# rig. The fault tests keep the rig's timeouts.
PATIENT = {"sensor_timeout": 0.5, "motor_timeout": 0.5}


def emulate(tmp: Path, *extra: str, priority: int = LOOP_PRIORITY) -> subprocess.Popen[str]:
    """``rthm emulate rig`` at 9600 baud (the driver switches it to 115200), links in tmp."""
    proc = subprocess.Popen(
        [*RTHM, "emulate", "rig", "hybrid_case1", "--baud", "9600",
         "--motor-link", str(tmp / "motor"), "--sensor-link", str(tmp / "sensor"),
         "--truth", str(tmp / "truth.csv"), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        # the bench's stand-in keeps its real time whatever else runs, above the loop's
        # services (at ``priority``)
        preexec_fn=(lambda: os.sched_setscheduler(0, os.SCHED_FIFO,
                                                  os.sched_param(priority + 5)))
        if priority else None)
    assert proc.stdout is not None
    first = proc.stdout.readline()  # "[hardware]" once both links exist
    assert first.strip() == "[hardware]", proc.stderr.read() if proc.stderr else first
    return proc


def stop(proc: subprocess.Popen[str]) -> str:
    if proc.poll() is None:
        proc.terminate()
    _, err = proc.communicate(timeout=20)
    return err


def launch(tmp: Path, out: Path, duration: float, priority: int = LOOP_PRIORITY,
           launcher: int = 0, **hardware: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*RTHM, "launch", str(deployment(tmp, free_port(), **hardware)), "--case", "hybrid_case1",
         "--duration", str(duration), "--startup", str(STARTUP), "--out", str(out),
         *loop_priority(priority)],
        capture_output=True, text=True, timeout=240, preexec_fn=launcher_at(launcher))


@pytest.fixture(scope="module")
def hil_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    tmp = tmp_path_factory.mktemp("hil")
    emulator = emulate(tmp, priority=QUALITY_PRIORITY)
    try:
        # the launcher (the hub the loop's messages pass) at SCHED_FIFO too: this run is
        # judged by its motion (its report, built at that priority, runs with nothing beside)
        run = launch(tmp, tmp / "run", 30.0, QUALITY_PRIORITY, launcher=QUALITY_PRIORITY,
                     **PATIENT)
    finally:
        emulator_err = stop(emulator)
    return {"run": run, "out": tmp / "run", "tmp": tmp, "emulator": emulator_err}


def test_only_the_hardware_table_differs_from_the_virtual_deployment(tmp_path: Path) -> None:
    """Acceptance 2: the deployment on emulated hardware is deploy/local.toml plus its
    [hardware] table, nothing else."""
    import tomllib

    from rthm.launcher.deployment import load_deployment

    path = deployment(tmp_path, 7447)
    hw = tomllib.loads(path.read_text())
    base = tomllib.loads((ROOT / "deploy" / "local.toml").read_text())
    assert {k: v for k, v in hw.items() if k != "hardware"} == base
    dep = load_deployment(path)
    assert dep.hardware.backend == "serial" and dep.hardware.motor_run_baudrate == 115200
    assert load_deployment(ROOT / "deploy" / "local.toml").hardware.backend == "virtual"


@CASE_ONE
@pytest.mark.alone
def test_case_one_runs_on_emulated_hardware(hil_run: dict[str, object]) -> None:
    run = hil_run["run"]
    assert isinstance(run, subprocess.CompletedProcess)
    assert run.returncode == 0, run.stderr + "\n--- emulator ---\n" + str(hil_run["emulator"])
    out = hil_run["out"]
    assert isinstance(out, Path)
    assert f"report: {out / 'report.html'}" in run.stdout
    assert "estimated (x_P_hat, force ring)" in run.stdout
    k = json.loads((out / "kpis.json").read_text())
    assert k["samples"]["logged"] >= 0.98 * k["samples"]["expected"]
    assert k["all_finite"] is True
    # the rig service spoke to the two ptys: no truth stream, the drive's acknowledgements
    streams = read_log(sorted((out / "log").glob("run_*.mcap")))
    assert "rthm/lab/truth" not in streams
    drive = streams["rthm/lab/drive"]
    delays = np.asarray(drive.fields["cmd_delay"], dtype=float)
    batches = np.asarray(drive.fields["batch_time"], dtype=float)
    assert drive.fields["cmd_delay"].size > 1000
    # at 115200 baud a LA + M + POS batch takes ~2.5 ms of line time, far less than 9600's ~26
    assert 0.0015 < float(np.median(batches)) < 0.012, np.median(batches)
    assert float(np.median(delays)) > 0.0
    rig_log = (out / "logs" / "rig.log").read_text()
    assert "Traceback" not in rig_log, rig_log


@CASE_ONE
@pytest.mark.alone
def test_hil_agrees_with_mil_at_the_measured_delays(hil_run: dict[str, object]) -> None:
    """Acceptance 1: MIL on the same rig parameters, with the loop latency and the command
    delay the run measured, gives the same physical mass motion (x_P NRMSE < 5 %)."""
    out = hil_run["out"]
    assert isinstance(out, Path)
    k = json.loads((out / "kpis.json").read_text())
    round_trip = k["latency"]["median"]
    command_delay = k["command_delay"]["median"]
    _, cfg = resolve("hybrid_case1", [
        "run.duration=30", f"network.delay={round_trip / 2}",
        f"loop.computation_delay={min(command_delay, 0.0199)}",
    ])
    sim = mil.run(cfg)
    hil = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    n = min(hil.size, sim.signals["t"].size)
    # hardware has no truth: the run's x_P is the estimate, compared with MIL's truth and MIL's
    # estimate alike
    vs_true = kpis.nrmse(sim.signals["x_P"][:n], hil["x_P"][:n])
    vs_est = kpis.nrmse(sim.signals["x_P_hat"][:n], hil["x_P"][:n])
    print(f"HIL vs MIL (round trip {1e3 * round_trip:.1f} ms, command delay "
          f"{1e3 * command_delay:.1f} ms): x_P NRMSE {vs_true:.4f} against MIL's x_P, "
          f"{vs_est:.4f} against MIL's x_P_hat")
    assert vs_true < 0.05
    assert vs_est < 0.05


def fault_run(tmp: Path, fault: str, at_rig_time: float = 3.0) -> dict[str, object]:
    """A Case I launch on emulated hardware with ``fault`` injected about ``at_rig_time``
    seconds into the test (the drive is enabled at the arm, rig time -1 s)."""
    emulator = emulate(tmp, "--fault", f"{fault}@+{at_rig_time + 1.0:g}", "--burst", "2")
    try:
        run = launch(tmp, tmp / "run", 20.0)
    finally:
        emulator_err = stop(emulator)
    return {"run": run, "out": tmp / "run", "emulator": emulator_err}


@pytest.mark.parametrize(("fault", "cause"), [
    ("motor-unplug", "MCBL 3006 S port"),
    ("motor-silent", "no answer"),
    ("motor-overtemperature", "Overtemperature"),
    ("sensor-corrupt", "no frame from sensor front-end"),
    ("sensor-stall", "no frame from sensor front-end"),
    ("sensor-unplug", "lost sensor front-end port"),
])
def test_a_hardware_fault_ends_safe_named_and_reported(fault: str, cause: str,
                                                       tmp_path: Path) -> None:
    """Acceptance 5: each fault of the hardware path ends in the safe state, the cause named
    by the launcher and in the report, the log up to the fault kept."""
    started = time.monotonic()
    r = fault_run(tmp_path, fault)
    run = r["run"]
    assert isinstance(run, subprocess.CompletedProcess)
    assert run.returncode != 0
    # the rig service's fault is named, even where the actuation saw its effect first
    assert "service rig exited with code 1" in run.stderr, run.stderr
    assert cause in run.stderr, run.stderr
    if fault == "motor-unplug":
        assert "DI could not be sent" in run.stderr, run.stderr
    out = r["out"]
    assert isinstance(out, Path)
    # the actuation went safe and ended disabled
    streams = read_log(sorted((out / "log").glob("run_*.mcap")))
    cmds = streams["rthm/lab/motor_cmd"]
    states = list(cmds.fields["state"])
    assert "safe" in states
    assert not bool(np.asarray(cmds.fields["enabled"], dtype=bool)[-1])
    assert np.all(np.isfinite(np.asarray(cmds.fields["angle"], dtype=float)))
    # the log holds the run up to the fault; the report says what ended it and when
    t_state = np.asarray(streams["rthm/lab/state"].fields["t"], dtype=float)
    assert t_state.max() > 2.0
    k = json.loads((out / "kpis.json").read_text())
    assert cause in k["ended"]["cause"]
    assert 2.0 < k["ended"]["t"] < 10.0
    report = (out / "report.html").read_text()
    assert "Incomplete run" in report
    print(f"{fault}: ended at rig time {k['ended']['t']:.2f} s ({k['ended']['cause']}); "
          f"{time.monotonic() - started:.0f} s")
