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

import dataclasses
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rthm.config import ConfigError, load_toml, param, reference_table, section_from_dict
from rthm.rig.hardware import (
    VIRTUAL,
    HardwareConfig,
    hardware_from_dict,
    require_ports,
)
from rthm.transport.bus import ServiceSettings, settings_from_dict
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


@dataclass(frozen=True)
class DeploymentTable:
    """The `[deployment]` table of a deployment file."""

    rig: str = param("lab", "-", "the rig's name: key expressions are `rthm/<rig>/...` "
                     "(letters, digits, _ and -)")
    orchestrator: str = param("", "-", "the host whose launcher arms, starts and stops the "
                              "test; empty: the first `[hosts.NAME]`")


@dataclass(frozen=True)
class TopologyTable:
    """The `[zenoh]` table of a deployment file: the Zenoh topology (DESIGN §5)."""

    mode: str = param("peer", "-", "the services' mode: peer (sessions on explicit endpoints) "
                      "or client (of the orchestrator's router)", choices=("peer", "client"))
    hub: str = param("tcp/127.0.0.1:7447", "-", "the endpoint the orchestrator's launcher "
                     "listens on, which every other session connects to (`tls/...` with "
                     "`[security]`)")
    router: bool = param(False, "-", "true: the orchestrator's launcher session is a Zenoh "
                         "router (the services its clients)")
    lease: float = param(1.0, "s", "how long a hung session stays alive to the others",
                         lo=0.01, hi=60.0)


@dataclass(frozen=True)
class HostTable:
    """A `[hosts.NAME]` table of a deployment file: one host and what runs there."""

    services: tuple[str, ...] = param((), "-", "the services this host runs; several joined "
                                      "by + share one process "
                                      "(`\"sensing+estimation+actuation\"`)")
    listen: str = param("tcp/127.0.0.1:0", "-", "where this host's services listen (peer "
                        "mode)")
    connect: str = param("", "-", "the endpoint this host's services and launcher connect to "
                         "instead of the hub (a delay proxy in front of it); empty: the hub")


@dataclass(frozen=True)
class SecurityTable:
    """The `[security]` table of a deployment file (docs/deploy.md §6): mutual TLS on every
    link and the router's access policy."""

    certs: str = param("", "-", "the folder `rthm certs` wrote (relative to the deployment "
                       "file); required in the table")
    acl: bool = param(True, "-", "the router enforces the access policy generated from the "
                      "deployment")


TABLES = {"deployment": DeploymentTable, "zenoh": TopologyTable, "security": SecurityTable}
"""The deployment file's single tables; besides them `[hosts.NAME]`, `[settings.SERVICE]` and
`[hardware]`."""

_NAME = re.compile(r"[A-Za-z0-9_-]+")


def deployment_documentation() -> list[str]:
    """The reference of a deployment file's tables (docs/configuration.md)."""
    return [*reference_table("deployment", DeploymentTable, "[deployment] (a deployment file)"),
            *reference_table("zenoh", TopologyTable, "[zenoh] (a deployment file)"),
            *reference_table("hosts.NAME", HostTable, "[hosts.NAME] (a deployment file)"),
            *reference_table("security", SecurityTable, "[security] (a deployment file)")]


