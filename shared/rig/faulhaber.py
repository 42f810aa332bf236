"""FAULHABER MCBL 3006 S motion controller over RS232: the real motor behind ``MotorBackend``.

The controller speaks ASCII (communication manual; thesis 7.3.2 and Table B.3). A command is
``[node]COMMAND[argument]`` followed by CR; spaces are ignored and case does not matter. Queries
(``POS``) answer a value ending in CR LF; in answer mode ``ANSW2`` every other command is
acknowledged with ``OK``. Errors come back as ``Unknown command``, ``Invalid parameter``,
``Command not available`` or, asynchronously, ``Overtemperature – drive disabled``. The link is
8N1 at 9600 baud (``BAUD`` goes up to 115200), with Xon/Xoff for rapid sequences. The thesis
used ``EN``, ``DI``, ``LA``, ``LR``, ``M`` and ``HO``, plus ``POS`` to read the position back.

Units. The controller counts increments of the motor shaft; the driver speaks output-shaft
radians::

    θ = 2π·n / (N_rev·i)        n = round(θ·N_rev·i / 2π)

with ``N_rev`` increments per motor revolution and ``i`` the gear ratio (43:1, 7.3.1). The
3564K024B is a brushless motor whose analog Hall sensors the MCBL 3006 S uses as position
encoder, at 3000 increments per motor revolution (``DEFAULT_INCREMENTS_PER_REV``); with an
external encoder the controller counts 4 × its lines per revolution — pass that instead.

Every command's answer is checked. No answer within ``timeout`` raises ``FaulhaberTimeout``, an
error answer a ``FaulhaberRejected`` subclass, a broken port ``FaulhaberPortError``; each message
names the command and the port. Answers owed by a command that failed are awaited (at most one
``timeout``) and discarded before the next command is sent, so a late ``OK`` is never taken for
the answer to a later command; ``disable()`` does not wait: it sends ``DI`` first.

Safety (DESIGN §7). Connecting sets ``ANSW2``, sends ``DI`` and reads ``POS`` (a connect that
fails still writes a last ``DI``); nothing sends ``EN`` but an explicit ``enable()``.
``disable()`` is attempted on every exit path: ``close()``,
leaving a ``with`` block (normally or by an exception) and, once ``install_signal_handlers()`` has
been called, SIGTERM/SIGINT. A service with its own shutdown logic calls
``install_signal_handlers(exit=False)`` and watches ``shutdown_requested``: the handler has
already sent ``DI`` when the event is set, and a second signal forces the process out.

Timing. ``command()`` writes ``LA<n>`` and ``M`` in one write and blocks until both are
acknowledged. A loop thread pipelines instead: ``submit(θ)`` writes ``LA<n>``, ``M`` and
(``read_position``) ``POS`` in one write and returns at once, ``poll()`` reads whatever answers
have arrived without blocking and checks them (``read_back``, ``acknowledged_at``,
``batch_time``); while answers are outstanding (``busy``) ``submit()`` writes nothing and returns
False, so the caller keeps its newest target for the next tick. Every blocking method first
waits for a submitted batch's answers and raises what ``poll()`` would raise on them;
``disable()`` alone does not wait (the answers become owed).

RS232 is full duplex and every character is 10 bits (8N1). A command line of n characters
(CR included) is received n·10/baud after its first byte can start (when it is written, or when
the previous line is in); the controller then executes it and sends the answer (CR LF included)
on the other line as soon as that line is free. ``line_time()`` gives a batch's duration under
this model (``transmission_end`` is the one step of it, which the emulator spends in real time).
For ``LA-123456``, ``M`` (answers ``OK``, ``OK``) and ``POS`` (answer ``-123456``) [ms]:

    ======  ======  ===========  =====================
    baud    LA+M    LA+M+POS     fits a period of
    ======  ======  ===========  =====================
    9600    18.75   28.13        20 ms: LA+M only
    19200   9.38    14.06        20 ms; 10 ms: LA+M
    38400   4.69    7.03         20 ms and 10 ms
    57600   3.13    4.69         20 ms and 10 ms
    115200  1.56    2.34         20 ms and 10 ms
    ======  ======  ===========  =====================

(18 and 27 character times: the answers' line is the bottleneck; the commands' characters
overlap them.)

With a 20 ms period ``LA``+``M`` alone fits at 9600 baud, only just, and leaves nothing for
``POS``; ``LA``+``M``+``POS`` needs 19200 baud, and a 10 ms period needs 38400 (19200 for
``LA``+``M`` alone, tightly). ``set_baudrate()`` (``BAUD``) switches controller and port;
the constructor's ``set_baudrate`` does it right after connecting.
This module holds no rthm algorithm; the actuation service owns limits, rates and lifecycle.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import re
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from types import FrameType, TracebackType

import serial

log = logging.getLogger(__name__)

DEFAULT_INCREMENTS_PER_REV = 3000
"""Increments per motor revolution of the MCBL 3006 S on the 3564K024B's Hall sensors."""
DEFAULT_GEAR_RATIO = 43.0
"""Planetary gearhead 30/1 S 43:1 (7.3.1, Table B.2)."""
DEFAULT_ANGLE_LIMITS = (-2.0 * math.pi, 2.0 * math.pi)
"""Soft limits on the output-shaft target [rad]: one turn each way. 20 N at r = 0.05 m winds the
clock spring by F·r/k_s ≈ 2.9 rad, and θ_M follows the wheel (8.2)."""
POSITION_RANGE = (-1_800_000_000, 1_800_000_000)
"""Admissible ``LA``/``LR`` arguments [increments] (a 32-bit position with headroom)."""
BAUDRATES = (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200)
"""Line speeds the ``BAUD`` command accepts [bit/s]."""
CHARACTER_BITS = 10
"""Bits on the line per character, 8N1: start bit, 8 data bits, stop bit."""

