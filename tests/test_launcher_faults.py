"""Faults of the launcher itself (issue 10, item 4 and 6): a SIGKILLed launcher, repeated
signals, a second launch into a running test's folder, an orchestrator that vanishes under
another host's launcher. Real processes on loopback, on wall-clock time: the assertions are
outcomes (no process left, the drive disabled, nothing moved), the times only bounds."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_distributed import free_port, loop_priority, service_pid, wait_for_rig_time

from rthm.transport.bus import SHUTDOWN_MARGIN, ServiceSettings, read_epoch

RTHM = [sys.executable, "-m", "rthm.cli"]
SERVICES = ("rig", "sensing", "estimation", "substructure", "actuation", "logger")
pytestmark = pytest.mark.zenoh


def deployment(tmp: Path, port: int) -> Path:
    path = tmp / "deploy.toml"
    path.write_text(
        f'[deployment]\nrig = "lf{port}"\norchestrator = "local"\n'
        f'[zenoh]\nmode = "peer"\nhub = "tcp/127.0.0.1:{port}"\nrouter = false\nlease = 1.0\n'
        '[hosts.local]\nservices = ["rig", "sensing", "estimation", "substructure", '
        '"actuation", "logger"]\nlisten = "tcp/127.0.0.1:0"\n')
    return path


def launch(dep: Path, out: Path, duration: float) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*RTHM, "launch", str(dep), "--case", "hybrid_case1", "--duration", str(duration),
         "--startup", "30", "--out", str(out), *loop_priority()],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def alive(pid: int) -> bool:
    """The process exists and is not a zombie (a reparented child init has yet to reap)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def pids_of(out: Path) -> dict[str, int]:
    found = {name: service_pid(name, out) for name in SERVICES}
    missing = [name for name, pid in found.items() if pid is None]
    assert not missing, f"services not running: {missing}"
    return {name: pid for name, pid in found.items() if pid is not None}


def wait_gone(pids: dict[str, int], timeout: float) -> float:
    """Seconds until every process in ``pids`` is gone; AssertionError after ``timeout``."""
    start = time.monotonic()
    while time.monotonic() - start < timeout:
        if not any(alive(pid) for pid in pids.values()):
            return time.monotonic() - start
        time.sleep(0.02)
    left = [name for name, pid in pids.items() if alive(pid)]
    for pid in pids.values():  # this test's own orphans: never leave them running
        if alive(pid):
            os.kill(pid, signal.SIGKILL)
    raise AssertionError(f"still running {timeout:.1f} s later: {left}")


def test_a_sigkilled_launcher_leaves_no_service_and_a_disabled_drive(tmp_path: Path) -> None:
    """SIGKILL runs no clean-up in the launcher: each service sees it go (parent-death
    signal) and shuts down as on SIGTERM: the actuation's safe hold and disable, the rig's
    drive disabled, the logger's file closed. All gone within the lease, the staleness limit
    and the actuation's shutdown."""
    out = tmp_path / "run"
    proc = launch(deployment(tmp_path, free_port()), out, 60.0)
    try:
        wait_for_rig_time(out, 4.0)
        pids = pids_of(out)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        s = ServiceSettings()
        took = wait_gone(pids, timeout=1.0 + s.staleness + SHUTDOWN_MARGIN)  # lease 1 s
    finally:
        if proc.poll() is None:
            proc.kill()
    print(f"every service gone {took:.2f} s after the launcher's SIGKILL")
    rig_log = (out / "logs" / "rig.log").read_text()
    assert "drive disabled (shutdown)" in rig_log, rig_log[-2000:]
    assert "the launcher (pid" in (out / "logs" / "actuation.log").read_text()
    from rthm.logs.tools import read_log

    streams = read_log(sorted((out / "log").glob("run_*.mcap")))  # closed, readable
    sense = next(v for k, v in streams.items() if k.endswith("/sense"))
    assert len(sense.fields["t"]) > 100


