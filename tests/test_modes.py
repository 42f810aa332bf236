"""Per-mode validity (rthm.blocks.modes, rthm.runtime.evaluate.validity): against closed-form
free responses, synthetic limit cycles, and the MIL Case I and II of the thesis (issue 12)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rthm.blocks import modes
from rthm.cases import resolve
from rthm.results.output import summary_lines
from rthm.results.report import write_report
from rthm.runtime import evaluate, mil
from rthm.runtime.result import RunResult

T = 0.02
t = np.arange(0.0, 200.0, T)
AT = [50.0, 100.0, 150.0]
TOL: modes.Tolerances = {"frequency": 0.01, "damping": 0.005, "amplitude": 0.2}


def decay(f: float, zeta: float, a: float) -> np.ndarray:
    """a·e^(−ζωt)·cos(ω_d t): the free response of one mode."""
    w = 2 * math.pi * f
    return a * np.exp(-zeta * w * t) * np.cos(w * math.sqrt(1 - zeta**2) * t)


def envelope(f: float, a_of_t: np.ndarray) -> np.ndarray:
    return a_of_t * np.cos(2 * math.pi * f * t)


def judge(run: np.ndarray, base: np.ndarray, f0: float) -> modes.ModeVerdict:
    return modes.judge_mode(modes.mode_response(t, run, f0, at=AT),
                            modes.mode_response(t, base, f0, at=AT), mode=1, freq_model=f0,
                            checkpoints=AT, tolerances=TOL, free=True)


# the Case I baseline's two modes: the low one 30 times larger, as in x_P
LOW, HIGH = (0.0995, 0.00197, 0.15), (0.5287, 0.00041, 0.005)


@pytest.mark.parametrize(("mode", "other", "zeta_abs"), [(HIGH, LOW, 5e-5), (LOW, HIGH, 6e-4)])
def test_frequency_damping_and_envelope_of_a_free_decay(mode: tuple[float, float, float],
                                                         other: tuple[float, float, float],
                                                         zeta_abs: float) -> None:
    """Two decaying modes plus an offset: each one's frequency, damping ratio and envelope
    against the closed form a·e^(−ζωt). The low mode's ζ is the harder: 18 cycles in the record
    and a decay of 18 % over it (its ripple sets the resolution)."""
    f, zeta, a = mode
    r = modes.mode_response(t, decay(*mode) + decay(*other) + 0.2, f, at=AT)
    f_d = f * math.sqrt(1 - zeta**2)
    assert r["freq"] == pytest.approx(f_d, rel=1e-3)  # a tenth of the default tolerance
    assert r["damping"] == pytest.approx(zeta, abs=zeta_abs)
    want = [a * math.exp(-zeta * 2 * math.pi * f * c) for c in AT]
    assert r["amplitude"] == pytest.approx(want, rel=0.02)


def test_a_run_equal_to_its_baseline_is_valid() -> None:
    base = decay(*HIGH) + decay(*LOW)
    rng = np.random.default_rng(0)
    v = judge(base + 1e-5 * rng.standard_normal(t.size), base, HIGH[0])
    assert v["valid"] and v["judged"] and not v["limit_cycle"] and v["reasons"] == []


def test_a_frequency_shift_beyond_the_tolerance_is_named() -> None:
    base = decay(*HIGH)
    within = judge(decay(HIGH[0] * 1.005, *HIGH[1:]), base, HIGH[0])
    beyond = judge(decay(HIGH[0] * 0.95, *HIGH[1:]), base, HIGH[0])
    assert within["valid"], within["reasons"]
    assert not beyond["valid"] and beyond["freq_error"] == pytest.approx(-0.05, abs=1e-3)
    assert any("frequency 0.502 Hz against the baseline's 0.529 Hz (-5.0 %" in r
               for r in beyond["reasons"]), beyond["reasons"]


def test_an_envelope_that_stops_decaying_is_a_limit_cycle() -> None:
    """Fast decay to a floor the baseline's slow decay never reaches: Case I's physical mode."""
    f, w = HIGH[0], 2 * math.pi * HIGH[0]
    base = envelope(f, 5e-3 * np.exp(-0.0003 * w * t))
    run = envelope(f, 2.8e-3 + 4e-3 * np.exp(-0.08 * t))
    v = judge(run, base, f)
    assert v["limit_cycle"] and not v["valid"]
    assert any("limit cycle: its envelope stops decaying" in r for r in v["reasons"])


def test_a_growing_envelope_is_a_limit_cycle() -> None:
    f, w = HIGH[0], 2 * math.pi * HIGH[0]
    v = judge(envelope(f, 1e-3 * np.exp(0.001 * w * t)),
              envelope(f, 5e-3 * np.exp(-0.0003 * w * t)), f)
    assert v["limit_cycle"] and any("limit cycle: its envelope grows" in r for r in v["reasons"])
    assert v["damping"] == pytest.approx(-0.001, abs=1e-4)


def test_a_mode_damped_more_than_its_baseline_is_no_limit_cycle() -> None:
    """The thesis' too-small 0.52 Hz peak: over-damped, out of tolerance, but decaying."""
    f = HIGH[0]
    v = judge(decay(f, 0.005, 0.005), decay(*HIGH), f)
    assert not v["limit_cycle"] and not v["valid"]
    assert v["damping"] == pytest.approx(0.005, abs=2e-4)
    assert any("amplitude 0." in r and "at 150 s" in r for r in v["reasons"])


