"""The FAULHABER MCBL 3006 S driver against its emulator, through a real pty device path.

pyserial opens ``/dev/pts/N`` exactly as it opens the rig's serial port. Timeouts are short
(0.2 s); tests wait on the emulator's log, never on the clock.
"""

from __future__ import annotations

import argparse
import math
import os
import select
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import serial

from rthm.config import RigConfig
from rthm.rig.faulhaber import (
    FaulhaberError,
    FaulhaberInvalidParameter,
    FaulhaberMCBL,
    FaulhaberNotAvailable,
    FaulhaberOvertemperature,
    FaulhaberPortError,
    FaulhaberTimeout,
    FaulhaberUnknownCommand,
    ShaftScale,
    classify_error,
)
from rthm.rig.faulhaber_emulator import (
    FaulhaberEmulator,
    FirstOrderMotor,
    MotorLag,
    add_parser,
)
from rthm.rig.virtual import VirtualRig

TIMEOUT = 0.2
SLACK = 0.5  # scheduling slack on a loaded CI machine [s]
QUANTUM = 2.0 * math.pi / (3000 * 43.0)  # one increment of the default scale [rad]


@dataclass
class FakeMotor:
    """An ideal motor: it is where it was last told to be."""

    angle: float = 0.0
    targets: list[float] = field(default_factory=list)
    events: list[str] = field(default_factory=list)

    def on_target(self, angle: float) -> None:
        self.targets.append(angle)
        self.angle = angle

    def position(self) -> float:
        return self.angle

    def on_enable(self) -> None:
        self.events.append("enable")

    def on_disable(self) -> None:
        self.events.append("disable")


def _emulator(motor: FakeMotor, **kwargs: object) -> FaulhaberEmulator:
    return FaulhaberEmulator(on_target=motor.on_target, position=motor.position,
                             on_enable=motor.on_enable, on_disable=motor.on_disable,
                             **kwargs)


@pytest.fixture
def motor() -> FakeMotor:
    return FakeMotor()


@pytest.fixture
def emulator(motor: FakeMotor) -> Iterator[FaulhaberEmulator]:
    with _emulator(motor) as emu:
        yield emu


@pytest.fixture
def drive(emulator: FaulhaberEmulator) -> Iterator[FaulhaberMCBL]:
    with FaulhaberMCBL(emulator.path, timeout=TIMEOUT) as d:
        yield d


def _raw(emulator: FaulhaberEmulator) -> serial.Serial:
    return serial.Serial(emulator.path, timeout=TIMEOUT)


# -- units ------------------------------------------------------------------------------------
@pytest.mark.parametrize(("per_rev", "ratio"), [(3000, 43.0), (12000, 43.0), (4096, 1.0)])
@pytest.mark.parametrize("angle", [0.0, 1e-5, 1.0, -2.5, math.pi, 6.0])
def test_increments_round_trip(per_rev: int, ratio: float, angle: float) -> None:
    scale = ShaftScale(per_rev, ratio)
    n = scale.to_increments(angle)
    assert n == round(angle * per_rev * ratio / (2.0 * math.pi))  # n = θ·N_rev·i / 2π
    assert abs(scale.to_angle(n) - angle) <= 0.5 * scale.quantum + 1e-15
    assert scale.to_increments(scale.to_angle(n)) == n


@pytest.mark.parametrize(("per_rev", "ratio"), [(0, 43.0), (3000, 0.0), (3000, math.nan)])
def test_bad_scale_is_rejected(per_rev: int, ratio: float) -> None:
    with pytest.raises(ValueError):
        ShaftScale(per_rev, ratio)


# -- connecting -------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", [0, 1, 2])
def test_connect_sets_answer_mode_2_disables_and_never_enables(motor: FakeMotor,
                                                               mode: int) -> None:
    with _emulator(motor, answer_mode=mode) as emu, FaulhaberMCBL(emu.path, timeout=TIMEOUT):
        assert emu.log == ["ANSW2", "DI", "POS"]
        assert emu.answer_mode == 2
        assert not emu.enabled
    assert "EN" not in emu.log


def test_connect_retries_an_unacknowledged_mode_switch(motor: FakeMotor) -> None:
    with _emulator(motor) as emu:
        emu.drop_next(1)  # as if ANSW0 did not acknowledge the ANSW2 that left it
        with FaulhaberMCBL(emu.path, timeout=TIMEOUT):
            assert emu.log == ["ANSW2", "ANSW2", "DI", "POS"]


