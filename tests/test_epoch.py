"""The rig clock's epoch as the orchestrating launcher gives it: once every service is up, in a
file its host's services wait for before their set-up (rthm.transport.bus)."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import pytest

from rthm.config import Config
from rthm.transport.bus import Service, ServiceSettings, read_epoch, write_epoch


class Recorder(Service):
    """A service that records its set-up and its safe-making, and stops after one step."""

    name = "recorder"

    def __init__(self, settings: ServiceSettings) -> None:
        super().__init__(settings, Config())
        self.calls: list[str] = []
        self.set_up_at = math.nan  # rig time of the set-up

    def setup(self) -> None:
        self.set_up_at = self.clock.now()
        self.calls.append("setup")

    def loop_once(self) -> bool:
        self.calls.append("step")
        return False

    def make_safe(self) -> None:
        self.calls.append("make_safe")

    def close(self) -> None:
        self.calls.append("close")


def test_the_epoch_file_is_written_whole_and_read_only_for_its_run(tmp_path: Path) -> None:
    path = tmp_path / "epoch.json"
    assert read_epoch(path, "r1") is None  # not there yet
    write_epoch(path, 1234.5, "r1")
    assert read_epoch(path, "r1") == 1234.5
    assert read_epoch(path, "") == 1234.5  # "" takes any
    assert read_epoch(path, "r2") is None  # another run's
    assert not (tmp_path / "epoch.json.tmp").exists()
    for bad in ("", "{", '{"epoch": "soon", "run": "r1"}', '{"epoch": 1.0}',
                '{"epoch": NaN, "run": "r1"}', '{"epoch": -3.0, "run": "r1"}', "[1, 2]",
                '{"epoch": true, "run": "r1"}', '{"epoch": "5", "run": "r1"}',
                '{"epoch": 1' + "0" * 400 + ', "run": "r1"}', '{"epoch": 5.0, "run": 1}'):
        path.write_text(bad)
        assert read_epoch(path, "r1") is None, bad


def test_a_service_sets_up_only_once_it_has_the_epoch(tmp_path: Path) -> None:
    path = tmp_path / "epoch.json"
    svc = Recorder(ServiceSettings(rig="epoch", run="r1", epoch_file=str(path)))
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(svc.serve()))
    thread.start()
    time.sleep(0.2)
    assert svc.calls == [] and not svc.ready.is_set()  # waiting, not set up
    write_epoch(path, time.monotonic() + 5.0, "r2")  # another run's: not taken
    time.sleep(0.1)
    assert svc.calls == []
    epoch = time.monotonic() + 5.0
    write_epoch(path, epoch, "r1")
    thread.join(timeout=2.0)
    assert result == [0]
    assert svc.settings.epoch == epoch and svc.clock.epoch == epoch
    assert svc.calls == ["setup", "step"]
    assert -5.0 <= svc.set_up_at < -4.5  # set up at once, on the rig clock it was given


def test_a_service_stopped_before_the_epoch_has_nothing_to_make_safe(tmp_path: Path) -> None:
    svc = Recorder(ServiceSettings(rig="epoch", run="r1", epoch_file=str(tmp_path / "e.json")))
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(svc.serve()))
    thread.start()
    time.sleep(0.1)
    svc.stop.set()  # SIGTERM: the launcher gave up waiting for another service
    thread.join(timeout=2.0)
    assert result == [0] and svc.calls == []
    svc._subs, svc._queryable, svc._config_queryable, svc._token = [], Dummy(), Dummy(), Dummy()
    assert svc.detach(0) == 0
    assert svc.calls == []  # no make_safe, no close of what was never opened


def test_without_an_epoch_file_the_given_epoch_is_used_at_once() -> None:
    svc = Recorder(ServiceSettings(rig="epoch", epoch=time.monotonic() + 2.0))
    assert svc.serve() == 0
    assert svc.calls == ["setup", "step"] and -2.0 <= svc.set_up_at < -1.5


class Dummy:
    def undeclare(self) -> None:
        pass


def test_a_deployment_cannot_set_the_epoch_file() -> None:
    from rthm.config import ConfigError
    from rthm.launcher.deployment import load_deployment, service_settings

    dep = load_deployment(Path(__file__).resolve().parents[1] / "deploy" / "local.toml")
    with pytest.raises(ConfigError, match="epoch_file is set by the launcher"):
        service_settings(dep, {"sensing": {"epoch_file": "/tmp/x"}})
