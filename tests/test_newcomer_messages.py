"""Messages a newcomer understands (issue 13 item 5): a suggestion for a mistyped case, the
file and line of a bad key in a case file, the key named with the prefix that was typed, and
a port that another launch holds named as such: one line each, exit code 2."""

from __future__ import annotations

import socket
import tomllib
from pathlib import Path

import pytest

from rthm.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    return err.strip()


def test_a_mistyped_case_gets_a_suggestion(capsys: pytest.CaptureFixture[str]) -> None:
    err = _error(capsys, ["run", "hybrid_cas1"])
    assert "unknown case 'hybrid_cas1' (did you mean 'hybrid_case1'?" in err
    assert "did you mean" not in _error(capsys, ["run", "zzzz"])


def test_a_bad_key_in_a_case_file_is_named_with_its_file_and_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    case = tmp_path / "mine.toml"
    case.write_text('# my case\n[run]\nmode = "hybrid"\nduration = 20\n\n[predictor]\n'
                    "horizon = 0.046\nhorizn = 0.04  # a typo\n")
    err = _error(capsys, ["run", str(case)])
    assert err == (f"rthm: error: {case}:8: unknown key predictor.horizn (did you mean "
                   "'predictor.horizon'?)")
    case.write_text("[run]\nduration = 20\n\n[actuation]\nstaleness = 0.2\n")
    assert f"{case}:4: unknown section [actuation]" in _error(capsys, ["run", str(case)])
    case.write_text("[run]\nduration = -3\n")
    assert f"{case}:2: run.duration must be > 0 s" in _error(capsys, ["run", str(case)])
    # the same mistake on the command line is the command line's, not the file's
    err = _error(capsys, ["run", str(case), "--set", "run.duration=-5"])
    assert err == "rthm: error: run.duration must be > 0 s (got -5.0)"
    case.write_text("[run]\nduration = 20\n")
    err = _error(capsys, ["run", str(case), "--set", "lop.period=0.02"])
    assert err.startswith("rthm: error: unknown section [lop]")


def test_keys_are_named_with_the_prefix_that_was_typed(
        capsys: pytest.CaptureFixture[str]) -> None:
    err = _error(capsys, ["run", "hybrid_case1", "--set", "predictor.horizn=0.04"])
    assert "unknown key predictor.horizn (did you mean 'predictor.horizon'?)" in err
    deploy = str(ROOT / "deploy" / "local.toml")
    err = _error(capsys, ["launch", deploy, "--case", "hybrid_case1", "--service-set",
                          "actuation.stalenes=0.2"])
    assert "unknown key actuation.stalenes (did you mean 'actuation.staleness'?)" in err


def test_a_port_another_launch_holds_is_named_as_such(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """No Rust backtrace, no folder left: one line saying who holds the port."""
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        dep = tmp_path / "local.toml"
        dep.write_text((ROOT / "deploy" / "local.toml").read_text()
                       .replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}"))
        out = tmp_path / "out"
        err = _error(capsys, ["launch", str(dep), "--case", "hybrid_case1", "--duration", "2",
                              "--out", str(out)])
    assert (f"another rthm launch or Zenoh router already listens on tcp/127.0.0.1:{port}"
            in err)
    assert ".rs:" not in err
    assert not out.exists()


def test_the_license_is_an_spdx_expression() -> None:
    """A license table is deprecated by setuptools (a warning on every install)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == "MIT"