def test_node_prefix(motor: FakeMotor) -> None:
    with _emulator(motor, node=3) as emu:
        with FaulhaberMCBL(emu.path, timeout=TIMEOUT, node=3) as drive:
            drive.enable()
            drive.command(0.5, 0.0)
        assert emu.log[:3] == ["3ANSW2", "3DI", "3POS"]
        assert emu.log[-3:] == [f"3LA{round(0.5 / QUANTUM)}", "3M", "3DI"]
        # a driver for node 4: the controller on node 3 ignores it
        with pytest.raises(FaulhaberTimeout, match="'4ANSW2'"):
            FaulhaberMCBL(emu.path, timeout=TIMEOUT, node=4)


def test_unplugged_port_is_one_clear_error() -> None:
    port = "/dev/rthm-no-such-faulhaber"
    with pytest.raises(FaulhaberPortError) as info:
        FaulhaberMCBL(port, timeout=TIMEOUT)
    assert port in str(info.value)
    assert info.value.port == port
    assert info.value.__cause__ is None and info.value.__suppress_context__


def test_opens_pyserial_urls() -> None:
    # loop:// echoes what is written, so nothing ever answers "OK": the connect times out
    with pytest.raises(FaulhaberTimeout, match=r"loop://.*'ANSW2'"):
        FaulhaberMCBL("loop://", timeout=TIMEOUT)


def test_port_lost_mid_session(emulator: FaulhaberEmulator) -> None:
    drive = FaulhaberMCBL(emulator.path, timeout=TIMEOUT)
    emulator.stop()  # the cable is pulled
    with pytest.raises(FaulhaberPortError, match=f"{emulator.path}.*'POS'"):
        drive.position()
    with pytest.raises(FaulhaberPortError, match="'DI'"):
        drive.close()  # DI attempted and reported; the port is closed anyway
    assert not drive.is_open
    drive.close()  # and closing again is a no-op


# -- commands ---------------------------------------------------------------------------------
def test_commands_and_increments(emulator: FaulhaberEmulator, drive: FaulhaberMCBL,
                                 motor: FakeMotor) -> None:
    drive.enable()
    assert emulator.log[-1] == "EN" and emulator.enabled and motor.events == ["enable"]
    drive.command(1.0, t=0.0)
    n = round(1.0 * 3000 * 43.0 / (2.0 * math.pi))
    assert n == 20531
    assert emulator.log[-2:] == [f"LA{n}", "M"]
    assert motor.targets[-1] == pytest.approx(n * QUANTUM, abs=1e-12)
    assert drive.position() == pytest.approx(1.0, abs=0.5 * QUANTUM)
    assert emulator.log[-1] == "POS"
    # LR: relative to the last started target
    drive.move_relative(-0.25)
    dn = round(-0.25 / QUANTUM)
    assert emulator.log[-2:] == [f"LR{dn}", "M"]
    assert motor.targets[-1] == pytest.approx((n + dn) * QUANTUM, abs=1e-12)
    # LA without M loads but does not move
    drive.load_absolute(0.1)
    assert emulator.log[-1] == f"LA{round(0.1 / QUANTUM)}" and len(motor.targets) == 2
    drive.start_motion()
    assert motor.targets[-1] == pytest.approx(round(0.1 / QUANTUM) * QUANTUM, abs=1e-12)
    # HO: the present position becomes 0; targets are relative to the new home
    drive.home()
    assert emulator.log[-1] == "HO"
    assert drive.position() == 0.0
    drive.command(0.2, 0.02)
    assert motor.targets[-1] == pytest.approx(
        (round(0.1 / QUANTUM) + round(0.2 / QUANTUM)) * QUANTUM, abs=1e-12)
    assert drive.position() == pytest.approx(0.2, abs=0.5 * QUANTUM)
    drive.home(0.5)
    assert emulator.log[-1] == f"HO{round(0.5 / QUANTUM)}"
    assert drive.position() == pytest.approx(0.5, abs=0.5 * QUANTUM)
    drive.disable()
    assert emulator.log[-1] == "DI" and not emulator.enabled and motor.events[-1] == "disable"
    assert emulator.counters["errors"] == 0


