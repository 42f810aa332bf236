"""``rthm launch``: start a deployment's services on this host, run a case, collect outputs.

A deployment file (TOML) names the rig, the Zenoh topology and which services run on which
host::

    [deployment]
    rig = "lab"                    # key expressions rthm/lab/...
    orchestrator = "local"         # the host whose launcher arms, starts and stops the test
    [zenoh]
    mode = "peer"                  # services' mode: peer (embedded default) or client
    hub = "tcp/127.0.0.1:7447"     # the orchestrator's launcher listens here
    router = false                 # true: that session is a Zenoh router, services are clients
    [hosts.local]
    services = ["rig", "sensing", "estimation", "substructure", "actuation", "logger"]
    listen = "tcp/127.0.0.1:0"     # where this host's services listen (peer mode)
    connect = "tcp/127.0.0.1:7448" # optional: this host's services (and launcher) connect here
                                   # instead of the hub, e.g. a delay proxy in front of it

The orchestrating launcher picks the rig clock's epoch, waits until every service of the
deployment (on any host) has declared its liveliness token, arms, starts at rig time 0, stops
after the case's duration, and builds the same outputs as ``rthm run`` from the logger's MCAP
file. A launcher on another host (``--host NAME``) starts its services and ends them when the
orchestrator stops the test. If a service dies or never appears, everything is stopped and the
launcher exits non-zero naming it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

from rthm import messages
from rthm.bus import (
    LAUNCHER_ENV,
    SERVICE_NAMES,
    SHUTDOWN_MARGIN,
    ServiceSettings,
    ZenohSettings,
    settings_from_dict,
)
from rthm.config import Config, ConfigError, to_toml
from rthm.rig.hardware import (
    VIRTUAL,
    HardwareConfig,
    calibration_overrides,
    hardware_from_dict,
    require_ports,
)
from rthm.security import access_policy, check_folder


@dataclass(frozen=True)
class Host:
    name: str
    services: tuple[str, ...]
    listen: str = "tcp/127.0.0.1:0"
    connect: str | None = None  # endpoint this host's sessions connect to (default: the hub)
    # the host's processes: one service each, or several joined by "+" in the deployment
    # ("sensing+estimation+actuation": one process, one Zenoh session, no network hop between)
    processes: tuple[tuple[str, ...], ...] = ()

    def __post_init__(self) -> None:
        if not self.processes:
            object.__setattr__(self, "processes", tuple((s,) for s in self.services))


@dataclass(frozen=True)
class Deployment:
    rig: str
    orchestrator: str
    mode: str
    hub: str
    router: bool
    hosts: dict[str, Host] = field(default_factory=dict)
    lease: float = 1.0
    # [settings.SERVICE] tables ("*" for every service): service settings, under --service-set
    settings: dict[str, dict[str, Any]] = field(default_factory=dict)
    # [hardware]: the rig backend the rig service runs (no table: the virtual rig)
    hardware: HardwareConfig = VIRTUAL
    # [security]: the folder of `rthm certs` (mutual TLS on every link), and whether the
    # router enforces the generated access policy; None: plain TCP (the loopback default)
    certs: Path | None = None
    acl: bool = True

    def process_of(self, service: str) -> str:
        """The name of the process (its identity) that runs ``service``."""
        for host in self.hosts.values():
            for members in host.processes:
                if service in members:
                    return "+".join(members)
        raise KeyError(service)

    def processes(self) -> list[str]:
        return ["+".join(m) for h in self.hosts.values() for m in h.processes]

    def tls(self, role: str) -> dict[str, str]:
        """The [zenoh] TLS keys of a session of ``role`` (empty without security)."""
        if self.certs is None:
            return {}
        return {"tls_ca": str(self.certs / "ca.pem"), "tls_cert": str(self.certs / f"{role}.pem"),
                "tls_key": str(self.certs / f"{role}.key")}

    def all_services(self) -> list[str]:
        return [s for h in self.hosts.values() for s in h.services]


_ENDPOINT = re.compile(r"(tcp|tls|udp|quic|ws)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):(\d{1,5})")


def _is_endpoint(value: Any) -> bool:
    """A Zenoh locator: ``PROTOCOL/HOST:PORT`` (``tcp/127.0.0.1:7447``), port 0-65535."""
    if not isinstance(value, str):
        return False
    m = _ENDPOINT.fullmatch(value)
    return m is not None and int(m.group(3)) <= 65535


def load_deployment(path: Path, hardware: dict[str, Any] | None = None) -> Deployment:
    """A deployment file, checked whole; ``hardware`` overrides keys of its ``[hardware]``
    table (``rthm launch --set-hardware``)."""
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"no such deployment file: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    known = {"deployment": {"rig", "orchestrator"},
             "zenoh": {"mode", "hub", "router", "lease"}}
    for top in data:
        if top not in (*known, "hosts", "settings", "hardware", "security"):
            raise ConfigError(f"{path}: unknown table [{top}] (known: deployment, zenoh, "
                              "hosts, settings, hardware, security)")
    for top, keys in known.items():
        if not isinstance(data.get(top, {}), dict):
            raise ConfigError(f"{path}: [{top}] must be a table")
        for key in data.get(top, {}):
            if key not in keys:
                raise ConfigError(f"{path}: unknown key {top}.{key} (known: "
                                  f"{', '.join(sorted(keys))})")
    dep = data.get("deployment", {})
    z = data.get("zenoh", {})
    rig = dep.get("rig", "lab")
    if not isinstance(rig, str) or not re.fullmatch(r"[A-Za-z0-9_-]+", rig):
        raise ConfigError(f"deployment.rig must be a plain name (letters, digits, _ and -; it "
                          f"is part of every key expression) (got {rig!r})")
    if not isinstance(data.get("hosts", {}), dict):
        raise ConfigError(f"{path}: hosts must be tables [hosts.NAME]")
    hosts: dict[str, Host] = {}
    for name, h in data.get("hosts", {}).items():
        if not isinstance(h, dict):
            raise ConfigError(f"{path}: hosts.{name} must be a table")
        if not re.fullmatch(r"[A-Za-z0-9_-]+", name):
            raise ConfigError(f"{path}: host name {name!r} must be a plain name")
        for key in h:
            if key not in ("services", "listen", "connect"):
                raise ConfigError(f"{path}: unknown key hosts.{name}.{key} (known: services, "
                                  "listen, connect)")
        listen = h.get("listen", "tcp/127.0.0.1:0")
        if not _is_endpoint(listen):
            raise ConfigError(f"hosts.{name}.listen must be an endpoint string such as "
                              f"\"tcp/127.0.0.1:0\" (got {listen!r})")
        entries = h.get("services", ())
        if not isinstance(entries, list | tuple) or not all(isinstance(e, str) for e in entries):
            raise ConfigError(f"hosts.{name}.services must be a list of service names "
                              f"(got {entries!r})")
        processes = tuple(tuple(entry.split("+")) for entry in entries)
        services = tuple(s for group in processes for s in group)
        for s in services:
            if s not in SERVICE_NAMES:
                raise ConfigError(f"hosts.{name}.services: unknown service {s!r} "
                                  f"(known: {', '.join(SERVICE_NAMES)}; join several into "
                                  f"one process with +)")
        connect = h.get("connect")
        if connect is not None and not _is_endpoint(connect):
            raise ConfigError(f"hosts.{name}.connect must be an endpoint string such as "
                              f"\"tcp/127.0.0.1:7448\" (got {connect!r})")
        hosts[name] = Host(name, services, listen, connect, processes)
    if not hosts:
        raise ConfigError(f"{path}: no [hosts.NAME] table")
    everything = [s for h in hosts.values() for s in h.services]
    for s in SERVICE_NAMES:
        if everything.count(s) != 1:
            raise ConfigError(f"{path}: service {s!r} must run on exactly one host "
                              f"(found {everything.count(s)})")
    orchestrator = dep.get("orchestrator", next(iter(hosts)))
    if not isinstance(orchestrator, str) or orchestrator not in hosts:
        raise ConfigError(f"deployment.orchestrator {orchestrator!r} is not a host")
    mode = z.get("mode", "peer")
    if mode not in ("peer", "client"):
        raise ConfigError(f"zenoh.mode must be peer or client (got {mode!r})")
    settings = data.get("settings", {})
    if not isinstance(settings, dict):
        raise ConfigError(f"{path}: settings must be tables [settings.SERVICE]")
    for name, table in settings.items():
        if name != "*" and name not in SERVICE_NAMES:
            raise ConfigError(f"{path}: [settings.{name}]: unknown service (known: "
                              f"{', '.join(SERVICE_NAMES)}, or \"*\" for all)")
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: settings.{name} must be a table of service settings")
    table = data.get("hardware")
    if hardware:
        table = {**(table if isinstance(table, dict) else {}), **hardware}
    hardware_config = VIRTUAL
    if table is not None:
        hardware_config = hardware_from_dict(table, base=path.parent)
        if hardware_config.backend == "serial":
            require_ports(hardware_config)
    hub = z.get("hub", "tcp/127.0.0.1:7447")
    router = z.get("router", False)
    if not isinstance(router, bool):
        raise ConfigError(f"zenoh.router must be true or false (got {router!r})")
    security = data.get("security")
    certs, acl = None, True
    if security is not None:
        if not isinstance(security, dict) or set(security) - {"certs", "acl"}:
            raise ConfigError(f"{path}: [security] takes certs = \"FOLDER\" and acl = true/false "
                              f"(got {security!r})")
        folder, acl = security.get("certs"), security.get("acl", True)
        if not isinstance(folder, str) or not folder:
            raise ConfigError("security.certs must be the folder `rthm certs` wrote")
        if not isinstance(acl, bool):
            raise ConfigError(f"security.acl must be true or false (got {acl!r})")
        certs = (path.parent / folder).resolve()
        if not (isinstance(hub, str) and hub.startswith("tls/")):
            raise ConfigError(f"with [security], zenoh.hub must be a tls/ endpoint (got {hub!r})")
        if not router or mode != "client":
            raise ConfigError("with [security], the orchestrator's launcher must be the router "
                              "(zenoh.router = true) and the services its clients (zenoh.mode = "
                              "\"client\"): the router is where the access policy is enforced")
        for name, host in hosts.items():
            if host.connect is not None and not host.connect.startswith("tls/"):
                raise ConfigError(f"with [security], hosts.{name}.connect must be a tls/ "
                                  f"endpoint (got {host.connect!r})")
    lease = z.get("lease", 1.0)
    if isinstance(lease, bool) or not isinstance(lease, int | float) or not 0.01 <= lease <= 60:
        raise ConfigError(f"zenoh.lease must be a number of seconds in [0.01, 60] (got "
                          f"{lease!r})")
    if not _is_endpoint(hub):
        raise ConfigError(f"zenoh.hub must be an endpoint such as \"tcp/127.0.0.1:7447\" "
                          f"(got {hub!r})")
    return Deployment(
        rig=rig, orchestrator=orchestrator, mode=mode,
        hub=hub, router=router, hosts=hosts, lease=float(lease),
        settings={k: dict(v) for k, v in settings.items()}, hardware=hardware_config,
        certs=certs, acl=acl,
    )


LAUNCHER_KEYS = ("rig", "epoch", "out", "run")
"""Service settings the launcher sets itself (from the deployment and its clock)."""
CONFIG_WAIT = 5.0  # s a service may take to answer its configuration query, token seen
CAUSE_WAIT = 2.0  # s the launcher waits, after the actuation went safe, for a dying service


def service_settings(dep: Deployment, overrides: dict[str, dict[str, Any]]
                     ) -> dict[str, dict[str, Any]]:
    """Each service's settings: the deployment's ``[settings."*"]``, then its
    ``[settings.NAME]``, then the command line's ``*.key`` and ``NAME.key`` (later wins);
    checked for every service of the deployment before anything starts."""
    for source, tables in (("deployment [settings]", dep.settings), ("--service-set", overrides)):
        for name, table in tables.items():
            if name != "*" and name not in SERVICE_NAMES:
                raise ConfigError(f"{source}: unknown service {name!r} (known: "
                                  f"{', '.join(SERVICE_NAMES)}, or * for all)")
            for key in table:
                if key in LAUNCHER_KEYS:
                    raise ConfigError(f"{source}: {name}.{key} is set by the launcher")
    merged: dict[str, dict[str, Any]] = {}
    for name in dep.all_services():
        table = {**dep.settings.get("*", {}), **dep.settings.get(name, {}),
                 **overrides.get("*", {}), **overrides.get(name, {})}
        try:
            settings_from_dict({"service": table})
        except (ConfigError, TypeError) as exc:
            raise ConfigError(f"settings of service {name}: {exc}") from None
        merged[name] = table
    return merged


def _service_file(
    out: Path, name: str, dep: Deployment, host: Host, config: Config, epoch: float,
    extra: dict[str, Any], run: str = "",
) -> Path:
    service = {"rig": dep.rig, "epoch": epoch, "out": str(out), "run": run,
               **extra.get("*", {}), **extra.get(name, {})}
    zen = {
        "mode": dep.mode,
        "connect": [host.connect or dep.hub],
        "listen": [host.listen] if dep.mode == "peer" else [],
        "lease": dep.lease,
        **dep.tls(dep.process_of(name)),
    }
    tables: dict[str, Any] = {"service": service, "zenoh": zen}
    if name == "rig" and dep.hardware != VIRTUAL:
        tables["hardware"] = dataclasses.asdict(dep.hardware)
    text = to_toml(tables, comments=False) + to_toml(config.to_dict())
    path = out / "services" / f"{name}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


class Interrupted(Exception):
    """The launcher was told to stop (SIGINT, SIGTERM): the test ends, the rig made safe."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


