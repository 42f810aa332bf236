"""The ``rthm`` command line: outputs, reproducibility, bad input, docs in sync."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import io as sio

from rthm.cases import resolve
from rthm.cli import configuration_reference, main, progress_bar
from rthm.config import from_dict

ROOT = Path(__file__).resolve().parents[1]


def _strict_json(text: str) -> object:
    def reject(name: str) -> None:
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=reject)


def test_run_writes_every_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "case1"
    assert main(["run", "hybrid_case1", "--out", str(out), "--set", "run.duration=20"]) == 0
    printed = capsys.readouterr().out
    assert f"report: {out / 'report.html'}" in printed
    assert "x_P NRMSE vs baseline" in printed
    for name in ("config.toml", "timeseries.csv", "baseline.csv", "signals.json",
                 "timeseries.mat", "kpis.json", "timeseries.png", "force_error.png", "psd.png",
                 "report.html"):
        assert (out / name).stat().st_size > 0, name
    # readable without rthm: numpy, MATLAB (scipy.io), strict JSON
    table = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    units = _strict_json((out / "signals.json").read_text())
    assert isinstance(units, dict)
    assert set(table.dtype.names or ()) == set(units["timeseries"])
    assert units["timeseries"]["x_P"]["unit"] == "m"
    assert table["t"][1] == pytest.approx(0.02)
    mat = sio.loadmat(out / "timeseries.mat")
    np.testing.assert_array_equal(mat["x_P"].ravel(), table["x_P"])
    kpis = _strict_json((out / "kpis.json").read_text())
    assert isinstance(kpis, dict) and kpis["all_finite"] is True
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 3 and 'src="http' not in html


def test_rerunning_the_resolved_config_is_bit_exact(tmp_path: Path) -> None:
    first, second = tmp_path / "a", tmp_path / "b"
    args = ["--set", "run.duration=15", "--set", "network.jitter=0.003", "--no-report"]
    assert main(["run", "hybrid_sea_state", "--out", str(first), *args]) == 0
    assert main(["run", str(first / "config.toml"), "--out", str(second), "--no-report"]) == 0
    assert (first / "timeseries.csv").read_bytes() == (second / "timeseries.csv").read_bytes()
    assert (first / "config.toml").read_text().splitlines()[1:] == (
        second / "config.toml"
    ).read_text().splitlines()[1:]


def test_seed_changes_the_noise(tmp_path: Path) -> None:
    a = tmp_path / "a"
    b = tmp_path / "b"
    main(["run", "fixed_sine", "--out", str(a), "--no-report", "--set", "run.duration=5"])
    main(["run", "fixed_sine", "--out", str(b), "--no-report", "--set", "run.duration=5",
          "--set", "run.seed=2"])
    assert (a / "timeseries.csv").read_bytes() != (b / "timeseries.csv").read_bytes()


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["run", "no_such_case"], "unknown case 'no_such_case'"),
        (["run", "missing.toml"], "no such case or file: missing.toml"),
        (["run", "hybrid_case1", "--set", "rig.mP=2"],
         "unknown key rig.mP (did you mean 'rig.m_P'?)"),
        (["run", "hybrid_case1", "--set", "rgi.m_P=2"], "unknown section [rgi]"),
        (["run", "hybrid_case1", "--set", "rig.m_P=-1"], "rig.m_P must be > 0 kg (got -1.0)"),
        (["run", "hybrid_case1", "--set", "rig.m_P=heavy"], "rig.m_P must be a number"),
        (["run", "hybrid_case1", "--set", "predictor.horizon=-0.01"], "predictor.horizon must be"),
        (["run", "hybrid_case1", "--set", "predictor.degree=6"], "predictor.degree must be <"),
        (["run", "hybrid_case1", "--set", "predictor.samples=2.5"], "predictor.samples must be an"),
        (["run", "hybrid_case1", "--set", "run.mode=fast"], "run.mode must be one of"),
        (["run", "hybrid_case1", "--set", "loop.period=0.0125"], "loop.period must be a whole"),
        (["run", "hybrid_case1", "--set", "controller.force_max=40"], "controller.force_max"),
        (["run", "hybrid_case1", "--set", "rig.mass_fixed=1"], "rig.mass_fixed must be true or"),
        (["run", "hybrid_case1", "--set", "horizon"], "--set needs section.key=value"),
        (["sweep", "fixed_sine", "--grid", "predictor.horizon=0.01,-1"], "predictor.horizon"),
        (["config", "show", "hybrid_case1", "--set", "rig.k_s=0"], "rig.k_s must be > 0"),
        (["run", "hybrid_case1", "--set", "run.duration=0.3"], "run.duration must be >= 16"),
        (["run", "hybrid_case1", "--set", "loop.period=0.1"], "loop.period must be < 0.05 s"),
        (["run", "decay_following", "--set", "rig.x0=0"], "rig.x0 must be non-zero"),
        (["run", "free_decay", "--set", "rig.x0=0"], "rig.x0 must be non-zero"),
        (["run", "hybrid_case1", "--set", "controller.kp=-1"], "controller.kp must be >= 0"),
        (["run", "hybrid_case1", "--set", "rig.force_cal_a=0"], "rig.force_cal_a must be non-"),
        (["run", "hybrid_case1", "--set", "rig.k_wire=1e7"], "use a smaller rig.dt"),
        (["run", "hybrid_case1", "--set", "rig.J_w=1e-9"], "rig.J_w"),
        (["run", "hybrid_case1", "--set", "rig.mass_fixed=true"], "rig.mass_fixed = true needs"),
        (["run", "fixed_sine", "--set", "load.offset=0"], "below controller.force_min"),
        (["run", "hybrid_case1", "--set", "substructure.g=0"], "initial wire tension"),
        (["sweep", "fixed_sine", "--grid", "horizon=1"], "--grid needs section.key=v1,v2"),
        (["sweep", "fixed_sine", "--grid", "predictor.horizon=0,0.01",
          "--grid", "predictor.horizon=0.02"], "--grid predictor.horizon is given twice"),
        (["config", "docs", "--write", "nodir/x.md"], "No such file or directory: nodir/x.md"),
        (["messages", "docs", "--write", "nodir/x.md"], "No such file or directory: nodir/x.md"),
    ],
)
def test_bad_input_fails_before_running_with_one_line(
    args: list[str], expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rthm: error: ")
    assert expected in err
    assert not (tmp_path / "runs").exists()  # nothing written, nothing run


def test_a_malformed_toml_file_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    case = tmp_path / "bad.toml"
    case.write_text("[rig]\nm_P = = 1\n")
    assert main(["run", str(case)]) == 2
    err = capsys.readouterr().err
    assert "not valid TOML" in err and err.count("\n") == 1


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["run", "hybrid_case1", "--out", "afile"], "--out afile is a file, not a directory"),
        (["run", "hybrid_case1", "--out", "afile/sub/out"], "lies under afile, which is a file"),
        (["sweep", "fixed_sine", "--grid", "predictor.horizon=0", "--out", "afile"],
         "--out afile is a file"),
        (["analyze", "hybrid_case1", "--out", "afile"], "File exists: afile"),
        (["run", "adir"], "adir is a directory, not a case file"),
        (["run", "latin1.toml"], "latin1.toml: not UTF-8 text"),
    ],
)
def test_bad_paths_fail_before_running_with_one_line(
    args: list[str], expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("not a directory\n")
    (tmp_path / "adir").mkdir()
    (tmp_path / "latin1.toml").write_bytes('[load]\nkind = "step"  # Größe\n'.encode("latin-1"))
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rthm: error: ")
    assert expected in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing run, nothing written


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (["--metric", "force_mes"], "no KPI 'force_mes' in run.mode = force_tracking (did you "
                                    "mean 'force_mse'?)"),
        (["--also", "decay.zeta"], "no KPI 'decay.zeta'"),
        (["--also", "rths"], "'rths' is a table of KPIs; name one of rths.J1"),
    ],
)
def test_an_unknown_sweep_metric_fails_before_the_grid_runs(
    flags: list[str], expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from rthm.tools import sweep

    runs: list[object] = []
    job = sweep._job

    def counted(args: Any) -> dict[str, Any]:
        runs.append(args)
        return job(args)

    monkeypatch.setattr(sweep, "_job", counted)
    out = tmp_path / "sweep"
    args = ["sweep", "fixed_sine", "--grid", "predictor.horizon=0,0.02,0.04", "--set",
            "run.duration=1", "--out", str(out), "--jobs", "1", *flags]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and expected in err
    assert not out.exists()
    assert len(runs) == 1  # the first point names the KPIs; the rest of the grid never ran


def test_a_sweep_kpi_names_a_list_element_by_its_index() -> None:
    """validity.modes.1.freq: the second mode's frequency; a list itself, or past its end,
    is refused with a hint."""
    from rthm.config import ConfigError
    from rthm.tools.sweep import check_metrics, lookup

    kpis = {"validity": {"modes": [{"freq": 0.1, "amplitude_ratio": [1.0, 0.9]},
                                   {"freq": 0.53, "amplitude_ratio": [0.6, 0.7]}]}}
    assert lookup(kpis, "validity.modes.1.freq") == 0.53
    assert lookup(kpis, "validity.modes.1.amplitude_ratio.0") == 0.6
    assert lookup(kpis, "validity.modes.2.freq") is None
    check_metrics(kpis, ["validity.modes.1.freq", "validity.modes.0.amplitude_ratio.1"],
                  mode="hybrid")
    for bad in ("validity.modes.1.amplitude_ratio", "validity.modes.3.freq",
                "validity.modes.x.freq"):
        with pytest.raises(ConfigError, match="by its index"):
            check_metrics(kpis, [bad], mode="hybrid")


def test_config_show_is_the_resolved_configuration(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "show", "hybrid_case2", "--set", "predictor.horizon=0.04"]) == 0
    shown = tomllib.loads(capsys.readouterr().out)
    _, expected = resolve("hybrid_case2", ["predictor.horizon=0.04"])
    assert from_dict(shown) == expected
    assert shown["substructure"]["f0_N"] == 0.2


def test_configuration_docs_are_in_sync() -> None:
    documented = (ROOT / "docs" / "configuration.md").read_text()
    assert documented == configuration_reference() + "\n", "run `make docs` to regenerate"


def test_sweep_writes_table_and_heat_map(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sweep"
    code = main(["sweep", "fixed_sine", "--grid", "predictor.horizon=0,0.04",
                 "--grid", "load.frequency=0.5,2", "--set", "run.duration=10", "--out", str(out)])
    assert code == 0
    rows = np.genfromtxt(out / "sweep.csv", delimiter=",", names=True)
    assert rows.size == 4
    # prediction lowers the MSE at both frequencies (the ordering of Table 12.1)
    for f in (0.5, 2.0):
        at_f = rows[rows["loadfrequency"] == f]
        assert at_f[at_f["predictorhorizon"] == 0.04]["force_mse"] < at_f[
            at_f["predictorhorizon"] == 0.0
        ]["force_mse"]
    assert (out / "heatmap.png").stat().st_size > 0
    assert "force_mse" in (out / "sweep.md").read_text()


def test_analyze_prints_the_closed_forms(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["analyze", "hybrid_case1"]) == 0
    assert "coupled_frequencies" in capsys.readouterr().out
    assert main(["analyze", "hybrid_case1", "--json"]) == 0
    summary = _strict_json(capsys.readouterr().out)
    assert isinstance(summary, dict)
    assert summary["coupled_frequencies"][0] == pytest.approx(0.0995, abs=1e-3)


def test_in_ci_progress_is_plain_lines_not_a_bar(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A CI log (or a pipe) gets a line every few seconds, no bar's carriage returns; none
    at the end (the summary follows) and none when disabled."""
    monkeypatch.setenv("CI", "true")
    with progress_bar("run x", every=0.0) as update:
        update(0.25)
        update(0.5)
        update(1.0)
    captured = capsys.readouterr()
    assert captured.out == "" and "\r" not in captured.err
    assert [line.split(" (")[0] for line in captured.err.splitlines()] == ["run x: 25 %",
                                                                          "run x: 50 %"]
    with progress_bar("run", every=3600.0) as update:
        update(0.5)
    with progress_bar("run", enabled=False, every=0.0) as update:
        update(0.5)
    assert capsys.readouterr().err == ""


def test_the_example_case_file_runs(tmp_path: Path) -> None:
    example = ROOT / "docs" / "examples" / "sea_state.toml"
    out = tmp_path / "sea"
    assert main(["run", str(example), "--out", str(out), "--no-report",
                 "--set", "run.duration=10"]) == 0
    shown = tomllib.loads((out / "config.toml").read_text())
    assert shown["load"]["kind"] == "jonswap" and shown["run"]["seed"] == 7
