"""The rig boundary: what hardware speaks, and what every backend implements.

A backend gives raw sensor frames (counts, echo times, volts) and takes absolute motor angle
targets. The virtual rig, the FAULHABER driver and a replay all implement the same two
protocols, so swapping them touches no algorithm (STYLE 5).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from rthm.blocks.calibration import SensorCalibration
from rthm.config import RigConfig


@dataclass(frozen=True)
class SensorFrame:
    """One raw sample of every rig sensor, taken at rig time ``t``.

    Attributes
    ----------
    t : sample time on the rig clock [s]
    counter : sample counter (increments by one per frame)
    encoder_count : wheel encoder count since zeroing [-]
    us_echo : ultrasound echo time (there and back) [s]
    bridge_voltage : force-ring bridge voltage [V]
    motor_position : motor angle read back from the motion controller (``POS``) [rad]
    """

    t: float
    counter: int
    encoder_count: int
    us_echo: float
    bridge_voltage: float
    motor_position: float


class SensorBackend(Protocol):
    def read(self, t: float) -> SensorFrame:
        """The sensor frame sampled at rig time ``t``."""
        ...


class MotorBackend(Protocol):
    def enable(self) -> None:
        """Activate the drive (``EN``); only ever called by an explicit arm step."""
        ...

    def disable(self) -> None:
        """Deactivate the drive (``DI``); safe to call in any state."""
        ...

    def command(self, angle: float, t: float) -> None:
        """Load a new absolute output-shaft target [rad] and start motion (``LA`` + ``M``).

        ``t`` is the rig time at which the command leaves the controller.
        """
        ...


def calibration_of(rig: RigConfig) -> SensorCalibration:
    """The sensor calibration of a rig configuration (7.1-7.2): the thesis rig's by default,
    the bench's once a ``[hardware]`` calibration file is overlaid on the configuration."""
    return SensorCalibration(
        encoder_ppr=rig.encoder_ppr,
        encoder_ratio=rig.encoder_ratio,
        force_cal_a=rig.force_cal_a,
        force_cal_b=rig.force_cal_b,
        us_distance=rig.us_distance,
    )


def rest_position(params: RigConfig, tension: float, *, attached: bool = True) -> float:
    """Position of the mass at the start of a test: at rest under ``tension``, plus ``x0``
    (x_eq = T/k_P; the encoder is referenced to it)."""
    if params.mass_fixed:
        return 0.0
    x_eq = tension / params.k_P if attached else 0.0
    return x_eq + params.x0