def test_a_mode_that_dies_out_says_so() -> None:
    f = HIGH[0]
    v = judge(decay(f, 0.2, 0.005), decay(*HIGH), f)
    assert not v["valid"] and not v["limit_cycle"]
    assert any("died out" in r for r in v["reasons"]), v["reasons"]


def test_a_record_too_short_for_the_band_pass_is_not_judged() -> None:
    short = t < 12.0
    f = LOW[0]
    r = modes.mode_response(t[short], decay(*LOW)[short], f, at=[6.0])
    v = modes.judge_mode(r, r, mode=0, freq_model=f, checkpoints=[6.0], tolerances=TOL,
                         free=True)
    assert not v["judged"] and not v["valid"]
    # two periods, and 3/(π·bandwidth) lost to the band-pass at each end
    need = 2 / f + 2 * 3 / (math.pi * (1.3 * f - f / 1.3))
    assert v["reasons"] == [f"mode 1 ({f:.3f} Hz): not judged: the record is too short for it "
                            f"(it needs {need:.0f} s) (the baseline's record)"]


def test_a_run_equal_to_its_baseline_whose_checkpoints_lie_outside_is_not_judged() -> None:
    """80 s: the window shows the low mode from 18 to 62 s only; the 20 s and 60 s checkpoints
    are outside it: not judged (and not "not valid")."""
    short = t < 80.0
    x = (decay(*LOW) + decay(*HIGH))[short]
    at = [20.0, 40.0, 60.0]
    r = modes.mode_response(t[short], x, LOW[0], at=at)
    v = modes.judge_mode(r, r, mode=0, freq_model=LOW[0], checkpoints=at, tolerances=TOL,
                         free=True)
    assert not v["judged"] and not v["valid"]
    assert "not judged: the record does not show its envelope at 20, 60 s" in v["reasons"][0]


@pytest.mark.parametrize("record", ["constant", "nan", "uneven"])
def test_records_that_cannot_show_a_mode_are_not_judged(record: str) -> None:
    """No motion (a constant: rounding is no mode), a missing sample, uneven time steps."""
    x = decay(*HIGH) + 0.0123
    tt = t.copy()
    if record == "constant":
        x = np.full(t.size, 0.0123)
    elif record == "nan":
        x[5000] = math.nan
    else:
        tt[5000:] += 2.0  # a gap of 2 s in the time stamps
    base = modes.mode_response(tt, x, HIGH[0], at=AT)
    v = modes.judge_mode(base, base, mode=1, freq_model=HIGH[0], checkpoints=AT,
                         tolerances=TOL, free=True)
    want = {"constant": "there is no motion in it", "nan": "samples are missing",
            "uneven": "time steps are not uniform"}[record]
    assert not v["judged"] and want in v["reasons"][0], v["reasons"]


def test_a_mode_whose_band_reaches_the_nyquist_frequency_is_not_judged() -> None:
    r = modes.mode_response(t, decay(*HIGH), 20.0, at=AT)  # 26 Hz at band 0.3, Nyquist 25 Hz
    assert "reaches the Nyquist frequency" in r["problem"]


def test_a_linear_mode_less_damped_than_its_baseline_is_no_limit_cycle() -> None:
    """ζ = 0.00005 against 0.0003: its decay does not change with its amplitude, so no limit
    cycle; 13 % more amplitude than the baseline's at 150 s is inside the ±20 %, and 0.005
    of ζ far beyond: valid (a tighter [validity] would say otherwise)."""
    f = HIGH[0]
    v = judge(decay(f, 5e-5, 0.005), decay(f, 3e-4, 0.005), f)
    assert not v["limit_cycle"] and v["valid"]
    assert v["amplitude_ratio"][-1] == pytest.approx(math.exp(2.5e-4 * 2 * math.pi * f * 150),
                                                     rel=0.01)
    strict = modes.judge_mode(modes.mode_response(t, decay(f, 5e-5, 0.005), f, at=AT),
                              modes.mode_response(t, decay(f, 3e-4, 0.005), f, at=AT), mode=1,
                              freq_model=f, checkpoints=AT, free=True,
                              tolerances={**TOL, "amplitude": 0.1})
    assert not strict["valid"] and not strict["limit_cycle"]


def test_a_forced_mode_is_judged_on_a_refined_spectral_peak() -> None:
    """Two sines 0.94 % apart: the refined peak says so, within the 1 % tolerance (one Welch
    bin is 1.9 % of 0.53 Hz)."""
    fs = 1 / T
    base = modes.spectral_response(np.sin(2 * math.pi * 0.530 * t), fs, 0.53)
    run = modes.spectral_response(np.sin(2 * math.pi * 0.535 * t), fs, 0.53)
    assert run["freq"] / base["freq"] - 1 == pytest.approx(0.0094, abs=0.003)
    assert run["amplitude_start"] / base["amplitude_start"] == pytest.approx(1.0, abs=0.05)
    assert base["amplitude_start"] == pytest.approx(1.0, rel=0.05)  # √(2∫P df) of a unit sine