LAUNCHER_TOKEN = "launcher"
"""``rthm/<rig>/launcher/<host>``: the liveliness token of each host's launcher (not under
``health/``: a launcher is not one of the deployment's services)."""


class Launcher:
    """Runs one host's share of a deployment; orchestrates the test on the orchestrator."""

    def __init__(
        self, dep: Deployment, host: str, config: Config, out: Path, *,
        startup: float = 20.0, service_settings: dict[str, Any] | None = None,
        status_line: bool | None = None, lock_fd: int | None = None,
    ) -> None:
        self.lock_fd = lock_fd
        if host not in dep.hosts:
            raise ConfigError(f"--host {host!r} is not in the deployment "
                              f"(hosts: {', '.join(dep.hosts)})")
        self.dep, self.host, self.config, self.out = dep, dep.hosts[host], config, out
        if dep.certs is not None:  # this host's identities, before anything starts
            check_folder(dep.certs, ["+".join(m) for m in self.host.processes]
                         + ["router" if host == dep.orchestrator else "launcher"])
        self.orchestrating = host == dep.orchestrator
        self.startup = startup
        self.extra = service_settings or {}
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.status_line = sys.stderr.isatty() and not os.environ.get("CI") \
            if status_line is None else status_line
        self.alive: set[str] = set()
        self.lost: list[str] = []
        self._lock = threading.Lock()
        self.stopped = threading.Event()
        self.latest: dict[str, dict[str, Any]] = {}
        self.control_seq = 0
        # the run's id: the services of this host refuse an arm or start of another run
        self.run_id = f"{int(time.time())}-{os.getpid()}"
        self.source = f"orchestrator@{host}" if host == dep.orchestrator else f"launcher@{host}"
        self.foreign_stop: str | None = None  # a stop or estop someone else sent
        self.orchestrator_seen = threading.Event()
        self.orchestrator_gone = threading.Event()  # its launcher's token went away
        self.problem: str | None = None  # what ended the test early
        self.ended_at = math.nan  # rig time of that end

    # -- processes -------------------------------------------------------------------------
    def _spawn(self, members: tuple[str, ...], paths: list[Path]) -> None:
        name = "+".join(members)
        logs = self.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        err = (logs / f"{name}.log").open("wb")
        if len(members) == 1:
            argv = ["-m", f"rthm.services.{name}", "--config", str(paths[0])]
        else:
            argv = ["-m", "rthm.cli", "service", name,
                    *(a for path in paths for a in ("--config", str(path)))]
        # its own session, so that a Ctrl-C at the terminal reaches only this launcher, which
        # stops the services in their safe order; bound to this launcher's life all the same
        # (rthm.bus.bind_to_launcher: a SIGKILLed launcher leaves no service behind)
        self.procs[name] = subprocess.Popen(
            [sys.executable, *argv], stdout=err, stderr=subprocess.STDOUT,
            start_new_session=True, env={**os.environ, LAUNCHER_ENV: str(os.getpid())},
            # the --out folder's lock: held until the last service is gone, too
            pass_fds=(self.lock_fd,) if self.lock_fd is not None else (),
        )

    def _process_of(self, service: str) -> str | None:
        """The key in :attr:`procs` of the process running ``service`` on this host."""
        for name in self.procs:
            if service in name.split("+"):
                return name
        return None

    def _terminate(self, names: list[str], timeout: float = 5.0) -> None:
        for name in names:
            p = self.procs.get(name)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for name in names:
            p = self.procs.get(name)
            if p is None:
                continue
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def _grace(self, process: str | None) -> float:
        """s a process may take to shut down before it forces itself out (rthm.bus), plus a
        second: the launcher waits that long before it kills it."""
        if process is None:
            return 0.0
        timeouts = [float(self.extra.get(m, {}).get("stop_timeout", ServiceSettings.stop_timeout))
                    for m in process.split("+")]
        return sum(timeouts) + SHUTDOWN_MARGIN + 1.0

    def _log_tail(self, name: str) -> str:
        """What a service that died said last about why: its last ERROR record (the last line
        of its traceback, if one follows), not a warning logged while it shut down (a late
        answer the driver discarded after the fault); else its log's last line."""
        path = self.out / "logs" / f"{name}.log"
        try:
            lines = path.read_text(errors="replace").strip().splitlines()
        except FileNotFoundError:
            return ""
        return cause_line(lines)

    # -- zenoh -----------------------------------------------------------------------------
    def _session(self) -> Any:
        dep = self.dep
        policy = None
        if self.orchestrating:
            zs = ZenohSettings(mode="router" if dep.router else "peer",
                               listen=(dep.hub,), lease=dep.lease, **dep.tls("router"))
            if dep.certs is not None and dep.acl:
                policy = access_policy(dep.rig, dep.processes(),
                                       [h for h in dep.hosts if h != dep.orchestrator])
        else:
            zs = ZenohSettings(mode=dep.mode, connect=(self.host.connect or dep.hub,),
                               lease=dep.lease,
                               listen=(self.host.listen,) if dep.mode == "peer" else (),
                               **dep.tls("launcher"))
        try:
            return zenoh.open(zs.zenoh_config(access_control=policy))
        except Exception as exc:
            where = self.dep.hub if self.orchestrating else self.host.connect or self.dep.hub
            raise ConfigError(f"cannot open Zenoh at {where}: {exc}") from None

    def _on_liveliness(self, sample: Any) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            elif name in self.alive:
                self.alive.discard(name)
                self.lost.append(name)

    def _on_orchestrator(self, sample: Any) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.orchestrator_seen.set()
        elif self.orchestrator_seen.is_set():
            self.orchestrator_gone.set()

    def _on_stream(self, sample: Any) -> None:
        key = str(sample.key_expr)
        try:
            stream = messages.stream_of(key)
            if stream in ("latency", "motor_cmd", "control", "actuator"):
                msg = messages.decode(stream, sample.payload.to_bytes())
                self.latest[stream] = msg
                if stream == "control" and msg["command"] in ("stop", "estop"):
                    self.stopped.set()
                    if msg["source"] != self.source and self.foreign_stop is None:
                        source = re.sub(r"[^\x20-\x7e]", "?", msg["source"])[:80]
                        self.foreign_stop = f"{msg['command']} from {source!r}"
        except messages.DecodeError:
            pass

    def _control(self, publisher: Any, command: str, t: float) -> None:
        publisher.put(messages.encode("control", seq=self.control_seq, t=t, command=command,
                                      source=self.source, run=self.run_id))
        self.control_seq += 1

    def _dead(self) -> str | None:
        for name, p in self.procs.items():
            if p.poll() is not None and name not in self.finished_ok:
                return f"service {name} exited with code {p.returncode}: {self._log_tail(name)}"
        with self._lock:
            local = {s for key in self.procs for s in key.split("+")}
            remote_lost = [n for n in self.lost if n not in local]
        if remote_lost:
            return f"service {remote_lost[0]} disappeared (liveliness token lost)"
        return None

    def _went_safe(self) -> str | None:
        """The actuation left 'running' on its own (stale reference, dead upstream)."""
        cmd = self.latest.get("motor_cmd")
        if cmd is None or cmd["state"] not in ("safe", "stopped"):
            return None
        reason = "?"
        try:
            reason = str(status_of(self.session, self.dep.rig, "actuation").get("reason", "?"))
        except TimeoutError:
            pass
        return f"actuation went to its safe state at t = {cmd['t']:.2f} s ({reason})"

    def _print_status(self, t: float, duration: float) -> None:
        if not self.status_line:
            return
        lat = self.latest.get("latency", {})
        cmd = self.latest.get("motor_cmd", {})
        act = self.latest.get("actuator", {})
        line = (f"\r t {t:7.1f}/{duration:.0f} s  state {cmd.get('state', '-'):>9}  "
                f"latency {1e3 * lat.get('latency', math.nan):6.1f} ms  "
                f"in use {1e3 * lat.get('age', math.nan):5.1f} ms  "
                f"actuator {1e3 * act.get('delay', math.nan):5.1f} ms  "
                f"horizon+ {1e3 * lat.get('latency_smoothed', math.nan):5.1f} ms  "
                f"force {cmd.get('force_ref', math.nan):6.2f} N ")
        sys.stderr.write(line)
        sys.stderr.flush()

    # -- the run ---------------------------------------------------------------------------
    def run(self, duration: float) -> int:
        self.finished_ok: set[str] = set()
        session = self._session()
        self.session = session
        with session:
            token_sub = session.liveliness().declare_subscriber(
                f"rthm/{self.dep.rig}/{messages.HEALTH_PREFIX}/*", self._on_liveliness,
                history=True,
            )
            # only the streams the launcher reads: on the orchestrator this session is the
            # router, and every Python callback here holds up the routing of that message
            stream_subs = [session.declare_subscriber(messages.STREAMS[s].key(self.dep.rig),
                                                      self._on_stream)
                           for s in ("latency", "motor_cmd", "control", "actuator")]
            control = session.declare_publisher(
                messages.STREAMS["control"].key(self.dep.rig),
                congestion_control=zenoh.CongestionControl.BLOCK, express=True,
            )
            # the other hosts' launchers end their services when this one goes
            self._token = session.liveliness().declare_token(
                f"rthm/{self.dep.rig}/{LAUNCHER_TOKEN}/{self.host.name}")
            orchestrator_sub = None
            if not self.orchestrating:
                orchestrator_sub = session.liveliness().declare_subscriber(
                    f"rthm/{self.dep.rig}/{LAUNCHER_TOKEN}/{self.dep.orchestrator}",
                    self._on_orchestrator, history=True)
            epoch = time.monotonic() + self.startup
            if not self.orchestrating:
                epoch = 0.0  # services here use only the sample times in the messages
            signals: list[int] = []

            cleaning = threading.Event()

            def on_signal(signum: int, frame: Any) -> None:
                # the first ends the test; later ones, and any once the clean-up has begun,
                # never cut it short (an operator's repeated Ctrl-C must not leave services
                # or an enabled motor)
                signals.append(signum)
                if len(signals) == 1 and not cleaning.is_set():
                    raise Interrupted(signum)
                print(f"\nrthm launch: {signal.Signals(signum).name} again: still making the "
                      "rig safe and stopping the services (a few seconds)", file=sys.stderr)

            previous = {sig: signal.signal(sig, on_signal)
                        for sig in (signal.SIGINT, signal.SIGTERM)}
            code = 1
            try:
                for members in self.host.processes:
                    self._spawn(members, [
                        _service_file(self.out, name, self.dep, self.host, self.config, epoch,
                                      self.extra, self.run_id if self.orchestrating else "")
                        for name in members])
                code = self._orchestrate(control, epoch, duration) if self.orchestrating \
                    else self._follow()
            except Interrupted as exc:
                if self.orchestrating and self.problem is None:
                    self.problem = f"interrupted by {exc} at the launcher"
                    self.ended_at = time.monotonic() - epoch
                raise
            finally:
                cleaning.set()
                if self.orchestrating and code != 0:
                    # on every way out but a normal stop, every host's actuation goes safe
                    try:
                        self._control(control, "estop", time.monotonic() - epoch)
                    except Exception:  # the session may be gone; the local SIGTERMs remain
                        pass
                # the actuation first, given its stop time to hold and disable, then the rest
                first = self._process_of("actuation")
                self._terminate([first] if first else [], timeout=max(8.0, self._grace(first)))
                order: list[str] = []
                for service in ("substructure", "estimation", "sensing", "rig"):
                    key = self._process_of(service)
                    if key is not None and key != first and key not in order:
                        order.append(key)
                self._terminate(order, timeout=max([5.0, *map(self._grace, order)]))
                rest = [n for n in self.procs if n not in order and n != first]
                self._terminate(rest, timeout=max([5.0, *map(self._grace, rest)]))
                failed = [(n, p.returncode) for n, p in self.procs.items()
                          if p.returncode not in (0, None)]
                if self.orchestrating and code == 0 and failed and sys.exc_info()[0] is None:
                    # the test ran to its end, but a service failed on the way out (the
                    # logger: the log may lack its end): not a clean run
                    name, rc = failed[0]
                    self.problem = (f"service {name} exited with code {rc} while stopping: "
                                    f"{self._log_tail(name)}")
                    self.ended_at = duration
                    print(f"rthm launch: {self.problem}", file=sys.stderr)
                    code = 1
                for sig, handler in previous.items():
                    signal.signal(sig, handler)
                if self.status_line:
                    sys.stderr.write("\n")
                if orchestrator_sub is not None:
                    orchestrator_sub.undeclare()
                self._token.undeclare()
                token_sub.undeclare()
                for sub in stream_subs:
                    sub.undeclare()
                control.undeclare()
        return code

    def _wait_alive(self, deadline: float) -> str | None:
        wanted = set(self.dep.all_services())
        while time.monotonic() < deadline:
            dead = self._dead()
            if dead:
                return dead
            with self._lock:
                missing = wanted - self.alive
            if not missing:
                return None
            time.sleep(0.05)
        with self._lock:
            never = sorted(wanted - self.alive)
        return f"service(s) never appeared: {', '.join(never)}"

    def _orchestrate(self, control: Any, epoch: float, duration: float) -> int:
        clock = lambda: time.monotonic() - epoch  # noqa: E731 - the rig clock
        problem = self._wait_alive(epoch - 1.0) or self._check_configs()
        if problem:
            print(f"rthm launch: {problem}", file=sys.stderr)
            return 1
        while clock() < -1.0:
            time.sleep(0.01)
        self._control(control, "arm", clock())
        while clock() < 0.0:
            time.sleep(0.001)
        self._control(control, "start", clock())
        problem = None
        while clock() < duration:
            problem = self._dead()
            if problem:
                break
            if self.foreign_stop is not None:
                problem = f"{self.foreign_stop} (not this launcher)"
                break
            problem = self._went_safe()
            if problem:
                # the actuation is often the first to see a fault upstream (its references
                # stop): a service that dies meanwhile is the cause to name
                until = time.monotonic() + CAUSE_WAIT
                while time.monotonic() < until:
                    dead = self._dead()
                    if dead:
                        problem = f"{dead} (then the {problem})"
                        break
                    time.sleep(0.05)
                break
            self._print_status(clock(), duration)
            time.sleep(0.1)
        self._control(control, "estop" if problem else "stop", clock())
        if problem:
            self.problem, self.ended_at = problem, clock()
            print(f"\nrthm launch: {problem}; stopped the test", file=sys.stderr)
        key = self._process_of("actuation")
        if key == "actuation":  # its own process ends after the disable
            try:
                self.procs[key].wait(5.0)
                self.finished_ok.add(key)
            except subprocess.TimeoutExpired:
                pass
        elif key is not None:  # it shares a process: wait for the disable on motor_cmd
            until = time.monotonic() + 5.0
            while time.monotonic() < until and self.procs[key].poll() is None:
                cmd = self.latest.get("motor_cmd")
                if cmd is not None and not cmd["enabled"]:
                    break
                time.sleep(0.05)
        time.sleep(0.3)
        return 1 if problem else 0

    def _check_configs(self) -> str | None:
        """Every service of the deployment, on any host, runs this launcher's configuration:
        a host whose launcher got another case or ``--set`` would make the test invalid."""
        ours = msgpack.unpackb(msgpack.packb(self.config.to_dict(), use_bin_type=True,
                                             default=str), raw=False)
        for name in self.dep.all_services():
            deadline = time.monotonic() + CONFIG_WAIT
            while True:
                try:
                    theirs = config_of(self.session, self.dep.rig, name, timeout=2.0)["config"]
                    break
                except (TimeoutError, KeyError):
                    # a query that meets no queryable ends at once: the service's may not have
                    # reached this host yet, though its token has
                    if time.monotonic() > deadline:
                        return f"service {name} did not report its configuration"
                    time.sleep(0.1)
            diff = _first_difference(ours, theirs)
            if diff is not None:
                key, mine, other = diff
                return (f"service {name} runs another configuration ({key} = {other!r} there, "
                        f"{mine!r} here): start every host's launcher with the same case and "
                        "--set")
        return None

    def _follow(self) -> int:
        while not self.stopped.is_set():
            if self.orchestrator_gone.is_set():
                print(f"rthm launch: the orchestrating launcher (host {self.dep.orchestrator}) "
                      "is gone: stopping this host's services", file=sys.stderr)
                return 1
            problem = self._dead()
            if problem:
                print(f"rthm launch: {problem}", file=sys.stderr)
                return 1
            time.sleep(0.1)
        time.sleep(0.5)
        return 0


