"""A FAULHABER MCBL 3006 S emulator on a pseudo-terminal: the driver's simulated twin (STYLE 5).

The emulator opens a pty (``os.openpty``, raw mode), serves its slave device ``path`` (e.g.
``/dev/pts/5``) from a background thread, and speaks the controller's ASCII protocol as the
driver in ``rthm.rig.faulhaber`` expects it, so the driver opens the same kind of device path
as on the rig:

- ``[node]COMMAND[argument]`` + CR; spaces ignored, case-insensitive, LF and Xon/Xoff ignored.
  A command whose node prefix names another node is ignored (not answered).
- ``EN``, ``DI``, ``LA<n>``, ``LR<n>``, ``M``, ``HO[n]``, ``POS``, ``ANSW<0|1|2>``,
  ``BAUD<n>`` (n one of ``BAUDRATES``; acknowledged at the old speed, then the line runs at n).
- Answer modes (as we read the manual): queries (``POS``) are answered in every mode,
  ``value`` CR LF; error strings are always sent; ``ANSW2`` also acknowledges every other command
  with ``OK``; asynchronous messages (overtemperature) are sent in ``ANSW1`` and ``ANSW2``.
- Errors: ``Unknown command``; ``Invalid parameter`` (missing, malformed or out-of-range
  argument); ``Command not available`` (``LA``, ``LR``, ``M`` while disabled; ``EN`` until
  ``clear_overtemperature()``). ``inject_overtemperature()`` disables the drive and sends
  ``Overtemperature – drive disabled`` as an asynchronous message (never as the answer to a
  command, so every command still gets exactly one answer).
- Faults: ``stall()`` (nothing is executed or answered), ``delay_answers(seconds)``,
  ``drop_next(n)`` (the next n answers are not sent; the commands are executed).

Line time. With a ``baudrate`` the emulator spends the line's time in real time (a pty moves
bytes at once), on two independent lines as RS232 is full duplex, with the driver's model
(``transmission_end``, ``line_time``): a character takes 10/baud s (8N1); a command line is
complete, and is then executed (and logged), when its last character is in, its characters
following the previous line's; its answer is sent when it is executed and the answers before it
are out, and written to the pty when its last character would arrive (a writer thread paces
the answers to absolute deadlines while the next command executes). ``LA1000``, ``M``, ``POS``
written at once are executed after 7, 9 and 13 character times and answered at 11, 15 and 15 +
len(position) + 2. ``delay_answers`` delays an answer's start. Without a ``baudrate`` nothing
takes line time (``BAUD`` is then accepted but changes nothing). ``line_rate`` is the current
speed, ``characters`` counts what was received and sent.

Positions. The emulator counts increments relative to home, ``n = n_abs − n_home`` with
``n_abs = round(θ·N_rev·i / 2π)`` of the motor model's output-shaft angle θ (same
``ShaftScale`` as the driver). ``M`` calls ``on_target(θ_target)`` with the absolute angle of the
loaded target; ``POS`` answers from ``position()``. Wired to the virtual rig::

    FaulhaberEmulator(on_target=lambda a: rig.command(a, clock()),
                      position=lambda: rig.state.theta_M,
                      on_enable=rig.enable, on_disable=rig.disable)

Without callables the emulator owns a ``FirstOrderMotor`` (dead time and lag of
``RigConfig``) advanced by wall time, as ``rthm emulate faulhaber`` runs it; that command's
``--baud`` (default 9600; 0: no line time) sets the line speed at power-up.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import select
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
from rthm.rig.faulhaber import (
    BAUDRATES,
    DEFAULT_GEAR_RATIO,
    DEFAULT_INCREMENTS_PER_REV,
    INVALID_PARAMETER,
    NOT_AVAILABLE,
    OK,
    OVERTEMPERATURE,
    POSITION_RANGE,
    UNKNOWN_COMMAND,
    ShaftScale,
    transmission_end,
)

_COMMAND = re.compile(r"(\d*)([A-Z]+)(.*)")
_INTEGER = re.compile(r"[+-]?\d+")
_KNOWN = frozenset({"EN", "DI", "LA", "LR", "M", "HO", "POS", "ANSW", "BAUD"})


@dataclass(frozen=True)
class MotorLag:
    """Dead time and first-order lag of the position-controlled motor (9.2.1, Fig. 9.6)."""

    dead_time: float
    lag: float

    @classmethod
    def from_rig(cls, rig: RigConfig) -> MotorLag:
        return cls(dead_time=rig.motor_dead_time, lag=rig.motor_lag)


class FirstOrderMotor:
    """A target set at ``t`` takes effect at ``t + dead_time``; θ then follows it as

        θ(t) = θ_ref + (θ(t₀) − θ_ref)·exp(−(t − t₀)/lag)

    exactly (no time step). While disabled θ holds and pending targets are dropped. Time is an
    argument; queries earlier than the last one see the last state.
    """

    def __init__(self, params: MotorLag, *, angle: float = 0.0, t: float = 0.0) -> None:
        self.params = params
        self.enabled = False
        self._angle = angle
        self._target = angle
        self._t = t
        self._pending: deque[tuple[float, float]] = deque()

    def _advance(self, t: float) -> None:
        while self._pending and self._pending[0][0] <= t:
            t_on, target = self._pending.popleft()
            self._relax(t_on)
            self._target = target
        self._relax(t)

    def _relax(self, t: float) -> None:
        if t <= self._t:
            return
        if self.enabled:
            lag = self.params.lag
            decay = math.exp(-(t - self._t) / lag) if lag > 0.0 else 0.0
            self._angle = self._target + (self._angle - self._target) * decay
        self._t = t

    def command(self, angle: float, t: float) -> None:
        """Set a new target [rad] at time ``t`` [s] (ignored while disabled)."""
        self._advance(t)
        if self.enabled:
            self._pending.append((t + self.params.dead_time, angle))

    def position(self, t: float) -> float:
        """Output-shaft angle at time ``t`` [rad]."""
        self._advance(t)
        return self._angle

    def enable(self, t: float) -> None:
        self._advance(t)
        self.enabled = True
        self._target = self._angle

    def disable(self, t: float) -> None:
        self._advance(t)
        self.enabled = False
        self._pending.clear()
        self._target = self._angle


class FaulhaberEmulator:
    """MCBL 3006 S emulator on a pty (see the module docstring).

    Parameters
    ----------
    on_target : called with the absolute output-shaft target [rad] when ``M`` starts a motion
    position : returns the output-shaft angle [rad] that ``POS`` reports
    on_enable, on_disable : called on ``EN`` / ``DI`` (and on an overtemperature)
    increments_per_rev, gear_ratio : as the driver's
    node : this controller's node number (commands prefixed with another are ignored)
    answer_mode : answer mode at power-up (0, 1 or 2)
    motor : lag model for standalone mode (no callables; default ``RigConfig()``'s)
    clock : time source of the standalone motor [s]
    baudrate : line speed at power-up [bit/s], one of ``BAUDRATES`` (None: no line time)
    """

    def __init__(
        self,
        *,
        on_target: Callable[[float], None] | None = None,
        position: Callable[[], float] | None = None,
        on_enable: Callable[[], None] | None = None,
        on_disable: Callable[[], None] | None = None,
        increments_per_rev: int = DEFAULT_INCREMENTS_PER_REV,
        gear_ratio: float = DEFAULT_GEAR_RATIO,
        node: int = 0,
        answer_mode: int = 0,
        motor: MotorLag | None = None,
        clock: Callable[[], float] = time.monotonic,
        baudrate: int | None = None,
    ) -> None:
        if baudrate is not None and baudrate not in BAUDRATES:
            raise ValueError(f"baudrate must be one of {BAUDRATES} or None (got {baudrate!r})")
        if (on_target is None) != (position is None):
            raise ValueError("give both on_target and position, or neither (standalone motor)")
        if answer_mode not in (0, 1, 2):
            raise ValueError(f"answer_mode must be 0, 1 or 2 (got {answer_mode!r})")
        self.scale = ShaftScale(increments_per_rev, gear_ratio)
        self.node = node
        self.answer_mode = answer_mode
        self.motor: FirstOrderMotor | None = None
        if on_target is None or position is None:
            model = FirstOrderMotor(motor or MotorLag.from_rig(RigConfig()), t=clock())
            self.motor = model
            on_target = lambda a: model.command(a, clock())  # noqa: E731
            position = lambda: model.position(clock())  # noqa: E731
            on_enable = lambda: model.enable(clock())  # noqa: E731
            on_disable = lambda: model.disable(clock())  # noqa: E731
        self._on_target = on_target
        self._position = position
        self._on_enable = on_enable
        self._on_disable = on_disable
        self.enabled = False
        self.overtemperature = False
        self.counters = {"commands": 0, "errors": 0, "dropped": 0}
        self.characters = {"received": 0, "sent": 0}  # on the line, CR LF and spaces included
        self._log: list[str] = []
        self._home = 0  # n_abs of the home position [increments]
        self._loaded: int | None = None  # loaded target, relative to home [increments]
        self._started = 0  # last started target, relative to home [increments]
        self._stalled = False
        self._delay = 0.0
        self._drop = 0
        self._cond = threading.Condition()  # the controller's state and log
        # a command's execution and its answer's transmission, against an alarm raised
        # meanwhile (taken before _cond and _tx, never while holding either)
        self._order = threading.RLock()
        # the TX line: its speed, when it is free, the answers in transit; taken before _cond
        self._tx = threading.Condition()
        self._baud = baudrate
        self._rx_free = -math.inf  # when the last character received is in [s, monotonic]
        self._tx_free = -math.inf  # when the last answer sent is out [s, monotonic]
        self._outbox: deque[tuple[float, bytes]] = deque()  # (due, answer), due ascending
        self._new_rate: int | None = None  # BAUD executed: the speed after its answer
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._writer: threading.Thread | None = None
        self._master = -1
        self._slave = -1
        self._wake_r = -1
        self._wake_w = -1
        self.path = ""

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> FaulhaberEmulator:
        """Open the pty and start serving it; ``path`` is then the device to open."""
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name=f"faulhaber-emulator {self.path}",
                                        daemon=True)
        self._writer = threading.Thread(target=self._write_answers,
                                        name=f"faulhaber-emulator-tx {self.path}", daemon=True)
        self._thread.start()
        self._writer.start()
        return self

    def stop(self) -> None:
        """Stop serving and close the pty (an open driver then sees a port failure)."""
        if self._thread is None:
            return
        self._stop.set()
        os.write(self._wake_w, b"x")
        with self._tx:
            self._tx.notify_all()
        self._thread.join(timeout=5.0)
        if self._writer is not None:
            self._writer.join(timeout=5.0)
        self._thread = self._writer = None
        self._outbox.clear()
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._master = self._slave = self._wake_r = self._wake_w = -1

    def __enter__(self) -> FaulhaberEmulator:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- fault injection ----------------------------------------------------------------------
    def stall(self, stalled: bool = True) -> None:
        """Stop (or resume) executing and answering commands; they are still logged."""
        self._stalled = stalled

    def delay_answers(self, seconds: float) -> None:
        """Delay every answer by ``seconds`` (0 to stop); commands still execute on arrival,
        and the answers keep their order on the line."""
        if not (math.isfinite(seconds) and seconds >= 0.0):
            raise ValueError(f"delay must be finite and >= 0 s (got {seconds!r})")
        self._delay = seconds

    def drop_next(self, n: int = 1) -> None:
        """Execute the next ``n`` commands but send no answer to them."""
        if n < 0:
            raise ValueError(f"cannot drop {n} answers")
        with self._cond:
            self._drop += n

    def inject_overtemperature(self) -> None:
        """Overheat: the drive is disabled and (ANSW1/2) the message is sent at once."""
        with self._order:  # the message goes out before any answer given after the disable
            with self._cond:
                self.overtemperature = True
                self._set_enabled(False)
            if self.answer_mode >= 1:
                self._transmit(OVERTEMPERATURE, time.monotonic())

    def clear_overtemperature(self) -> None:
        """The drive has cooled down: ``EN`` is accepted again."""
        self.overtemperature = False

    # -- observation --------------------------------------------------------------------------
    @property
    def log(self) -> list[str]:
        """Every command received, normalised (upper case, no spaces), oldest first."""
        with self._cond:
            return list(self._log)

    def wait_for(self, predicate: Callable[[list[str]], bool], timeout: float) -> bool:
        """Wait until ``predicate(log)`` holds (evaluated on each received command)."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self._log), timeout)

    @property
    def line_rate(self) -> int | None:
        """The line speed now [bit/s] (None: no line time)."""
        return self._baud

    def position_increments(self) -> int:
        """The position ``POS`` would answer [increments, relative to home]."""
        return self.scale.to_increments(self._position()) - self._home

    # -- serving ------------------------------------------------------------------------------
    def _serve(self) -> None:
        """Receive command lines; execute each when its last character is in."""
        partial = b""
        received: deque[tuple[float, bytes]] = deque()  # (complete at, line), in order
        while not self._stop.is_set():
            timeout = None
            if received:
                timeout = max(0.0, received[0][0] - time.monotonic())
            try:
                ready, _, _ = select.select([self._master, self._wake_r], [], [], timeout)
            except (OSError, ValueError):
                return
            if self._wake_r in ready:
                return
            if self._master in ready:
                try:
                    data = os.read(self._master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:  # EIO: nobody holds the slave (cannot happen while we hold it)
                    return
                if data:
                    partial = self._arrive(data, time.monotonic(), partial, received)
            now = time.monotonic()
            while received and received[0][0] <= now:
                complete, line = received.popleft()
                self._receive(line, complete)

    def _arrive(self, data: bytes, now: float, partial: bytes,
                received: deque[tuple[float, bytes]]) -> bytes:
        """Bytes read at ``now``: queue each line at the time its CR is in; the unfinished rest."""
        self.characters["received"] += len(data)
        *lines, rest = data.split(b"\r")
        for chunk in lines:
            self._rx_free = transmission_end(self._rx_free, now, len(chunk) + 1, self._baud)
            received.append((self._rx_free, _clean(partial + chunk)))
            partial = b""
        if rest:
            self._rx_free = transmission_end(self._rx_free, now, len(rest), self._baud)
        return partial + rest

    def _receive(self, raw: bytes, complete: float) -> None:
        """Execute one received line, complete at ``complete`` [s], and send its answer."""
        text = raw.decode("ascii", errors="replace")
        line = "".join(text.split()).upper()
        if not line:
            return
        with self._order:
            self._answer(line, complete)

    def _answer(self, line: str, complete: float) -> None:
        """Execute one command and transmit its answer (holding ``_order``)."""
        with self._cond:
            self._log.append(line)
            self.counters["commands"] += 1
            self._cond.notify_all()
            if self._stalled:
                self.counters["dropped"] += 1
                return
            answer = self._execute(line)
            new_rate, self._new_rate = self._new_rate, None
            if answer is not None:
                if answer != OK and not _INTEGER.fullmatch(answer):
                    self.counters["errors"] += 1
                if self._drop > 0:
                    self._drop -= 1
                    self.counters["dropped"] += 1
                    answer = None
            delay = self._delay
        if answer is not None:
            self._transmit(answer, complete + delay)
        if new_rate is not None:
            with self._tx:  # after BAUD's answer, which goes out at the old speed
                if self._baud is not None:
                    self._baud = new_rate

    def _transmit(self, answer: str, ready: float) -> None:
        """Send ``answer`` + CR LF once the TX line is free after ``ready`` [s, monotonic]."""
        data = (answer + "\r\n").encode("utf-8")
        with self._tx:
            due = transmission_end(self._tx_free, ready, len(data), self._baud)
            self._tx_free = due
            if not self._outbox and due <= time.monotonic():
                self._write(data)  # nothing in transit: no line time, or late already
            else:
                self._outbox.append((due, data))
                self._tx.notify_all()

    def _write_answers(self) -> None:
        """The TX line: write each answer when its last character would have arrived."""
        with self._tx:
            while not self._stop.is_set():
                if not self._outbox:
                    self._tx.wait()
                    continue
                due, data = self._outbox[0]
                wait = due - time.monotonic()
                if wait > 0.0:
                    self._tx.wait(wait)  # woken early by a stop or a new answer: look again
                    continue
                self._outbox.popleft()
                self._write(data)

    def _write(self, data: bytes) -> None:
        """Write an answer to the pty (holding ``_tx``)."""
        try:
            self.characters["sent"] += os.write(self._master, data)
        except OSError:  # nobody reads and the buffer is full, or the pty is closed
            with self._cond:
                self.counters["dropped"] += 1

    def _set_enabled(self, enabled: bool) -> None:
        self.enabled = enabled
        callback = self._on_enable if enabled else self._on_disable
        if callback is not None:
            callback()

    def _execute(self, line: str) -> str | None:
        """The answer to one normalised command line (None: no answer in this mode)."""
        match = _COMMAND.fullmatch(line)
        if match is None:
            return UNKNOWN_COMMAND
        node, name, arg = match.groups()
        if node and int(node) != self.node:
            return None  # for another drive on the bus
        if name not in _KNOWN:
            return UNKNOWN_COMMAND
        value: int | None = None
        if arg:
            if not _INTEGER.fullmatch(arg):
                return INVALID_PARAMETER
            value = int(arg)
        ack = OK if self.answer_mode == 2 else None
        if name == "POS":
            if value is not None:
                return INVALID_PARAMETER
            return str(self.position_increments())
        if name == "ANSW":
            if value not in (0, 1, 2):
                return INVALID_PARAMETER
            self.answer_mode = value
            return OK if value == 2 else None
        if name == "BAUD":
            if value not in BAUDRATES:
                return INVALID_PARAMETER
            self._new_rate = value  # applied once the answer is on its way
            return ack
        if name in ("EN", "DI", "M") and value is not None:
            return INVALID_PARAMETER
        if name == "EN":
            if self.overtemperature:
                return NOT_AVAILABLE
            if not self.enabled:
                self._set_enabled(True)
            return ack
        if name == "DI":
            if self.enabled:
                self._set_enabled(False)
            return ack
        if name == "HO":
            here = self.scale.to_increments(self._position())
            self._home = here - (value or 0)
            self._started = value or 0
            self._loaded = None
            return ack
        # LA, LR, M need an active drive
        if not self.enabled:
            return NOT_AVAILABLE
        if name in ("LA", "LR"):
            if value is None:
                return INVALID_PARAMETER
            target = value if name == "LA" else self._started + value
            if not POSITION_RANGE[0] <= target <= POSITION_RANGE[1]:
                return INVALID_PARAMETER
            self._loaded = target
            return ack
        # M: start positioning to the loaded target (or re-start the last one)
        target = self._started if self._loaded is None else self._loaded
        self._started = target
        self._on_target(self.scale.to_angle(target + self._home))
        return ack


def _clean(line: bytes) -> bytes:
    """A received line without the LF and Xon/Xoff the controller ignores."""
    return line.replace(b"\n", b"").replace(b"\x11", b"").replace(b"\x13", b"")


# -- CLI: ``rthm emulate faulhaber`` ------------------------------------------------------------
def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``emulate faulhaber`` (reusing an ``emulate`` command another module added)."""
    sp = subcommands.group(subparsers, "emulate", help="serve a hardware emulator on a pty",
                           dest="device").add_parser(
        "faulhaber", help="FAULHABER MCBL 3006 S motion controller on a pseudo-terminal",
        description="Serve an MCBL 3006 S emulator with its own first-order motor (dead time "
                    "and lag) on a pty; print the device path; stop on Ctrl-C or SIGTERM.")
    rig = RigConfig()
    sp.add_argument("--node", type=int, default=0, help="node number (default 0)")
    sp.add_argument("--answer-mode", type=int, choices=(0, 1, 2), default=0,
                    help="answer mode at power-up (default 0; the driver sets 2)")
    sp.add_argument("--increments-per-rev", type=int, default=DEFAULT_INCREMENTS_PER_REV,
                    help=f"increments per motor revolution (default {DEFAULT_INCREMENTS_PER_REV})")
    sp.add_argument("--gear-ratio", type=float, default=DEFAULT_GEAR_RATIO,
                    help=f"gearhead ratio (default {DEFAULT_GEAR_RATIO:g})")
    sp.add_argument("--dead-time", type=float, default=rig.motor_dead_time,
                    help=f"motor dead time [s] (default {rig.motor_dead_time:g})")
    sp.add_argument("--lag", type=float, default=rig.motor_lag,
                    help=f"motor first-order lag [s] (default {rig.motor_lag:g})")
    sp.add_argument("--baud", type=int, choices=(0, *BAUDRATES), default=9600,
                    help="line speed at power-up [bit/s], spent in real time (default 9600; "
                         "0: no line time)")
    sp.add_argument("--link", help="also make this symlink to the device (removed at exit)")
    sp.set_defaults(func=cmd_emulate_faulhaber)


def cmd_emulate_faulhaber(args: argparse.Namespace) -> int:
    """Run the emulator until SIGINT/SIGTERM; print the device path, then the counters."""
    if args.dead_time < 0.0 or args.lag < 0.0:
        print("rthm: error: --dead-time and --lag must be >= 0 s", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if stop.is_set():
            raise SystemExit(128 + signum)  # second signal: leave now
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    link = args.link
    if link and os.path.lexists(link) and not os.path.islink(link):
        print(f"rthm: error: --link {link} exists and is not a symlink", file=sys.stderr)
        return 2
    try:
        emulator = FaulhaberEmulator(
            increments_per_rev=args.increments_per_rev, gear_ratio=args.gear_ratio,
            node=args.node, answer_mode=args.answer_mode,
            motor=MotorLag(dead_time=args.dead_time, lag=args.lag),
            baudrate=args.baud or None)
        with emulator:
            if link:
                if os.path.islink(link):
                    os.unlink(link)  # a stale link from an earlier run
                os.symlink(emulator.path, link)
            print(emulator.path, flush=True)
            speed = f"{args.baud} baud" if args.baud else "no line time"
            print(f"MCBL 3006 S emulator on {emulator.path} ({speed}); Ctrl-C or SIGTERM to "
                  f"stop", file=sys.stderr, flush=True)
            while not stop.wait(0.2):
                pass
        counters = " ".join(f"{k}={v}" for k, v in emulator.counters.items())
        print(f"counters: {counters}", flush=True)
        characters = " ".join(f"{k}={v}" for k, v in emulator.characters.items())
        print(f"characters: {characters}", flush=True)
        return 0
    finally:
        if link:
            with contextlib.suppress(OSError):
                if os.path.islink(link):
                    os.unlink(link)
        for s, h in previous.items():
            signal.signal(s, h)
