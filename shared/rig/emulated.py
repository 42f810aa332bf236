"""Emulated hardware with physics behind it: the bench's stand-in (``rthm emulate rig``).

:class:`EmulatedRig` serves the two serial devices of the rig on pseudo-terminals over one
virtual rig running in real time:

- the **sensor front-end** (:class:`~rthm.rig.frontend_emulator.FrontEndEmulator`) advances
  the physics frame by frame (1 kHz by default) and streams the sensors as
  docs/sensor-protocol.md frames;
- the **motion controller** (:class:`~rthm.rig.faulhaber_emulator.FaulhaberEmulator`) speaks
  the MCBL 3006 S protocol at the configured baud rate, spending each character's line time
  (10 bits a character: 1.04 ms at 9600 baud), and a target it starts (``M``) becomes the
  virtual motor's target at the physics' present, after which the motor's dead time and lag
  (``rig.motor_dead_time``, ``rig.motor_lag``) act. The command path's delay is thus the
  protocol's line time plus the motor's, as on the bench, not a constant.

Both share one lock around the physics. The rig services open the two pty paths (or the
stable symlinks ``--motor-link`` / ``--sensor-link``) exactly as they would open
``/dev/ttyUSB0`` and ``/dev/ttyACM0``: nothing else tells them apart from the bench.

Faults can be scheduled at emulator times (``--fault KIND@SECONDS``), or counted from the
drive's first enable (``--fault KIND@+SECONDS``: the arm, one second before a launched test
starts), to rehearse what the rig side does when hardware misbehaves: ``motor-unplug`` /
``sensor-unplug`` (the pty goes away), ``motor-silent`` (the controller stops answering),
``motor-overtemperature`` (the drive disables itself and says so), ``sensor-stall`` (no more
frames), ``sensor-corrupt`` (every frame bit-flipped for ``--burst`` seconds).

With ``--truth FILE`` the emulator writes the true physical state (mass position, wire
tension, motor angle) at 100 Hz to a CSV file when it stops: what a lab would measure with an
independent reference sensor, for judging a run's estimates.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import FrameType, TracebackType

from rthm import subcommands
from rthm.config import Config
from rthm.rig.faulhaber import BAUDRATES, DEFAULT_GEAR_RATIO, DEFAULT_INCREMENTS_PER_REV
from rthm.rig.faulhaber_emulator import FaulhaberEmulator
from rthm.rig.frontend import DEFAULT_RATE
from rthm.rig.frontend_emulator import Faults, FrontEndEmulator
from rthm.rig.hardware import HardwareConfig
from rthm.rig.interface import SensorFrame
from rthm.rig.virtual import VirtualRig

FAULT_KINDS = ("motor-unplug", "motor-silent", "motor-overtemperature", "sensor-unplug",
               "sensor-stall", "sensor-corrupt")
TRUTH_EVERY = 10  # frames between truth rows (100 Hz at the default 1 kHz)


def motion_controller_emulator(
    rig: VirtualRig,
    clock: Callable[[], float],
    *,
    increments_per_rev: int = DEFAULT_INCREMENTS_PER_REV,
    gear_ratio: float = DEFAULT_GEAR_RATIO,
    baudrate: int | None = None,
    lock: threading.Lock | None = None,
    enabled: Callable[[], None] | None = None,
) -> FaulhaberEmulator:
    """An MCBL 3006 S emulator (not started) that moves ``rig``'s motor model.

    ``M`` becomes ``rig.command(θ_target, clock())``, ``POS`` answers the rig's motor angle,
    ``EN``/``DI`` enable and disable the rig's motor; each under ``lock`` when given (the
    physics runs in another thread). ``baudrate`` None answers at once (model-in-the-loop
    runs); a rate spends the line time of every character. ``enabled`` is called after each
    enable.
    """
    guard = lock if lock is not None else contextlib.nullcontext()

    def on_target(angle: float) -> None:
        with guard:
            rig.command(angle, clock())

    def position() -> float:
        with guard:
            return rig.state.theta_M

    def on_enable() -> None:
        with guard:
            rig.enable()
        if enabled is not None:
            enabled()

    def on_disable() -> None:
        with guard:
            rig.disable()

    return FaulhaberEmulator(
        on_target=on_target, position=position, on_enable=on_enable, on_disable=on_disable,
        increments_per_rev=increments_per_rev, gear_ratio=gear_ratio, baudrate=baudrate,
    )


@dataclass(frozen=True)
class Fault:
    """One scheduled fault: ``kind`` (see :data:`FAULT_KINDS`) at emulator time ``at`` [s],
    or ``at`` after the drive was first enabled (``after_enable``)."""

    kind: str
    at: float
    after_enable: bool = False

    @classmethod
    def parse(cls, text: str) -> Fault:
        kind, sep, at = text.partition("@")
        if kind not in FAULT_KINDS or not sep:
            raise ValueError(f"--fault must be KIND@SECONDS or KIND@+SECONDS with KIND one of "
                             f"{', '.join(FAULT_KINDS)} (got {text!r})")
        after_enable = at.startswith("+")
        number = at[1:] if after_enable else at
        try:
            if not number[:1].isdigit():  # "+-1", "++1", " +1": not a time this takes
                raise ValueError
            seconds = float(number)
        except ValueError:
            raise ValueError(f"--fault {text!r}: {at!r} is not a number of seconds") from None
        if not (math.isfinite(seconds) and seconds >= 0.0):
            raise ValueError(f"--fault {text!r}: the time must be finite and >= 0 s")
        return cls(kind, seconds, after_enable)


class EmulatedRig:
    """Both emulators on pseudo-terminals, fed by one virtual rig in real time.

    The sensor front-end emulator advances the rig's physics frame by frame and streams its
    sensors; the motion-controller emulator commands the rig's motor at the physics' present.
    :attr:`hardware` is the given ``[hardware]`` table with the two pty paths as ports. ``with``
    starts and stops both.

    Parameters
    ----------
    config : the rig's parameters (``config.rig``) and the case (initial tension)
    hardware : ports are filled in; increments, gear ratio and ``motor_baudrate`` are used
    seed : seed of the rig's noise and of the fault injector
    rate : sensor frames per second
    tension : wire tension at rest at the start [N]
    attached : wire attached to the mass (False: free decay)
    line_time : spend the motion controller's line time at ``hardware.motor_baudrate``
    faults : scheduled faults
    truth_every : frames between the rows of :attr:`truth` (10: 100 Hz at 1 kHz)
    """

    def __init__(self, config: Config, hardware: HardwareConfig, *, seed: int = 0,
                 rate: float = DEFAULT_RATE, tension: float = 2.0, attached: bool = True,
                 line_time: bool = False, faults: tuple[Fault, ...] = (),
                 burst: float = 1.0, truth_every: int = TRUTH_EVERY) -> None:
        self.config = config
        self.rig = VirtualRig(config.rig, seed=seed, tension=tension, attached=attached)
        self.lock = threading.Lock()
        rig, lock = self.rig, self.lock
        self.enabled_at = math.nan  # emulator time of the drive's first enable
        self._enabled = threading.Event()

        def enabled() -> None:
            if not self._enabled.is_set():
                self.enabled_at = self.elapsed
                self._enabled.set()

        self.motion = motion_controller_emulator(
            rig, lambda: rig.state.t, increments_per_rev=hardware.increments_per_rev,
            gear_ratio=hardware.gear_ratio,
            baudrate=hardware.motor_baudrate if line_time else None, lock=lock,
            enabled=enabled)
        # (physics t, x_P, tension, θ_M, θ_M target, CLOCK_MONOTONIC when it was computed)
        self.truth: list[tuple[float, float, float, float, float, float]] = []
        self._frames = 0

        def sample(t: float) -> SensorFrame:
            with lock:
                rig.advance(t)
                frame = rig.read(rig.state.t)
                if self._frames % truth_every == 0:
                    s = rig.state
                    self.truth.append((s.t, s.x, s.tension, s.theta_M, s.target,
                                       time.monotonic()))
                self._frames += 1
            return frame

        self.frontend = FrontEndEmulator(sample, rate=rate, seed=seed)
        self.hardware = dataclasses.replace(hardware, motor_port="",
                                            sensor_port=self.frontend.path)
        self.faults = faults  # each waits in a thread of its own
        self.burst = burst
        self.applied: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._schedulers: list[threading.Thread] = []
        self._burst_lock = threading.Lock()
        self._bursts = 0  # sensor-corrupt bursts under way
        self._before_burst = Faults()
        self._started = math.nan

    def __enter__(self) -> EmulatedRig:
        self.motion.start()
        self.hardware = dataclasses.replace(self.hardware, motor_port=self.motion.path)
        self.frontend.start()
        self._started = time.monotonic()
        for fault in self.faults:  # one waiter each: an enable may come before or after
            thread = threading.Thread(target=self._schedule, args=(fault,), name="rthm-fault",
                                      daemon=True)
            thread.start()
            self._schedulers.append(thread)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stop.set()
        for thread in self._schedulers:
            thread.join(timeout=2.0)
        self.frontend.stop()
        self.motion.stop()

    @property
    def elapsed(self) -> float:
        """Emulator time: seconds since the emulators started."""
        return time.monotonic() - self._started

    def inject(self, kind: str) -> None:
        """Apply one fault now (see the module docstring)."""
        if kind == "motor-unplug":
            self.motion.stop()
        elif kind == "motor-silent":
            self.motion.stall()
        elif kind == "motor-overtemperature":
            self.motion.inject_overtemperature()
        elif kind == "sensor-unplug":
            self.frontend.unplug()
        elif kind == "sensor-stall":
            self.frontend.paused = True
        elif kind == "sensor-corrupt":
            injector = self.frontend.injector
            with self._burst_lock:  # bursts may overlap: the last to end restores the first's
                if self._bursts == 0:
                    self._before_burst = injector.faults
                self._bursts += 1
                injector.faults = Faults(corrupt=1.0)
            stopped = self._stop.wait(self.burst)
            with self._burst_lock:
                self._bursts -= 1
                if self._bursts == 0:
                    injector.faults = self._before_burst
            if stopped:
                return
        else:
            raise ValueError(f"unknown fault {kind!r}")
        self.applied.append((self.elapsed, kind))

    def _schedule(self, fault: Fault) -> None:
        at = fault.at
        if fault.after_enable:
            while not self._enabled.wait(0.05):
                if self._stop.is_set():
                    return
            at += self.enabled_at
        if not self._stop.wait(max(0.0, at - self.elapsed)):
            print(f"rthm emulate rig: fault {fault.kind} at {self.elapsed:.2f} s",
                  file=sys.stderr, flush=True)
            self.inject(fault.kind)

    def write_truth(self, path: Path) -> None:
        """The true state at 100 Hz as CSV: t [s] (physics time), x_P [m], tension [N],
        theta_M [rad], theta_M_target [rad], monotonic [s] (the host's CLOCK_MONOTONIC when
        the row was computed: the rig clock is that minus the deployment's epoch)."""
        with self.lock:
            rows = list(self.truth)
        with path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["t", "x_P", "tension", "theta_M", "theta_M_target", "monotonic"])
            w.writerows(rows)


