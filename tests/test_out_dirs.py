"""Output folders never mix runs (issue 13 item 4): a folder that holds a run is refused
unless --replace (which clears it first), the default name goes fresh, a rerun of a run's
config.toml goes to a folder of its own, and a failed start leaves no folder behind."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from rthm.cli import main

ROOT = Path(__file__).resolve().parents[1]
SHORT = ["--set", "run.duration=2", "--no-report"]


def _names(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir()}


def test_a_folder_that_holds_a_run_is_refused_and_left_as_it_was(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert main(["run", "hybrid_case1", "--out", str(out), *SHORT]) == 0
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    capsys.readouterr()
    assert main(["run", "fixed_sine", "--out", str(out), *SHORT]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds another run" in err and "--replace" in err
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before


def test_replace_clears_the_old_run_first(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    """Everything rthm wrote of the old run goes, also what the new one would not overwrite
    (a report: the new run writes none). A file rthm did not write stops it: nothing is
    touched until it is moved out."""
    out = tmp_path / "out"
    assert main(["run", "hybrid_case1", "--out", str(out), "--set", "run.duration=2"]) == 0
    assert (out / "report.html").exists()
    (out / "notes.txt").write_text("the operator's note, inside the run folder\n")
    before = _names(out)
    capsys.readouterr()
    assert main(["run", "fixed_sine", "--out", str(out), "--replace", *SHORT]) == 2
    assert "files rthm did not write (notes.txt)" in capsys.readouterr().err
    assert _names(out) == before
    (out / "notes.txt").unlink()
    assert main(["run", "fixed_sine", "--out", str(out), "--replace", *SHORT]) == 0
    assert not (out / "report.html").exists()
    assert "x_N" not in (out / "timeseries.csv").read_text().splitlines()[0]
    assert not any(p.name.startswith(".rthm-replaced") for p in out.iterdir())


def test_a_replacing_run_that_fails_puts_the_old_run_back(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """An interrupt (Ctrl-C) during the new run: the old run is back, byte for byte."""
    from rthm.runtime import mil

    out = tmp_path / "out"
    assert main(["run", "hybrid_case1", "--out", str(out), *SHORT]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}

    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(mil, "run", interrupted)
    assert main(["run", "fixed_sine", "--out", str(out), "--replace", *SHORT]) != 0
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    assert {p.name for p in out.iterdir()} == set(before)


@pytest.mark.parametrize("where", ["cwd", "git"])
def test_replace_never_empties_the_current_folder_or_a_repository(
        where: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert main(["run", "fixed_sine", "--out", str(out), *SHORT]) == 0
    if where == "git":
        (out / ".git").mkdir()
        (out / ".git" / "HEAD").write_text("ref: refs/heads/main\n")
    else:
        monkeypatch.chdir(out)
    before = _names(out)
    capsys.readouterr()
    target = str(out) if where == "git" else "."
    assert main(["run", "fixed_sine", "--out", target, "--replace", *SHORT]) == 2
    err = capsys.readouterr().err
    assert "not replaced" in err and ("current folder" in err or "git repository" in err)
    assert _names(out) == before


def test_a_folder_that_merely_has_a_logs_folder_is_no_run(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Another project's folder (its own config.toml, a logs/ with files): not a run, so
    --replace refuses it and nothing goes."""
    out = tmp_path / "site"
    (out / "logs").mkdir(parents=True)
    (out / "logs" / "build.log").write_text("built\n")
    (out / "config.toml").write_text('baseURL = "https://example.org/"\n')
    assert main(["run", "fixed_sine", "--out", str(out), "--replace", *SHORT]) == 2
    assert "not an rthm run" in capsys.readouterr().err
    assert _names(out) == {"logs", "config.toml"}


