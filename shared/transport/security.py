"""Security with Zenoh's own mechanisms: mutual TLS, one identity per role, access control.

A lab CA signs one certificate per role; the certificate's common name is the role (DESIGN §5):
each service (``rig``, ``sensing``, ``estimation``, ``substructure``, ``actuation``,
``logger``), ``launcher`` (a launcher on a host that does not orchestrate) and ``router`` (the
orchestrating launcher, whose session is the deployment's Zenoh router and listens on the
``tls/`` hub). Every link is TLS with both ends authenticated against the lab CA (Zenoh's
``enable_mtls``); a client without a certificate of that CA, or speaking plain TCP, never gets a
session.

At the router, an ``access_control`` policy generated from the deployment (default deny)
names, per role, what it may put and what it may read: a stream may be put only by its
publisher role (:data:`rthm.transport.messages.STREAMS`), ``control`` only by the orchestrator (the
router's own session), and each role subscribes only to the streams it reads
(:data:`READS`). Zenoh enforces it on every message that crosses the router (its ingress and
egress checks by the certificate's common name). What it does not do is documented in
docs/deploy.md §6.

``rthm certs DIR --deployment FILE`` writes the CA and the certificates (keys readable by
their owner only); the deployment's ``[security]`` table points at that folder.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from rthm.config import ConfigError
from rthm.transport import messages
from rthm.transport.roles import ALL, SERVICE_NAMES, SERVICES

ROLES = (*SERVICE_NAMES, "launcher", "router")
"""The identities of a deployment that runs each service in its own process; a process of
several services (``sensing+estimation+actuation``) is one identity of that name."""

READS: Mapping[str, tuple[str, ...]] = {
    **{name: role.reads for name, role in SERVICES.items()},
    "launcher": ("latency", "motor_cmd", "control", "actuator"),
}
"""The streams each role subscribes to (:data:`rthm.transport.roles.SERVICES`; ``**``: all
of them, the logger's)."""

CA_NAME = "ca"


def _paths(folder: Path, role: str) -> tuple[Path, Path]:
    return folder / f"{role}.pem", folder / f"{role}.key"


def check_folder(folder: Path, roles: Iterable[str]) -> None:
    """ConfigError naming the first file missing or readable by others."""
    if not folder.is_dir():
        raise ConfigError(f"security.certs: no such folder {folder} (make it with `rthm certs "
                          f"{folder} --deployment FILE`)")
    needed = [folder / f"{CA_NAME}.pem"]
    for role in roles:
        needed += list(_paths(folder, role))
    for path in needed:
        if not path.is_file():
            raise ConfigError(f"security.certs: {path} is missing (make it with `rthm certs "
                              f"{folder} --deployment FILE`, or copy it from the host that did)")
        if path.suffix == ".key" and path.stat().st_mode & 0o077:
            raise ConfigError(f"security.certs: {path} is readable by others: chmod 600 {path}")


def _rule(rule_id: str, kinds: list[str], flows: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rule_id, "messages": kinds, "flows": flows, "permission": "allow",
            "key_exprs": keys}


def access_policy(rig: str, processes: Iterable[str], hosts: Iterable[str]) -> dict[str, Any]:
    """The router's ``access_control``: default deny, then what each role may do.

    ``processes`` are the deployment's service processes, one identity each: a service's
    name, or several joined by ``+`` (one session: the union of its members' rights)."""
    base = f"rthm/{rig}"
    rules: list[dict[str, Any]] = []
    owned: dict[str, list[str]] = {}
    for role in (*SERVICE_NAMES, "launcher"):
        own = owned.setdefault(role, [])
        writes = [s.key(rig) for s in messages.STREAMS.values() if s.publisher == role]
        if writes:
            rules.append(_rule(f"{role}-put", ["put"], ["ingress"], writes))
            # the router tells a declared publisher who subscribes (it sends nothing before)
            # (the logger's rthm/<rig>/** included: truth and drive have no other reader)
            rules.append(_rule(f"{role}-matching", ["declare_subscriber"], ["egress"],
                               [f"{base}/**"]))
            own += [f"{role}-put", f"{role}-matching"]
        reads = [f"{base}/**"] if ALL in READS[role] else \
            [messages.STREAMS[s].key(rig) for s in READS[role]]
        rules.append(_rule(f"{role}-subscribe", ["declare_subscriber"], ["ingress"], reads))
        rules.append(_rule(f"{role}-deliver", ["put"], ["egress"], reads))
        own += [f"{role}-subscribe", f"{role}-deliver"]
        if role == "launcher":
            watched = [f"{base}/{messages.HEALTH_PREFIX}/*", f"{base}/launcher/*"]
            rules.append(_rule("launcher-watch", ["declare_liveliness_subscriber"], ["ingress"],
                               watched))
            rules.append(_rule("launcher-tokens", ["liveliness_token"], ["egress"], watched))
            rules.append(_rule("launcher-token", ["liveliness_token"], ["ingress"],
                               [f"{base}/launcher/{host}" for host in hosts] or [
                                   f"{base}/launcher/*"]))
            own += ["launcher-watch", "launcher-tokens", "launcher-token"]
        else:
            answers = [f"{base}/{messages.STATUS_PREFIX}/{role}",
                       f"{base}/{messages.CONFIG_PREFIX}/{role}"]
            rules.append(_rule(f"{role}-queryable", ["declare_queryable", "reply"], ["ingress"],
                               answers))
            rules.append(_rule(f"{role}-asked", ["query"], ["egress"], answers))
            rules.append(_rule(f"{role}-token", ["liveliness_token"], ["ingress"],
                               [f"{base}/{messages.HEALTH_PREFIX}/{role}"]))
            own += [f"{role}-queryable", f"{role}-asked", f"{role}-token"]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for i, process in enumerate((*dict.fromkeys(processes), "launcher")):
        members = process.split("+")
        unknown = [m for m in members if m not in owned]
        if unknown:
            raise ConfigError(f"no access rules for {', '.join(unknown)}")
        subjects.append({"id": f"s{i}", "cert_common_names": [process]})
        policies.append({"id": f"p{i}", "subjects": [f"s{i}"],
                         "rules": [r for m in members for r in owned[m]]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# -- certificates ---------------------------------------------------------------------------

def make_certs(folder: Path, *, names: Iterable[str] = (), days: int = 365,
               roles: Iterable[str] = ROLES, replace: bool = False) -> list[Path]:
    """A lab CA and one certificate per role, in ``folder`` (0700; keys 0600, certificates
    0644). ``names`` are the DNS names and IP addresses the router's certificate is valid
    for (the hub's host; 127.0.0.1 and localhost are always in). An existing CA is reused
    (certificates for a new role then chain to it); ``replace`` makes a new one. Returns the
    files written."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if days < 1 or days > 3650:
        raise ConfigError(f"--days must be 1-3650 (got {days})")
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o700)
    now = datetime.datetime.now(datetime.UTC)
    written: list[Path] = []

    def write(path: Path, data: bytes, mode: int) -> None:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        path.chmod(mode)
        written.append(path)

    def pem_key(key: Any) -> bytes:
        return bytes(key.private_bytes(serialization.Encoding.PEM,
                                       serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))

    ca_cert_path, ca_key_path = _paths(folder, CA_NAME)
    if ca_cert_path.exists() and ca_key_path.exists() and not replace:
        ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), password=None)
        ca_cert = x509.load_pem_x509_certificate(ca_cert_path.read_bytes())
    else:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        subject = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "rthm lab"),
                             x509.NameAttribute(NameOID.COMMON_NAME, "rthm lab CA")])
        ca_cert = (
            x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
            .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(
                digital_signature=True, key_cert_sign=True, crl_sign=True,
                content_commitment=False, key_encipherment=False, data_encipherment=False,
                key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .sign(ca_key, hashes.SHA256()))
        write(ca_key_path, pem_key(ca_key), 0o600)
        write(ca_cert_path, ca_cert.public_bytes(serialization.Encoding.PEM), 0o644)
    sans: list[x509.GeneralName] = []
    for name in dict.fromkeys(["127.0.0.1", "localhost", *names]):
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            sans.append(x509.DNSName(name))
    for role in roles:
        if not all(part in ROLES for part in role.split("+")):
            raise ConfigError(f"unknown role {role!r} (roles: {', '.join(ROLES)}, or services "
                              "joined by +)")
        key = ec.generate_private_key(ec.SECP256R1())
        builder = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "rthm lab"),
                                     x509.NameAttribute(NameOID.COMMON_NAME, role)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True))
        if role == "router":
            # only the router may serve: the addresses it is reached at, server use
            builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False) \
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]),
                               critical=False)
        else:
            # every other identity is a client only: a stolen one cannot pose as the router
            builder = builder.add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        cert = builder.sign(ca_key, hashes.SHA256())  # type: ignore[arg-type]
        cert_path, key_path = _paths(folder, role)
        write(key_path, pem_key(key), 0o600)
        write(cert_path, cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return written
