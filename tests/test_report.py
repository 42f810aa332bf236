"""HTML report of a run: self-contained, every figure embedded, only signals that exist."""

import base64
import re
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest

from rthm.results.report import write_report
from rthm.runtime.result import RunResult

FS = 50.0
UNITS = {
    "t": "s",
    "force_ref": "N",
    "force_meas": "N",
    "force_true": "N",
    "x_P": "m",
    "x_N": "m",
    "F_N": "N",
    "force": "N",
    "horizon": "s",
}
CONFIG = {
    "case": "hybrid_case_I",
    "seed": 7,
    "rig": {"m_P": 1.84, "k_P": 20.098, "motor_dead_time": 0.019, "name": "virtual"},
    "loop": {"period": 0.02},
    "predictor": {"degree": 3, "samples": 6, "horizon": 0.046, "enabled": True},
    "controller": {"kp": 0.01, "ki": 0.2},
    "substructure": {"m_N": 0.5, "f0_N": 0.1, "zeta_N": 0.002, "scaling": {"ratio": 1.0}},
}
PNG = b"\x89PNG\r\n\x1a\n"


def hybrid_result(samples: int = 25_000) -> RunResult:
    """Hybrid-like run: the two coupled modes (0.099 and 0.529 Hz) decaying, plus noise."""
    rng = np.random.default_rng(42)
    t = np.arange(samples) / FS
    decay = np.exp(-0.003 * t)
    x_N = 0.06 * decay * np.sin(2 * np.pi * 0.099 * t)
    x_P = 0.02 * decay * np.sin(2 * np.pi * 0.099 * t) + 0.004 * decay * np.sin(
        2 * np.pi * 0.529 * t
    )
    force_ref = 0.197 * (x_N - x_P) + 3.0
    force_true = 0.197 * (np.roll(x_N, 2) - np.roll(x_P, 2)) + 3.0
    force_meas = force_true + 0.02 * rng.standard_normal(samples)
    signals = {
        "t": t,
        "force_ref": force_ref,
        "force_meas": force_meas,
        "force_true": force_true,
        "x_P": x_P + 1e-4 * rng.standard_normal(samples),
        "x_N": x_N,
        "horizon": np.full(samples, 0.046),
    }
    baseline = {"t": t, "x_P": x_P * 1.05, "x_N": x_N, "F_N": force_ref}
    kpis = {
        "force_mse": 0.0031,
        "nrmse": 0.012,
        "rths": {"J1": 0.021, "J2": 0.15, "J3": {"delay": 0.046}},
        "psd_peaks": [{"freq": 0.099, "power": 1.2e-3}, {"freq": 0.529, "power": 4e-6}],
        "peak_ratio": [0.98, 0.61],
        "long": list(range(40)),
        "verdict": "peak at 0.52 Hz too small <check>",
        "stable": True,
    }
    return RunResult(
        case="hybrid_case_I",
        mode="hybrid",
        config=CONFIG,
        signals=signals,
        units=UNITS,
        baseline=baseline,
        kpis=kpis,
    )


def fixed_mass_result() -> RunResult:
    rng = np.random.default_rng(3)
    t = np.arange(3000) / FS
    force_ref = 2.0 + 1.5 * np.sin(2 * np.pi * 1.0 * t)
    force_true = 2.0 + 1.45 * np.sin(2 * np.pi * 1.0 * (t - 0.01))
    signals = {
        "t": t,
        "force_ref": force_ref,
        "force_true": force_true,
        "force_meas": force_true + 0.05 * rng.standard_normal(t.size),
    }
    return RunResult(
        case="fixed_mass_sine_1Hz",
        mode="fixed_mass",
        config={"loop": {"period": 0.02}},
        signals=signals,
        units=UNITS,
        kpis={"force_mse": 0.0042},
    )


def free_decay_result() -> RunResult:
    t = np.arange(2000) / FS
    x_P = 0.05 * np.exp(-0.05 * t) * np.cos(2 * np.pi * 0.526 * t)
    signals = {"t": t, "x_P": x_P, "force_meas": 2.0 + 0.1 * x_P}
    return RunResult(
        case="free_decay",
        mode="free_decay",
        config={},
        signals=signals,
        units=UNITS,
        baseline={"t": t, "x_P": x_P},
    )


def embedded_images(page: str) -> list[bytes]:
    return [
        base64.b64decode(data) for data in re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    ]


def check_report(report: Path, expected: set[str]) -> str:
    assert report.name == "report.html" and report.is_file()
    page = report.read_text(encoding="utf-8")
    assert 'src="http' not in page and "href=" not in page
    assert "<link" not in page and "<script" not in page
    written = {p.name for p in report.parent.glob("*.png")}
    assert written == expected
    images = embedded_images(page)
    assert len(images) == len(expected)
    files = {(report.parent / name).read_bytes() for name in expected}
    for image in images:
        assert image.startswith(PNG)
        assert len(image) > 10_000
        assert image in files
    assert plt.get_fignums() == []
    return page


ANALYSIS = {"bode.png", "predictor.png", "damping.png"}


def test_hybrid_report(tmp_path: Path) -> None:
    result = hybrid_result()
    report = write_report(result, tmp_path / "run")
    page = check_report(report, {"timeseries.png", "force_error.png", "psd.png", *ANALYSIS})
    assert "<title>hybrid_case_I — hybrid</title>" in page
    for key in ("force_mse", "rths.J1", "rths.J3.delay", "psd_peaks[1].freq", "peak_ratio"):
        assert f"<td>{key}</td>" in page
    assert "(40 items)" in page
    assert "&lt;check&gt;" in page  # strings are escaped
    assert "<details>" in page and "[substructure.scaling]" in page
    assert 'name = "virtual"' in page and "enabled = true" in page
    assert "horizon_stability_limit" in page and "tracking_bandwidth" in page


def test_fixed_mass_report_without_positions_or_baseline(tmp_path: Path) -> None:
    report = write_report(fixed_mass_result(), tmp_path)
    page = check_report(report, {"timeseries.png", "force_error.png", "psd.png", *ANALYSIS})
    assert "fixed_mass_sine_1Hz — fixed_mass" in page
    assert "no baseline" in page


def test_free_decay_report_without_force_reference(tmp_path: Path) -> None:
    report = write_report(free_decay_result(), tmp_path)
    page = check_report(report, {"timeseries.png", "psd.png", *ANALYSIS})
    assert "No KPIs" in page


def test_report_with_unusable_analysis_config_still_written(tmp_path: Path) -> None:
    result = fixed_mass_result()
    result.config = {"predictor": {"horizon": "auto"}}
    report = write_report(result, tmp_path)
    page = check_report(report, {"timeseries.png", "force_error.png", "psd.png"})
    assert "Analysis unavailable" in page


def test_report_needs_time(tmp_path: Path) -> None:
    result = fixed_mass_result()
    result.signals["t"] = np.array([0.0])
    with pytest.raises(ValueError, match="t"):
        write_report(result, tmp_path)
