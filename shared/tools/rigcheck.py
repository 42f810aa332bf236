"""``rthm rig check``: is the rig's hardware there, and does it behave? (DESIGN §2, §7)

The check connects to the motion controller (FAULHABER MCBL 3006 S, :mod:`rthm.rig.faulhaber`)
and the sensor front-end (:mod:`rthm.rig.frontend`) named in the ``[hardware]`` table of a TOML
file, then

1. reads every sensor for ``--duration`` seconds (the drive disabled) and reports the frame rate,
   the noise of each sensor (standard deviation of the raw value and of the calibrated one) and
   the front-end's loss counters, plus the motor position read back (``POS``) and its round trip;
2. only after an explicit confirmation (a prompt, or ``--yes``; refused when stdin is not a
   terminal), enables the drive, moves ``hardware.move`` radians away and back, verifies each
   position read back within ``hardware.tolerance``, and disables the drive. ``DI`` is sent on
   every exit path (``finally``, the driver's ``with`` block, SIGINT/SIGTERM); the driver's soft
   limits are narrowed to the start position ± ``hardware.move_limit`` before ``EN``.

Configuration (the other tables of the file, all optional, give the calibration used to express
the noise in SI units)::

    [hardware]
    motor_port = "/dev/ttyUSB0"     # device path or pyserial URL of the MCBL 3006 S
    sensor_port = "/dev/ttyACM0"    # device path or pyserial URL of the sensor front-end
    motor_baudrate = 9600           # bit/s
    sensor_baudrate = 921600        # bit/s
    increments_per_rev = 3000       # controller increments per motor revolution
    gear_ratio = 43.0               # gearhead reduction
    move = 0.05                     # rad, output shaft: the test move (sign = direction)
    move_limit = 0.2                # rad: largest |move| accepted, and the soft-limit window
    tolerance = 0.002               # rad: accepted error of a position read back
    settle_time = 2.0               # s: longest wait for the motor to reach a target

``--emulate`` runs the same check against the two emulators on pseudo-terminals, fed by one
virtual rig in real time (:class:`EmulatedRig`), so it needs no hardware. The module also holds
the small adapters that put the FAULHABER driver in a model-in-the-loop run
(:class:`CommandTime`, :class:`TimedMotor`; the emulator is
:func:`rthm.rig.emulated.motion_controller_emulator`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rthm import subcommands
from rthm.config import Config, ConfigError, from_dict, load_toml
from rthm.rig.emulated import EmulatedRig
from rthm.rig.faulhaber import (
    FaulhaberError,
    FaulhaberMCBL,
)
from rthm.rig.frontend import FrontEndError, SensorFrontEnd
from rthm.rig.hardware import HardwareConfig, hardware_from_dict
from rthm.rig.interface import MotorBackend, calibration_of

READ_PERIOD = 0.01
"""Period of the sensor reads of the check [s] (the front-end streams faster)."""
POS_EVERY = 10
"""Query the motor position every this many sensor reads (``POS`` costs ~10 ms at 9600 baud)."""


# -- configuration ------------------------------------------------------------------------------
def load_check_config(path: Path) -> tuple[HardwareConfig, Config]:
    """``[hardware]`` and the rig configuration (the other tables) of a rig-check file."""
    data = dict(load_toml(path))
    hardware = data.pop("hardware", None)
    if hardware is None:
        raise ConfigError(f"{path}: no [hardware] table (motor_port, sensor_port, ...)")
    return hardware_from_dict(hardware, base=path.parent), from_dict(data)


# -- the driver in a model-in-the-loop run ------------------------------------------------------
class CommandTime:
    """Rig time of the command in flight: the serial line carries no time, so the runner notes
    it here before each command and the emulator's ``on_target`` reads it (``clock()``)."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class TimedMotor:
    """A :class:`MotorBackend` that notes each command's rig time ``t`` in ``clock``, then sends
    the command through ``drive`` (which blocks until it is acknowledged, so the emulator has
    acted on it, at ``clock()``, when ``command`` returns)."""

    def __init__(self, drive: MotorBackend, clock: CommandTime) -> None:
        self.drive = drive
        self.clock = clock

    def enable(self) -> None:
        self.drive.enable()

    def disable(self) -> None:
        self.drive.disable()

    def command(self, angle: float, t: float) -> None:
        self.clock.t = t
        self.drive.command(angle, t)