@pytest.mark.parametrize(("per_rev", "ratio"), [(12000, 43.0), (4096, 1.0)])
def test_emulator_and_driver_share_the_scale(motor: FakeMotor, per_rev: int,
                                             ratio: float) -> None:
    with _emulator(motor, increments_per_rev=per_rev, gear_ratio=ratio) as emu, \
            FaulhaberMCBL(emu.path, timeout=TIMEOUT, increments_per_rev=per_rev,
                          gear_ratio=ratio) as drive:
        drive.enable()
        drive.command(-1.234, 0.0)
        q = 2.0 * math.pi / (per_rev * ratio)
        assert emu.log[-2] == f"LA{round(-1.234 / q)}"
        assert motor.targets[-1] == pytest.approx(-1.234, abs=0.5 * q)
        assert drive.position() == pytest.approx(-1.234, abs=0.5 * q)


# -- error answers ----------------------------------------------------------------------------
def test_unknown_command(emulator: FaulhaberEmulator, drive: FaulhaberMCBL) -> None:
    with pytest.raises(FaulhaberUnknownCommand) as info:
        drive.send("XYZ")
    assert info.value.command == "XYZ" and info.value.answer == "Unknown command"
    assert "'XYZ'" in str(info.value) and emulator.path in str(info.value)
    assert drive.position() == 0.0  # and the link is still in step


def test_invalid_parameter(drive: FaulhaberMCBL) -> None:
    with pytest.raises(FaulhaberInvalidParameter, match=r"'ANSW7'.*Invalid parameter"):
        drive.send("ANSW 7")
    drive.enable()
    with pytest.raises(FaulhaberInvalidParameter, match="'LA12X'"):
        drive.send("LA12X")


def test_motion_while_disabled_is_not_available(emulator: FaulhaberEmulator,
                                                drive: FaulhaberMCBL,
                                                motor: FakeMotor) -> None:
    with pytest.raises(FaulhaberNotAvailable) as info:
        drive.command(0.5, 0.0)
    assert info.value.command == f"LA{round(0.5 / QUANTUM)}" and emulator.path in str(info.value)
    with pytest.raises(FaulhaberNotAvailable, match="'M'"):
        drive.start_motion()
    assert motor.targets == []
    assert drive.position() == 0.0  # the late answer to M was discarded, not taken for POS


def test_overtemperature_disables_the_drive(emulator: FaulhaberEmulator, drive: FaulhaberMCBL,
                                            motor: FakeMotor) -> None:
    drive.enable()
    drive.command(0.5, 0.0)
    emulator.inject_overtemperature()
    assert not emulator.enabled and motor.events == ["enable", "disable"]
    with pytest.raises(FaulhaberOvertemperature) as info:
        drive.command(0.6, 0.02)
    # reported before the command was sent, or while its answers were read
    assert info.value.command in (f"LA{round(0.6 / QUANTUM)}", "M")
    assert emulator.path in str(info.value) and not drive.enabled
    with pytest.raises(FaulhaberNotAvailable, match="'EN'"):
        drive.enable()  # still hot
    emulator.clear_overtemperature()
    drive.enable()
    drive.command(0.6, 0.04)
    assert motor.targets[-1] == pytest.approx(0.6, abs=0.5 * QUANTUM)


@pytest.mark.parametrize("answer", [
    "Overtemperature – drive disabled", "Overtemperature - drive disabled",
    "overtemperature \ufffd drive disabled", "OVERTEMPERATURE – DRIVE DISABLED",
])
def test_overtemperature_message_with_any_dash(answer: str) -> None:
    assert classify_error(answer) is FaulhaberOvertemperature


@pytest.mark.parametrize(("answer", "kind"), [
    ("Unknown command", FaulhaberUnknownCommand), ("invalid  parameter", FaulhaberInvalidParameter),
    ("Command not available", FaulhaberNotAvailable), ("OK", None), ("98956", None),
])
def test_error_answers_are_classified(answer: str, kind: type | None) -> None:
    assert classify_error(answer) is kind


