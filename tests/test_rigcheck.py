"""``rthm rig check`` against both emulators on ptys, fed by one virtual rig.

The check opens the pty paths exactly as it opens the rig's serial ports. Sensor reads last
0.3 s (``--duration``); the motor move waits on the position read back, not on the clock.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

from rthm.config import Config, ConfigError
from rthm.tools import rigcheck
from rthm.tools.rigcheck import EmulatedRig, HardwareConfig, hardware_from_dict

QUANTUM = 2.0 * math.pi / (3000 * 43.0)


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="rthm")
    sub = parser.add_subparsers(dest="command", required=True)
    rigcheck.add_parser(sub)
    args = parser.parse_args(argv)
    return int(args.func(args))


@pytest.fixture
def rig() -> Iterator[EmulatedRig]:
    with EmulatedRig(Config(), HardwareConfig(), seed=3) as emulated:
        yield emulated


def _config(tmp_path: Path, rig: EmulatedRig | None = None, **hardware: object) -> Path:
    table = {"motor_port": rig.hardware.motor_port if rig else "",
             "sensor_port": rig.hardware.sensor_port if rig else "", **hardware}
    lines = ["[hardware]"]
    for key, value in table.items():
        lines.append(f"{key} = {json.dumps(value)}")
    path = tmp_path / "rig.toml"
    path.write_text("\n".join(lines) + "\n[rig]\nus_noise = 0.002\n")
    return path


def test_without_a_terminal_and_without_yes_nothing_is_enabled(
    rig: EmulatedRig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO("yes\n"))  # piped: not a confirmation
    assert _main(["rig", "check", str(_config(tmp_path, rig)), "--duration", "0.3"]) == 1
    out, err = capsys.readouterr()
    assert "frames/s" in out and "encoder" in out and "frame loss" in out
    assert "--yes" in err and "not a terminal" in err
    log = rig.motion.log
    assert "EN" not in log and not any(c.startswith(("LA", "LR", "M")) for c in log)
    assert log[-1] == "DI"  # closing the driver
    assert not rig.rig.enabled


@pytest.mark.parametrize("answer", ["", "n", "no", "maybe"])
def test_declined_at_the_prompt_nothing_is_enabled(
    answer: str, rig: EmulatedRig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    prompts: list[str] = []
    monkeypatch.setattr("sys.stdin", Terminal())
    monkeypatch.setattr("builtins.input", lambda p: prompts.append(p) or answer)
    assert _main(["rig", "check", str(_config(tmp_path, rig)), "--duration", "0.3"]) == 1
    assert len(prompts) == 1 and "+0.05 rad" in prompts[0]
    assert "not confirmed" in capsys.readouterr().err
    assert "EN" not in rig.motion.log


def test_no_move_reads_sensors_only(rig: EmulatedRig, tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    report = tmp_path / "report.json"
    # 1 s: the check reads the newest frame at its own rate, and the MAD of the 15 or so reads
    # of 0.3 s scatters by about 30 % (3.3 mm for the 2 mm noise once, on a loaded machine)
    argv = ["rig", "check", str(_config(tmp_path, rig)), "--duration", "1.0", "--no-move",
            "--json", str(report)]
    assert _main(argv) == 0
    assert "EN" not in rig.motion.log
    sensors = json.loads(report.read_text())["sensors"]
    assert 200.0 < sensors["frame_rate"] < 1500.0  # the emulator's 1 kHz, on a busy machine
    assert sensors["loss"]["frames_missed"] == 0 and sensors["loss"]["crc_errors"] == 0
    assert sensors["encoder_count_std"] == 0.0  # the rig is at rest, the drive disabled
    # HC-SR04 noise 2 mm (robust: outliers off nearby objects excluded); 2 N pretension
    assert sensors["position_std_robust"] == pytest.approx(0.002, rel=0.5)
    assert sensors["force_mean"] == pytest.approx(2.0, abs=0.1)
    assert sensors["motor_position"] == pytest.approx(rig.rig.state.theta_M, abs=QUANTUM)


@pytest.mark.parametrize("confirm", ["--yes", "prompt"])
def test_confirmed_check_moves_verifies_and_disables(
    confirm: str, rig: EmulatedRig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    start = rig.rig.state.theta_M
    report = tmp_path / "report.json"
    argv = ["rig", "check", str(_config(tmp_path, rig)), "--duration", "0.3", "--json",
            str(report)]
    if confirm == "--yes":
        argv.append("--yes")
    else:
        monkeypatch.setattr("sys.stdin", Terminal())
        monkeypatch.setattr("builtins.input", lambda p: "yes")
    assert _main(argv) == 0
    assert "rig check: OK" in capsys.readouterr().out
    log = rig.motion.log
    en = log.index("EN")
    moves = [c for c in log[en:] if c.startswith("LA")]
    n0 = round(start / QUANTUM)
    assert moves == [f"LA{n0 + round(0.05 / QUANTUM)}", f"LA{n0}"]  # out by 0.05 rad and back
    assert log[-1] == "DI" and log.index("DI", en) > log.index(moves[-1])
    assert not rig.motion.enabled and not rig.rig.enabled
    motion = json.loads(report.read_text())["motion"]
    assert motion["ok"] is True
    assert motion["reached"] == pytest.approx(start + 0.05, abs=0.002)
    assert motion["back"] == pytest.approx(start, abs=0.002)


def test_interrupted_move_still_disables(rig: EmulatedRig, tmp_path: Path,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    def interrupt(*args: object) -> tuple[float, float]:
        raise KeyboardInterrupt

    monkeypatch.setattr(rigcheck, "_settle", interrupt)
    with pytest.raises(KeyboardInterrupt):
        _main(["rig", "check", str(_config(tmp_path, rig)), "--duration", "0.3", "--yes"])
    log = rig.motion.log
    assert "EN" in log and log[-1] == "DI" and log.index("DI", log.index("EN")) > 0
    assert not rig.motion.enabled and not rig.rig.enabled


def test_unplugged_motor_port_is_one_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    path = _config(tmp_path, motor_port="/dev/rthm-no-such-port", sensor_port="/dev/null")
    assert _main(["rig", "check", str(path), "--yes"]) == 1
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rthm: error: ")
    assert "/dev/rthm-no-such-port" in lines[0] and "MCBL 3006 S" in lines[0]
    assert out == ""


def test_unplugged_sensor_port_is_one_clear_error_and_the_drive_is_disabled(
    rig: EmulatedRig, tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    path = _config(tmp_path, rig, sensor_port="/dev/rthm-no-such-sensor")
    assert _main(["rig", "check", str(path), "--yes"]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "/dev/rthm-no-such-sensor" in lines[0]
    assert "EN" not in rig.motion.log and rig.motion.log[-1] == "DI"


def test_emulate_needs_no_hardware(capsys: pytest.CaptureFixture[str]) -> None:
    assert _main(["rig", "check", "--emulate", "--yes", "--duration", "0.3"]) == 0
    out = capsys.readouterr().out
    assert "rig check: OK" in out and "drive disabled" in out


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"move": 0.5}, "hardware.move must be non-zero and within hardware.move_limit"),
        ({"move": 0.0}, "hardware.move must be non-zero"),
        ({"tolerance": 0.1}, "hardware.tolerance must be <"),
        ({"gear_ratio": -43.0}, "hardware.gear_ratio must be > 0"),
        ({"increments_per_rev": 3000.5}, "hardware.increments_per_rev must be an integer"),
        ({"motor_port": 3}, "hardware.motor_port must be a string"),
        ({"baud": 9600}, "unknown key hardware.baud"),
    ],
)
def test_bad_hardware_table(table: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        hardware_from_dict(table)


def test_missing_port_or_table(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"hardware\.motor_port is not set"):
        _main(["rig", "check", str(_config(tmp_path)), "--yes"])
    bare = tmp_path / "bare.toml"
    bare.write_text("[rig]\nm_P = 1.84\n")
    with pytest.raises(ConfigError, match=r"no \[hardware\] table"):
        _main(["rig", "check", str(bare)])
    with pytest.raises(ConfigError, match="needs a CONFIG"):
        _main(["rig", "check"])


def test_add_parser_shares_the_rig_command() -> None:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command", required=True)
    other = sub.add_parser("rig").add_subparsers(dest="rig_command", required=True)
    other.add_parser("status")
    rigcheck.add_parser(sub)
    assert parser.parse_args(["rig", "check", "x.toml"]).config == "x.toml"
    assert parser.parse_args(["rig", "status"]).rig_command == "status"
