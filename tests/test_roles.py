"""The service registry (rthm.transport.roles) against the services' code and the stream table:
what a service subscribes to, what it publishes, the order it is made safe in."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest

from rthm.launcher.deployment import load_deployment
from rthm.transport import messages
from rthm.transport.bus import Service
from rthm.transport.roles import ALL, REQUIRED, SAFETY_ORDER, SERVICE_NAMES, SERVICES
from rthm.transport.security import READS

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", SERVICE_NAMES)
def test_each_registered_service_is_a_module_of_that_name(name: str) -> None:
    module = importlib.import_module(f"rthm.services.{name}")
    classes = [c for c in vars(module).values()
               if isinstance(c, type) and issubclass(c, Service) and c is not Service]
    assert [c.name for c in classes] == [name]
    assert callable(module.main)


def test_every_service_module_is_registered() -> None:
    modules = {p.stem for p in (ROOT / "services").glob("*.py")} - {"__init__"}
    assert modules == set(SERVICE_NAMES)


def test_what_a_service_reads_and_publishes_is_in_the_tables() -> None:
    for name, role in SERVICES.items():
        assert role.reads == (ALL,) or set(role.reads) <= set(messages.STREAMS), name
        assert READS[name] == role.reads  # the security policy's source is the registry
    publishers = {s.publisher for s in messages.STREAMS.values()}
    # control is the orchestrating launcher's ("launch": the router's own session)
    assert publishers <= {*SERVICE_NAMES, "launch"}, publishers


def test_the_motor_is_made_safe_first_and_the_log_closed_last() -> None:
    assert SAFETY_ORDER[0] == "actuation" and SAFETY_ORDER[-1] == "logger"
    assert sorted(SERVICES[n].safety for n in SAFETY_ORDER) == [
        SERVICES[n].safety for n in SAFETY_ORDER]
    assert len({r.safety for r in SERVICES.values()}) == len(SERVICES)  # no ties


def test_a_deployment_must_run_every_required_service_once(tmp_path: Path) -> None:
    from rthm.config import ConfigError

    base = (ROOT / "deploy" / "local.toml").read_text()
    assert set(load_deployment(ROOT / "deploy" / "local.toml").processes()) == set(REQUIRED)
    without = base.replace(', "logger"]', "]")
    assert without != base
    path = tmp_path / "d.toml"
    path.write_text(without)
    with pytest.raises(ConfigError, match="'logger' must run on exactly one host"):
        load_deployment(path)
