"""A sensor front-end emulator on a pseudo-terminal, with fault injection.

:class:`FrontEndEmulator` plays the microcontroller of ``docs/sensor-protocol.md``: a background
thread samples a source (a :class:`~rthm.rig.virtual.VirtualRig`, or any ``t ↦ SensorFrame``) at
a fixed frame rate, encodes each sample and writes it to the master side of a pty; a
:class:`~rthm.rig.frontend.SensorFrontEnd` opens the slave path as if it were ``/dev/ttyACM0``.
It speaks only what the hardware speaks (STYLE 5), so the driver cannot tell them apart.

:class:`FaultInjector` damages the byte stream the way a bad cable, an overrun UART or a busy
microcontroller does: flipped bits, dropped bytes, inserted garbage, skipped samples. It is
seeded and records what it did, so tests can check the decoder's counters against it.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import signal
import sys
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from types import FrameType, TracebackType

from rthm import subcommands
from rthm.config import RigConfig
from rthm.rig.frontend import DEFAULT_RATE, Frame, encode_frame
from rthm.rig.interface import SensorFrame
from rthm.rig.virtual import VirtualRig

Source = Callable[[float], SensorFrame]


def rig_source(rig: VirtualRig) -> Source:
    """``t ↦ frame`` of a virtual rig: advance its physics to ``t``, then sample it."""

    def sample(t: float) -> SensorFrame:
        rig.advance(t)
        return rig.read(rig.state.t)

    return sample


@dataclass(frozen=True)
class Faults:
    """What the emulator does to the byte stream (all probabilities in [0, 1]).

    Attributes
    ----------
    corrupt : fraction of frames with 1..max_flips distinct bits flipped (CRC-16/CCITT detects
        every error of up to 3 bits in a frame this size)
    drop : probability that any one byte is dropped
    garbage : fraction of frames followed by 1..max_garbage random bytes
    skip : fraction of samples never sent (the sample counter jumps)
    max_flips : most bits flipped in one corrupted frame
    max_garbage : longest garbage burst [bytes]
    """

    corrupt: float = 0.0
    drop: float = 0.0
    garbage: float = 0.0
    skip: float = 0.0
    max_flips: int = 3
    max_garbage: int = 16

    def __post_init__(self) -> None:
        for name in ("corrupt", "drop", "garbage", "skip"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"faults.{name} must be in [0, 1] (got {value!r})")
        if self.max_flips < 1 or self.max_garbage < 1:
            raise ValueError("faults.max_flips and faults.max_garbage must be >= 1")


@dataclass(frozen=True)
class Injection:
    """What the injector did to one frame: bit and byte positions are offsets in the frame."""

    skipped: bool = False
    flips: tuple[int, ...] = ()
    drops: tuple[int, ...] = ()
    garbage: bytes = b""

    @property
    def damaged(self) -> bool:
        """Whether the frame itself (not the garbage after it) was lost or altered."""
        return self.skipped or bool(self.flips) or bool(self.drops)


@dataclass(frozen=True)
class InjectorStats:
    frames: int
    skipped: int
    corrupted: int
    bits_flipped: int
    truncated: int
    bytes_dropped: int
    garbage_bursts: int
    garbage_bytes: int


class FaultInjector:
    """Seeded fault injection on whole frames: :meth:`apply` maps a frame to the bytes sent.

    Order per frame: skip it (nothing sent); else flip bits; else/also drop bytes; then append
    garbage. :attr:`last` records what happened to the latest frame.
    """

    def __init__(self, faults: Faults, *, seed: int) -> None:
        self.faults = faults
        self._rng = random.Random(seed)
        self.last = Injection()
        self._frames = self._skipped = self._corrupted = self._bits = 0
        self._truncated = self._dropped = self._bursts = self._garbage = 0

    @property
    def stats(self) -> InjectorStats:
        return InjectorStats(
            frames=self._frames, skipped=self._skipped, corrupted=self._corrupted,
            bits_flipped=self._bits, truncated=self._truncated, bytes_dropped=self._dropped,
            garbage_bursts=self._bursts, garbage_bytes=self._garbage,
        )

    def apply(self, frame: bytes) -> bytes:
        f, rng = self.faults, self._rng
        self._frames += 1
        if f.skip and rng.random() < f.skip:
            self._skipped += 1
            self.last = Injection(skipped=True)
            return b""
        data = bytearray(frame)
        flips: tuple[int, ...] = ()
        drops: tuple[int, ...] = ()
        garbage = b""
        if f.corrupt and rng.random() < f.corrupt:
            flips = tuple(sorted(rng.sample(range(8 * len(data)), rng.randint(1, f.max_flips))))
            for bit in flips:
                data[bit // 8] ^= 1 << (bit % 8)
            self._corrupted += 1
            self._bits += len(flips)
        if f.drop:
            drops = tuple(i for i in range(len(data)) if rng.random() < f.drop)
            if drops:
                for i in reversed(drops):
                    del data[i]
                self._truncated += 1
                self._dropped += len(drops)
        if f.garbage and rng.random() < f.garbage:
            garbage = rng.randbytes(rng.randint(1, f.max_garbage))
            data += garbage
            self._bursts += 1
            self._garbage += len(garbage)
        self.last = Injection(flips=flips, drops=drops, garbage=garbage)
        return bytes(data)


class FrontEndEmulator:
    """A microcontroller front-end on a pty, streaming ``source`` at ``rate`` frames/s.

    Frame ``k`` is the sample at emulated time ``t_k = k/rate`` (counter from the source,
    ``timestamp_us = round(t_k·10⁶)`` modulo 2^32), paced to absolute wall-clock deadlines
    (``next += 1/rate``; late deadlines are counted in ``overruns``, and after falling more than
    0.25 s behind the pacing restarts from now instead of bursting). The slave side is put in raw
    mode (``tty.setraw``) so the line discipline passes every byte untouched, and kept open so
    the pty lives while no client is attached. The master is non-blocking: bytes that do not
    fit the pty buffer (nobody reading) are dropped and counted in ``overflow_bytes``, as a UART
    with no listener loses them.

    Lifecycle: construct (the pty exists, :attr:`path` is valid) → :meth:`start` →
    :meth:`stop` (closes the pty; an emulator is not restarted). ``with`` starts and stops.

    Parameters
    ----------
    source : a virtual rig (advanced and sampled per frame) or any ``t ↦ SensorFrame``
    rate : frames per second
    faults : fault injection (default none)
    seed : seed of the fault injector
    history : how many sent frames (before fault injection) :meth:`sent` keeps
    """

    def __init__(
        self,
        source: VirtualRig | Source,
        *,
        rate: float = DEFAULT_RATE,
        faults: Faults | None = None,
        seed: int,
        history: int = 1024,
    ) -> None:
        if not (rate > 0.0 and math.isfinite(rate)):
            raise ValueError(f"rate must be > 0 frames/s (got {rate!r})")
        self.rate = rate
        self._source = rig_source(source) if isinstance(source, VirtualRig) else source
        self.injector = FaultInjector(faults or Faults(), seed=seed)
        self._history: deque[Frame] = deque(maxlen=history)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames = 0
        self.overruns = 0
        self.overflow_bytes = 0
        self.error: BaseException | None = None
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self._closed = False
        self.paused = False  # a stalled microcontroller: samples taken, nothing sent
        self._unplugged = False

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def sent(self) -> list[Frame]:
        """The last ``history`` frames produced, as encoded before fault injection."""
        with self._lock:
            return list(self._history)

    def start(self) -> None:
        if self._closed or self._thread is not None:
            raise RuntimeError("a front-end emulator is started once")
        self._thread = threading.Thread(target=self._run, name="rthm-frontend-emulator",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop streaming and close the pty (idempotent); the client then sees a lost port."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self._lock:
            if not self._closed:
                self._closed = True
                if not self._unplugged:
                    os.close(self._master)
                    os.close(self._slave)

    def unplug(self) -> None:
        """The cable is pulled: the pty goes away (its client sees a lost port) while the
        source keeps being sampled, so a rig's physics behind it runs on."""
        with self._lock:
            if self._closed or self._unplugged:
                return
            self._unplugged = True
            os.close(self._master)
            os.close(self._slave)

    def _write(self, data: bytes) -> None:
        with self._lock:  # never a write to a descriptor unplug() or stop() has closed
            if self.paused or self._unplugged or self._closed:
                return
            try:
                n = os.write(self._master, data) if data else 0
            except BlockingIOError:
                n = 0
            self.overflow_bytes += len(data) - n

    def _run(self) -> None:
        period = 1.0 / self.rate
        deadline = time.monotonic()
        k = 0
        try:
            while not self._stop.is_set():
                t = k * period
                frame = Frame.from_sensor_frame(self._source(t), timestamp_us=round(t * 1e6))
                wire = encode_frame(frame)
                with self._lock:
                    self._history.append(frame)
                self._write(self.injector.apply(wire))
                self.frames += 1
                k += 1
                deadline += period  # absolute deadlines (STYLE 7)
                delay = deadline - time.monotonic()
                if delay > 0.0:
                    self._stop.wait(delay)
                else:
                    self.overruns += 1
                    if delay < -0.25:
                        deadline = time.monotonic()
        except BaseException as exc:  # kept for the owner: a thread has nobody to raise to
            self.error = exc

    def __enter__(self) -> FrontEndEmulator:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()


