"""The MCBL 3006 S driver pipelined for a loop thread, and the emulator's line time.

``line_time`` is checked against hand-counted characters. The driver's ``submit``/``poll`` and
``set_baudrate`` run against the emulator on a pty, mostly without line time (fast, no clock).
The tests marked ``zenoh`` measure wall-clock time against the emulator's line time: lower
bounds are strict (the emulator never answers earlier than the model), upper bounds generous
(two noisy cores), and speeds are compared as ratios of the fastest of a few batches.
"""

from __future__ import annotations

import argparse
import math
import re
import threading
import time
from collections.abc import Callable, Iterator

import pytest
import serial

from rthm.rig import faulhaber
from rthm.rig.faulhaber import (
    FaulhaberMCBL,
    FaulhaberNotAvailable,
    FaulhaberOvertemperature,
    FaulhaberPortError,
    FaulhaberProtocolError,
    FaulhaberTimeout,
    line_time,
    transmission_end,
)
from rthm.rig.faulhaber_emulator import FaulhaberEmulator, add_parser

TIMEOUT = 0.2
SLACK = 0.5  # scheduling slack on a loaded machine [s]
QUANTUM = 2.0 * math.pi / (3000 * 43.0)  # one increment of the default scale [rad]
TARGET = -123456  # the module docstring's target [increments], -6.01 rad
BATCH = (["LA-123456", "M", "POS"], ["OK", "OK", "-123456"])


def char(baud: int) -> float:
    """One 8N1 character [s]."""
    return 10.0 / baud


class TimedMotor:
    """An ideal motor that notes when (monotonic) each target and disable arrived."""

    def __init__(self) -> None:
        self.angle = 0.0
        self.targets: list[tuple[float, float]] = []  # (time, angle)
        self.disabled_at: list[float] = []
        self.on_position: Callable[[], None] | None = None

    def on_target(self, angle: float) -> None:
        self.targets.append((time.monotonic(), angle))
        self.angle = angle

    def position(self) -> float:
        if self.on_position is not None:
            self.on_position()
        return self.angle

    def on_disable(self) -> None:
        self.disabled_at.append(time.monotonic())


def _emulator(motor: TimedMotor, **kwargs: object) -> FaulhaberEmulator:
    return FaulhaberEmulator(on_target=motor.on_target, position=motor.position,
                             on_disable=motor.on_disable, **kwargs)


@pytest.fixture
def motor() -> TimedMotor:
    return TimedMotor()


@pytest.fixture
def emulator(motor: TimedMotor) -> Iterator[FaulhaberEmulator]:
    with _emulator(motor) as emu:
        yield emu


@pytest.fixture
def drive(emulator: FaulhaberEmulator) -> Iterator[FaulhaberMCBL]:
    with FaulhaberMCBL(emulator.path, timeout=TIMEOUT) as d:
        yield d


def _poll_until_idle(drive: FaulhaberMCBL, within: float = TIMEOUT + SLACK) -> None:
    """Call ``poll()`` as a loop would, until no answer is outstanding."""
    deadline = time.monotonic() + within
    while drive.busy:
        drive.poll()
        assert time.monotonic() < deadline, "answers still outstanding"
        time.sleep(0.001)  # a loop's tick, not a wait for time


# -- the line-time model ----------------------------------------------------------------------
@pytest.mark.parametrize(("commands", "answers", "characters"), [
    # the emulator's docstring example: LA in after 7, M after 9, POS after 13 characters;
    # OK 7..11, OK 11..15, "0" CR LF 15..18
    (["LA1000", "M", "POS"], ["OK", "OK", "0"], 18),
    # the module docstring's batches: 10 + 4 + 4, then the position's 9 after M's OK
    (["LA-123456", "M"], ["OK", "OK"], 18),
    (["LA-123456", "M", "POS"], ["OK", "OK", "-123456"], 27),
    (["POS"], ["-123456"], 4 + 9),
    # long commands, short answers: the commands' line is the bottleneck (in at 10, 20)
    (["HO1234567", "HO1234567"], ["OK", "OK"], 20 + 4),
    ([], [], 0),
])
@pytest.mark.parametrize("baud", [9600, 115200])
def test_line_time_against_counted_characters(commands: list[str], answers: list[str],
                                              characters: int, baud: int) -> None:
    assert line_time(commands, answers, baud) == pytest.approx(characters * char(baud),
                                                               rel=1e-12)


def test_line_time_rejects_what_it_cannot_model() -> None:
    with pytest.raises(ValueError):
        line_time(["LA1", "M"], ["OK"], 9600)  # one answer per command
    with pytest.raises(ValueError):
        line_time(["M"], ["OK"], 0)


