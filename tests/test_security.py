"""Security (issue 10, item 1): certificates, the generated access policy, and a foreign
client's attacks on a Case I run with and without security, so that the secure result cannot
hold vacuously."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_distributed import (
    LOOP_PRIORITY,
    QUALITY,
    QUALITY_PRIORITY,
    free_port,
    launcher_at,
    loop_priority,
    wait_for_rig_time,
)
from test_groups import FakeSession

from rthm.cases import resolve
from rthm.config import ConfigError
from rthm.launcher.deployment import load_deployment
from rthm.logs.tools import read_valid
from rthm.transport import messages
from rthm.transport.bus import ServiceSettings
from rthm.transport.roles import SERVICE_NAMES
from rthm.transport.security import READS, access_policy, check_folder, make_certs

ROOT = Path(__file__).resolve().parent
RTHM = [sys.executable, "-m", "rthm.cli"]


def test_certificates_chain_to_the_lab_ca_and_keys_are_private(tmp_path: Path) -> None:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    folder = tmp_path / "certs"
    make_certs(folder, names=["10.0.0.2", "rig.lab"], roles=["router", "actuation"])
    ca = x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes())
    from cryptography.x509.oid import ExtendedKeyUsageOID

    for role in ("router", "actuation"):
        cert = x509.load_pem_x509_certificate((folder / f"{role}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)  # raises if another CA signed it
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert list(usage) == [ExtendedKeyUsageOID.SERVER_AUTH if role == "router"
                               else ExtendedKeyUsageOID.CLIENT_AUTH]
        assert (folder / f"{role}.key").stat().st_mode & 0o777 == 0o600
    router = x509.load_pem_x509_certificate((folder / "router.pem").read_bytes())
    sans = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"rig.lab", "localhost"} <= set(sans.get_values_for_type(x509.DNSName))
    actuation = x509.load_pem_x509_certificate((folder / "actuation.pem").read_bytes())
    with pytest.raises(x509.ExtensionNotFound):  # no address: it cannot serve as the router
        actuation.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    assert folder.stat().st_mode & 0o777 == 0o700
    assert (folder / "ca.key").stat().st_mode & 0o777 == 0o600
    # a second call reuses the CA: a new role's certificate chains to the same one
    make_certs(folder, roles=["logger"])
    x509.load_pem_x509_certificate((folder / "logger.pem").read_bytes()).verify_directly_issued_by(
        x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes()))
    (folder / "logger.key").chmod(0o644)
    with pytest.raises(ConfigError, match="readable by others"):
        check_folder(folder, ["logger"])
    with pytest.raises(ConfigError, match=r"substructure\.pem is missing"):
        check_folder(folder, ["substructure"])


def rights(policy: dict[str, Any], process: str) -> list[dict[str, Any]]:
    """The rules the policy grants the certificate common name ``process``."""
    subject = next(s["id"] for s in policy["subjects"] if s["cert_common_names"] == [process])
    ids = {r for p in policy["policies"] if subject in p["subjects"] for r in p["rules"]}
    return [r for r in policy["rules"] if r["id"] in ids]


def may(policy: dict[str, Any], process: str, kind: str, flow: str, key: str) -> bool:
    """Whether ``process`` may send (ingress) or be sent (egress) ``kind`` on ``key`` (exact
    keys and a trailing ``/**`` are all the policy uses)."""
    for rule in rights(policy, process):
        if kind in rule["messages"] and flow in rule["flows"]:
            for expr in rule["key_exprs"]:
                if expr == key or (expr.endswith("/**") and key.startswith(expr[:-2])) or (
                        expr.endswith("/*") and key.rsplit("/", 1)[0] == expr[:-2]):
                    return True
    return False


def test_the_policy_lets_each_stream_be_put_by_its_publisher_only() -> None:
    processes = ["rig", "sensing+estimation+actuation", "substructure", "logger"]
    policy = access_policy("lab", processes, ["rig", "model"])
    assert policy["default_permission"] == "deny"
    for stream in messages.STREAMS.values():
        key = stream.key("lab")
        for process in (*processes, "launcher"):
            allowed = may(policy, process, "put", "ingress", key)
            assert allowed == (stream.publisher in process.split("+")), (stream.name, process)
    # control: the orchestrator's own (router) session only; no client identity may put it
    assert not any(may(policy, p, "put", "ingress", "rthm/lab/control")
                   for p in (*processes, "launcher"))
    # reads: what the role needs and no more
    assert may(policy, "substructure", "put", "egress", "rthm/lab/predicted")
    assert not may(policy, "substructure", "put", "egress", "rthm/lab/motor_cmd")
    assert not may(policy, "launcher", "put", "egress", "rthm/lab/force_ref")
    assert may(policy, "logger", "put", "egress", "rthm/lab/truth")


def test_every_service_subscribes_only_to_what_the_policy_lets_it_read() -> None:
    """READS is the policy's source: a service that starts reading another stream must be
    added there, or the router would starve it (this test fails first)."""
    from rthm.services.actuation import ActuationService
    from rthm.services.estimation import EstimationService
    from rthm.services.rig import RigService
    from rthm.services.sensing import SensingService
    from rthm.services.substructure import SubstructureService

    _, cfg = resolve("hybrid_case1", ["run.duration=2"])
    for cls in (RigService, SensingService, EstimationService, SubstructureService,
                ActuationService):
        svc = cls(ServiceSettings(rig="reads"), cfg)
        svc.attach(FakeSession())
        svc.setup()
        assert {*svc.inboxes, "control"} <= set(READS[svc.name]), svc.name
        svc.close()
    assert set(READS) == {*SERVICE_NAMES, "launcher"}
    assert READS["logger"] == ("**",)  # the logger reads everything


def secure_deployment(tmp: Path, port: int, *, secure: bool) -> Path:
    path = tmp / ("secure.toml" if secure else "plain.toml")
    scheme = "tls" if secure else "tcp"
    path.write_text(
        f'[deployment]\nrig = "at{port}"\norchestrator = "local"\n'
        f'[zenoh]\nmode = "client"\nhub = "{scheme}/127.0.0.1:{port}"\nrouter = true\n'
        'lease = 1.0\n'
        + ('[security]\ncerts = "certs"\n' if secure else "")
        + '[hosts.local]\nservices = ["rig", "sensing", "estimation", "substructure", '
        '"actuation", "logger"]\n')
    return path


def test_a_secure_deployment_needs_tls_and_the_router(tmp_path: Path) -> None:
    good = secure_deployment(tmp_path, 7447, secure=True)
    dep = load_deployment(good)
    assert dep.certs == (tmp_path / "certs").resolve() and dep.acl
    for old, new, match in [
        ('hub = "tls/', 'hub = "tcp/', "must be a tls/ endpoint"),
        ("router = true", "router = false", "must be the router"),
        ('mode = "client"', 'mode = "peer"', "must be the router"),
        ('certs = "certs"', 'certs = 3', "security.certs must be"),
        ('certs = "certs"', 'certs = "certs"\nacl = "yes"', "security.acl must be true or"),
    ]:
        bad = tmp_path / "bad.toml"
        bad.write_text(good.read_text().replace(old, new))
        with pytest.raises(ConfigError, match=match):
            load_deployment(bad)


def attacked_run(tmp: Path, *, secure: bool, priority: int = LOOP_PRIORITY,
                 ) -> tuple[subprocess.CompletedProcess[str], dict[str, Any], Path]:
    """Case I for 12 s with the attacker running from rig time 2 s for 5 s."""
    port = free_port()
    dep = secure_deployment(tmp, port, secure=secure)
    attacker = [sys.executable, str(ROOT / "attacker.py"),
                f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}", f"at{port}", "5",
                str(tmp / "attack.json")]
    if secure:
        make_certs(tmp / "certs", roles=["router", "launcher", *SERVICE_NAMES])
        make_certs(tmp / "other", roles=["actuation"])  # a certificate of another CA
        c = tmp / "certs"
        attacker += [str(c / "ca.pem"), str(c / "launcher.pem"), str(c / "launcher.key"),
                     str(tmp / "other" / "actuation.pem"), str(tmp / "other" / "actuation.key")]
    out = tmp / "run"
    proc = subprocess.Popen([*RTHM, "launch", str(dep), "--case", "hybrid_case1", "--duration",
                             "12", "--startup", "30", "--out", str(out), "--no-report",
                             *loop_priority(priority)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            # a quality run's router (in the launcher) above the others' loops
                            preexec_fn=launcher_at(priority if priority >= QUALITY_PRIORITY
                                                   else 0))
    try:
        wait_for_rig_time(out, 2.0)
        subprocess.run(attacker, check=True, timeout=60, capture_output=True, text=True)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    done = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)
    return done, json.loads((tmp / "attack.json").read_text()), out


def logged(out: Path) -> dict[str, dict[str, np.ndarray]]:
    streams, _ = read_valid(sorted((out / "log").glob("run_*.mcap")))
    return streams


@pytest.mark.zenoh
def test_without_security_a_foreign_client_reads_and_drives_everything(tmp_path: Path) -> None:
    """The control experiment: on plain TCP the same attacks succeed (so the secure test
    below cannot pass vacuously)."""
    done, report, out = attacked_run(tmp_path, secure=False)
    assert report["opened"]["identity"]
    assert report["read"]["force_ref"] > 50
    streams = logged(out)
    assert np.any(streams["motor_cmd"]["angle"] == 9.9)  # fake commands reached the rig's bus
    assert np.any(streams["force_ref"]["force_ref"] == 81.0)
    assert np.any(streams["motor_cmd"]["angle"] == 50.0)
    assert "estop" in set(streams["control"]["command"])
    # and the test did not survive it: the rig's interlock or the foreign estop ended it
    assert done.returncode != 0
    assert "beyond the soft limits" in done.stderr or "from 'attacker'" in done.stderr, \
        done.stderr
    print(f"plain TCP: read {report['read']}, sent {report['sent']}; exit {done.returncode}: "
          f"{done.stderr.strip().splitlines()[0]}")


@pytest.mark.zenoh
@QUALITY  # it judges the loop's motion against the baseline: one such run at a time, its loop
def test_with_security_every_attack_is_refused_and_the_run_is_unaffected(  # above the others'
        tmp_path: Path) -> None:
    done, report, out = attacked_run(tmp_path, secure=True, priority=QUALITY_PRIORITY)
    assert done.returncode == 0, done.stderr
    opened = report["opened"]
    assert opened == {"plaintext": False, "other_ca": False, "identity": True}, report
    # the launcher identity may watch motor_cmd, not the substructure's force reference
    assert report["read"]["force_ref"] == 0 and report["read"]["motor_cmd"] > 50
    assert report["sent"]["fake_motor_cmd"] > 50 and report["sent"]["fake_estop"] == 1
    streams = logged(out)
    # nothing it put reached anyone: the logger, which subscribes to everything, has none
    assert not np.any(np.isin(streams["motor_cmd"]["angle"], [9.9, 50.0]))
    assert not np.any(streams["force_ref"]["force_ref"] == 81.0)
    assert list(streams["control"]["command"]) == ["arm", "start", "stop"]
    assert not set(streams["motor_cmd"]["state"]) & {"safe"}
    kpis = json.loads((out / "kpis.json").read_text())
    assert "ended" not in kpis
    assert kpis["x_P_nrmse"] < 0.05  # the rig's motion: as an unattacked run's (about 0.012)
    print(f"TLS + ACL: opened {opened}, read {report['read']}, sent {report['sent']}")