def read_valid(files: list[Path]) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, int]]:
    """Every message of the log that passes its stream's schema, as float columns per stream.

    The logger stores payloads untouched, malformed ones included: they are counted per
    stream and left out here, exactly as the services drop them. A segment the logger could
    not finish (killed, a full disk) is read up to its last complete record (recovered into a
    temporary file first, as ``rthm log recover`` does).
    """
    import tempfile

    from mcap.reader import make_reader

    from rthm.logtools import _check_file, recover

    rows: dict[str, list[dict[str, Any]]] = {}
    bad: dict[str, int] = {}
    for original in files:
        with tempfile.TemporaryDirectory(prefix="rthm-recover-") as scratch:
            path = original
            try:
                _check_file(original, complete=True)
            except ConfigError:
                path = recover(original, Path(scratch) / original.name).out
            _read_valid_file(path, rows, bad, make_reader)
    columns: dict[str, dict[str, np.ndarray]] = {}
    for stream, msgs in rows.items():
        names = ["t", *(f.name for f in messages.STREAMS[stream].fields if f.kind is not str)]
        columns[stream] = {n: np.array([float(m[n]) for m in msgs]) for n in names}
        for f in messages.STREAMS[stream].fields:
            if f.kind is str:
                columns[stream][f.name] = np.array([m[f.name] for m in msgs])
    return columns, bad