# -- timeouts and stalls ----------------------------------------------------------------------
def test_dropped_answer_times_out_naming_the_command(emulator: FaulhaberEmulator,
                                                     drive: FaulhaberMCBL) -> None:
    emulator.drop_next(1)
    start = time.monotonic()
    with pytest.raises(FaulhaberTimeout) as info:
        drive.position()
    elapsed = time.monotonic() - start
    assert TIMEOUT * 0.9 <= elapsed < TIMEOUT + SLACK
    assert info.value.command == "POS" and "'POS'" in str(info.value)
    assert emulator.path in str(info.value) and "0.2 s" in str(info.value)
    assert emulator.counters["dropped"] == 1
    assert drive.position() == 0.0  # recovers


def test_late_answer_is_not_taken_for_the_next_one(emulator: FaulhaberEmulator,
                                                   drive: FaulhaberMCBL,
                                                   motor: FakeMotor) -> None:
    motor.angle = 1.0
    emulator.delay_answers(1.5 * TIMEOUT)
    with pytest.raises(FaulhaberTimeout, match="'POS'"):
        drive.position()
    emulator.delay_answers(0.0)
    motor.angle = -1.0
    assert drive.position() == pytest.approx(-1.0, abs=0.5 * QUANTUM)
    assert drive.counters["discarded"] == 1


def test_stalled_controller(emulator: FaulhaberEmulator, drive: FaulhaberMCBL) -> None:
    emulator.stall()
    with pytest.raises(FaulhaberTimeout, match="'EN'"):
        drive.enable()
    assert emulator.log[-1] == "EN" and not emulator.enabled
    emulator.stall(False)
    drive.enable()
    assert emulator.enabled


# -- disabling on every exit path -------------------------------------------------------------
def test_disable_on_exception_in_with_block(emulator: FaulhaberEmulator,
                                            motor: FakeMotor) -> None:
    with pytest.raises(RuntimeError, match="boom"):
        with FaulhaberMCBL(emulator.path, timeout=TIMEOUT) as drive:
            drive.enable()
            drive.command(0.5, 0.0)
            raise RuntimeError("boom")
    assert emulator.log[-1] == "DI" and not emulator.enabled
    assert motor.events[-1] == "disable"
    assert not drive.is_open


def test_disable_is_attempted_when_the_controller_stalls(emulator: FaulhaberEmulator) -> None:
    with pytest.raises(FaulhaberTimeout, match="'LA"):  # the original error, not DI's
        with FaulhaberMCBL(emulator.path, timeout=TIMEOUT) as drive:
            drive.enable()
            emulator.stall()
            drive.command(0.5, 0.0)
    assert emulator.wait_for(lambda log: log[-1] == "DI", TIMEOUT + SLACK)


def test_close_disables(emulator: FaulhaberEmulator) -> None:
    drive = FaulhaberMCBL(emulator.path, timeout=TIMEOUT)
    drive.enable()
    drive.close()
    assert emulator.log[-1] == "DI" and not emulator.enabled
    with pytest.raises(FaulhaberPortError, match="closed"):
        drive.enable()
    assert emulator.log[-1] == "DI"


_SERVICE = textwrap.dedent("""
    import math, sys, time
    from rthm.rig.faulhaber import FaulhaberMCBL

    with FaulhaberMCBL(sys.argv[1], timeout=0.2) as drive:
        drive.install_signal_handlers()
        drive.enable()
        print("armed", flush=True)
        k = 0
        while True:
            drive.command(0.1 * math.sin(0.02 * k), 0.02 * k)
            k += 1
            time.sleep(0.005)
""")