def test_transmission_end() -> None:
    c = char(9600)
    assert transmission_end(-math.inf, 1.0, 4, 9600) == pytest.approx(1.0 + 4 * c)
    assert transmission_end(2.0, 1.0, 4, 9600) == pytest.approx(2.0 + 4 * c)  # line busy
    assert transmission_end(2.0, 3.0, 4, None) == 3.0  # no line time


def test_docstring_table_is_line_time() -> None:
    doc = faulhaber.__doc__
    assert doc is not None
    rows = re.findall(r"^\s+(\d+)\s+(\d+\.\d\d)\s+(\d+\.\d\d)\s", doc, flags=re.MULTILINE)
    assert [int(b) for b, _, _ in rows] == [9600, 19200, 38400, 57600, 115200]
    for baud, two, three in rows:
        assert float(two) == pytest.approx(1e3 * line_time(BATCH[0][:2], BATCH[1][:2],
                                                           int(baud)), abs=0.006)
        assert float(three) == pytest.approx(1e3 * line_time(*BATCH, int(baud)), abs=0.006)


# -- the emulator's BAUD command and counters (no line time) ---------------------------------
def test_baud_command(emulator: FaulhaberEmulator) -> None:
    with serial.Serial(emulator.path, timeout=TIMEOUT) as port:
        port.write(b"ANSW2\r")
        assert port.read_until(b"\n") == b"OK\r\n"
        for bad in (b"BAUD1000", b"BAUD", b"BAUD9600X", b"BAUD-9600"):
            port.write(bad + b"\r")
            assert port.read_until(b"\n") == b"Invalid parameter\r\n", bad
        port.write(b"BAUD115200\r")  # accepted, but an emulator without line time keeps none
        assert port.read_until(b"\n") == b"OK\r\n"
    assert emulator.line_rate is None


def test_baud_changes_the_line_rate(motor: TimedMotor) -> None:
    with _emulator(motor, baudrate=9600) as emu, \
            serial.Serial(emu.path, timeout=TIMEOUT) as port:
        assert emu.line_rate == 9600
        port.write(b"ANSW2\rBAUD1000\r")
        assert port.read_until(b"\n") == b"OK\r\n"
        assert port.read_until(b"\n") == b"Invalid parameter\r\n"
        assert emu.line_rate == 9600
        port.write(b"BAUD57600\r")
        assert port.read_until(b"\n") == b"OK\r\n"
        assert emu.line_rate == 57600


def test_emulator_rejects_a_baudrate_the_controller_lacks() -> None:
    with pytest.raises(ValueError, match="baudrate"):
        FaulhaberEmulator(baudrate=10000)


def test_character_counters(emulator: FaulhaberEmulator) -> None:
    with serial.Serial(emulator.path, timeout=TIMEOUT) as port:
        port.write(b" pos\r\n")  # spaces and LF are on the line too
        assert port.read_until(b"\n") == b"0\r\n"
    # the emulator counts a write once os.write returns, and may read the LF after it
    # answered the CR: the answer can be here a moment before the counters are
    until = time.monotonic() + 2.0
    while emulator.characters != {"received": 6, "sent": 3} and time.monotonic() < until:
        time.sleep(0.005)
    assert emulator.characters == {"received": 6, "sent": 3}
    assert emulator.counters == {"commands": 1, "errors": 0, "dropped": 0}


def test_cli_baud_option() -> None:
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers(dest="command", required=True))
    assert parser.parse_args(["emulate", "faulhaber"]).baud == 9600  # line time on
    assert parser.parse_args(["emulate", "faulhaber", "--baud", "115200"]).baud == 115200
    assert parser.parse_args(["emulate", "faulhaber", "--baud", "0"]).baud == 0  # none
    with pytest.raises(SystemExit):
        parser.parse_args(["emulate", "faulhaber", "--baud", "10000"])


# -- set_baudrate -----------------------------------------------------------------------------
def test_set_baudrate(motor: TimedMotor) -> None:
    with _emulator(motor, baudrate=9600) as emu, \
            FaulhaberMCBL(emu.path, timeout=TIMEOUT) as drive:
        seen = len(emu.log)
        with pytest.raises(ValueError, match="baudrate"):
            drive.set_baudrate(10000)
        assert emu.log[seen:] == []
        drive.set_baudrate(115200)
        assert emu.log[seen:] == ["BAUD115200", "POS"]  # the switch, then the link check
        assert emu.line_rate == 115200 and drive.baudrate == 115200
        drive.enable()
        drive.command(0.5, 0.0)
        assert drive.position() == pytest.approx(0.5, abs=0.5 * QUANTUM)