def _read_valid_file(path: Path, rows: dict[str, list[dict[str, Any]]], bad: dict[str, int],
                     make_reader: Any) -> None:
    with path.open("rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages():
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


def collect(out: Path, config: Config, case: str) -> Any:
    """Build a RunResult from the logger's MCAP file: the loop signals on the state grid."""
    from rthm.loop import initial_tension, load_signal
    from rthm.mil import UNITS, _baseline, compute_kpis
    from rthm.result import RunResult

    files = sorted((out / "log").glob("run_*.mcap"))
    if not files:
        raise ConfigError(f"no log written under {out / 'log'}")
    streams, bad = read_valid(files)
    T = config.loop.period
    if "predicted" not in streams or "motor_cmd" not in streams:
        raise ConfigError("the log holds no loop data (predicted/motor_cmd missing)")
    tp = streams["predicted"]["t"]
    keep = (tp >= -1e-9) & (tp < config.run.duration - 1e-9)
    t = tp[keep]

    def on_grid(stream: str, name: str, *, interp: bool = False) -> np.ndarray:
        data = streams.get(stream)
        if data is None or name not in data:
            return np.full(t.size, np.nan)
        ts, vs = data["t"], data[name]
        order = np.argsort(ts, kind="stable")
        ts, vs = ts[order], vs[order]
        if interp:
            return np.interp(t, ts, vs)
        idx = np.searchsorted(ts, t - 1e-9)
        hit = (idx < ts.size) & (np.abs(ts[np.minimum(idx, ts.size - 1)] - t) < 0.5 * T)
        out_ = np.full(t.size, np.nan)
        out_[hit] = vs[idx[hit]]
        return out_

    sig: dict[str, np.ndarray] = {"t": t - t[0] if t.size else t}
    sig["force_ref"] = on_grid("motor_cmd", "force_ref")
    sig["force_ff"] = on_grid("motor_cmd", "force_ff")
    sig["force_meas"] = on_grid("predicted", "force_meas")
    sig["force_hat"] = on_grid("predicted", "force_hat")
    # the virtual rig knows the true state; hardware only what its sensors say, so there the
    # KPIs judge the estimates (x̂_P of the bias observer, the force ring's force)
    has_truth = "truth" in streams
    sig["force_true"] = on_grid("truth", "tension", interp=True) if has_truth \
        else on_grid("predicted", "force_meas")
    sig["theta_w"] = on_grid("predicted", "theta_w")
    sig["theta_w_pred"] = on_grid("predicted", "theta_w_pred")
    sig["theta_M_cmd"] = on_grid("motor_cmd", "angle")
    sig["theta_M"] = on_grid("predicted", "theta_M")
    sig["x_P"] = on_grid("truth", "x_P", interp=True) if has_truth \
        else on_grid("predicted", "x_P_hat")
    sig["x_P_hat"] = on_grid("predicted", "x_P_hat")
    sig["x_us"] = on_grid("state", "x_us")
    sig["horizon"] = on_grid("predicted", "horizon")
    if "actuator" in streams:
        sig["actuator_delay"] = on_grid("actuator", "delay", interp=True)
    if config.run.mode == "hybrid":
        sig["horizon_sub"] = on_grid("predicted", "horizon_sub")
        sig["latency"] = on_grid("latency", "latency")
        sig["age"] = on_grid("latency", "age")
        # the numerical mass as the actuation used it: the force reference's echo time
        sig["x_N"] = on_grid("force_ref", "x_N")
        sig["F_ext"] = on_grid("force_ref", "F_ext")
    for name, values in sig.items():  # hold the last value over lost samples
        if name != "t" and np.isnan(values).any() and not np.isnan(values).all():
            valid = ~np.isnan(values)
            idx = np.where(valid, np.arange(values.size), 0)
            np.maximum.accumulate(idx, out=idx)
            first = int(np.argmax(valid))
            values[first:] = values[idx[first:]]
            values[:first] = values[first]
    ts = sig["t"]
    baseline = _baseline(config, ts, load_signal(config, ts), config.rig.k_P,
                         initial_tension(config))
    result = RunResult(case=case, mode=config.run.mode, config=config.to_dict(), signals=sig,
                       units={k: UNITS[k] for k in (*sig, *baseline) if k in UNITS},
                       baseline=baseline)
    result.kpis = compute_kpis(result, k_P=config.rig.k_P)
    result.kpis["samples"] = {"expected": round(config.run.duration / T), "logged": int(t.size)}
    result.kpis["log_bad_payloads"] = bad
    lat = sig.get("latency")
    if lat is not None and np.isfinite(lat).any():
        p50, p90, p99, p999 = np.nanpercentile(lat, [50, 90, 99, 99.9])
        result.kpis["latency"] = {
            "median": float(p50), "p90": float(p90), "p99": float(p99), "p999": float(p999),
            "max": float(np.nanmax(lat)), "t_max": float(t[int(np.nanargmax(lat))]),
            "age_median": float(np.nanmedian(sig["age"])),
        }
    actuator = streams.get("actuator")
    if actuator is not None and actuator["t"].size:
        last = int(np.argmax(actuator["t"]))
        result.kpis["actuator_delay"] = {
            "source": config.predictor.horizon_source,
            **{k: float(actuator[k][last]) for k in ("delay", "raw", "correlation")},
            **{k: int(actuator[k][last]) for k in ("windows", "rejected")},
        }
    result.kpis["physical_state"] = "true (virtual rig)" if has_truth \
        else "estimated (x_P_hat, force ring)"
    cmd_delay = on_grid("truth", "cmd_delay", interp=True) if has_truth \
        else on_grid("drive", "cmd_delay", interp=True)
    if np.isfinite(cmd_delay).any():
        result.kpis["command_delay"] = {
            "median": float(np.nanmedian(cmd_delay)),
            "p90": float(np.nanpercentile(cmd_delay, 90)),
        }
    return result


def cmd_launch(args: Any) -> int:
    from rthm.cases import resolve
    from rthm.output import write_run

    hardware: dict[str, Any] = {}
    for text in getattr(args, "set_hardware", []):
        key, sep, raw = text.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set-hardware needs KEY=VALUE (got {text!r})")
        hardware[key] = _toml_or_text(raw)
    dep = load_deployment(Path(args.deployment), hardware)
    # the bench's identified values first, so that --set still has the last word
    sets = [*calibration_overrides(dep.hardware), *args.set]
    if args.duration is not None:
        sets.append(f"run.duration={args.duration}")
    name, config = resolve(args.case, sets)
    host = args.host or dep.orchestrator
    out = Path(args.out) if args.out else Path("runs") / f"launch_{name}"
    extra: dict[str, Any] = {}
    for text in args.service_set:
        key, _, raw = text.partition("=")
        svc, _, k = key.partition(".")
        if not k:
            raise ConfigError(f"--service-set needs SERVICE.key=value (got {text!r})")
        extra.setdefault(svc, {})[k] = _toml_or_text(raw)
    extra = service_settings(dep, extra)  # before anything is written or moved
    if host in dep.hosts and "rig" in dep.hosts[host].services:
        check_ports(dep.hardware)
    out.mkdir(parents=True, exist_ok=True)
    lock = _claim(out)  # before anything in the folder is moved: it may be a running test's
    old_log = out / "log"
    if old_log.exists() and any(old_log.glob("*.mcap")):
        # a rerun into the same folder keeps the previous raw log, once, as log.previous
        previous = out / "log.previous"
        if previous.exists():
            shutil.rmtree(previous)
        old_log.rename(previous)
        print(f"rthm launch: moved the previous raw log to {previous}", file=sys.stderr)
    launcher = Launcher(dep, host, config, out, startup=args.startup, service_settings=extra,
                        lock_fd=lock.fileno())
    try:
        code = launcher.run(config.run.duration)
    except Interrupted as exc:
        code = 128 + exc.signum
        print(f"rthm launch: interrupted ({exc}): the rig was made safe and every service of "
              "this host stopped", file=sys.stderr)
    if not launcher.orchestrating:
        lock.close()
        return code
    if code != 0:
        return _report_incomplete(launcher, out, config, name, code, report=not args.no_report)
    result = collect(out, config, name)
    report = write_run(result, out, report=not args.no_report)
    from rthm.cli import _summary_lines

    print(f"case {name} ({config.run.mode}, {config.run.duration:g} s) distributed on "
          f"{', '.join(dep.hosts)} -> {out}")
    for line in _summary_lines(result.kpis):
        print(line)
    if "latency" in result.kpis:
        lat = result.kpis["latency"]
        print(f"  {'loop latency p50 / p99 / p99.9 / max':<34} {1e3 * lat['median']:.1f} / "
              f"{1e3 * lat['p99']:.1f} / {1e3 * lat['p999']:.1f} / {1e3 * lat['max']:.1f} ms "
              f"(max at t = {lat['t_max']:.1f} s; reference age in use "
              f"{1e3 * lat['age_median']:.0f} ms)")
    if "command_delay" in result.kpis:
        cd = result.kpis["command_delay"]
        print(f"  {'sample -> motor command median':<34} {1e3 * cd['median']:.1f} ms")
    if result.kpis.get("physical_state", "").startswith("estimated"):
        print(f"  {'physical state':<34} {result.kpis['physical_state']}: hardware has no "
              "truth stream")
    if report is not None:
        print(f"report: {report}")
    return 0


LOCK_FILE = ".launch.lock"


def _claim(out: Path) -> Any:
    """Hold ``out`` for this launch (an exclusive ``flock`` on a file in it, released when the
    process ends, however it ends); ConfigError if another launch holds it."""
    import fcntl

    handle = (out / LOCK_FILE).open("a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "?"
        handle.close()
        raise ConfigError(f"{out} is in use by another launch (pid {holder}); nothing in it was "
                          "touched: give this one another --out") from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"{os.getpid()}\n")
    handle.flush()
    return handle


def _report_incomplete(launcher: Launcher, out: Path, config: Config, name: str, code: int,
                       *, report: bool) -> int:
    """After a test a fault ended: the report of what was logged, marked incomplete (the
    cause and the rig time it ended at). ``code`` is returned whatever happens here."""
    from rthm.output import write_run

    if launcher.problem is None:
        return code  # it never started: there is nothing to report
    ended = {"cause": launcher.problem, "t": launcher.ended_at}
    try:
        short = dataclasses.replace(config.run, duration=max(
            config.loop.period * 8, min(config.run.duration, launcher.ended_at)))
        result = collect(out, dataclasses.replace(config, run=short), name)
    except (ConfigError, ValueError, OSError) as exc:
        print(f"rthm launch: no report of the incomplete run: {exc}", file=sys.stderr)
        return code
    result.kpis["ended"] = ended
    path = write_run(result, out, report=report)
    print(f"rthm launch: incomplete run ({launcher.problem}, at rig time "
          f"{launcher.ended_at:.2f} s): report of the data up to then: {path or out}",
          file=sys.stderr)
    return code


_RECORD = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} \S+ ([A-Z]+) ")