def test_two_runs_that_start_together_take_two_folders(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from rthm.results.output import claim_out_dir

    monkeypatch.chdir(tmp_path)
    first = claim_out_dir(None, Path("runs") / "case")
    second = claim_out_dir(None, Path("runs") / "case")  # before the first has written
    assert (first.path.name, second.path.name) == ("case", "case-2")
    first.abandon()
    second.abandon()
    assert not (tmp_path / "runs" / "case").exists()


def test_a_folder_of_other_files_is_never_touched(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "thesis"
    out.mkdir()
    (out / "chapter1.tex").write_text("\\chapter{Introduction}\n")
    for extra in ([], ["--replace"]):
        assert main(["run", "fixed_sine", "--out", str(out), *SHORT, *extra]) == 2
        assert "not an rthm run" in capsys.readouterr().err
    assert _names(out) == {"chapter1.tex"}


def test_the_default_folder_goes_fresh_and_a_rerun_gets_its_own(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    for _ in range(2):
        assert main(["run", "fixed_sine", *SHORT]) == 0
    runs = tmp_path / "runs"
    assert _names(runs) == {"fixed_sine", "fixed_sine-2"}
    assert main(["run", str(runs / "fixed_sine" / "config.toml"), *SHORT]) == 0
    assert (runs / "fixed_sine-rerun" / "kpis.json").is_file()
    assert not (runs / "config").exists()
    # the original is as it was: its config.toml read, never rewritten
    assert _names(runs / "fixed_sine") == _names(runs / "fixed_sine-rerun")


def test_a_failed_start_leaves_no_folder(tmp_path: Path) -> None:
    out = tmp_path / "never"
    assert main(["run", "fixed_sine", "--out", str(out), "--set", "run.duration=-1"]) == 2
    assert main(["run", "no_such_case", "--out", str(out)]) == 2
    assert not out.exists()


def test_a_launch_into_a_finished_runs_folder_is_refused_before_anything_starts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """No service is spawned (the check comes before): the launcher's own refusal, one line,
    and the old run untouched; a folder it created for the refusal is removed again."""
    out = tmp_path / "out"
    assert main(["run", "hybrid_case1", "--out", str(out), *SHORT]) == 0
    before = _names(out)
    capsys.readouterr()
    code = main(["launch", str(ROOT / "deploy" / "local.toml"), "--case", "hybrid_case1",
                 "--duration", "5", "--out", str(out)])
    assert code == 2
    err = capsys.readouterr().err
    assert "holds another run" in err and "--replace" in err
    assert _names(out) == before  # not even the lock is left
    assert not (out / "services").exists() and not (out / "logs").exists()
    assert os.listdir(tmp_path) == ["out"]


def test_a_folder_with_only_empty_folders_is_taken_and_they_are_kept(tmp_path: Path) -> None:
    """A folder made ready for a run, its log/ a mount point of a disk of its own: empty
    folders are no run, and nothing of them is removed."""
    out = tmp_path / "out"
    (out / "log").mkdir(parents=True)
    assert main(["run", "fixed_sine", "--out", str(out), *SHORT]) == 0
    assert (out / "log").is_dir() and (out / "kpis.json").is_file()


@pytest.mark.zenoh
def test_a_replacing_launch_that_never_begins_puts_the_old_run_back(tmp_path: Path) -> None:
    """--replace, then the services do not come up in time: the old run is back as it was,
    and the launch's service logs (why) are beside it, not in it."""
    import socket
    import subprocess
    import sys

    out = tmp_path / "out"
    assert main(["run", "hybrid_case1", "--out", str(out), *SHORT]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dep = tmp_path / "local.toml"
    dep.write_text((ROOT / "deploy" / "local.toml").read_text()
                   .replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}"))
    done = subprocess.run([sys.executable, "-m", "rthm.cli", "launch", str(dep), "--case",
                           "hybrid_case1", "--duration", "5", "--startup", "0.1", "--out",
                           str(out), "--replace"], capture_output=True, text=True, timeout=120)
    assert done.returncode != 0
    assert "the test never began" in done.stderr, done.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    beside = tmp_path / "out-failed-start"
    assert (beside / "logs").is_dir() and any((beside / "logs").glob("*.log"))
