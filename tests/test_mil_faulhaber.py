"""A MIL hybrid test with the motor commanded through the FAULHABER driver and its emulator.

Acceptance ("Real hardware"): Case I with the motor backend swapped for the MCBL 3006 S driver
talking to the emulator (on a pty, moving the run's virtual motor at the command's virtual time)
runs to the end and gives KPIs within 10 % of the same run with the virtual rig's own motor.
The only difference on the way is the controller's increments (2π/(3000·43) rad) instead of the
virtual motor's resolution.
"""

from __future__ import annotations

import math
from contextlib import ExitStack
from typing import Any

import numpy as np
import pytest

from rthm.cases import resolve
from rthm.rig.emulated import motion_controller_emulator
from rthm.rig.faulhaber import FaulhaberMCBL
from rthm.rig.faulhaber_emulator import FaulhaberEmulator
from rthm.rig.interface import MotorBackend
from rthm.rig.virtual import VirtualRig
from rthm.runtime import mil
from rthm.tools.rigcheck import CommandTime, TimedMotor

KPIS = ("force_mse", "force_nrmse", "force_peak_error", "x_P_nrmse", "x_N_nrmse",
        "psd_ratio_low_mode", "psd_ratio_high_mode")
QUANTUM = 2.0 * math.pi / (3000 * 43.0)


class WatchedMotor(TimedMotor):
    """Notes what the emulator had received when the runner enabled and disabled the drive."""

    def __init__(self, drive: MotorBackend, clock: CommandTime, emulator: FaulhaberEmulator):
        super().__init__(drive, clock)
        self.emulator = emulator
        self.log_before_enable: list[str] | None = None
        self.log_after_disable: list[str] | None = None

    def enable(self) -> None:
        self.log_before_enable = self.emulator.log
        super().enable()

    def disable(self) -> None:
        super().disable()
        self.log_after_disable = self.emulator.log


@pytest.fixture(scope="module")
def runs() -> dict[str, Any]:
    _, config = resolve("hybrid_case1", ["run.duration=60"])
    own = mil.run(config)
    clock = CommandTime()
    made: dict[str, Any] = {}
    with ExitStack() as stack:

        def through_driver(rig: VirtualRig) -> MotorBackend:
            emulator = stack.enter_context(motion_controller_emulator(rig, clock))
            # θ_M follows the wheel (8.2): Case I winds up to ~7.6 rad, past the default ±2π
            drive = stack.enter_context(FaulhaberMCBL(
                emulator.path, timeout=1.0, angle_limits=(-4 * math.pi, 4 * math.pi)))
            made.update(emulator=emulator, drive=drive, rig=rig)
            motor = WatchedMotor(drive, clock, emulator)
            made["motor"] = motor
            return motor

        driven = mil.run(config, motor=through_driver)
        made["enabled_at_end"] = made["emulator"].enabled
    return {"own": own, "driven": driven, **made}


def test_the_run_through_the_driver_completes(runs: dict[str, Any]) -> None:
    own, driven = runs["own"], runs["driven"]
    assert driven.kpis["all_finite"] is True
    assert driven.signals["t"].size == own.signals["t"].size == 3000
    log = runs["emulator"].log
    assert log.count("M") == 3000  # one LA + M per tick, each acknowledged
    assert runs["emulator"].counters["errors"] == 0
    assert runs["drive"].counters["timeouts"] == 0


def test_kpis_within_ten_percent_of_the_virtual_motor(runs: dict[str, Any]) -> None:
    own, driven = runs["own"].kpis, runs["driven"].kpis
    for name in KPIS:
        assert driven[name] == pytest.approx(own[name], rel=0.10), name


def test_commands_reach_the_virtual_motor_quantised_at_the_virtual_time(
    runs: dict[str, Any],
) -> None:
    own, driven = runs["own"].signals, runs["driven"].signals
    # the same loop, so the first command is the same; then the runs drift apart slightly
    assert driven["theta_M_cmd"][0] == own["theta_M_cmd"][0]
    first = next(e for e in runs["emulator"].log if e.startswith("LA"))
    assert int(first[2:]) * QUANTUM == pytest.approx(own["theta_M_cmd"][0], abs=0.5 * QUANTUM)
    # the target took effect at t_k + computation delay + dead time, as with the own motor:
    # motor read-back agrees with the own motor's to within a few increments early on
    k = 10
    assert np.max(np.abs(driven["theta_M"][:k] - own["theta_M"][:k])) < 5 * QUANTUM
    assert runs["rig"].state.t == pytest.approx(60.0)


def test_enable_only_by_the_runner_and_disabled_at_the_end(runs: dict[str, Any]) -> None:
    motor = runs["motor"]
    before = motor.log_before_enable
    assert before is not None and "EN" not in before
    assert before[:3] == ["ANSW2", "DI", "POS"]  # what connecting sends
    log = runs["emulator"].log
    assert log.count("EN") == 1
    assert log.index("EN") == len(before)  # the runner's explicit enable
    assert not any(e.startswith("LA") for e in log[: log.index("EN")])
    after = motor.log_after_disable
    assert after is not None and after[-1] == "DI"  # the runner's DI at the end
    assert not runs["enabled_at_end"]
    assert not runs["rig"].enabled


def test_default_motor_is_unchanged() -> None:
    _, config = resolve("hybrid_case1", ["run.duration=5"])
    a, b = mil.run(config), mil.run(config, motor=None)
    for name, values in a.signals.items():
        assert np.array_equal(values, b.signals[name], equal_nan=True), name


def test_a_backend_object_is_used_as_it_is() -> None:
    """A plain backend (not a factory): the runner only enables, commands and disables it."""

    class Recorder:
        def __init__(self) -> None:
            self.calls: list[tuple[str, float]] = []

        def enable(self) -> None:
            self.calls.append(("enable", math.nan))

        def disable(self) -> None:
            self.calls.append(("disable", math.nan))

        def command(self, angle: float, t: float) -> None:
            self.calls.append(("command", t))

    _, config = resolve("hybrid_case1", ["run.duration=1"])
    rec = Recorder()
    mil.run(config, motor=rec)
    assert rec.calls[0][0] == "enable" and rec.calls[-1][0] == "disable"
    times = [t for name, t in rec.calls if name == "command"]
    T, delay = config.loop.period, config.loop.computation_delay
    assert times == pytest.approx([k * T + delay for k in range(50)])