def test_connect_then_switch_the_speed(motor: TimedMotor) -> None:
    with _emulator(motor, baudrate=9600) as emu, \
            FaulhaberMCBL(emu.path, timeout=TIMEOUT, baudrate=9600,
                          set_baudrate=115200) as drive:
        assert emu.log == ["ANSW2", "DI", "POS", "BAUD115200", "POS"]
        assert emu.line_rate == 115200 and drive.baudrate == 115200
    with pytest.raises(ValueError, match="set_baudrate"):
        FaulhaberMCBL(emu.path, set_baudrate=10000)


def test_no_answer_at_the_new_speed_names_port_and_speeds(motor: TimedMotor) -> None:
    with _emulator(motor, baudrate=9600) as emu:

        def lost_at_the_new_speed() -> None:  # the controller is not heard at 115200
            if emu.line_rate == 115200:
                emu.drop_next(1)

        motor.on_position = lost_at_the_new_speed
        with pytest.raises(FaulhaberTimeout) as info:
            FaulhaberMCBL(emu.path, timeout=TIMEOUT, set_baudrate=115200)
        assert info.value.port == emu.path and emu.path in str(info.value)
        assert info.value.command == "POS" and "9600 to 115200 baud" in str(info.value)
        assert emu.wait_for(lambda log: log[-1] == "DI", TIMEOUT + SLACK)  # the last DI


# -- submit and poll (no line time) -----------------------------------------------------------
def test_submit_returns_false_while_busy(emulator: FaulhaberEmulator, drive: FaulhaberMCBL,
                                         motor: TimedMotor) -> None:
    drive.enable()
    assert not drive.busy
    assert drive.submit(0.5)
    assert drive.busy
    assert not drive.submit(0.6)  # the answers are not consumed yet: nothing written
    assert drive.counters["busy"] == 1
    _poll_until_idle(drive)
    n = round(0.5 / QUANTUM)
    assert emulator.log[-3:] == [f"LA{n}", "M", "POS"]
    assert drive.read_back is not None
    angle, t_read = drive.read_back
    assert angle == pytest.approx(n * QUANTUM, abs=1e-12) == motor.angle
    assert drive.acknowledged_at <= t_read <= time.monotonic()
    assert 0.0 < drive.batch_time < TIMEOUT + SLACK
    assert drive.submit(0.6, read_position=False)
    _poll_until_idle(drive)
    assert emulator.log[-2:] == [f"LA{round(0.6 / QUANTUM)}", "M"]
    assert drive.read_back[0] == angle  # no POS this time
    assert drive.counters["timeouts"] == drive.counters["rejected"] == 0
    assert drive.counters["discarded"] == 0


def test_submit_while_disabled_writes_nothing(emulator: FaulhaberEmulator,
                                              drive: FaulhaberMCBL) -> None:
    seen = len(emulator.log)
    assert not drive.submit(0.5)
    assert drive.counters["not_enabled"] == 1
    drive.position()  # a round trip: anything written before it would be logged first
    assert emulator.log[seen:] == ["POS"]


@pytest.mark.parametrize("angle", [math.nan, math.inf, -math.inf, 2.0 * math.pi + 0.01, -7.0])
def test_submit_bad_target_raises_before_writing(emulator: FaulhaberEmulator,
                                                 drive: FaulhaberMCBL, angle: float) -> None:
    drive.enable()
    seen = len(emulator.log)
    with pytest.raises(ValueError):
        drive.submit(angle)
    assert not drive.busy
    drive.position()
    assert emulator.log[seen:] == ["POS"]


def test_blocking_methods_wait_for_a_submitted_batch(emulator: FaulhaberEmulator,
                                                     drive: FaulhaberMCBL,
                                                     motor: TimedMotor) -> None:
    drive.enable()
    assert drive.submit(0.5)
    assert drive.position() == pytest.approx(0.5, abs=0.5 * QUANTUM)  # not the batch's POS
    assert not drive.busy and drive.read_back is not None  # the batch's answers were checked
    assert emulator.log[-4:] == [f"LA{round(0.5 / QUANTUM)}", "M", "POS", "POS"]
    assert drive.counters["discarded"] == 0
    assert drive.submit(0.25)
    drive.move_relative(0.25)  # relative to the submitted target, acknowledged meanwhile
    assert motor.angle == pytest.approx(0.5, abs=QUANTUM)