def cause_line(lines: list[str]) -> str:
    """The line of a service log (``TIME SERVICE LEVEL message`` records, tracebacks under
    them) that names why it failed: the last ERROR or CRITICAL record, or the last line of
    the traceback under it; the last line when there is none."""
    if not lines:
        return ""
    levels = {i: m.group(1) for i, line in enumerate(lines) if (m := _RECORD.match(line))}
    starts = sorted(levels)
    errors = [i for i in starts if levels[i] in ("ERROR", "CRITICAL")]
    if not errors:
        return lines[-1]
    first = errors[-1]
    end = next((i for i in starts if i > first), len(lines))
    return lines[end - 1]


def check_ports(hw: HardwareConfig) -> None:
    """On the rig's host, before anything starts: the serial backend's device paths exist
    (pyserial URLs such as ``socket://`` are left to the driver)."""
    if hw.backend != "serial":
        return
    for key in ("motor_port", "sensor_port"):
        port = getattr(hw, key)
        if "://" not in port and not os.path.exists(port):
            raise ConfigError(f"hardware.{key}: no such device {port} (is it plugged in? "
                              f"`ls /dev/serial/by-id/`; or rehearse with `rthm emulate rig`)")


def _toml_or_text(raw: str) -> Any:
    """A command-line value: as TOML (numbers, booleans, quoted strings), else the text."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def _first_difference(a: Any, b: Any, key: str = "") -> tuple[str, Any, Any] | None:
    """(dotted key, a's value, b's value) of the first place two nested maps differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            sub = f"{key}.{k}" if key else str(k)
            if k not in a or k not in b:
                return sub, a.get(k), b.get(k)
            found = _first_difference(a[k], b[k], sub)
            if found is not None:
                return found
        return None
    return None if a == b else (key, a, b)


def _query(session: Any, key: str, what: str, timeout: float) -> dict[str, Any]:
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            body: dict[str, Any] = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
            return body
    raise TimeoutError(f"no {what}")


def config_of(session: Any, rig: str, service: str, timeout: float = 1.0) -> dict[str, Any]:
    """Query one service's configuration: {"service", "settings", "config"}."""
    return _query(session, f"rthm/{rig}/{messages.CONFIG_PREFIX}/{service}",
                  f"configuration from {service}", timeout)


def status_of(session: Any, rig: str, service: str, timeout: float = 1.0) -> dict[str, Any]:
    """Query one service's status (a msgpack map)."""
    return _query(session, f"rthm/{rig}/{messages.STATUS_PREFIX}/{service}",
                  f"status from {service}", timeout)


__all__ = ["Deployment", "Launcher", "cmd_launch", "collect", "config_of", "load_deployment",
           "status_of"]