def test_saturation_is_the_fraction_of_steps_at_the_speed_limit() -> None:
    theta = np.concatenate([np.zeros(10), 5.0 * T * np.arange(1, 31)])  # 10 still, 30 at 5 rad/s
    assert modes.saturation_fraction(theta, T, 5.0) == pytest.approx(30 / 39)
    assert modes.saturation_fraction(theta, T, 10.0) == 0.0
    assert math.isnan(modes.saturation_fraction([1.0], T, 5.0))


# -- MIL on the virtual rig: the thesis' Case I and II ------------------------------------------
# the tests of the module's one set of runs: one worker computes it
SHARED_RUNS = pytest.mark.xdist_group("modes-default-runs")


@pytest.fixture(scope="module")
def runs() -> dict[str, RunResult]:
    return {case: mil.run(resolve(case)[1]) for case in ("hybrid_case1", "hybrid_case2")}


@pytest.fixture(scope="module")
def defaults(runs: dict[str, RunResult]) -> dict[str, dict[str, object]]:
    return {case: r.kpis for case, r in runs.items()}


@SHARED_RUNS
@pytest.mark.parametrize(("case", "shift"), [("hybrid_case1", -1), ("hybrid_case2", 1)])
def test_at_the_defaults_the_physical_mode_is_a_limit_cycle_at_a_shifted_frequency(
        defaults: dict[str, dict[str, object]], case: str, shift: int) -> None:
    """Issue 12, acceptance 1: Case I and II at today's defaults are not valid. The low mode
    (the numerical one) is followed; the physical mode is a limit cycle, at a frequency 5 %
    below the baseline's in Case I and 8 % above it in Case II (an 800 s run shows its
    amplitude constant from 100 s on, while the baseline's decays)."""
    v = defaults[case]["validity"]
    assert isinstance(v, dict)
    assert v["verdict"] == "not valid"
    low, physical = v["modes"]
    assert low["valid"], low["reasons"]
    assert physical["limit_cycle"]
    assert shift * physical["freq_error"] > 0.03
    text = " ".join(physical["reasons"])
    assert "limit cycle" in text and "frequency" in text
    lines = summary_lines(defaults[case])  # type: ignore[arg-type]
    assert lines[0].split() == ["verdict", "NOT", "VALID"]
    assert any("limit cycle" in line for line in lines[1:4])


def test_a_forced_response_is_judged_on_its_spectrum() -> None:
    _, cfg = resolve("hybrid_sea_state", ["run.duration=120"])
    v = mil.run(cfg).kpis["validity"]
    assert [m["method"] for m in v["modes"]] == ["spectrum", "spectrum"]
    assert all(math.isnan(m["damping"]) for m in v["modes"])
    assert v["modes"][0]["freq_error"] == pytest.approx(0.0, abs=0.02)


@SHARED_RUNS
def test_the_baseline_through_the_same_judge_is_valid(runs: dict[str, RunResult]) -> None:
    """The run's x_P replaced by its baseline's (the ideal hybrid test), everything else as
    the run: valid, with no reason given."""
    r = runs["hybrid_case2"]
    v = evaluate.validity({**r.signals, "x_P": r.baseline["x_P"]}, r.baseline, r.config,
                          r.kpis["coupled_frequencies"])
    assert v["verdict"] == "valid" and v["reasons"] == [], v["reasons"]
    assert all(m["freq_error"] == 0.0 and not m["limit_cycle"] for m in v["modes"])


@SHARED_RUNS
def test_the_report_opens_with_the_verdict(runs: dict[str, RunResult], tmp_path: Path) -> None:
    page = write_report(runs["hybrid_case1"], tmp_path).read_text()
    verdict = page.index('<div class="verdict invalid"><strong>Not valid</strong>')
    assert verdict < page.index("Validity per mode") < page.index("Key performance indicators")
    assert "limit cycle" in page[verdict:page.index("Validity per mode")]


def test_the_summary_names_each_checkpoint_and_marks_the_ones_without_an_envelope() -> None:
    """A short record has no envelope at its first and last checkpoints: the summary says
    "-" there with the checkpoint's time, not "nan"."""
    mode = {"mode": 1, "method": "free response", "judged": True, "freq": 0.5018,
            "freq_baseline": 0.5214, "damping": 0.0196, "damping_baseline": 0.0260,
            "checkpoints": [3.0, 6.0, 9.0], "amplitude_ratio": [None, 1.3604, math.nan],
            "limit_cycle": False}
    lines = summary_lines({"validity": {"verdict": "not valid", "reasons": [],
                                        "modes": [mode]}})
    line = next(x for x in lines if x.strip().startswith("mode 2"))
    assert line.endswith("amplitude ratio - at 3 s, 1.36 at 6 s, - at 9 s")
    assert "nan" not in line
