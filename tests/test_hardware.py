"""The [hardware] table and the rig backends (rthm.rig.hardware), in one process.

The serial backend runs against rthm.rig.emulated.EmulatedRig: the FAULHABER and the sensor
front-end on ptys over one virtual-rig physics. A few tests wait for the emulated motor to move
(bounded polls, not timing assertions).
"""

from __future__ import annotations

import dataclasses
import math
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from rthm.config import Config, ConfigError
from rthm.launcher.deployment import check_ports, load_deployment
from rthm.rig.emulated import EmulatedRig, Fault
from rthm.rig.hardware import (
    VIRTUAL,
    BackendError,
    HardwareConfig,
    SerialBackend,
    VirtualBackend,
    calibration_overrides,
    hardware_from_dict,
)
from rthm.rig.virtual import VirtualRig

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("table", "message"), [
    ({"backend": "usb"}, "hardware.backend must be one of virtual, serial"),
    ({"motor_baudrate": 1234}, "hardware.motor_baudrate must be one of"),
    ({"motor_run_baudrate": 9601}, "hardware.motor_run_baudrate must be one of"),
    ({"angle_min": 1.0, "angle_max": -1.0}, "hardware.angle_min must be < hardware.angle_max"),
    ({"angle_max": math.inf}, "hardware.angle_max must be finite"),
    ({"motor_timeout": 0.0}, "hardware.motor_timeout must be > 0"),
    ({"calibration": "nowhere.toml"}, "hardware.calibration: no such file"),
    ({"backend": True}, "hardware.backend must be a string"),
    ({"motor_timeout": 1e6}, "hardware.motor_timeout must be <= 2 s"),
    ({"angle_max": 1e5}, "hardware.angle_max must be <= 100 rad"),
    ({"node": 256}, "hardware.node must be <= 255"),
    ({"motr_port": "/dev/x"},
     "unknown key hardware.motr_port (did you mean 'hardware.motor_port'?)"),
])
def test_bad_hardware_values_are_one_line_errors(table: dict[str, object], message: str,
                                                 tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        hardware_from_dict(table, base=tmp_path)


def test_calibration_file_becomes_overrides_relative_to_the_table(tmp_path: Path) -> None:
    (tmp_path / "bench.toml").write_text("[rig]\nk_s = 0.36\nforce_cal_a = -47.0\n"
                                         "[predictor]\nhorizon = 0.041\n")
    hw = hardware_from_dict({"calibration": "bench.toml"}, base=tmp_path)
    assert Path(hw.calibration).is_absolute()
    assert calibration_overrides(hw) == ["rig.k_s=0.36", "rig.force_cal_a=-47.0",
                                         "predictor.horizon=0.041"]


@pytest.mark.parametrize(("text", "message"), [
    ("[rig\n", "not valid TOML"),
    ("[service]\nrig = 'x'\n", "only [rig] and [predictor] tables"),
    ("[rig]\nk_s = 'stiff'\n", "rig.k_s must be a number"),
])
def test_a_junk_calibration_file_is_refused(text: str, message: str, tmp_path: Path) -> None:
    (tmp_path / "bench.toml").write_text(text)
    hw = hardware_from_dict({"calibration": "bench.toml"}, base=tmp_path)
    with pytest.raises(ConfigError, match=re.escape(message)):
        calibration_overrides(hw)


def test_deployment_hardware_table_and_command_line_overrides() -> None:
    assert load_deployment(ROOT / "deploy" / "local.toml").hardware == VIRTUAL
    dep = load_deployment(ROOT / "deploy" / "hardware.toml")
    assert (dep.hardware.backend, dep.hardware.motor_port) == ("serial", "/dev/ttyUSB0")
    dep = load_deployment(ROOT / "deploy" / "hardware.toml", {"motor_port": "/tmp/m"})
    assert dep.hardware.motor_port == "/tmp/m"
    with pytest.raises(ConfigError, match=r"hardware\.sensor_port is not set"):
        load_deployment(ROOT / "deploy" / "local.toml", {"motor_port": "/tmp/m"})
    with pytest.raises(ConfigError, match="are the same device"):
        hardware_from_dict({"motor_port": "/dev/null", "sensor_port": "/dev/../dev/null"})
    with pytest.raises(ConfigError, match="no such device /dev/nothing-here"):
        check_ports(HardwareConfig(motor_port="/dev/nothing-here", sensor_port="/dev/null"))


def test_virtual_backend_is_the_virtual_rig() -> None:
    """The backend's frames are the virtual rig's own, with rig time t0 as physics time 0."""
    cfg = Config()
    backend = VirtualBackend(cfg, seed=4, tension=2.0, attached=True)
    rig = VirtualRig(cfg.rig, seed=4, tension=2.0)
    backend.configure()
    backend.activate()
    rig.enable()
    t0 = 100.0
    for k in range(50):
        frame = backend.read(t0 + 0.004 * k)
        rig.advance(0.004 * k)
        ref = rig.read(rig.state.t)
        assert frame == ref
        backend.write(0.6 + 0.01 * k, t0 + 0.004 * k)
        rig.command(0.6 + 0.01 * k, rig.state.t)
    backend.write(math.nan, t0 + 1.0)  # refused, counted, the rig goes on
    assert backend.counters["refused"] == 1
    assert backend.truth() is not None and backend.drive() is None


@pytest.fixture
def emulated() -> Iterator[EmulatedRig]:
    with EmulatedRig(Config(), HardwareConfig(motor_baudrate=115200), seed=2,
                     line_time=True) as rig:
        yield rig


def drive_goes_off(rig: EmulatedRig, within: float = 1.0) -> bool:
    """DI is written first, but it may still be on the line when disable() returns."""
    deadline = time.monotonic() + within
    while rig.rig.enabled and time.monotonic() < deadline:
        time.sleep(0.005)
    return not rig.rig.enabled


def _serial(rig: EmulatedRig) -> SerialBackend:
    backend = SerialBackend(rig.hardware, clock=lambda m: m)
    backend.configure()
    return backend


def test_serial_backend_drives_the_emulated_rig(emulated: EmulatedRig) -> None:
    backend = _serial(emulated)
    try:
        assert backend.lifecycle == "inactive"
        start = backend.read(time.monotonic()).motor_position
        assert not emulated.rig.enabled  # nothing enabled before an explicit activate
        backend.activate()
        assert emulated.rig.enabled and backend.lifecycle == "active"
        target = start + 0.2
        deadline = time.monotonic() + 5.0
        positions = []
        while time.monotonic() < deadline:
            backend.write(target, time.monotonic())
            positions.append(backend.read(time.monotonic()).motor_position)
            if abs(positions[-1] - target) < 0.005:
                break
            time.sleep(0.002)
        assert abs(positions[-1] - target) < 0.005, positions[-5:]
        drive = backend.drive()
        assert drive is not None and 0.0 < drive["batch_time"] < 0.05
        backend.deactivate()
        assert backend.lifecycle == "inactive"
        assert drive_goes_off(emulated)
        # while the drive is off, the frames still say where the shaft is (POS, polled)
        with emulated.lock:
            emulated.rig.state = dataclasses.replace(emulated.rig.state, theta_M=target + 0.3)
        deadline = time.monotonic() + 2.0
        while abs(backend.read(time.monotonic()).motor_position - (target + 0.3)) > 0.005:
            assert time.monotonic() < deadline, backend.position
            time.sleep(0.005)
        backend.activate()
        # a target beyond the soft limits is never sent: the test stops (the motor would
        # freeze at its last target while the loop runs on)
        with pytest.raises(BackendError, match="outside the soft limits"):
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                backend.write(100.0, time.monotonic())
                backend.read(time.monotonic())
                time.sleep(0.002)
        assert backend.counters["refused"] == 1 and backend.lifecycle == "error"
        assert abs(emulated.rig.state.target - target) < 0.01  # never sent
        with pytest.raises(BackendError, match="cannot activate the drive from the error"):
            backend.activate()
    finally:
        backend.close()
    assert drive_goes_off(emulated)


@pytest.mark.parametrize(("fault", "cause"), [
    ("motor-unplug", "MCBL 3006 S port"),
    ("motor-silent", "no answer"),
    ("motor-overtemperature", "Overtemperature"),
    ("sensor-unplug", "lost sensor front-end port"),
    ("sensor-stall", "no frame from sensor front-end"),
    ("sensor-corrupt", "no frame from sensor front-end"),
])
def test_each_hardware_fault_is_an_error_state_naming_it(emulated: EmulatedRig, fault: str,
                                                         cause: str) -> None:
    backend = _serial(emulated)
    try:
        backend.activate()
        angle = backend.read(time.monotonic()).motor_position
        emulated.burst = 2.0
        # inject() holds a corruption burst for its length: from another thread
        threading.Thread(target=emulated.inject, args=(fault,), daemon=True).start()
        with pytest.raises(BackendError, match=re.escape(cause)):
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                backend.write(angle + 0.01 * np.sin(time.monotonic()), time.monotonic())
                backend.read(time.monotonic())
                time.sleep(0.002)
        assert backend.lifecycle == "error" and backend.error is not None
        assert cause in backend.error
        if fault.startswith("sensor") or fault == "motor-overtemperature":
            assert drive_goes_off(emulated)  # the drive was told to disable
        with pytest.raises(BackendError):
            backend.read(time.monotonic())  # stays in error
    finally:
        backend.close()


def test_fault_schedule_parsing() -> None:
    assert Fault.parse("motor-silent@3.5") == Fault("motor-silent", 3.5)
    assert Fault.parse("motor-silent@+3.5") == Fault("motor-silent", 3.5, after_enable=True)
    for bad in ("motor-silent", "melt@1", "sensor-stall@-1", "sensor-stall@soon",
                "sensor-stall@+-1", "sensor-stall@+", "sensor-stall@+inf", "sensor-stall@++3",
                "sensor-stall@ +3", "sensor-stall@nan"):
        with pytest.raises(ValueError, match="--fault"):
            Fault.parse(bad)


def test_a_fault_counted_from_the_enable_waits_for_it() -> None:
    """``KIND@+S``: S seconds after the drive's first enable, however late that comes; one
    at an emulator time is not held up by it."""
    faults = (Fault("sensor-corrupt", 0.3, after_enable=True), Fault("sensor-stall", 0.2))
    with EmulatedRig(Config(), HardwareConfig(motor_baudrate=115200), faults=faults,
                     burst=0.05) as rig:
        backend = _serial(rig)
        try:
            time.sleep(0.8)
            assert [kind for _, kind in rig.applied] == ["sensor-stall"]  # no enable yet
            assert math.isnan(rig.enabled_at)
            backend.activate()
            deadline = time.monotonic() + 3.0
            while len(rig.applied) < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
        finally:
            backend.close()
    assert [kind for _, kind in rig.applied] == ["sensor-stall", "sensor-corrupt"]
    at, _ = rig.applied[1]  # recorded when the burst ended
    assert rig.enabled_at > 0.8 and 0.35 <= at - rig.enabled_at < 0.5


def test_overlapping_corruption_bursts_end_clean() -> None:
    """Two sensor-corrupt bursts that overlap: the front-end is clean once the later ends
    (the second must not restore the first's corruption)."""
    faults = (Fault("sensor-corrupt", 0.1), Fault("sensor-corrupt", 0.2))
    with EmulatedRig(Config(), HardwareConfig(motor_baudrate=115200), faults=faults,
                     burst=0.3) as rig:
        time.sleep(0.25)
        assert rig.frontend.injector.faults.corrupt == 1.0  # both under way
        deadline = time.monotonic() + 2.0
        while len(rig.applied) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(rig.applied) == 2
        assert rig.frontend.injector.faults.corrupt == 0.0


def test_the_cause_a_dying_service_names_is_its_error_not_a_later_warning() -> None:
    """A driver's warning while the rig shuts down (a late answer it discarded) must not hide
    the fault the launcher reports; a traceback's last line names the exception."""
    from rthm.launcher.launch import cause_line

    fault = "2026-12-17 22:13:51,000 rig ERROR rig: hardware fault: no frame (DI written)"
    log = ["2026-12-17 22:13:50,100 rig WARNING a warning before", fault,
           "2026-12-17 22:13:51,416 rig WARNING /dev/pts/3: discarded late answer '130658'"]
    assert cause_line(log) == fault
    trace = ["2026-12-17 22:13:51,000 estimation ERROR estimation failed",
             "Traceback (most recent call last):", '  File "x.py", line 1', "ValueError: boom",
             "2026-12-17 22:13:52,000 estimation WARNING after"]
    assert cause_line(trace) == "ValueError: boom"
    assert cause_line(["no record format at all"]) == "no record format at all"
    assert cause_line([]) == ""