def load_deployment(path: Path, hardware: dict[str, Any] | None = None) -> Deployment:
    """A deployment file, checked whole; ``hardware`` overrides keys of its ``[hardware]``
    table (``rthm launch --set-hardware``)."""
    data = load_toml(path, missing="no such deployment file", kind="deployment file")
    for top in data:
        if top not in (*TABLES, "hosts", "settings", "hardware"):
            raise ConfigError(f"{path}: unknown table [{top}] (known: deployment, zenoh, "
                              "hosts, settings, hardware, security)")
    def checked(name: str, cls: type, value: Any) -> Any:
        """One table through the schema; its error names the file and the table's keys."""
        try:
            return section_from_dict(name, cls, value)
        except ConfigError as exc:
            keys = ", ".join(f.name for f in dataclasses.fields(cls))
            raise ConfigError(f"{path}: {exc} (the keys of [{name}]: {keys})") from None

    dep = checked("deployment", DeploymentTable, data.get("deployment", {}))
    z = checked("zenoh", TopologyTable, data.get("zenoh", {}))
    if "orchestrator" in data.get("deployment", {}) and not dep.orchestrator:
        raise ConfigError(f"{path}: deployment.orchestrator must name a host (leave it out for "
                          "the first)")
    if not _NAME.fullmatch(dep.rig):
        raise ConfigError(f"deployment.rig must be a plain name (letters, digits, _ and -; it "
                          f"is part of every key expression) (got {dep.rig!r})")
    if not isinstance(data.get("hosts", {}), dict):
        raise ConfigError(f"{path}: hosts must be tables [hosts.NAME]")
    hosts: dict[str, Host] = {}
    for name, entry in data.get("hosts", {}).items():
        if not _NAME.fullmatch(name):
            raise ConfigError(f"{path}: host name {name!r} must be a plain name")
        h = checked(f"hosts.{name}", HostTable, entry)
        if isinstance(entry, dict) and "connect" in entry and not h.connect:
            raise ConfigError(f"{path}: hosts.{name}.connect must be an endpoint such as "
                              "\"tcp/127.0.0.1:7448\" (leave it out for the hub)")
        if not _is_endpoint(h.listen):
            raise ConfigError(f"hosts.{name}.listen must be an endpoint string such as "
                              f"\"tcp/127.0.0.1:0\" (got {h.listen!r})")
        processes = tuple(tuple(entry.split("+")) for entry in h.services)
        services = tuple(s for group in processes for s in group)
        for s in services:
            if s not in SERVICE_NAMES:
                raise ConfigError(f"hosts.{name}.services: unknown service {s!r} "
                                  f"(known: {', '.join(SERVICE_NAMES)}; join several into "
                                  f"one process with +)")
        if h.connect and not _is_endpoint(h.connect):
            raise ConfigError(f"hosts.{name}.connect must be an endpoint string such as "
                              f"\"tcp/127.0.0.1:7448\" (got {h.connect!r})")
        hosts[name] = Host(name, services, h.listen, h.connect or None, processes)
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
    orchestrator = dep.orchestrator or next(iter(hosts))
    if orchestrator not in hosts:
        raise ConfigError(f"deployment.orchestrator {orchestrator!r} is not a host")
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
    certs, acl = None, True
    if "security" in data:
        sec = checked("security", SecurityTable, data["security"])
        if not sec.certs:
            raise ConfigError("security.certs must be the folder `rthm certs` wrote")
        certs, acl = (path.parent / sec.certs).resolve(), sec.acl
        if not z.hub.startswith("tls/"):
            raise ConfigError(f"with [security], zenoh.hub must be a tls/ endpoint (got "
                              f"{z.hub!r})")
        if not z.router or z.mode != "client":
            raise ConfigError("with [security], the orchestrator's launcher must be the router "
                              "(zenoh.router = true) and the services its clients (zenoh.mode = "
                              "\"client\"): the router is where the access policy is enforced")
        for name, host in hosts.items():
            if host.connect is not None and not host.connect.startswith("tls/"):
                raise ConfigError(f"with [security], hosts.{name}.connect must be a tls/ "
                                  f"endpoint (got {host.connect!r})")
    if not _is_endpoint(z.hub):
        raise ConfigError(f"zenoh.hub must be an endpoint such as \"tcp/127.0.0.1:7447\" "
                          f"(got {z.hub!r})")
    return Deployment(
        rig=dep.rig, orchestrator=orchestrator, mode=z.mode, hub=z.hub, router=z.router,
        hosts=hosts, lease=z.lease, settings={k: dict(v) for k, v in settings.items()},
        hardware=hardware_config, certs=certs, acl=acl,
    )


LAUNCHER_KEYS = ("rig", "epoch", "epoch_file", "out", "run")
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
            # each key named as it was written: NAME.key on the command line,
            # settings.NAME.key in the file
            where = name if source == "--service-set" else f"settings.{name}"
            try:
                section_from_dict(where, ServiceSettings, table)
            except (ConfigError, TypeError) as exc:
                raise ConfigError(f"{source}: {exc}") from None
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