def _readline(proc: subprocess.Popen[str], timeout: float) -> str:
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    return proc.stdout.readline() if ready else ""


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_disable_on_signal_in_a_subprocess(emulator: FaulhaberEmulator, motor: FakeMotor,
                                           signum: int) -> None:
    proc = subprocess.Popen([sys.executable, "-c", _SERVICE, emulator.path],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert _readline(proc, 20.0).strip() == "armed", proc.stderr
        assert emulator.wait_for(lambda log: log.count("M") >= 3, 5.0)  # streaming
        proc.send_signal(signum)
        proc.wait(timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if signum == signal.SIGTERM:
        assert proc.returncode == 128 + signal.SIGTERM
    else:
        assert proc.returncode != 0
    assert emulator.wait_for(lambda log: log[-1] == "DI", 2.0), emulator.log[-5:]
    last_move = max(i for i, c in enumerate(emulator.log) if c == "M")
    assert "DI" in emulator.log[last_move:]
    assert not emulator.enabled and motor.events[-1] == "disable"


def test_install_signal_handlers_restores_the_previous_ones(drive: FaulhaberMCBL) -> None:
    before = signal.getsignal(signal.SIGTERM)
    restore = drive.install_signal_handlers(exit=False)
    assert signal.getsignal(signal.SIGTERM) is not before
    restore()
    assert signal.getsignal(signal.SIGTERM) is before


def test_signal_without_exit_disables_and_sets_the_event(emulator: FaulhaberEmulator,
                                                         drive: FaulhaberMCBL) -> None:
    drive.install_signal_handlers([signal.SIGUSR1], exit=False)
    drive.enable()
    os.kill(os.getpid(), signal.SIGUSR1)
    assert drive.shutdown_requested.wait(2.0)
    assert emulator.log[-1] == "DI" and not emulator.enabled
    drive.close()
    assert signal.getsignal(signal.SIGUSR1) is signal.SIG_DFL


# -- validation before anything is written ----------------------------------------------------
@pytest.mark.parametrize("angle", [math.nan, math.inf, -math.inf, 2.0 * math.pi + 0.01, -7.0])
def test_bad_target_raises_before_writing(emulator: FaulhaberEmulator, drive: FaulhaberMCBL,
                                          angle: float) -> None:
    drive.enable()
    seen = len(emulator.log)
    with pytest.raises(ValueError):
        drive.command(angle, 0.0)
    with pytest.raises(ValueError):
        drive.load_absolute(angle)
    with pytest.raises(ValueError):
        drive.load_relative(angle if not math.isfinite(angle) else 3.0 * angle)
    drive.position()  # a round trip: anything written before it would be logged first
    assert emulator.log[seen:] == ["POS"]


def test_soft_limits_are_configurable(emulator: FaulhaberEmulator) -> None:
    with FaulhaberMCBL(emulator.path, timeout=TIMEOUT, angle_limits=(-0.5, 1.0)) as drive:
        drive.enable()
        drive.command(1.0, 0.0)
        with pytest.raises(ValueError, match="soft limits"):
            drive.command(1.01, 0.02)
        with pytest.raises(ValueError, match="soft limits"):
            drive.move_relative(0.1)  # 1.0 + 0.1 from the last started target
    with pytest.raises(ValueError):
        FaulhaberMCBL(emulator.path, angle_limits=(1.0, -1.0))


def test_no_en_without_enable(emulator: FaulhaberEmulator) -> None:
    with FaulhaberMCBL(emulator.path, timeout=TIMEOUT) as drive:
        for call in (lambda: drive.command(0.5, 0.0), drive.start_motion,
                     lambda: drive.load_absolute(0.1)):
            with pytest.raises(FaulhaberNotAvailable):
                call()
        drive.home()
        drive.position()
        drive.disable()
        for raw in ("EN", " e n ", "en"):
            with pytest.raises(ValueError, match="enable"):
                drive.send(raw)
    assert not any(c.lstrip("0123456789") == "EN" for c in emulator.log)
    assert not emulator.enabled


# -- the emulator on its own ------------------------------------------------------------------
def test_emulator_protocol(emulator: FaulhaberEmulator) -> None:
    with _raw(emulator) as port:
        port.write(b" 0 p o s \r")  # node prefix, spaces, lower case
        assert port.read_until(b"\n") == b"0\r\n"
        port.write(b"EN\r")  # ANSW0: commands are not acknowledged ...
        assert port.read_until(b"\n") == b""
        assert emulator.enabled
        port.write(b"LA\r")  # ... but errors are
        assert port.read_until(b"\n") == b"Invalid parameter\r\n"
        port.write(b"ANSW1\rM7\r")
        assert port.read_until(b"\n") == b"Invalid parameter\r\n"
        port.write(b"answ2\r")
        assert port.read_until(b"\n") == b"OK\r\n"
        port.write(b"FOO\r7POS\rDI\r")  # unknown; another node's command is ignored
        assert port.read_until(b"\n") == b"Unknown command\r\n"
        assert port.read_until(b"\n") == b"OK\r\n"
        port.write(b"M\r")
        assert port.read_until(b"\n") == b"Command not available\r\n"
        emulator.inject_overtemperature()
        assert port.read_until(b"\n") == "Overtemperature – drive disabled\r\n".encode()
        port.write(b"EN\r")
        assert port.read_until(b"\n") == b"Command not available\r\n"  # until it cools down
    assert emulator.counters == {"commands": 11, "errors": 5, "dropped": 0}


def test_first_order_motor_closed_form() -> None:
    p = MotorLag(dead_time=0.019, lag=0.013)
    m = FirstOrderMotor(p)
    m.command(1.0, 0.0)  # disabled: ignored
    assert m.position(1.0) == 0.0
    m.enable(1.0)
    m.command(1.0, 1.0)
    assert m.position(1.0 + p.dead_time) == 0.0  # nothing happens during the dead time
    t = 1.0 + p.dead_time + p.lag
    assert m.position(t) == pytest.approx(1.0 - math.exp(-1.0), rel=1e-12)
    assert m.position(t + 0.05) == pytest.approx(1.0 - math.exp(-1.0 - 0.05 / p.lag), rel=1e-12)
    held = m.position(t + 0.1)
    m.disable(t + 0.1)
    assert m.position(t + 1.0) == held


def test_standalone_emulator_runs_its_own_motor_on_its_clock() -> None:
    now = [0.0]
    rig = RigConfig()
    with FaulhaberEmulator(clock=lambda: now[0]) as emu, \
            FaulhaberMCBL(emu.path, timeout=TIMEOUT) as drive:
        drive.enable()
        drive.command(1.0, 0.0)
        assert drive.position() == 0.0
        now[0] = rig.motor_dead_time + rig.motor_lag
        assert drive.position() == pytest.approx(1.0 - math.exp(-1.0), abs=QUANTUM)


def test_emulator_driven_by_the_virtual_rig() -> None:
    rig = VirtualRig(RigConfig(), seed=1, duration=1.0)
    with FaulhaberEmulator(on_target=lambda a: rig.command(a, rig.state.t),
                           position=lambda: rig.state.theta_M,
                           on_enable=rig.enable, on_disable=rig.disable) as emu, \
            FaulhaberMCBL(emu.path, timeout=TIMEOUT) as drive:
        start = drive.position()
        assert start == pytest.approx(rig.state.theta_M, abs=0.5 * QUANTUM)
        drive.enable()
        assert rig.enabled
        drive.command(start + 0.2, rig.state.t)
        rig.advance(0.5)
        assert rig.state.target == pytest.approx(start + 0.2, abs=QUANTUM)
        assert drive.position() == pytest.approx(rig.state.theta_M, abs=0.5 * QUANTUM)
        assert rig.state.theta_M == pytest.approx(start + 0.2, abs=0.01)
    assert not rig.enabled


# -- CLI --------------------------------------------------------------------------------------
def test_add_parser_shares_the_emulate_command() -> None:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command", required=True)
    other = sub.add_parser("emulate").add_subparsers(dest="device", required=True)
    other.add_parser("sensors")
    add_parser(sub)
    args = parser.parse_args(["emulate", "faulhaber", "--node", "2"])
    assert args.node == 2 and callable(args.func)
    assert parser.parse_args(["emulate", "sensors"]).device == "sensors"


_CLI = textwrap.dedent("""
    import argparse, sys
    from rthm.rig.faulhaber_emulator import add_parser

    parser = argparse.ArgumentParser(prog="rthm")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(sys.argv[1:])
    sys.exit(args.func(args))
""")


def test_emulate_faulhaber_command(tmp_path: Path) -> None:
    link = tmp_path / "faulhaber"
    proc = subprocess.Popen([sys.executable, "-c", _CLI, "emulate", "faulhaber", "--link",
                             str(link)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        path = _readline(proc, 20.0).strip()
        assert path.startswith("/dev/"), proc.stderr
        assert os.path.realpath(link) == path
        with FaulhaberMCBL(str(link), timeout=TIMEOUT) as drive:
            drive.enable()
            drive.command(0.3, 0.0)
            assert math.isfinite(drive.position())
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0
    assert "counters: commands=8 errors=0 dropped=0" in out
    assert "characters: received=" in out  # spent at the default 9600 baud
    assert not link.exists()


def test_errors_are_faulhaber_errors() -> None:
    for kind in (FaulhaberTimeout, FaulhaberPortError, FaulhaberUnknownCommand,
                 FaulhaberInvalidParameter, FaulhaberNotAvailable, FaulhaberOvertemperature):
        assert issubclass(kind, FaulhaberError)