OK = "OK"
UNKNOWN_COMMAND = "Unknown command"
INVALID_PARAMETER = "Invalid parameter"
NOT_AVAILABLE = "Command not available"
OVERTEMPERATURE = "Overtemperature – drive disabled"


@dataclass(frozen=True)
class ShaftScale:
    """Conversion between controller increments and output-shaft radians.

    ``θ = 2π·n / (N_rev·i)``, ``n = round(θ·N_rev·i / 2π)``.
    """

    increments_per_rev: int = DEFAULT_INCREMENTS_PER_REV
    gear_ratio: float = DEFAULT_GEAR_RATIO

    def __post_init__(self) -> None:
        if not (isinstance(self.increments_per_rev, int) and self.increments_per_rev > 0):
            raise ValueError(f"increments_per_rev must be a positive integer "
                             f"(got {self.increments_per_rev!r})")
        if not (math.isfinite(self.gear_ratio) and self.gear_ratio > 0.0):
            raise ValueError(f"gear_ratio must be finite and > 0 (got {self.gear_ratio!r})")

    @property
    def quantum(self) -> float:
        """Output-shaft angle of one increment [rad]."""
        return 2.0 * math.pi / (self.increments_per_rev * self.gear_ratio)

    def to_increments(self, angle: float) -> int:
        """Output-shaft angle [rad] → controller increments, rounded to the nearest."""
        return round(angle / self.quantum)  # n = θ·N_rev·i / 2π

    def to_angle(self, increments: int) -> float:
        """Controller increments → output-shaft angle [rad]."""
        return increments * self.quantum  # θ = 2π·n / (N_rev·i)


# -- errors -----------------------------------------------------------------------------------
class FaulhaberError(RuntimeError):
    """A motion-controller exchange failed; the message names the command and the port."""

    def __init__(self, message: str, *, command: str | None, port: str) -> None:
        super().__init__(message)
        self.command = command
        self.port = port


class FaulhaberPortError(FaulhaberError):
    """The serial port cannot be opened, or failed while in use (unplugged, closed)."""


class FaulhaberTimeout(FaulhaberError):
    """The controller did not answer within the timeout."""


class FaulhaberProtocolError(FaulhaberError):
    """The controller answered something that is neither the expected answer nor an error."""


class FaulhaberRejected(FaulhaberError):
    """The controller answered with an error string (kept in ``answer``)."""

    def __init__(self, message: str, *, command: str | None, port: str, answer: str) -> None:
        super().__init__(message, command=command, port=port)
        self.answer = answer


class FaulhaberUnknownCommand(FaulhaberRejected):
    """``Unknown command``."""


class FaulhaberInvalidParameter(FaulhaberRejected):
    """``Invalid parameter``."""


class FaulhaberNotAvailable(FaulhaberRejected):
    """``Command not available`` (e.g. ``M`` or ``LA`` while the drive is disabled)."""


class FaulhaberOvertemperature(FaulhaberRejected):
    """``Overtemperature – drive disabled``: the controller has disabled the drive."""


_ERROR_ANSWERS: dict[str, type[FaulhaberRejected]] = {
    "unknown command": FaulhaberUnknownCommand,
    "invalid parameter": FaulhaberInvalidParameter,
    "command not available": FaulhaberNotAvailable,
}
_INTEGER = re.compile(r"[+-]?\d+")
_RAW_COMMAND = re.compile(r"([A-Za-z]+)([^\r\n]*)")


def classify_error(answer: str) -> type[FaulhaberRejected] | None:
    """The exception class of an error answer, or None if ``answer`` is not an error.

    Matching ignores case and extra spaces; any dash (en dash, hyphen, a byte that did not
    decode) is accepted in the overtemperature message.
    """
    norm = " ".join(answer.lower().split())
    if norm.startswith("overtemperature"):
        return FaulhaberOvertemperature
    return _ERROR_ANSWERS.get(norm)


# -- line time --------------------------------------------------------------------------------
def transmission_end(busy_until: float, ready: float, characters: int,
                     baudrate: int | None) -> float:
    """When ``characters`` characters ready at ``ready`` [s] are through one direction of the line.

    The line sends one character after another and is busy until ``busy_until`` [s]::

        t_end = max(ready, busy_until) + characters·10/baud

    (8N1: ``CHARACTER_BITS`` bits a character). ``baudrate`` None: no line time. ``t_end`` is
    also the time the line is busy until afterwards.
    """
    start = max(ready, busy_until)
    if baudrate is None:
        return start
    return start + characters * CHARACTER_BITS / baudrate