def test_a_loop_thread_and_blocking_calls_share_the_driver(emulator: FaulhaberEmulator,
                                                           drive: FaulhaberMCBL) -> None:
    drive.enable()
    failures: list[BaseException] = []
    submitted = [0]

    def loop() -> None:
        try:
            for k in range(300):
                drive.poll()
                submitted[0] += drive.submit(0.1 * math.sin(0.05 * k))
                time.sleep(0.0005)
            drive.drain()
        except BaseException as exc:  # reported below
            failures.append(exc)

    thread = threading.Thread(target=loop)
    thread.start()
    for _ in range(20):
        assert abs(drive.position()) <= 0.1 + QUANTUM  # every answer matched to its command
    thread.join(timeout=30.0)
    assert not thread.is_alive() and failures == []
    assert submitted[0] > 0 and emulator.log.count("M") == submitted[0]
    assert drive.counters["timeouts"] == drive.counters["rejected"] == 0
    assert drive.counters["discarded"] == 0 and emulator.counters["errors"] == 0


def test_poll_raises_an_error_answer(emulator: FaulhaberEmulator,
                                     drive: FaulhaberMCBL) -> None:
    drive.enable()
    drive.send("DI")  # the controller is off, the driver does not know
    assert drive.submit(0.5)
    with pytest.raises(FaulhaberNotAvailable) as info:
        _poll_until_idle(drive)
    assert info.value.command == f"LA{round(0.5 / QUANTUM)}" and emulator.path in str(info.value)
    _poll_until_idle(drive)  # M's and POS's answers are discarded, not raised again
    assert drive.counters["discarded"] == 2 and drive.counters["rejected"] == 1
    assert drive.position() == 0.0  # in step


def test_a_blocking_method_raises_a_submitted_batchs_error(emulator: FaulhaberEmulator,
                                                drive: FaulhaberMCBL) -> None:
    drive.enable()
    drive.send("DI")
    assert drive.submit(0.5)
    with pytest.raises(FaulhaberNotAvailable, match="'LA"):  # the batch's error, not EN's
        drive.enable()
    drive.enable()
    assert emulator.enabled


def test_poll_raises_asynchronous_overtemperature(emulator: FaulhaberEmulator,
                                                  drive: FaulhaberMCBL) -> None:
    drive.enable()
    assert drive.submit(0.5)
    emulator.inject_overtemperature()
    with pytest.raises(FaulhaberOvertemperature) as info:
        # the message may come after the batch's answers (the drive overheated once they
        # were sent) or before them: poll as a loop would until it is in
        deadline = time.monotonic() + TIMEOUT + SLACK
        while time.monotonic() < deadline:
            drive.poll()
            time.sleep(0.001)
    assert emulator.path in str(info.value) and not drive.enabled
    _poll_until_idle(drive)
    assert not drive.submit(0.5)  # disabled now
    assert drive.counters["not_enabled"] == 1


def test_poll_raises_an_unexpected_answer(emulator: FaulhaberEmulator,
                                          drive: FaulhaberMCBL) -> None:
    drive.enable()
    with pytest.raises(FaulhaberTimeout):
        drive.send("ANSW0")  # acknowledges nothing from now on, answers POS only
    _poll_until_idle(drive)  # the owed answer to ANSW0 never comes: one timeout
    assert drive.submit(0.5)
    with pytest.raises(FaulhaberProtocolError, match=r"'LA\d+'.*expected 'OK'"):
        _poll_until_idle(drive)
    drive.send("ANSW2")  # after the rest of the batch was given up on
    assert drive.position() == pytest.approx(0.5, abs=QUANTUM)


def test_poll_times_out_on_a_stalled_controller(emulator: FaulhaberEmulator,
                                                drive: FaulhaberMCBL,
                                                motor: TimedMotor) -> None:
    drive.enable()
    emulator.stall()
    start = time.monotonic()
    assert drive.submit(0.5)
    with pytest.raises(FaulhaberTimeout) as info:
        _poll_until_idle(drive)
    assert TIMEOUT * 0.9 <= time.monotonic() - start < TIMEOUT + SLACK
    assert info.value.command == f"LA{round(0.5 / QUANTUM)}" and emulator.path in str(info.value)
    assert drive.counters["timeouts"] == 1
    emulator.stall(False)
    assert not drive.submit(0.5)  # still owed for one more timeout ...
    _poll_until_idle(drive)  # ... then given up on, without raising again
    assert drive.submit(0.5)
    _poll_until_idle(drive)
    assert motor.angle == pytest.approx(0.5, abs=QUANTUM)