# -- command line ----------------------------------------------------------------------------
def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``rthm emulate frontend`` to the top-level sub-commands of the ``rthm`` parser."""
    sp = subcommands.group(subparsers, "emulate", help="serve a hardware emulator on a pty",
                           dest="device").add_parser(
        "frontend", help="a sensor front-end on a pseudo-terminal, fed by the virtual rig",
        description="Stream docs/sensor-protocol.md frames from the virtual rig on a pty. "
        "Prints the device path on stdout, then runs until Ctrl-C or SIGTERM.",
    )
    sp.add_argument("case", nargs="?", help="built-in case or TOML file for the rig "
                    "(default: the thesis rig)")
    sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a configuration key, e.g. --set rig.us_noise=0")
    sp.add_argument("--rate", type=float, default=DEFAULT_RATE, help="frames per second")
    sp.add_argument("--seed", type=int, default=0, help="seed of the rig and the fault injector")
    sp.add_argument("--duration", type=float, default=600.0,
                    help="rig time with pre-drawn transmission vibrations [s]")
    sp.add_argument("--corrupt", type=float, default=0.0, help="fraction of frames bit-flipped")
    sp.add_argument("--drop", type=float, default=0.0, help="probability of dropping a byte")
    sp.add_argument("--garbage", type=float, default=0.0,
                    help="fraction of frames followed by random bytes")
    sp.add_argument("--skip", type=float, default=0.0, help="fraction of samples not sent")
    sp.set_defaults(func=cmd_emulate_frontend)


def _rig_config(case: str | None, overrides: list[str]) -> RigConfig:
    from rthm.cases import resolve
    from rthm.config import from_dict, merge, parse_override

    if case is not None:
        return resolve(case, overrides)[1].rig
    data: dict[str, object] = {}
    for text in overrides:
        key, value = parse_override(text)
        data = merge(data, {key: value})
    return from_dict(data).rig


def cmd_emulate_frontend(args: argparse.Namespace) -> int:
    """Run the emulator until SIGINT/SIGTERM (a second signal forces exit); exit code."""
    try:
        faults = Faults(corrupt=args.corrupt, drop=args.drop, garbage=args.garbage,
                        skip=args.skip)
        rig = VirtualRig(_rig_config(args.case, args.set), seed=args.seed,
                         duration=args.duration)
        emulator = FrontEndEmulator(rig, rate=args.rate, faults=faults, seed=args.seed)
    except ValueError as exc:  # ConfigError is a ValueError
        print(f"rthm: error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if stop.is_set():
            raise KeyboardInterrupt  # second signal: force exit
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with emulator:
            print(emulator.path, flush=True)
            print(f"rthm: sensor front-end emulator on {emulator.path}, {args.rate:g} frames/s "
                  "(Ctrl-C to stop)", file=sys.stderr, flush=True)
            while not stop.wait(0.2) and emulator.alive:
                pass
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    st = emulator.injector.stats
    print(f"rthm: sent {emulator.frames} frames ({st.skipped} skipped, {st.corrupted} "
          f"corrupted, {st.bytes_dropped} bytes dropped, {st.garbage_bytes} garbage bytes, "
          f"{emulator.overflow_bytes} bytes overflowed, {emulator.overruns} late)",
          file=sys.stderr)
    if emulator.error is not None:
        print(f"rthm: error: emulator stopped: {emulator.error!r}", file=sys.stderr)
        return 1
    return 0