def line_time(commands: Sequence[str], answers: Sequence[str], baudrate: int) -> float:
    """Duration [s] of a pipelined batch on the full-duplex line, from its write to its last answer.

    ``commands`` are written together (each without its CR, e.g. ``"LA-123456"``); each is
    received once its characters are in, after the previous command's (``t_rx,k``), executed
    then, and ``answers[k]`` (without CR LF) is sent once it is executed and the previous answer
    is out::

        t_rx,k = max(0, t_rx,k−1) + (len(command_k) + 1)·10/baud
        t_tx,k = max(t_rx,k, t_tx,k−1) + (len(answer_k) + 2)·10/baud

    The result is ``t_tx`` of the last answer. One answer per command (``ANSW2``).
    """
    if baudrate <= 0:
        raise ValueError(f"baudrate must be > 0 (got {baudrate!r})")
    rx = tx = 0.0
    for command, answer in zip(commands, answers, strict=True):
        rx = transmission_end(rx, 0.0, len(command.encode()) + 1, baudrate)  # command + CR
        tx = transmission_end(tx, rx, len(answer.encode()) + 2, baudrate)  # answer + CR LF
    return tx


@dataclass(slots=True)
class _Awaited:
    """One answer still due from a ``submit()`` batch (or owed by a failed exchange)."""

    name: str  # command, with its node prefix
    query: bool  # an integer answer is expected, not OK
    written: float  # monotonic time of the batch's write [s]
    deadline: float  # monotonic time after which it is overdue [s]
    owed: bool = False  # its batch failed: discard the answer when it comes
    sampled: float = math.nan  # a query: when the controller had it in [s, monotonic]
    lone: bool = False  # a POS of its own (submit_position): no command batch to time
    target: int | None = None  # set on the M that starts this target [increments]


def _is_url(port: str) -> bool:
    return "://" in port


