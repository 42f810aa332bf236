"""A deployment: which services run on which host, over which Zenoh topology, with which
security (the deployment file, DESIGN §5); checked whole before anything starts.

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

See docs/deploy.md for the layouts and docs/configuration.md for every key.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rthm.config import ConfigError, load_toml
from rthm.rig.hardware import (
    VIRTUAL,
    HardwareConfig,
    hardware_from_dict,
    require_ports,
)
from rthm.transport.bus import settings_from_dict
from rthm.transport.roles import REQUIRED, SERVICE_NAMES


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
    data = load_toml(path, missing="no such deployment file", kind="deployment file")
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
        if s in REQUIRED and everything.count(s) != 1:
            raise ConfigError(f"{path}: service {s!r} must run on exactly one host "
                              f"(found {everything.count(s)})")
        if everything.count(s) > 1:
            raise ConfigError(f"{path}: service {s!r} may run on one host at most "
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
