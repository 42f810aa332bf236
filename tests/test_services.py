"""Service processes on their own: bad configuration, unreachable endpoints, signals."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rthm.cases import resolve
from rthm.config import to_toml

pytestmark = pytest.mark.zenoh


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def service_file(tmp: Path, service: dict[str, object], zenoh: dict[str, object]) -> Path:
    _, cfg = resolve("hybrid_case1")
    path = tmp / "svc.toml"
    path.write_text(to_toml({"service": service, "zenoh": zenoh}, comments=False)
                    + to_toml(cfg.to_dict()))
    return path


def wait_for_token(port: int, rig: str, service: str, proc: subprocess.Popen[str],
                   timeout: float = 30.0) -> None:
    """Until the service's liveliness token is up (it is set up and serving), seen through a
    session connected to its listen endpoint; fails if the process ends first."""
    import zenoh

    from rthm.transport import messages
    from rthm.transport.bus import ZenohSettings

    key = f"rthm/{rig}/{messages.HEALTH_PREFIX}/{service}"
    config = ZenohSettings(mode="peer", connect=(f"tcp/127.0.0.1:{port}",)).zenoh_config()
    until = time.monotonic() + timeout
    while time.monotonic() < until:
        assert proc.poll() is None, proc.communicate()
        try:
            with zenoh.open(config) as session:
                while time.monotonic() < until and proc.poll() is None:
                    if any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5)):
                        return
                    time.sleep(0.05)
        except zenoh.ZError:  # not listening yet
            time.sleep(0.1)
    raise AssertionError(f"{service} never declared {key} within {timeout} s")


def run_service(name: str, path: Path, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", f"rthm.services.{name}", "--config", str(path)],
                          capture_output=True, text=True, timeout=timeout)


def test_a_bad_service_config_is_one_line_and_nonzero(tmp_path: Path) -> None:
    path = service_file(tmp_path, {"rig": "lab", "staleness": -1.0}, {"mode": "peer"})
    done = run_service("actuation", path)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "service.staleness must be > 0 s (got -1.0)" in lines[0]


def test_an_unknown_key_in_a_service_config_is_named(tmp_path: Path) -> None:
    path = service_file(tmp_path, {"rig": "lab", "stalenes": 0.2}, {"mode": "peer"})
    done = run_service("sensing", path)
    assert done.returncode == 2 and "unknown key service.stalenes" in done.stderr


def test_an_unreachable_endpoint_is_one_line_and_nonzero(tmp_path: Path) -> None:
    port = free_port()  # nobody listens here
    path = service_file(tmp_path, {"rig": "lab"}, {
        "mode": "client", "connect": [f"tcp/127.0.0.1:{port}"], "connect_timeout": 1.0,
    })
    done = run_service("estimation", path)
    assert done.returncode == 3
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and f"cannot join Zenoh at tcp/127.0.0.1:{port}" in lines[0]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_service_shuts_down_on_a_signal_within_its_limit(tmp_path: Path, sig: int) -> None:
    port = free_port()
    path = service_file(tmp_path, {"rig": "lab", "stop_timeout": 2.0}, {
        "mode": "peer", "listen": [f"tcp/127.0.0.1:{port}"],
    })
    proc = subprocess.Popen([sys.executable, "-m", "rthm.services.rig", "--config", str(path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_token(port, "lab", "rig", proc)  # up and streaming
        assert proc.poll() is None
        sent = time.monotonic()
        proc.send_signal(sig)
        code = proc.wait(timeout=10)
        took = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 0
    assert took < 2.0 + 3.0  # its stop_timeout plus interpreter teardown


def test_launch_names_a_service_that_never_appears(tmp_path: Path) -> None:
    """A deployment whose model host never starts: the orchestrator gives up and names it."""
    port = free_port()
    dep = tmp_path / "dep.toml"
    dep.write_text(
        f'[deployment]\nrig = "lab"\norchestrator = "rig"\n[zenoh]\nmode = "peer"\n'
        f'hub = "tcp/127.0.0.1:{port}"\n'
        '[hosts.rig]\nservices = ["rig", "sensing", "estimation", "actuation", "logger"]\n'
        '[hosts.model]\nservices = ["substructure"]\n'
    )
    done = subprocess.run(
        [sys.executable, "-m", "rthm.cli", "launch", str(dep), "--host", "rig", "--duration",
         "5", "--startup", "10", "--out", str(tmp_path / "run")],
        capture_output=True, text=True, timeout=120,
    )
    assert done.returncode != 0
    assert "never appeared: substructure" in done.stderr


def test_more_signals_never_cut_the_actuations_safe_hold_short(tmp_path: Path) -> None:
    """SIGTERM starts the safe hold (0.5 s of minimum tension, then disable); a second and a
    third signal during that hold (an operator's repeated Ctrl-C) do not cut it short: the
    hold runs to its end, the last motor command is the disable, and the process exits 0."""
    import threading

    import zenoh

    from rthm.transport import messages
    from rthm.transport.bus import ZenohSettings

    port = free_port()
    rig = f"hurry{port}"
    path = service_file(tmp_path, {"rig": rig, "stop_timeout": 3.0, "safe_hold": 0.5}, {
        "mode": "peer", "listen": [f"tcp/127.0.0.1:{port}"],
    })
    zs = ZenohSettings(mode="peer", connect=(f"tcp/127.0.0.1:{port}",))
    commands: list[dict[str, object]] = []
    stop = threading.Event()
    proc = subprocess.Popen([sys.executable, "-m", "rthm.services.actuation", "--config",
                             str(path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        wait_for_token(port, rig, "actuation", proc)  # its session listens, set up
        with zenoh.open(zs.zenoh_config()) as session:
            sub = session.declare_subscriber(
                f"rthm/{rig}/motor_cmd",
                lambda s: commands.append(messages.decode("motor_cmd", s.payload.to_bytes())))
            predicted = session.declare_publisher(f"rthm/{rig}/predicted")
            control = session.declare_publisher(f"rthm/{rig}/control")

            def feed() -> None:
                k = 0
                while not stop.wait(0.02):
                    predicted.put(messages.encode(
                        "predicted", seq=k, t=0.02 * k, theta_w=0.0, theta_w_pred=0.0,
                        x_P_hat=0.24, x_pred=0.24, force_hat=4.9, force_meas=4.9, theta_M=0.7,
                        horizon=0.046, horizon_sub=0.046))
                    k += 1

            feeder = threading.Thread(target=feed, daemon=True)
            feeder.start()
            deadline = time.monotonic() + 20.0
            while not any(c["enabled"] for c in commands) and time.monotonic() < deadline:
                control.put(messages.encode("control", seq=0, t=0.0, command="arm",
                        source="test", run=""))
                time.sleep(0.3)
            assert any(c["enabled"] for c in commands), proc.stderr.read() if proc.poll() else ""
            proc.send_signal(signal.SIGTERM)
            time.sleep(0.1)  # inside the 0.5 s hold
            assert commands[-1]["enabled"]
            sent = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            proc.send_signal(signal.SIGINT)
            code = proc.wait(timeout=10)
            took = time.monotonic() - sent
            until = time.monotonic() + 3.0  # the last message's way here: the disable
            while commands[-1]["enabled"] and time.monotonic() < until:
                time.sleep(0.01)
            stop.set()
            feeder.join()
            sub.undeclare()
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert code == 0, proc.stderr.read()
    assert 0.25 < took < 3.0  # the rest of the 0.5 s hold, not an exit at once
    held = [c for c in commands if c["state"] == "stopped" and c["enabled"]]
    assert held and held[-1]["t"] - held[0]["t"] >= 0.3  # minimum tension held to the end
    assert commands[-1]["enabled"] is False
    assert commands[-1]["state"] == "stopped"


def test_launch_refuses_hosts_that_run_another_configuration(tmp_path: Path) -> None:
    """The model host's launcher got another --set: the orchestrator queries every service's
    configuration before arming, names the service and the first key that differs, and stops
    there (it never sends arm)."""
    port = free_port()
    dep = tmp_path / "dep.toml"
    dep.write_text(
        f'[deployment]\nrig = "cfg{port}"\norchestrator = "rig"\n[zenoh]\nmode = "peer"\n'
        f'hub = "tcp/127.0.0.1:{port}"\n'
        '[hosts.rig]\nservices = ["rig", "sensing", "estimation", "actuation", "logger"]\n'
        '[hosts.model]\nservices = ["substructure"]\n'
    )
    common = [sys.executable, "-m", "rthm.cli", "launch", str(dep), "--case", "hybrid_case1",
              "--duration", "5", "--startup", "12"]
    rig = subprocess.Popen([*common, "--host", "rig", "--out", str(tmp_path / "rig")],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    model = subprocess.Popen([*common, "--host", "model", "--out", str(tmp_path / "model"),
                              "--set", "substructure.zeta_N=0.05"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _, err = rig.communicate(timeout=90)
    finally:
        for p in (rig, model):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    assert rig.returncode != 0
    assert "service substructure runs another configuration (substructure.zeta_N = 0.05 " \
           "there" in err, err[-2000:]
    log = (tmp_path / "rig" / "logs" / "actuation.log")
    assert "Traceback" not in log.read_text()