# -- the check ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class SensorReport:
    """What ``duration`` seconds of sensor reads showed (drive disabled).

    Rates in frames (or answers) per second of wall time; ``*_std`` are standard deviations over
    the reads, raw (counts, s, V) and calibrated (rad, m, N). The ultrasound also has a robust
    std, 1.4826·median|x − median x|, and the number of outliers (more than 5 robust stds from
    the median: echoes off nearby objects, 7.2.1); ``loss`` holds the front-end's counters
    accumulated during the reads.
    """

    duration: float
    frames: int
    frame_rate: float
    reads: int
    encoder_count_std: float
    wheel_angle_std: float
    echo_std: float
    position_std: float
    position_std_robust: float
    position_outliers: int
    position_mean: float
    bridge_voltage_std: float
    force_std: float
    force_mean: float
    motor_position: float
    motor_position_std: float
    pos_queries: int
    pos_round_trip_max: float
    loss: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class MotionReport:
    """The bounded move: start and target [rad], the positions read back once settled [rad],
    and how long each leg took to come within the tolerance [s]."""

    start: float
    target: float
    reached: float
    back: float
    time_out: float
    time_back: float
    error_out: float
    error_back: float
    tolerance: float

    @property
    def ok(self) -> bool:
        return self.error_out <= self.tolerance and self.error_back <= self.tolerance


_LOSS_FIELDS = ("frames_missed", "counter_jumps", "counter_resets", "crc_errors",
                "length_errors", "version_errors", "resyncs", "bytes_skipped", "no_echo",
                "repeats")


def measure_sensors(
    frontend: SensorFrontEnd, drive: FaulhaberMCBL, config: Config, *, duration: float,
) -> SensorReport:
    """Read every sensor every :data:`READ_PERIOD` for ``duration`` s, to absolute deadlines;
    a frame read again before a new one came counts once."""
    cal = calibration_of(config.rig)
    before = frontend.stats
    counts, echoes, volts, positions = [], [], [], []
    round_trip = 0.0
    start = time.monotonic()
    deadline = start
    k = 0
    last: int | None = None
    while True:
        now = time.monotonic()
        if now - start >= duration:
            break
        frame = frontend.read(now - start)
        if frame.counter != last:  # a frame read twice (none came between) is one sample
            last = frame.counter
            counts.append(frame.encoder_count)
            echoes.append(frame.us_echo)
            volts.append(frame.bridge_voltage)
        if k % POS_EVERY == 0:
            positions.append(drive.position())
            round_trip = max(round_trip, drive.round_trip)
        k += 1
        deadline += READ_PERIOD  # absolute deadlines (STYLE 7)
        time.sleep(max(0.0, deadline - time.monotonic()))
    elapsed = time.monotonic() - start
    after = frontend.stats
    c = np.asarray(counts, dtype=float)
    e = np.asarray(echoes, dtype=float)
    v = np.asarray(volts, dtype=float)
    p = np.asarray(positions, dtype=float)
    frames = after.frames - before.frames
    wheel = 2.0 * math.pi / cal.counts_per_rev  # rad per count (7.1)
    x = cal.us_distance - 0.5 * cal.sound_speed * e  # x = d0 − c·t_echo/2 (7.2.1)
    force = cal.force_cal_a * v + cal.force_cal_b  # F = a·V + b (7.2.3)
    robust = 1.4826 * float(np.median(np.abs(x - np.median(x))))  # σ of a normal from its MAD
    return SensorReport(
        duration=elapsed, frames=frames, frame_rate=frames / elapsed if elapsed > 0 else 0.0,
        reads=len(counts), encoder_count_std=float(np.std(c)),
        wheel_angle_std=float(np.std(c)) * wheel, echo_std=float(np.std(e)),
        position_std=float(np.std(x)), position_std_robust=robust,
        position_outliers=int(np.sum(np.abs(x - np.median(x)) > 5.0 * robust)) if robust > 0
        else int(np.sum(x != np.median(x))),
        position_mean=float(np.median(x)),
        bridge_voltage_std=float(np.std(v)), force_std=float(np.std(force)),
        force_mean=float(np.mean(force)), motor_position=float(p[-1]),
        motor_position_std=float(np.std(p)), pos_queries=len(positions),
        pos_round_trip_max=round_trip,
        loss={name: getattr(after, name) - getattr(before, name) for name in _LOSS_FIELDS},
    )