@pytest.mark.parametrize("sequence", [
    (signal.SIGINT, signal.SIGINT, signal.SIGINT),
    (signal.SIGINT, signal.SIGTERM),
], ids=["three-ctrl-c", "sigint-then-sigterm"])
def test_repeated_signals_never_cut_the_clean_up_short(
        tmp_path: Path, sequence: tuple[int, ...]) -> None:
    """An operator's repeated Ctrl-C (or a SIGTERM after it): the launcher says it is still
    stopping, every service ends in its safe order, none is left, the drive is disabled, and
    the data up to the interrupt gets a report marked incomplete. Meanwhile a second launch
    into the same folder is refused and moves nothing of the running test's."""
    out = tmp_path / "run"
    dep = deployment(tmp_path, free_port())
    proc = launch(dep, out, 60.0)
    try:
        wait_for_rig_time(out, 4.0)
        pids = pids_of(out)
        second = subprocess.run(
            [*RTHM, "launch", str(dep), "--case", "hybrid_case1", "--duration", "5",
             "--out", str(out)], capture_output=True, text=True, timeout=60)
        assert second.returncode == 2
        assert "in use by another launch" in second.stderr
        assert not (out / "log.previous").exists() and any((out / "log").glob("*.mcap"))
        epoch = read_epoch(out / "services" / "epoch.json", "")
        assert epoch is not None
        interrupted_at = time.monotonic() - epoch  # rig time of the first signal
        for signum in sequence:
            proc.send_signal(signum)
            time.sleep(0.15)
        _, stderr = proc.communicate(timeout=60)
        took = wait_gone(pids, timeout=2.0)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + sequence[0], stderr
    assert "still making the rig safe" in stderr
    assert "interrupted" in stderr
    import json

    from rthm.logs.tools import read_log

    # the launcher stopped the actuation first: its safe hold, then the disable, logged
    streams = read_log(sorted((out / "log").glob("run_*.mcap")))
    cmds = next(v for k, v in streams.items() if k.endswith("/motor_cmd"))
    assert not bool(cmds.fields["enabled"][-1])
    assert {"stopped", "safe"} & set(cmds.fields["state"][-5:])

    kpis = json.loads((out / "kpis.json").read_text())
    assert "interrupted by SIGINT" in kpis["ended"]["cause"]
    # the report ends where the first signal came (the refused second launch took its time)
    assert interrupted_at - 0.05 < kpis["ended"]["t"] < interrupted_at + 1.0
    del took


def test_the_other_hosts_launcher_ends_its_services_when_the_orchestrator_goes(
        tmp_path: Path) -> None:
    """Two launchers (rig host, model host) on loopback; the orchestrator is SIGKILLed: its
    own services follow it (parent-death signal) and the model host's launcher, which sees
    the orchestrator's liveliness token go, stops the substructure and exits non-zero."""
    port = free_port()
    dep = tmp_path / "dep.toml"
    dep.write_text(
        f'[deployment]\nrig = "og{port}"\norchestrator = "rig"\n[zenoh]\nmode = "peer"\n'
        f'hub = "tcp/127.0.0.1:{port}"\nlease = 1.0\n'
        '[hosts.rig]\nservices = ["rig", "sensing", "estimation", "actuation", "logger"]\n'
        '[hosts.model]\nservices = ["substructure"]\n')
    common = [*RTHM, "launch", str(dep), "--case", "hybrid_case1", "--duration", "60",
              "--startup", "30", *loop_priority()]
    rig_out, model_out = tmp_path / "rig", tmp_path / "model"
    rig = subprocess.Popen([*common, "--host", "rig", "--out", str(rig_out)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    model = subprocess.Popen([*common, "--host", "model", "--out", str(model_out)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_rig_time(rig_out, 4.0)
        sub = service_pid("substructure", model_out)
        assert sub is not None
        os.kill(rig.pid, signal.SIGKILL)
        rig.wait(timeout=10)
        _, err = model.communicate(timeout=30)
        wait_gone({"substructure": sub}, timeout=2.0)
    finally:
        for p in (rig, model):
            if p.poll() is None:
                p.kill()
    assert model.returncode == 1 and "Traceback" not in err, err
    assert "orchestrating launcher (host rig) is gone" in err or "disappeared" in err, err


def test_a_full_disk_stops_the_test_names_the_cause_and_reports_what_was_logged(
        tmp_path: Path) -> None:
    """The log directory on a 512 KiB tmpfs fills up mid-test: the logger exits naming the
    cause, the launcher e-stops within a second of the last message logged, and the report of
    the data up to then is written (the folder itself is on another file system), marked
    incomplete."""
    import json

    out = tmp_path / "run"
    log_dir = out / "log"
    log_dir.mkdir(parents=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=512k", "tmpfs", str(log_dir)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    try:
        proc = launch(deployment(tmp_path, free_port()), out, 90.0)
        try:
            _, stderr = proc.communicate(timeout=150)
        finally:
            if proc.poll() is None:
                proc.kill()
        from rthm.logs.tools import read_valid

        streams, _ = read_valid(sorted(log_dir.glob("run_*.mcap")))  # unfinished: recovered
        last_logged = max(float(streams[s]["t"].max()) for s in ("sense", "state", "motor_cmd"))
    finally:
        subprocess.run(["umount", "-l", str(log_dir)], check=False)
    assert proc.returncode != 0
    assert "logger" in stderr and "No space left on device" in stderr, stderr
    kpis = json.loads((out / "kpis.json").read_text())
    ended = kpis["ended"]
    assert "logger" in ended["cause"]
    print(f"disk full: last message logged at rig time {last_logged:.2f} s, e-stop at "
          f"{ended['t']:.2f} s")
    assert 2.0 < last_logged < 80.0
    assert 0.0 <= ended["t"] - last_logged <= 1.0
    assert (out / "report.html").exists()