# -- driver -----------------------------------------------------------------------------------
class FaulhaberMCBL:
    """FAULHABER MCBL 3006 S driver; a ``MotorBackend`` in output-shaft radians.

    Opening connects: the port is opened (a device path such as ``/dev/ttyUSB0`` or
    ``/dev/pts/5``, or a pyserial URL such as ``loop://``), ``ANSW2`` is set and verified by its
    ``OK``, ``DI`` puts the drive in a known, disabled state and ``POS`` checks that queries are
    answered. ``EN`` is never sent here.

    Parameters
    ----------
    port : device path or pyserial URL
    baudrate : line speed to connect at [bit/s] (controller default 9600; 8N1)
    set_baudrate : after connecting, switch controller and port to this speed (``BAUD``; one
        of ``BAUDRATES``), e.g. connect at 9600 and run at 115200
    timeout : how long to wait for each answer [s]
    node : node number prefixed to every command (None: no prefix)
    increments_per_rev : controller increments per motor revolution
    gear_ratio : gearhead reduction (motor revolutions per output revolution)
    angle_limits : soft limits (min, max) on any target [rad, output shaft]
    xonxoff : software flow control, as the manual asks for rapid command sequences
    """

    def __init__(
        self,
        port: str,
        *,
        baudrate: int = 9600,
        set_baudrate: int | None = None,
        timeout: float = 0.1,
        node: int | None = None,
        increments_per_rev: int = DEFAULT_INCREMENTS_PER_REV,
        gear_ratio: float = DEFAULT_GEAR_RATIO,
        angle_limits: tuple[float, float] = DEFAULT_ANGLE_LIMITS,
        xonxoff: bool = True,
    ) -> None:
        lo, hi = angle_limits
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"angle_limits must be finite with min < max (got {angle_limits!r})")
        if not (math.isfinite(timeout) and timeout > 0.0):
            raise ValueError(f"timeout must be finite and > 0 s (got {timeout!r})")
        if node is not None and not 0 <= node <= 255:
            raise ValueError(f"node must be 0..255 (got {node!r})")
        if set_baudrate is not None and set_baudrate not in BAUDRATES:
            raise ValueError(f"set_baudrate must be one of {BAUDRATES} (got {set_baudrate!r})")
        self.port = port
        self.timeout = timeout
        self.node = node
        self.scale = ShaftScale(increments_per_rev, gear_ratio)
        self.angle_limits = (float(lo), float(hi))
        self.enabled = False
        self.shutdown_requested = threading.Event()
        self.counters = {"commands": 0, "timeouts": 0, "rejected": 0, "discarded": 0,
                         "busy": 0, "not_enabled": 0}
        self.round_trip = math.nan  # duration of the last exchange [s]
        self.read_back: tuple[float, float] | None = None
        """(angle [rad], monotonic time its ``POS`` answer was read [s]) of the last submit."""
        self.read_back_sampled = math.nan
        """Monotonic time [s] the controller took that position: when ``POS`` was in, the
        batch's write plus the line time of ``LA``, ``M`` and ``POS`` (the answer's own line
        time and the poll come after it; the actuator-delay estimate needs the instant)."""
        self.batch_time = math.nan
        """Seconds from a submitted batch's write to its last answer (the last complete one)."""
        self.acknowledged_at = math.nan
        """Monotonic time [s] the ``OK`` to the last submitted ``M`` was read."""
        self._prefix = "" if node is None else str(node)
        self._lock = threading.RLock()
        self._owed = 0  # answers still due from exchanges that failed
        self._pending: deque[_Awaited] = deque()  # answers due from submit(), oldest first
        self._rx = b""  # what was read after the last complete answer line
        self._baudrate = baudrate
        self._target: int | None = None  # last started target [increments]
        self._restore_signals: Callable[[], None] | None = None
        self._serial: serial.SerialBase | None = self._open(port, baudrate, xonxoff)
        try:
            self._connect()
            if set_baudrate is not None and set_baudrate != baudrate:
                self.set_baudrate(set_baudrate)
        except BaseException:
            # the drive may still be enabled from an earlier session: a last, unchecked DI
            with contextlib.suppress(serial.SerialException, OSError):
                self._serial.write(f"{self._prefix}DI\r".encode("ascii"))
            self._serial.close()
            self._serial = None
            raise

    def _open(self, port: str, baudrate: int, xonxoff: bool) -> serial.SerialBase:
        kwargs = dict(baudrate=baudrate, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                      stopbits=serial.STOPBITS_ONE, xonxoff=xonxoff, timeout=self.timeout,
                      write_timeout=self.timeout)
        try:
            if _is_url(port):
                return serial.serial_for_url(port, **kwargs)
            # exclusive: a second process must not drive the same motor
            return serial.serial_for_url(port, exclusive=True, **kwargs)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise FaulhaberPortError(
                f"cannot open the MCBL 3006 S port {port!r}: {exc}", command=None, port=port
            ) from None

    def _connect(self) -> None:
        ser = self._require_open("ANSW2")
        ser.reset_input_buffer()
        # In ANSW0/1 the controller may not acknowledge the ANSW2 that switches the mode: one
        # unanswered try is allowed, the second must come back OK.
        try:
            self._exchange(["ANSW2"])
        except FaulhaberTimeout:
            self._owed = 0
            self._exchange(["ANSW2"])
        self.disable()
        self.position()

    # -- lifecycle ----------------------------------------------------------------------------
    def __enter__(self) -> FaulhaberMCBL:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self._close_quietly(f"leaving the block on {exc_type.__name__}")

    def close(self) -> None:
        """Disable the drive (``DI``), restore signal handlers and close the port.

        The port is closed even if ``DI`` fails; the failure is raised afterwards.
        """
        failure: FaulhaberError | None = None
        try:
            if self._serial is not None:
                self.disable()
        except FaulhaberError as exc:
            failure = exc
        finally:
            self._release()
        if failure is not None:
            raise failure

    def _close_quietly(self, why: str) -> None:
        try:
            self._safe_disable(why)
        finally:
            self._release()

    def _release(self) -> None:
        if self._restore_signals is not None:
            try:
                self._restore_signals()
            except ValueError:  # not in the main thread: leave the handlers to the process
                log.warning("%s: signal handlers not restored (not the main thread)", self.port)
        with self._lock:
            self._pending.clear()
            self._owed = 0
            self._rx = b""
            if self._serial is not None:
                self._serial.close()
                self._serial = None

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    @property
    def baudrate(self) -> int:
        """The port's line speed [bit/s] (the controller's, once ``set_baudrate()`` is done)."""
        return self._baudrate

    def _safe_disable(self, why: str) -> bool:
        """Attempt ``DI``; log instead of raising (exit paths). True if acknowledged."""
        if self._serial is None:
            return False
        try:
            self.disable()
            return True
        except FaulhaberError as exc:
            log.error("%s: could not disable the drive (%s): %s", self.port, why, exc)
            return False

    def install_signal_handlers(
        self,
        signals: Iterable[int] = (signal.SIGTERM, signal.SIGINT),
        *,
        exit: bool = True,
    ) -> Callable[[], None]:
        """Disable the drive on SIGTERM/SIGINT; returns a function restoring the old handlers.

        The handler sends ``DI`` first, then sets ``shutdown_requested``; with ``exit`` it raises
        ``SystemExit(128 + signum)`` (``KeyboardInterrupt`` for SIGINT) so that the program
        unwinds through its ``with`` blocks. A second signal exits at once (``os._exit``).
        Call from the main thread; ``close()`` restores the previous handlers.
        """
        sigs = list(signals)

        def handler(signum: int, frame: FrameType | None) -> None:
            if self.shutdown_requested.is_set():
                os._exit(128 + signum)
            self._safe_disable(f"signal {signal.Signals(signum).name}")
            self.shutdown_requested.set()
            if exit:
                if signum == signal.SIGINT:
                    raise KeyboardInterrupt
                raise SystemExit(128 + signum)

        previous = {s: signal.signal(s, handler) for s in sigs}

        def restore() -> None:
            for s, h in previous.items():
                signal.signal(s, h)
            self._restore_signals = None

        self._restore_signals = restore
        return restore

    # -- MotorBackend -------------------------------------------------------------------------
    def enable(self) -> None:
        """Activate the drive (``EN``). Only an explicit arm step may call this."""
        self._exchange(["EN"])
        self.enabled = True

    def write_raw_disable(self) -> None:
        """Write ``DI`` straight to the port, without the lock or any answer (a last word from
        a signal handler, when the thread holding the lock may be the one interrupted)."""
        ser = self._serial
        if ser is None:
            return
        self.enabled = False
        with contextlib.suppress(serial.SerialException, OSError, TypeError):
            ser.write(f"{self._prefix}DI\r".encode("ascii"))
            ser.flush()

    def disable(self) -> None:
        """Deactivate the drive (``DI``); safe to call in any state.

        ``DI`` is written before anything else (no waiting for answers owed by a failed
        command or by a ``submit()`` batch in transit: they become owed too); the first ``OK``
        within the timeout acknowledges it.
        """
        name = self._prefix + "DI"
        with self._lock:
            self.enabled = False
            ser = self._require_open(name)
            owed = self._owed + len(self._pending)
            self._owed = 0
            self._pending.clear()
            if owed == 0:  # else what is waiting is owed answers, to be read in order below
                self._discard_pending(name, check=False)
            start = time.monotonic()
            self._write(ser, [name])
            self._owed = owed + 1
            while True:
                answer = self._read_answer(ser, name, overtemperature_raises=False)
                kind = classify_error(answer)
                if answer.upper() == OK:
                    break
                if kind is FaulhaberOvertemperature:
                    continue  # asynchronous, and the drive is off anyway: DI's answer is due
                if owed > 0 and (kind is not None or _INTEGER.fullmatch(answer)):
                    owed -= 1  # a late error or position owed by an earlier command
                    self._note_discarded(answer.encode(), None)
                    continue
                self._owed = 0
                self._check(answer, name, query=False)
            # the OK may have been a late one owed by a failed command: let the next exchange
            # wait for what may still come
            self._owed = owed
            self.round_trip = time.monotonic() - start

    def command(self, angle: float, t: float) -> None:
        """Load the absolute output-shaft target ``angle`` [rad] and start motion (``LA``, ``M``).

        ``angle`` must be finite and within ``angle_limits``, else ``ValueError`` is raised and
        nothing is written. ``t`` (rig time) is not sent: the controller acts on arrival. Blocks
        for the write and the two acknowledgements.
        """
        n = self._target_increments(angle, "target")
        self._exchange([f"LA{n}", "M"])
        self._target = n

    # -- pipelining (a loop thread) -----------------------------------------------------------
    def submit(self, angle: float, *, read_position: bool = True) -> bool:
        """Write ``LA<n>``, ``M`` (and ``POS``) in one write without waiting; True if written.

        ``angle`` [rad] is checked as in ``command()`` (``ValueError``, nothing written). Nothing
        is written, and False returned, while answers of an earlier batch are outstanding
        (``busy``: ``counters["busy"]``), while another thread is in a blocking method, or when
        the drive is not enabled (``counters["not_enabled"]``); the caller keeps its newest
        target and tries again next tick. The answers are read and checked by ``poll()``.
        """
        n = self._target_increments(angle, "target")
        if not self._lock.acquire(blocking=False):
            return False  # another thread's exchange: it reads this driver's answers
        try:
            self._adopt_owed(time.monotonic())
            if self._pending:
                self.counters["busy"] += 1
                return False
            if not self.enabled:
                self.counters["not_enabled"] += 1
                return False
            la, m, pos = (self._prefix + c for c in (f"LA{n}", "M", "POS"))
            names = [la, m, pos] if read_position else [la, m]
            ser = self._require_open(la)
            self._discard_pending(la, check=True)  # nothing is owed: what waits is stray
            start = time.monotonic()
            self._write(ser, names)
            deadline = start + self.timeout
            characters = 0
            for name in names:  # the answers come in the order of the commands
                characters += len(name.encode()) + 1  # with its CR: in at the controller
                if name == pos:
                    self._pending.append(_Awaited(
                        pos, query=True, written=start, deadline=deadline,
                        sampled=transmission_end(start, start, characters, self.baudrate)))
                else:
                    self._pending.append(_Awaited(name, query=False, written=start,
                                                  deadline=deadline,
                                                  target=n if name == m else None))
            return True
        finally:
            self._lock.release()

    def submit_position(self) -> bool:
        """Write ``POS`` alone without waiting; True if written (False as ``submit()``: busy,
        another thread, not enabled). The answer sets ``read_back`` and ``read_back_sampled``
        (not ``batch_time``, which times command batches). Between the targets it puts the
        read-back at other instants than right after each ``M``: a read-back always at one
        phase of the command's hold sees the motor at one point of its step response, which
        shifts the delay measured from it by up to a fraction of the loop period."""
        if not self._lock.acquire(blocking=False):
            return False
        try:
            self._adopt_owed(time.monotonic())
            if self._pending or not self.enabled:
                return False
            pos = self._prefix + "POS"
            ser = self._require_open(pos)
            self._discard_pending(pos, check=True)
            start = time.monotonic()
            self._write(ser, [pos])
            self._pending.append(_Awaited(
                pos, query=True, written=start, deadline=start + self.timeout, lone=True,
                sampled=transmission_end(start, start, len(pos.encode()) + 1, self.baudrate)))
            return True
        finally:
            self._lock.release()

    def poll(self) -> None:
        """Read the answers that have arrived, without blocking, and check them.

        Each answer line is matched to the oldest one due and checked as a blocking exchange
        checks it: an error answer raises its ``FaulhaberRejected`` subclass, an asynchronous
        overtemperature ``FaulhaberOvertemperature`` (the drive is then disabled), anything
        else unexpected ``FaulhaberProtocolError``; the rest of a failed batch is discarded
        when it comes. ``POS`` sets ``read_back``; ``M``'s ``OK`` sets ``acknowledged_at``; the
        last answer of a batch sets ``batch_time``. An answer still missing ``timeout`` after
        its write raises ``FaulhaberTimeout``; a failed port ``FaulhaberPortError``. Returns at
        once if another thread holds the driver (its exchange reads the answers).
        """
        if not self._lock.acquire(blocking=False):
            return
        try:
            self._adopt_owed(time.monotonic())
            self._collect(self._require_open(None), block=False)
        finally:
            self._lock.release()

    def drain(self) -> None:
        """Block until no answer is outstanding, processing them as ``poll()`` does.

        Raises what ``poll()`` raises; waits at most about twice ``timeout``.
        """
        with self._lock:
            self._adopt_owed(time.monotonic())
            if self._pending:
                self._collect(self._require_open(None), block=True)

    @property
    def busy(self) -> bool:
        """True while answers are outstanding (``submit()`` then writes nothing)."""
        return bool(self._pending) or self._owed > 0

    # -- further commands ---------------------------------------------------------------------
    def load_absolute(self, angle: float) -> None:
        """Load a new absolute target [rad] relative to home (``LA``), without starting it."""
        self._exchange([f"LA{self._target_increments(angle, 'target')}"])

    def load_relative(self, delta: float) -> None:
        """Load a target ``delta`` [rad] from the last started target (``LR``), not started.

        The resulting target must be within ``angle_limits`` (checked against the last target
        this driver started, or the position read at connect or after ``home()``).
        """
        if not math.isfinite(delta):
            raise ValueError(f"relative motion must be finite (got {delta!r})")
        base = self._target if self._target is not None else 0
        n = self.scale.to_increments(delta)
        self._target_increments(self.scale.to_angle(base + n), "relative target")
        self._exchange([f"LR{n}"])

    def start_motion(self) -> None:
        """Start positioning to the loaded target (``M``)."""
        self._exchange(["M"])

    def move_relative(self, delta: float) -> None:
        """``LR`` then ``M``: move ``delta`` [rad] from the last started target."""
        self.load_relative(delta)
        self.start_motion()
        self._target = (self._target or 0) + self.scale.to_increments(delta)

    def home(self, angle: float = 0.0) -> None:
        """Define the present position as ``angle`` [rad] (``HO``; without argument: 0)."""
        if not math.isfinite(angle):
            raise ValueError(f"home angle must be finite (got {angle!r})")
        n = self.scale.to_increments(angle)
        self._exchange(["HO" if n == 0 else f"HO{n}"])
        self._target = n

    def position(self) -> float:
        """Actual position (``POS``) [rad, output shaft]."""
        (answer,) = self._exchange(["POS"], query=True)
        n = int(answer)
        if self._target is None:
            self._target = n
        return self.scale.to_angle(n)

    def set_baudrate(self, baudrate: int) -> None:
        """Switch the controller and the port to ``baudrate`` [bit/s] (``BAUD``), then ``POS``.

        ``baudrate`` must be one of ``BAUDRATES`` (else ``ValueError``, nothing written). The
        controller acknowledges ``BAUD`` at the old speed; then the open port is switched and a
        ``POS`` query checks the link at the new one (``FaulhaberTimeout`` naming the port and
        both speeds if it does not answer).
        """
        if baudrate not in BAUDRATES:
            raise ValueError(f"{self.port}: baudrate must be one of {BAUDRATES} "
                             f"(got {baudrate!r})")
        name = f"{self._prefix}BAUD{baudrate}"
        with self._lock:
            old = self._baudrate
            self._exchange([f"BAUD{baudrate}"])
            ser = self._require_open(name)
            try:
                ser.baudrate = baudrate  # pyserial reconfigures an open port at once
            except (serial.SerialException, OSError, ValueError) as exc:
                raise self._port_failure(name, exc) from None
            self._baudrate = baudrate
            try:
                self.position()
            except FaulhaberTimeout as exc:
                raise FaulhaberTimeout(
                    f"{exc}, after switching from {old} to {baudrate} baud (is the controller "
                    f"at another speed?)", command=exc.command, port=self.port) from None
            log.info("%s: line speed %d baud (was %d)", self.port, baudrate, old)

    def send(self, command: str, *, query: bool = False) -> str:
        """Send one raw command (commissioning: ``BAUD``, ``ENCRES``…) and return its answer.

        Without the node prefix; spaces are dropped. The answer is checked like any other
        (``OK``, or an integer for a ``query``). ``EN`` is refused here: use ``enable()``.
        """
        text = "".join(command.split())
        match = _RAW_COMMAND.fullmatch(text)
        if match is None or not text.isascii():
            raise ValueError(f"not a motion-controller command: {command!r}")
        if match.group(1).upper() == "EN":
            raise ValueError("EN is sent only by enable() (an explicit arm step)")
        (answer,) = self._exchange([text], query=query)
        return answer

    # -- exchange -----------------------------------------------------------------------------
    def _target_increments(self, angle: float, what: str) -> int:
        lo, hi = self.angle_limits
        if not math.isfinite(angle):
            raise ValueError(f"{self.port}: motor {what} must be finite (got {angle!r})")
        if not lo <= angle <= hi:
            raise ValueError(f"{self.port}: motor {what} {angle!r} rad is outside the soft "
                             f"limits [{lo:g}, {hi:g}] rad")
        n = self.scale.to_increments(angle)
        if not POSITION_RANGE[0] <= n <= POSITION_RANGE[1]:
            raise ValueError(f"{self.port}: motor {what} {n} increments is out of range")
        return n

    def _require_open(self, name: str | None) -> serial.SerialBase:
        """The open port; ``name``: the command that cannot be sent (None: reading answers)."""
        if self._serial is None:
            what = f"{name!r} not sent" if name else "answers not read"
            raise FaulhaberPortError(f"MCBL 3006 S port {self.port!r} is closed ({what})",
                                     command=name, port=self.port)
        return self._serial

    def _exchange(self, commands: Sequence[str], *, query: bool = False) -> list[str]:
        """Send ``commands`` in one write and check one answer for each, in order."""
        names = [self._prefix + c for c in commands]
        with self._lock:
            ser = self._require_open(names[0])
            if self._pending:  # a submitted batch's answers come first
                self._collect(ser, block=True)
            self._settle(ser, names[0])
            start = time.monotonic()
            self._write(ser, names)
            self._owed = len(names)
            answers = []
            for name in names:
                answer = self._read_answer(ser, name)
                self._owed -= 1
                answers.append(self._check(answer, name, query=query))
            self.round_trip = time.monotonic() - start
            return answers

    def _settle(self, ser: serial.SerialBase, name: str) -> None:
        """Before writing: wait out answers owed by a failed exchange, then discard the rest."""
        deadline = time.monotonic() + self.timeout
        while self._owed > 0 and time.monotonic() < deadline:
            raw = self._readline(ser, name)
            if not raw.endswith(b"\n"):
                break
            self._note_discarded(raw, name)
            self._owed -= 1
        self._owed = 0
        self._discard_pending(name, check=True)

    def _discard_pending(self, name: str, *, check: bool) -> int:
        """Discard what was read or is waiting; the number of answers discarded.

        An overtemperature message is not counted (it answers no command); with ``check`` it
        raises ``FaulhaberOvertemperature``.
        """
        ser = self._require_open(name)
        try:
            waiting = ser.in_waiting
            junk = self._rx + (ser.read(waiting) if waiting else b"")
        except (serial.SerialException, OSError) as exc:
            raise self._port_failure(name, exc) from None
        self._rx = b""
        answers = 0
        for line in junk.split(b"\n"):
            if line.strip(b"\r\x11\x13 "):
                answers += classify_error(self._decode(line)) is not FaulhaberOvertemperature
                self._note_discarded(line, name if check else None)
        return answers

    def _note_discarded(self, raw: bytes, name: str | None) -> None:
        text = self._decode(raw)
        self.counters["discarded"] += 1
        log.warning("%s: discarded late answer %r", self.port, text)
        if name is not None and classify_error(text) is FaulhaberOvertemperature:
            self.enabled = False
            self.counters["rejected"] += 1
            raise FaulhaberOvertemperature(
                f"MCBL 3006 S on {self.port} reported {text!r} before {name!r} was sent",
                command=name, port=self.port, answer=text)

    def _write(self, ser: serial.SerialBase, names: Sequence[str]) -> None:
        data = "".join(n + "\r" for n in names).encode("ascii")
        self.counters["commands"] += len(names)
        try:
            ser.write(data)
        except serial.SerialTimeoutException:
            self.counters["timeouts"] += 1
            raise FaulhaberTimeout(
                f"MCBL 3006 S on {self.port}: could not write {names[0]!r} within "
                f"{self.timeout:g} s (flow control held?)", command=names[0], port=self.port
            ) from None
        except (serial.SerialException, OSError) as exc:
            raise self._port_failure(names[0], exc) from None

    def _readline(self, ser: serial.SerialBase, name: str) -> bytes:
        """The next line (ending in LF unless the timeout ran out), after what ``poll()`` kept."""
        if b"\n" in self._rx:
            line, _, self._rx = self._rx.partition(b"\n")
            return line + b"\n"
        try:
            raw: bytes = ser.read_until(b"\n")
        except (serial.SerialException, OSError) as exc:
            raise self._port_failure(name, exc) from None
        raw, self._rx = self._rx + raw, b""
        return raw

    # -- answers to submitted batches ---------------------------------------------------------
    def _awaited_name(self) -> str | None:
        return self._pending[0].name if self._pending else None

    def _adopt_owed(self, now: float) -> None:
        """Answers owed by failed exchanges become awaited (and discarded), for one timeout."""
        for _ in range(self._owed):
            self._pending.append(_Awaited("", query=False, written=now,
                                          deadline=now + self.timeout, owed=True))
        self._owed = 0

    def _collect(self, ser: serial.SerialBase, *, block: bool) -> None:
        """Read and check submitted answers; ``block``: until none is outstanding."""
        while True:
            wait = block and bool(self._pending) and b"\n" not in self._rx
            lines = self._take_lines(ser, wait=wait)
            now = time.monotonic()
            for i, raw in enumerate(lines):
                try:
                    self._absorb(raw, now)
                except FaulhaberError:
                    # keep the rest for the next call (a failed batch's answers, discarded then)
                    self._rx = b"".join(line + b"\n" for line in lines[i + 1:]) + self._rx
                    raise
            self._expire(now)
            if not (block and self._pending):
                return

    def _take_lines(self, ser: serial.SerialBase, *, wait: bool) -> list[bytes]:
        """Complete lines read so far; ``wait``: for one line, up to the port timeout."""
        try:
            if wait:
                data = ser.read_until(b"\n")
            else:
                waiting = ser.in_waiting
                data = ser.read(waiting) if waiting else b""
        except (serial.SerialException, OSError) as exc:
            raise self._port_failure(self._awaited_name(), exc) from None
        *lines, self._rx = (self._rx + data).split(b"\n")
        return lines

    def _absorb(self, raw: bytes, now: float) -> None:
        """Check one answer line read at ``now`` against the oldest answer due."""
        text = self._decode(raw)
        if not text:
            return
        if classify_error(text) is FaulhaberOvertemperature:  # asynchronous: answers nothing
            name = self._awaited_name()
            self.enabled = False
            self.counters["rejected"] += 1
            self._fail_batch(now)
            during = f"while {name!r} was outstanding" if name else "unprompted"
            raise FaulhaberOvertemperature(f"MCBL 3006 S on {self.port}: {text!r} ({during})",
                                           command=name, port=self.port, answer=text)
        if not self._pending or self._pending[0].owed:
            if self._pending:
                self._pending.popleft()
            self._note_discarded(raw, None)
            return
        due = self._pending.popleft()
        try:
            answer = self._check(text, due.name, query=due.query)
        except FaulhaberError:
            self._fail_batch(now)
            raise
        if due.query:
            self.read_back = (self.scale.to_angle(int(answer)), now)
            self.read_back_sampled = due.sampled if math.isfinite(due.sampled) else now
        if due.target is not None:
            self.acknowledged_at = now
            self._target = due.target
        if not self._pending and not due.lone:
            self.batch_time = self.round_trip = now - due.written

    def _fail_batch(self, now: float) -> None:
        """The rest of a failed batch is discarded when it comes (for one more timeout)."""
        for due in self._pending:
            due.owed = True
            due.deadline = max(due.deadline, now + self.timeout)

    def _expire(self, now: float) -> None:
        """Raise ``FaulhaberTimeout`` for an overdue answer; stop waiting for owed ones."""
        if not self._pending or now <= self._pending[0].deadline:
            return
        due = self._pending[0]
        if due.owed:
            while self._pending and self._pending[0].owed and now > self._pending[0].deadline:
                self._pending.popleft()
            return
        self.counters["timeouts"] += 1
        partial = f" (partial answer {self._rx!r})" if self._rx else ""
        self._fail_batch(now)
        raise FaulhaberTimeout(
            f"MCBL 3006 S on {self.port}: no answer to {due.name!r} within {self.timeout:g} s"
            f"{partial}", command=due.name, port=self.port)

    def _read_answer(
        self, ser: serial.SerialBase, name: str, *, overtemperature_raises: bool = True
    ) -> str:
        """The next non-empty answer line; asynchronous overtemperature raises at once."""
        deadline = time.monotonic() + self.timeout
        while True:
            raw = self._readline(ser, name)
            if not raw.endswith(b"\n"):
                self.counters["timeouts"] += 1
                partial = f" (partial answer {raw!r})" if raw else ""
                raise FaulhaberTimeout(
                    f"MCBL 3006 S on {self.port}: no answer to {name!r} within "
                    f"{self.timeout:g} s{partial}", command=name, port=self.port)
            text = self._decode(raw)
            if text:
                if classify_error(text) is FaulhaberOvertemperature:
                    self.enabled = False
                    if overtemperature_raises:
                        self._check(text, name, query=False)
                return text
            if time.monotonic() > deadline:
                self.counters["timeouts"] += 1
                raise FaulhaberTimeout(
                    f"MCBL 3006 S on {self.port}: no answer to {name!r} within "
                    f"{self.timeout:g} s (empty lines only)", command=name, port=self.port)

    @staticmethod
    def _decode(raw: bytes) -> str:
        return raw.decode("utf-8", errors="replace").strip("\r\n\x11\x13 ")

    def _check(self, answer: str, name: str, *, query: bool) -> str:
        kind = classify_error(answer)
        if kind is not None:
            self.counters["rejected"] += 1
            if kind is FaulhaberOvertemperature:
                self.enabled = False
            if kind is FaulhaberOvertemperature:
                message = f"MCBL 3006 S on {self.port}: {answer!r} (answering {name!r})"
            else:
                message = f"MCBL 3006 S on {self.port} rejected {name!r}: {answer!r}"
            raise kind(message, command=name, port=self.port, answer=answer)
        if query and _INTEGER.fullmatch(answer):
            return answer
        if not query and answer.upper() == OK:
            return answer
        expected = "an integer" if query else repr(OK)
        raise FaulhaberProtocolError(
            f"MCBL 3006 S on {self.port}: unexpected answer {answer!r} to {name!r} "
            f"(expected {expected})", command=name, port=self.port)

    def _port_failure(self, name: str | None, exc: BaseException) -> FaulhaberPortError:
        during = f"during {name!r}" if name else "while polling"
        return FaulhaberPortError(f"MCBL 3006 S port {self.port!r} failed {during}: {exc}",
                                  command=name, port=self.port)