# -- CLI: ``rthm emulate rig`` ------------------------------------------------------------------
def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``rthm emulate rig`` (reusing an ``emulate`` command another module added)."""
    sp = subcommands.group(subparsers, "emulate", help="serve a hardware emulator on a pty",
                           dest="device").add_parser(
        "rig", help="the whole rig: motion controller and sensor front-end on two ptys over "
        "one virtual-rig physics in real time",
        description="Serve the FAULHABER MCBL 3006 S and the sensor front-end on two "
        "pseudo-terminals over one virtual rig running in real time; print a [hardware] table "
        "naming them; run until Ctrl-C or SIGTERM.")
    sp.add_argument("case", nargs="?", default="hybrid_case1",
                    help="built-in case or TOML file: the rig parameters and the initial "
                    "tension (default hybrid_case1)")
    sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a configuration key, e.g. --set rig.motor_dead_time=0.03")
    sp.add_argument("--baud", type=int, default=9600, choices=BAUDRATES,
                    help="the motion controller's line rate at power-up [bit/s] (default 9600)")
    sp.add_argument("--rate", type=float, default=DEFAULT_RATE, help="sensor frames per second")
    sp.add_argument("--seed", type=int, default=0, help="seed of the rig's noise")
    sp.add_argument("--motor-link", help="also make this symlink to the motor pty")
    sp.add_argument("--sensor-link", help="also make this symlink to the sensor pty")
    sp.add_argument("--fault", action="append", default=[], metavar="KIND@SECONDS",
                    help=f"schedule a fault ({', '.join(FAULT_KINDS)}) at emulator time "
                         "SECONDS, or +SECONDS after the drive's first enable")
    sp.add_argument("--burst", type=float, default=1.0,
                    help="how long sensor-corrupt lasts [s] (default 1)")
    sp.add_argument("--truth", metavar="FILE", help="write the true state (CSV) at exit")
    sp.set_defaults(func=cmd_emulate_rig)


def _link(link: str | None, target: str) -> None:
    if not link:
        return
    if os.path.lexists(link):
        if not os.path.islink(link):
            raise ValueError(f"{link} exists and is not a symlink")
        os.unlink(link)  # a stale link from an earlier run
    os.symlink(target, link)


def cmd_emulate_rig(args: argparse.Namespace) -> int:
    """Run until SIGINT/SIGTERM; print the [hardware] table on stdout."""
    from rthm.cases import initial_tension, resolve

    try:
        faults = tuple(Fault.parse(text) for text in args.fault)
        if not (math.isfinite(args.burst) and args.burst > 0):
            raise ValueError(f"--burst must be > 0 s (got {args.burst})")
        _, config = resolve(args.case, args.set)
        rig = EmulatedRig(
            config, HardwareConfig(motor_baudrate=args.baud), seed=args.seed, rate=args.rate,
            tension=initial_tension(config), attached=config.run.mode != "free_decay",
            line_time=True, faults=faults, burst=args.burst)
    except ValueError as exc:  # ConfigError is a ValueError
        print(f"rthm: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if stop.is_set():
            raise SystemExit(128 + signum)  # a second signal: leave now
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    links = [link for link in (args.motor_link, args.sensor_link) if link]
    try:
        with rig:
            try:
                _link(args.motor_link, rig.hardware.motor_port)
                _link(args.sensor_link, rig.hardware.sensor_port)
            except (ValueError, OSError) as exc:
                print(f"rthm: error: {exc}", file=sys.stderr)
                return 2
            hw = rig.hardware
            print("[hardware]\nbackend = \"serial\"\n"
                  f"motor_port = \"{args.motor_link or hw.motor_port}\"\n"
                  f"sensor_port = \"{args.sensor_link or hw.sensor_port}\"\n"
                  f"motor_baudrate = {args.baud}", flush=True)
            print(f"rthm emulate rig: motion controller on {hw.motor_port} at {args.baud} baud, "
                  f"sensor front-end on {hw.sensor_port} at {args.rate:g} frames/s; Ctrl-C or "
                  "SIGTERM to stop", file=sys.stderr, flush=True)
            while not stop.wait(0.2) and rig.frontend.alive:
                pass
        if args.truth:
            rig.write_truth(Path(args.truth))
        counters = " ".join(f"{k}={v}" for k, v in rig.motion.counters.items())
        print(f"rthm emulate rig: motion controller {counters}; sensor front-end "
              f"{rig.frontend.frames} frames", file=sys.stderr)
        if rig.frontend.error is not None:
            print(f"rthm: error: emulator stopped: {rig.frontend.error!r}", file=sys.stderr)
            return 1
        return 0
    finally:
        for link in links:
            with contextlib.suppress(OSError):
                if os.path.islink(link):
                    os.unlink(link)
        for s, h in previous.items():
            signal.signal(s, h)
