"""Two hosts in two Linux network namespaces, joined by a veth pair, with the delay proxy.

Namespace A (10.231.X.1) is the rig host: its launcher is the Zenoh router and runs rig,
sensing, estimation, actuation and logger as clients. Namespace B (10.231.X.2) is the model
host: the substructure and its launcher connect to a :mod:`rthm.tools.delayproxy` on B's loopback,
which forwards over the veth pair to A's router, adding 10 ms each way. Case I for 30 s; both
launchers must exit 0 and the rig host must write the report and finite KPIs. Needs root and
``ip netns``; skipped with the reason otherwise. The namespaces (and with them the veth pair)
and every process the test started are removed by PID in a ``finally``.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_distributed import loop_priority

pytestmark = [pytest.mark.zenoh]

DURATION = 20.0  # s
STARTUP = 30.0  # s: the longest wait for the services
DELAY = 0.010  # s each way
ROUTER_PORT = 7447  # inside namespace A: nothing else listens there
PROXY_PORT = 7448  # on B's loopback


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check,
                          timeout=30.0)


class Namespaces:
    """Two namespaces joined by a veth pair, named after this process (``rthmA<pid>``)."""

    def __init__(self) -> None:
        pid = os.getpid()
        self.a, self.b = f"rthmA{pid}", f"rthmB{pid}"
        self.veth_a, self.veth_b = f"rvA{pid}", f"rvB{pid}"
        subnet = f"10.231.{pid % 256}"
        self.addr_a, self.addr_b = f"{subnet}.1", f"{subnet}.2"
        self.made: list[str] = []

    def create(self) -> None:
        for ns in (self.a, self.b):
            ip("netns", "add", ns)
            self.made.append(ns)
        ip("link", "add", self.veth_a, "netns", self.a, "type", "veth", "peer", "name",
           self.veth_b, "netns", self.b)
        for ns, dev, addr in ((self.a, self.veth_a, self.addr_a),
                              (self.b, self.veth_b, self.addr_b)):
            ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            ip("-n", ns, "link", "set", dev, "up")
            ip("-n", ns, "link", "set", "lo", "up")

    def exec(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def remove(self) -> None:
        """Kill what is left in our namespaces (by PID: only processes this test started),
        then delete them; the veth pair goes with them."""
        for ns in self.made:
            pids = ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            ip("netns", "del", ns, check=False)
        self.made.clear()


@pytest.fixture
def namespaces() -> Iterator[Namespaces]:
    if sys.platform != "linux" or shutil.which("ip") is None:
        pytest.skip("needs Linux with iproute2 (`ip netns`)")
    if os.geteuid() != 0:
        pytest.skip("needs root to create network namespaces")
    ns = Namespaces()
    try:
        try:
            ns.create()
        except subprocess.CalledProcessError as exc:
            pytest.skip(f"cannot create network namespaces: {exc.stderr.strip()}")
        yield ns
    finally:
        ns.remove()


def end(proc: subprocess.Popen[str], sig: int = signal.SIGINT) -> None:
    """End a process this test started, by PID (SIGINT lets a launcher stop its services)."""
    if proc.poll() is not None:
        return
    proc.send_signal(sig)
    try:
        proc.wait(15.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def test_two_hosts_in_network_namespaces_through_the_delay_proxy(
        namespaces: Namespaces, tmp_path: Path) -> None:
    ns = namespaces
    dep = tmp_path / "two-host.toml"
    dep.write_text(
        f'[deployment]\nrig = "lab"\norchestrator = "rig"\n'
        f'[zenoh]\nmode = "client"\nhub = "tcp/{ns.addr_a}:{ROUTER_PORT}"\nrouter = true\n'
        'lease = 1.0\n'
        '[hosts.rig]\nservices = ["rig", "sensing", "estimation", "actuation", "logger"]\n'
        f'[hosts.model]\nservices = ["substructure"]\n'
        f'connect = "tcp/127.0.0.1:{PROXY_PORT}"\n'
    )
    out_rig, out_model = tmp_path / "rig", tmp_path / "model"
    py = [sys.executable, "-m"]
    # the multi-degree-of-freedom model across the two hosts (issue 12, acceptance 4)
    common = ["--case", "hybrid_two_body", "--duration", str(DURATION), "--startup", str(STARTUP),
              *loop_priority()]
    procs: list[subprocess.Popen[str]] = []

    def start(ns_name: str, *args: str) -> subprocess.Popen[str]:
        p = subprocess.Popen([*ns.exec(ns_name), *py, *args], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        procs.append(p)
        return p

    try:
        proxy = start(ns.b, "rthm.tools.delayproxy", "--listen", f"127.0.0.1:{PROXY_PORT}",
                      "--target", f"{ns.addr_a}:{ROUTER_PORT}", "--delay", str(DELAY))
        assert proxy.stdout is not None
        banner = proxy.stdout.readline()  # printed once it listens
        assert "->" in banner, proxy.stderr.read() if proxy.stderr else ""
        rig = start(ns.a, "rthm.cli", "launch", str(dep), "--host", "rig", "--out",
                    str(out_rig), *common)
        # at once: the model launcher's client retries its connection for 5 s, and starting
        # both together leaves the whole start-up window to the services' imports
        model = start(ns.b, "rthm.cli", "launch", str(dep), "--host", "model", "--out",
                      str(out_model), *common)
        rig_out, rig_err = rig.communicate(timeout=STARTUP + DURATION + 120.0)
        _, model_err = model.communicate(timeout=30.0)
        end(proxy, signal.SIGTERM)
        proxy_out, _ = proxy.communicate(timeout=10.0)
    finally:
        for p in reversed(procs):
            end(p)
    print(f"\n{rig_out}\nmodel host: {model_err.strip()}\n{proxy_out.strip()}")
    assert rig.returncode == 0, rig_err[-3000:]
    assert model.returncode == 0, model_err[-3000:]
    assert (out_rig / "report.html").is_file()
    kpis = json.loads((out_rig / "kpis.json").read_text())
    assert math.isfinite(kpis["x_P_nrmse"])
    # its baseline's three coupled modes, each in the per-mode table (the low one needs a
    # longer record than the test: named as not judged)
    modes = kpis["validity"]["modes"]
    assert [round(m["freq_model"], 3) for m in modes] == [0.09, 0.331, 0.529]
    assert sum(m["judged"] for m in modes) >= 2
    assert math.isfinite(kpis["x_N_nrmse"])
    report = (out_rig / "report.html").read_text()
    assert "Validity per mode" in report
    assert all(f"<tr><td>{i}</td>" in report for i in (1, 2, 3))
    # the proxy was in the loop: the force reference came back at least 2·delay late
    assert kpis["latency"]["median"] >= 2 * DELAY
    counts = re.search(r"(\d+) connection\(s\), (\d+) bytes up, (\d+) bytes down", proxy_out)
    assert counts is not None, proxy_out
    connections, up, down = map(int, counts.groups())
    assert connections >= 2 and up > 0 and down > 0  # the substructure and its launcher
    assert (out_model / "logs" / "substructure.log").is_file()
    # the model host's launcher says what it does and why it ends
    assert "host model runs substructure" in model_err and "following it" in model_err
    assert "the orchestrator stopped the test" in model_err, model_err