def test_poll_on_a_lost_port(emulator: FaulhaberEmulator) -> None:
    drive = FaulhaberMCBL(emulator.path, timeout=TIMEOUT)
    drive.enable()
    assert drive.submit(0.5)
    emulator.stop()  # the cable is pulled
    with pytest.raises(FaulhaberPortError) as info:
        for _ in range(1000):  # what arrived before may still be read first
            drive.poll()
            time.sleep(0.001)
    assert emulator.path in str(info.value)
    with pytest.raises(FaulhaberPortError):
        drive.close()
    with pytest.raises(FaulhaberPortError, match="closed"):
        drive.poll()


def test_disable_during_a_batch_sends_di_first(emulator: FaulhaberEmulator,
                                               drive: FaulhaberMCBL,
                                               motor: TimedMotor) -> None:
    delay = 0.75 * TIMEOUT
    drive.enable()
    emulator.delay_answers(delay)
    start = time.monotonic()
    assert drive.submit(0.5)
    drive.disable()  # returns once acknowledged
    assert emulator.log[-4:] == [f"LA{round(0.5 / QUANTUM)}", "M", "POS", "DI"]
    assert motor.disabled_at[-1] - start < delay  # executed before any answer came back
    assert not drive.enabled and not emulator.enabled
    emulator.delay_answers(0.0)
    assert drive.position() == pytest.approx(0.5, abs=QUANTUM)  # in step after the owed
    assert not drive.busy and drive.counters["timeouts"] == 0


# -- line time in wall-clock time -------------------------------------------------------------
@pytest.mark.zenoh
@pytest.mark.alone
def test_emulator_answers_a_batch_after_its_line_time(motor: TimedMotor) -> None:
    c = char(9600)
    with _emulator(motor, baudrate=9600) as emu, \
            serial.Serial(emu.path, timeout=1.0) as port:
        port.write(b"ANSW2\rEN\r")
        assert [port.read_until(b"\n") for _ in range(2)] == [b"OK\r\n"] * 2
        start = time.monotonic()
        port.write(b"LA1000\rM\rPOS\r")
        arrivals = []
        for expected in (b"OK\r\n", b"OK\r\n", b"1000\r\n"):
            assert port.read_until(b"\n") == expected
            arrivals.append(time.monotonic() - start)
    # OK 7..11, OK 11..15, "1000" CR LF 15..21 character times
    for seen, chars in zip(arrivals, (11, 15, 21), strict=True):
        assert chars * c <= seen < chars * c + SLACK
    t_target = motor.targets[-1][0] - start
    assert 9 * c <= t_target < 9 * c + SLACK  # M is executed when its CR is in
    assert emu.characters["received"] == 9 + 13


def _batches(drive: FaulhaberMCBL, motor: TimedMotor, count: int) -> list[tuple[float, float]]:
    """(batch time, target applied after) [s] of ``count`` LA-123456 + M + POS batches."""
    out = []
    for k in range(count):
        n = TARGET + (k % 2) * 10  # same length: LA-123456, LA-123446
        start = time.monotonic()
        assert drive.submit(n * QUANTUM)
        drive.drain()
        assert drive.read_back is not None
        assert drive.read_back[0] == pytest.approx(n * QUANTUM, abs=1e-9)
        out.append((drive.batch_time, motor.targets[-1][0] - start))
    return out


@pytest.mark.zenoh
@pytest.mark.alone
def test_driver_batch_at_9600_takes_its_line_time(motor: TimedMotor) -> None:
    c = char(9600)
    modelled = line_time(*BATCH, 9600)
    assert modelled == pytest.approx(27 * c)
    with _emulator(motor, baudrate=9600) as emu, \
            FaulhaberMCBL(emu.path, timeout=TIMEOUT) as drive:
        drive.enable()
        batches = _batches(drive, motor, 5)
    for batch_time, target_after in batches:
        assert modelled <= batch_time < modelled + SLACK
        assert 12 * c <= target_after < 12 * c + SLACK  # LA-123456 CR, M CR
    assert min(b for b, _ in batches) < modelled + 0.015


@pytest.mark.zenoh
@pytest.mark.alone
def test_baud_change_shortens_the_batch(motor: TimedMotor) -> None:
    with _emulator(motor, baudrate=9600) as emu, \
            FaulhaberMCBL(emu.path, timeout=TIMEOUT) as drive:
        drive.enable()
        slow = min(b for b, _ in _batches(drive, motor, 5))
        drive.set_baudrate(115200)
        fast_batches = [b for b, _ in _batches(drive, motor, 5)]
    assert all(b >= line_time(*BATCH, 115200) for b in fast_batches)
    assert slow >= line_time(*BATCH, 9600)
    # the model's ratio is 12; allow for the pty and thread hops of a loaded machine
    assert slow / min(fast_batches) > 4.0