def _settle(drive: FaulhaberMCBL, target: float, hw: HardwareConfig) -> tuple[float, float]:
    """Poll ``POS`` until it is within the tolerance of ``target`` and has stopped moving (two
    reads within two increments), or ``settle_time`` passes.

    Returns (the last position read [rad], when it first came within the tolerance [s], or
    ``settle_time`` if it never did).
    """
    start = time.monotonic()
    still = 2.0 * drive.scale.quantum
    reached = math.nan
    previous = math.nan
    while True:
        position = drive.position()
        elapsed = time.monotonic() - start
        near = abs(position - target) <= hw.tolerance
        if near and math.isnan(reached):
            reached = elapsed
        if (near and abs(position - previous) <= still) or elapsed >= hw.settle_time:
            return position, hw.settle_time if math.isnan(reached) else reached
        previous = position
        time.sleep(READ_PERIOD)


def bounded_move(drive: FaulhaberMCBL, hw: HardwareConfig) -> MotionReport:
    """Enable, move ``hw.move`` from the present position and back, verify, disable.

    The soft limits are narrowed to start ± ``move_limit`` before ``EN``, so the driver refuses
    any other target; ``DI`` is sent whatever happens (``finally``).
    """
    start = drive.position()
    target = start + hw.move
    drive.angle_limits = (start - hw.move_limit, start + hw.move_limit)
    t0 = time.monotonic()
    try:
        drive.enable()
        drive.command(target, time.monotonic() - t0)
        reached, time_out = _settle(drive, target, hw)
        drive.command(start, time.monotonic() - t0)
        back, time_back = _settle(drive, start, hw)
    finally:
        drive.disable()
    return MotionReport(
        start=start, target=target, reached=reached, back=back, time_out=time_out,
        time_back=time_back, error_out=abs(reached - target), error_back=abs(back - start),
        tolerance=hw.tolerance,
    )


@contextmanager
def open_hardware(hw: HardwareConfig) -> Iterator[tuple[FaulhaberMCBL, SensorFrontEnd]]:
    """Connect the motion controller (``ANSW2``, ``DI``, ``POS``), then the sensor front-end.

    Leaving the block closes both; the driver sends ``DI`` on the way out, on any path.
    """
    if not hw.motor_port or not hw.sensor_port:
        missing = "motor_port" if not hw.motor_port else "sensor_port"
        raise ConfigError(f"hardware.{missing} is not set (give it in [hardware], or use "
                          f"--emulate)")
    with ExitStack() as stack:
        drive = stack.enter_context(FaulhaberMCBL(
            hw.motor_port, baudrate=hw.motor_baudrate, timeout=hw.motor_timeout,
            node=None if hw.node < 0 else hw.node, increments_per_rev=hw.increments_per_rev,
            gear_ratio=hw.gear_ratio))
        frontend = stack.enter_context(SensorFrontEnd(
            hw.sensor_port, baudrate=hw.sensor_baudrate, timeout=hw.sensor_timeout))
        yield drive, frontend


def confirmed(prompt: str, *, yes: bool, stdin_is_tty: bool,
              ask: Callable[[str], str] | None = None) -> tuple[bool, str]:
    """(go ahead?, why not) for enabling the motor: ``--yes``, or ``y``/``yes`` at a prompt on
    a terminal (``ask``, default :func:`input`); without a terminal and without ``--yes``
    the answer is no."""
    if yes:
        return True, ""
    if not stdin_is_tty:
        return False, "stdin is not a terminal: rerun with --yes to confirm the motor move"
    try:
        answer = (ask or input)(prompt)
    except EOFError:
        return False, "no answer"
    if answer.strip().lower() in ("y", "yes"):
        return True, ""
    return False, "not confirmed"


# -- report -------------------------------------------------------------------------------------
def sensor_lines(hw: HardwareConfig, r: SensorReport) -> list[str]:
    loss = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in r.loss.items())
    return [
        f"motor   {hw.motor_port}: MCBL 3006 S at {r.motor_position:.5f} rad "
        f"(std {r.motor_position_std:.2g} rad over {r.pos_queries} POS, round trip max "
        f"{r.pos_round_trip_max * 1e3:.1f} ms)",
        f"sensors {hw.sensor_port}: {r.frame_rate:.1f} frames/s over {r.duration:.2f} s "
        f"({r.frames} frames, {r.reads} reads)",
        f"  encoder     std {r.encoder_count_std:.3g} counts = {r.wheel_angle_std:.3g} rad",
        f"  ultrasound  std {r.echo_std:.3g} s = {r.position_std:.3g} m, robust "
        f"{r.position_std_robust:.3g} m with {r.position_outliers} outliers (median position "
        f"{r.position_mean:.4f} m)",
        f"  force ring  std {r.bridge_voltage_std:.3g} V = {r.force_std:.3g} N "
        f"(mean force {r.force_mean:.3f} N)",
        f"  frame loss  {loss}",
    ]


