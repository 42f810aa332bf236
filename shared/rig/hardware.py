"""The ``[hardware]`` table and the rig backends it selects (DESIGN §2, layer 2).

A rig backend is the boundary to the rig: it gives raw sensor frames and takes motor targets,
with a lifecycle in the spirit of ros2_control's hardware interfaces::

    unconfigured --configure()--> inactive --activate()--> active
         ^                          ^  |                    |
         |                          |  +----deactivate()----+
         +-------- close() ---------+
    any exchange that fails --> error (the cause in ``error``; the drive is told to disable)

``read(t)`` and ``write(angle, t)`` take the rig time of the tick (time is an argument, STYLE
2). Two backends ship:

``virtual``
    the virtual rig's physics (:class:`~rthm.rig.virtual.VirtualRig`) in the backend's own
    process, advanced to each read; it alone also gives ``truth`` (the true mass position and
    wire tension, for KPIs).
``serial``
    the FAULHABER MCBL 3006 S (:mod:`rthm.rig.faulhaber`) and the sensor front-end
    (:mod:`rthm.rig.frontend`) over serial ports: real hardware, or ``rthm emulate rig``'s two
    pseudo-terminals with the virtual rig's physics behind them. Motor targets are pipelined
    (``LA``, ``M`` and ``POS`` in one write, the answers collected on later ticks): the loop
    never waits on the line, and a target that comes while the line is still busy replaces the
    one waiting (the newest wins).

A deployment selects one with its ``[hardware]`` table (no table: ``virtual``); see
docs/hardware.md. ``calibration`` names a file written by ``rthm identify --write-config``
whose ``[rig]`` (and ``[predictor]``) values the launcher puts into the case before anything
starts, so that every service calibrates and predicts with the bench's identified values.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from rthm.config import Config, ConfigError, param, reference_table, section_from_dict
from rthm.rig.faulhaber import (
    BAUDRATES,
    DEFAULT_GEAR_RATIO,
    DEFAULT_INCREMENTS_PER_REV,
    FaulhaberError,
    FaulhaberMCBL,
    FaulhaberPortError,
    FaulhaberTimeout,
    line_time,
)
from rthm.rig.frontend import DEFAULT_BAUDRATE, FrontEndError, SensorFrontEnd
from rthm.rig.interface import SensorFrame
from rthm.rig.virtual import VirtualRig

log = logging.getLogger("rthm.rig")

BACKENDS = ("virtual", "serial")
POS_IDLE = 0.1  # s between position reads while the drive is off
# While the drive runs, a POS of its own goes out this long after the line's last write when
# no target waits, provided its exchange fits in POS_SLOT (from 57600 baud): read-backs then
# fall at every phase of the loop period, not only right after each M (the actuator-delay
# estimate from read-backs at one phase is off by up to a fraction of the period). 7 ms shares
# no divisor with a 20 ms loop; a target arriving meanwhile waits at most the exchange.
POS_EVERY = 0.007
POS_SLOT = 0.003  # s: a POS exchange of up to 10 answer digits is 2.6 ms at 57600


# -- configuration ------------------------------------------------------------------------------
@dataclass(frozen=True)
class HardwareConfig:
    """The `[hardware]` table of a deployment: which rig backend the rig service runs, where its
    devices are, the calibration file, and how far `rthm rig check` may move the motor
    (docs/hardware.md). No table: the virtual rig."""

    backend: str = param("serial", "-", "serial: the FAULHABER motion controller and the sensor "
                         "front-end on serial ports; virtual: the virtual rig",
                         choices=BACKENDS)
    motor_port: str = param("", "-", "the motion controller's serial port (e.g. "
                            "`/dev/ttyUSB0`, or a pyserial URL)")
    sensor_port: str = param("", "-", "the sensor front-end's serial port (e.g. `/dev/ttyACM0`)")
    motor_baudrate: int = param(9600, "bit/s", "the motion controller's line rate at power-up "
                                f"({', '.join(map(str, BAUDRATES))})", lo=1)
    motor_run_baudrate: int = param(0, "bit/s", "switch the controller's line to this rate "
                                    "after connecting (`BAUD`, then the port); it keeps it "
                                    "until power-off unless saved there, so the next connect "
                                    "tries `motor_baudrate` first; 0: stay at "
                                    "`motor_baudrate`", lo=0)
    sensor_baudrate: int = param(DEFAULT_BAUDRATE, "bit/s", "the sensor front-end's line rate",
                                 lo=0, lo_open=True)
    motor_timeout: float = param(0.2, "s", "longest wait for a controller's answer: a silent "
                                 "controller must be noticed within a test", lo=0.0,
                                 lo_open=True, hi=2.0)
    sensor_timeout: float = param(0.1, "s", "longest wait for a front-end frame", lo=0.0,
                                  lo_open=True, hi=1.0)
    node: int = param(-1, "-", "node number prefixed to the controller's commands (0-255, "
                      "several controllers on one line); -1: none", lo=-1, hi=255)
    increments_per_rev: int = param(DEFAULT_INCREMENTS_PER_REV, "-", "encoder increments per "
                                    "motor revolution", lo=0, lo_open=True)
    gear_ratio: float = param(DEFAULT_GEAR_RATIO, "-", "motor revolutions per output-shaft "
                              "revolution", lo=0.0, lo_open=True)
    calibration: str = param("", "-", "TOML file from `rthm identify --write-config` (relative "
                             "to the deployment file); its values override the case's "
                             "`rig.*`; empty: none")
    poll_period: float = param(0.001, "s", "the rig service's tick (front-end frame, "
                               "controller answers, sense); the virtual rig ticks at "
                               "`service.stream_period` instead", lo=0.0, lo_open=True,
                               hi=0.02)
    angle_min: float = param(-4.0 * math.pi, "rad", "soft limit of the motor target (output "
                             "shaft); the thesis' Case I/II reach 7.6/8.2 rad, so ±2 turns "
                             "(0.63 m of wire at r = 0.05 m)", lo=-100.0, hi=100.0)
    angle_max: float = param(4.0 * math.pi, "rad", "soft limit of the motor target; above "
                             "`angle_min`", lo=-100.0, hi=100.0)
    move: float = param(0.05, "rad", "`rthm rig check`'s test move (non-zero, within "
                        "`move_limit`)")
    move_limit: float = param(0.2, "rad", "the largest test move `rthm rig check` accepts",
                              lo=0.0, lo_open=True)
    tolerance: float = param(0.002, "rad", "`rthm rig check`: how close the read-back must "
                             "come to the target (below `move`)", lo=0.0, lo_open=True)
    settle_time: float = param(2.0, "s", "`rthm rig check`: how long the move may take",
                               lo=0.0, lo_open=True)


VIRTUAL = HardwareConfig(backend="virtual")
"""What a deployment without a ``[hardware]`` table runs on."""

def hardware_from_dict(data: Mapping[str, Any], *, base: Path | None = None) -> HardwareConfig:
    """Validate a ``[hardware]`` table; one :class:`ConfigError` line naming the key if bad.

    A relative ``calibration`` path is taken relative to ``base`` (the folder of the file
    that holds the table) and must exist.
    """
    hw: HardwareConfig = section_from_dict("hardware", HardwareConfig, data)
    if hw.motor_port and hw.sensor_port and (
            os.path.realpath(hw.motor_port) == os.path.realpath(hw.sensor_port)):
        raise ConfigError(f"hardware.motor_port and sensor_port are the same device "
                          f"({hw.motor_port})")
    if not hw.angle_min < hw.angle_max:
        raise ConfigError(f"hardware.angle_min must be < hardware.angle_max (got "
                          f"{hw.angle_min:g}, {hw.angle_max:g})")
    for key in ("motor_baudrate", "motor_run_baudrate"):
        rate = getattr(hw, key)
        if not (rate in BAUDRATES or (key == "motor_run_baudrate" and rate == 0)):
            raise ConfigError(f"hardware.{key} must be one of "
                              f"{', '.join(map(str, BAUDRATES))} (got {rate})")
    if hw.move == 0.0 or abs(hw.move) > hw.move_limit:
        raise ConfigError(f"hardware.move must be non-zero and within hardware.move_limit = "
                          f"{hw.move_limit:g} rad (got {hw.move:g})")
    if hw.tolerance >= abs(hw.move):
        raise ConfigError(f"hardware.tolerance must be < |hardware.move| = {abs(hw.move):g} rad "
                          f"(got {hw.tolerance:g}): the move could not be told from no move")
    if hw.calibration:
        path = Path(hw.calibration)
        if not path.is_absolute() and base is not None:
            path = base / path
        if not path.is_file():
            raise ConfigError(f"hardware.calibration: no such file {path}")
        hw = dataclasses.replace(hw, calibration=str(path.resolve()))
    return hw


def hardware_documentation() -> list[str]:
    """The reference of the ``[hardware]`` table (docs/configuration.md)."""
    return reference_table("hardware", HardwareConfig, "[hardware] (a deployment's rig backend)")


def require_ports(hw: HardwareConfig) -> None:
    """ConfigError unless both serial ports are given."""
    for key in ("motor_port", "sensor_port"):
        if not getattr(hw, key):
            raise ConfigError(f"hardware.{key} is not set (the serial backend needs the motion "
                              f"controller's and the sensor front-end's ports)")


def calibration_overrides(hw: HardwareConfig) -> list[str]:
    """The calibration file's values as ``key=value`` overrides (``rig.k_s=0.35``, ...).

    The file is what ``rthm identify --write-config`` writes: ``[rig]`` and possibly
    ``[predictor]`` tables of numbers.
    """
    if not hw.calibration:
        return []
    path = Path(hw.calibration)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"hardware.calibration {path}: cannot read it: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"hardware.calibration {path}: not valid TOML: {exc}") from None
    overrides = []
    for section, table in data.items():
        if section not in ("rig", "predictor") or not isinstance(table, dict):
            raise ConfigError(f"hardware.calibration {path}: only [rig] and [predictor] "
                              f"tables belong in a calibration file (found {section!r})")
        for key, value in table.items():
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"hardware.calibration {path}: {section}.{key} must be a "
                                  f"number (got {value!r})")
            overrides.append(f"{section}.{key}={value!r}")
    return overrides


# -- backends -----------------------------------------------------------------------------------
class BackendError(RuntimeError):
    """The rig backend failed; the message names the device and what happened."""


class RigBackend(Protocol):
    """What the rig service (and any runner) needs of a rig (see the module docstring)."""

    name: str
    lifecycle: str
    error: str | None
    counters: dict[str, int]
    disabled_on_error: bool  # False: entering the error state, the last DI could not be written

    def configure(self) -> None: ...
    def activate(self) -> None: ...
    def read(self, t: float) -> SensorFrame: ...
    def write(self, angle: float, t: float) -> None: ...
    def deactivate(self) -> None: ...
    def close(self) -> None: ...
    def emergency_disable(self) -> None: ...
    def truth(self) -> dict[str, float] | None: ...
    def drive(self) -> dict[str, float] | None: ...


class VirtualBackend:
    """The virtual rig as a backend: physics advanced to each read's rig time.

    Rig time ``t`` of the first read is physics time 0. A target written at ``t`` counts from
    then (never from before the physics' present), so the motor's dead time starts when the
    command reached the rig.
    """

    name = "virtual"

    def __init__(self, config: Config, *, seed: int, tension: float, attached: bool) -> None:
        self.rig = VirtualRig(config.rig, seed=seed, tension=tension, attached=attached)
        self.lifecycle = "unconfigured"
        self.error: str | None = None
        self.origin: float | None = None  # rig time at physics time 0
        self.counters = {"refused": 0}
        self.disabled_on_error = True

    def configure(self) -> None:
        self.lifecycle = "inactive"

    def activate(self) -> None:
        self.rig.enable()
        self.lifecycle = "active"

    def deactivate(self) -> None:
        self.rig.disable()
        if self.lifecycle == "active":
            self.lifecycle = "inactive"

    def read(self, t: float) -> SensorFrame:
        if self.origin is None:
            self.origin = t
        self.rig.advance(max(self.rig.state.t, t - self.origin))
        return self.rig.read(self.rig.state.t)

    def write(self, angle: float, t: float) -> None:
        origin = t if self.origin is None else self.origin
        try:
            self.rig.command(angle, max(self.rig.state.t, t - origin))
        except ValueError:  # a non-finite target: refused, the motor keeps its last one
            self.counters["refused"] += 1

    def emergency_disable(self) -> None:
        self.rig.disable()

    def close(self) -> None:
        self.rig.disable()
        self.lifecycle = "unconfigured"

    def truth(self) -> dict[str, float] | None:
        s = self.rig.state
        return {"x_P": s.x, "tension": s.tension, "theta_M": s.theta_M}

    def drive(self) -> dict[str, float] | None:
        return None


class SerialBackend:
    """FAULHABER MCBL 3006 S + sensor front-end over serial ports (see the module docstring).

    ``clock`` gives the rig time of a monotonic instant (the service's clock), so that the
    motor position read back and the acknowledgement of each target carry rig times.
    """

    name = "serial"

    def __init__(self, hw: HardwareConfig, *, clock: Callable[[float], float]) -> None:
        require_ports(hw)
        self.hw = hw
        self.clock = clock
        self.lifecycle = "unconfigured"
        self.error: str | None = None
        self.motor: FaulhaberMCBL | None = None
        self.frontend: SensorFrontEnd | None = None
        self.position = 0.0  # motor angle read back [rad]
        self.position_t = -math.inf  # rig time of that read-back
        self._target: tuple[float, float] | None = None  # (angle, t) waiting for the line
        self._in_flight: tuple[float, float] | None = None  # (angle, t) on the line
        # (t of the command, ack time, the target's angle)
        self._acknowledged: tuple[float, float, float] | None = None
        self.counters = {"targets": 0, "sent": 0, "replaced": 0, "refused": 0, "positions": 0}
        self.disabled_on_error = True  # False: the last DI could not be written
        self._polled = -math.inf  # when POS was last read while the drive was off
        self._written = -math.inf  # when the last batch or lone POS went on the line

    def _fail(self, exc: BaseException) -> BackendError:
        """Enter the error state, try a last DI, and give the error to raise."""
        self.lifecycle = "error"
        self.error = str(exc)
        self.disabled_on_error = False
        if self.motor is not None:
            try:
                self.motor.disable()
                self.disabled_on_error = True
            except FaulhaberError as failure:
                # written, but not acknowledged (a silent controller) or not even written (the
                # port is gone)
                self.disabled_on_error = not isinstance(failure, FaulhaberPortError)
        return BackendError(self.error)

    def _connect(self) -> FaulhaberMCBL:
        """Connect at the power-up rate, switching to the run rate; a controller still powered
        from an earlier run may be at the run rate already: tried second."""
        hw = self.hw
        common = dict(timeout=hw.motor_timeout, node=None if hw.node < 0 else hw.node,
                      increments_per_rev=hw.increments_per_rev, gear_ratio=hw.gear_ratio,
                      angle_limits=(hw.angle_min, hw.angle_max))
        try:
            return FaulhaberMCBL(hw.motor_port, baudrate=hw.motor_baudrate,
                                 set_baudrate=hw.motor_run_baudrate or None, **common)
        except FaulhaberTimeout:
            if not hw.motor_run_baudrate or hw.motor_run_baudrate == hw.motor_baudrate:
                raise
            return FaulhaberMCBL(hw.motor_port, baudrate=hw.motor_run_baudrate, **common)

    def configure(self) -> None:
        hw = self.hw
        try:
            self.motor = self._connect()
            self.position = self.motor.position()
            self._polled = time.monotonic()
            self.frontend = SensorFrontEnd(hw.sensor_port, baudrate=hw.sensor_baudrate,
                                           timeout=hw.sensor_timeout)
        except (FaulhaberError, FrontEndError) as exc:
            self.close()
            self.lifecycle = "error"
            self.error = str(exc)
            raise BackendError(str(exc)) from None
        self.lifecycle = "inactive"

    def activate(self) -> None:
        if self.lifecycle != "inactive" or self.motor is None:
            raise BackendError(f"cannot activate the drive from the {self.lifecycle} state"
                               + (f" ({self.error})" if self.error else ""))
        try:
            self.position = self.motor.position()  # the arm holds where the motor is now
            self.motor.enable()
        except FaulhaberError as exc:
            raise self._fail(exc) from None
        self.lifecycle = "active"

    def deactivate(self) -> None:
        self._target = self._in_flight = None
        if self.motor is None or self.lifecycle == "error":
            return
        try:
            self.motor.disable()
        except FaulhaberError as exc:
            raise self._fail(exc) from None
        self.lifecycle = "inactive"

    def _service(self) -> None:
        """Collect the answers that came; put the waiting target on the line if it is free."""
        motor = self.motor
        assert motor is not None
        try:
            motor.poll()
            if motor.read_back is not None:
                angle, _ = motor.read_back
                # stamped when the controller took it, not when its answer came in
                self.position, self.position_t = angle, self.clock(motor.read_back_sampled)
            if not motor.busy and self._in_flight is not None:
                if math.isfinite(motor.acknowledged_at):
                    self._acknowledged = (self._in_flight[1], self.clock(motor.acknowledged_at),
                                          self._in_flight[0])
                self._in_flight = None
            if self._target is not None and self.lifecycle == "active" and not motor.busy:
                angle, _ = self._target
                try:
                    sent = motor.submit(angle, read_position=True)
                except ValueError as exc:
                    # non-finite or beyond the soft limits: never sent; the motor would freeze
                    # at its last target while the loop runs on, so the test stops here
                    self.counters["refused"] += 1
                    raise self._fail(exc) from None
                if sent:
                    self._in_flight, self._target = self._target, None
                    self.counters["sent"] += 1
                    self._written = time.monotonic()
            elif self._target is None and self.lifecycle == "active" and not motor.busy \
                    and time.monotonic() - self._written >= POS_EVERY \
                    and line_time(["POS"], ["-99999999"], motor.baudrate) <= POS_SLOT:
                if motor.submit_position():
                    self._written = time.monotonic()
                    self.counters["positions"] += 1
            if self.lifecycle == "inactive" and time.monotonic() - self._polled > POS_IDLE:
                # the drive is off: whoever turns the shaft, the frames carry where it is
                self._polled = time.monotonic()
                self.position = motor.position()
                self.position_t = self.clock(self._polled)
        except FaulhaberError as exc:
            raise self._fail(exc) from None

    def read(self, t: float) -> SensorFrame:
        if self.lifecycle == "error":
            raise BackendError(self.error or "backend in error")
        assert self.frontend is not None
        self._service()
        try:
            frame = self.frontend.read(t)
        except FrontEndError as exc:
            raise self._fail(exc) from None
        return dataclasses.replace(frame, motor_position=self.position)

    def write(self, angle: float, t: float) -> None:
        if self.lifecycle != "active":
            return
        if self._target is not None:
            self.counters["replaced"] += 1
        self.counters["targets"] += 1
        self._target = (angle, t)
        self._service()

    def emergency_disable(self) -> None:
        """A last ``DI`` written straight to the port, unchecked (a second signal)."""
        if self.motor is not None:
            self.motor.write_raw_disable()

    def close(self) -> None:
        motor = self.motor
        if motor is not None and self.hw.motor_run_baudrate and self.lifecycle != "error":
            try:  # DI, then back to the power-up rate, so that the next connect finds it
                motor.disable()
                if motor.baudrate != self.hw.motor_baudrate:
                    motor.set_baudrate(self.hw.motor_baudrate)
            except (FaulhaberError, ValueError) as exc:
                log.warning("rig: could not set the controller back to %d baud: %s",
                            self.hw.motor_baudrate, exc)
        for device in (self.motor, self.frontend):
            if device is None:
                continue
            try:
                device.close()  # the driver sends DI before it lets the port go
            except (FaulhaberError, FrontEndError, OSError):
                pass
        self.motor = self.frontend = None
        if self.lifecycle != "error":
            self.lifecycle = "unconfigured"

    def truth(self) -> dict[str, float] | None:
        return None  # hardware knows only what its sensors say

    def drive(self) -> dict[str, float] | None:
        """The newest acknowledged target: its angle, the arrival time it came with and its
        acknowledgement on the rig clock, the line time of its batch, and the position read
        back."""
        if self._acknowledged is None or self.motor is None:
            return None
        t_cmd, acked, target = self._acknowledged
        return {"t_cmd": t_cmd, "acknowledged": acked, "target": target,
                "batch_time": float(getattr(self.motor, "batch_time", math.nan)),
                "position": self.position, "position_t": self.position_t}


def open_backend(hw: HardwareConfig, config: Config, *, seed: int, tension: float,
                 attached: bool, clock: Callable[[float], float]) -> RigBackend:
    """The backend ``hw.backend`` names, not yet configured."""
    if hw.backend == "virtual":
        return VirtualBackend(config, seed=seed, tension=tension, attached=attached)
    if hw.backend == "serial":
        return SerialBackend(hw, clock=clock)
    raise ConfigError(f"hardware.backend {hw.backend!r} is not known ({', '.join(BACKENDS)})")