def motion_lines(m: MotionReport) -> list[str]:
    verdict = "ok" if m.ok else f"FAILED (tolerance {m.tolerance:g} rad)"
    return [
        f"motor move  {m.start:.5f} -> {m.target:.5f} rad: within tolerance after "
        f"{m.time_out:.3f} s, read back {m.reached:.5f} rad (error {m.error_out:.2g} rad); "
        f"back within {m.time_back:.3f} s, read back {m.back:.5f} rad (error "
        f"{m.error_back:.2g} rad): {verdict}; drive disabled",
    ]


# -- command line -------------------------------------------------------------------------------
def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``rthm rig check`` to the top-level sub-commands of the ``rthm`` parser."""
    sp = subcommands.group(subparsers, "rig", help="the rig's hardware",
                           dest="rig_command").add_parser(
        "check", help="connect to the hardware, measure the sensors, make one small move",
        description="Connect to the motion controller and the sensor front-end of a [hardware] "
        "table, read every sensor for a while and report rates, noise and frame loss; then, "
        "only once confirmed, enable the motor, move it a little and back, verify the "
        "position read back and disable it.")
    sp.add_argument("config", nargs="?", help="TOML file with a [hardware] table (optional with "
                    "--emulate; its other tables give the rig calibration)")
    sp.add_argument("--emulate", action="store_true",
                    help="check the emulators on ptys, fed by a virtual rig (no hardware)")
    sp.add_argument("--yes", action="store_true",
                    help="enable and move the motor without asking")
    sp.add_argument("--no-move", action="store_true", help="sensors only; never enable")
    sp.add_argument("--duration", type=float, default=2.0,
                    help="how long to read the sensors [s] (default 2)")
    sp.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    sp.add_argument("--seed", type=int, default=0, help="seed of the emulated rig")
    sp.set_defaults(func=cmd_rig_check)


def cmd_rig_check(args: argparse.Namespace) -> int:
    """Run the check; 0 when everything asked for passed, 1 otherwise, 2 on a bad config."""
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(f"--duration must be > 0 s (got {args.duration})")
    if args.config:
        hw, config = load_check_config(Path(args.config))
    elif args.emulate:
        hw, config = HardwareConfig(), Config()
    else:
        raise ConfigError("rthm rig check needs a CONFIG with a [hardware] table (or --emulate)")
    report: dict[str, Any] = {}
    try:
        with ExitStack() as stack:
            if args.emulate:
                hw = stack.enter_context(EmulatedRig(config, hw, seed=args.seed)).hardware
            status = _check(hw, config, args, report)
    except (FaulhaberError, FrontEndError) as exc:
        print(f"rthm: error: {exc}", file=sys.stderr)
        report["error"] = str(exc)
        status = 1
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return status


def _check(hw: HardwareConfig, config: Config, args: argparse.Namespace,
           report: dict[str, Any]) -> int:
    with open_hardware(hw) as (drive, frontend):
        sensors = measure_sensors(frontend, drive, config, duration=args.duration)
        report["sensors"] = dataclasses.asdict(sensors)
        for line in sensor_lines(hw, sensors):
            print(line)
        if args.no_move:
            print("rig check: sensors read; motor not enabled (--no-move)")
            return 0
        prompt = (f"Enable the motor on {hw.motor_port} and move it {hw.move:+g} rad and back? "
                  "Make sure the rig is clear. [y/N] ")
        go, why = confirmed(prompt, yes=args.yes, stdin_is_tty=sys.stdin.isatty())
        if not go:
            report["motion"] = {"skipped": why}
            print(f"rthm: motor not enabled: {why}", file=sys.stderr)
            return 1
        if threading.current_thread() is threading.main_thread():
            drive.install_signal_handlers()  # SIGINT/SIGTERM: DI first (restored on close)
        motion = bounded_move(drive, hw)
        report["motion"] = {**dataclasses.asdict(motion), "ok": motion.ok}
        for line in motion_lines(motion):
            print(line)
    print(f"rig check: {'OK' if motion.ok else 'FAILED'}")
    return 0 if motion.ok else 1
