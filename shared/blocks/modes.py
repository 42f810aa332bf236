"""Per-mode validity of a hybrid test: each coupled mode's frequency, damping and amplitude
envelope in the run and in its baseline, limit cycles, and a verdict against tolerances.

A hybrid test is valid when the rig and the numerical model together behave like the coupled
structure they stand for [13.1]: every coupled mode keeps its frequency, its damping and its
amplitude. A PSD peak ratio alone cannot tell a well-damped mode from a limit cycle at a shifted
frequency, so each mode is isolated and followed in time.

**Free response** (a step or no load: the Ch. 13 tests). A Butterworth band-pass of order 4
(8 poles) with edges f₀/(1+b) and f₀(1+b), run forwards and backwards
(``scipy.signal.sosfiltfilt``: no phase shift, −6 dB at the edges), isolates the mode; the
analytic signal of the result (``scipy.signal.hilbert``) gives its amplitude envelope A(t) and
phase φ(t):

    x_k(t) = A(t)·cos φ(t),    f = φ'(t)/2π,    A(t) = A₀·exp(−ζ·2πf·t)

The frequency is the least-squares slope of φ over the judged window, divided by 2π; the
damping ratio comes from the least-squares slope σ of ln A, ζ = −σ/(2πf): the logarithmic
decrement of (A.2) taken over every cycle at once. The window leaves out 3/(π·B) at each end
(B the bandwidth: about one time constant of the filter's slowest pole), where the filter's
start and end transients are.

A **limit cycle** is an envelope whose decay stops, or that grows. Decay rates come from mean
envelopes over quarters of the window (length q; a mean over many cycles is steadier than a fit
through the beating with neighbouring modes): σ_early = ln(Ā₁/Ā₂)/q over the first two
quarters, σ_late = ln(Ā₃/Ā₄)/q over the last two, ζ_late = σ_late/(2πf). The run's decay
stopped when σ_late is below a quarter of both its own σ_early (the decay changed with the
amplitude: not a linear mode) and the baseline's σ_late, and (σ_late,baseline − σ_late)·q ≥
ln 1.03 (the run ends the last quarter at least 3 % above where the baseline's decay would have
taken it; a baseline with the thesis' ζ_P = 0.0003 decays by 5 % over the 48 s quarter of a
200 s run). It grows when −σ_late·q ≥ ln 1.03: unstable, or a limit cycle building up. Neither
is judged for a mode that has died out (its late envelope under 5 % of the baseline's).

**Forced response** (sines, chirps, sea states): each signal at its own Welch PSD peak within
±b of f₀ (the peak's frequency refined by a parabola through the log-power of the three bins
about it); the amplitude ratio is the square root of the ratio of the power in the band.
Damping and limit cycles are not assessed.

A mode is **not judged** when the record cannot show it: too short for the window (or for four
periods of a spectrum), its band reaching the Nyquist frequency, time steps that are not
uniform, samples missing, or no motion in the baseline (an envelope under 1e-9 of the signal's
size: rounding).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from rthm.blocks.kpis import welch_psd

__all__ = [
    "ModeResponse",
    "ModeVerdict",
    "Tolerances",
    "judge_mode",
    "mode_response",
    "saturation_fraction",
    "spectral_response",
]

STOPPED = 0.25  # late decay rate below this fraction of the early and the baseline's: stopped
DRIFT = math.log(1.03)  # ... by this much of ln A over the last quarter: beyond the ripple
ORDER = 4  # of the Butterworth band-pass: a lower mode 30 times larger stays out
DEAD = 0.05  # an envelope below this fraction of the baseline's (or of its start): died out
ROUNDING = 1e-9  # an envelope below this fraction of the signal's size is rounding, no motion


class ModeResponse(TypedDict):
    """One mode of one signal (:func:`mode_response` or :func:`spectral_response`)."""

    problem: str  # why the record cannot show the mode; "" when it can
    freq: float  # [Hz]
    damping: float  # ζ over the window [-]; nan for a forced response
    damping_late: float  # ζ_late [-]
    decay_early: float  # σ_early [1/s]
    decay_late: float  # σ_late [1/s]
    quarter: float  # q, a quarter of the window [s]
    amplitude: list[float]  # envelope at the checkpoints [signal unit]; nan where not shown
    amplitude_start: float  # mean envelope over the window's first period
    amplitude_late: float  # Ā₄, the mean envelope over the window's last quarter
    start: float  # judged window [s]
    end: float


class Tolerances(TypedDict):
    """What a valid mode may differ from its baseline by."""

    frequency: float  # |f − f_b|/f_b [-]
    damping: float  # |ζ − ζ_b| [-]
    amplitude: float  # |A/A_b − 1| at every checkpoint [-]


class ModeVerdict(TypedDict):
    """A mode of a run against the same mode of its baseline."""

    mode: int  # 0: the lowest coupled mode
    freq_model: float  # the coupled mode's frequency from the model [Hz]
    method: str  # "free response" or "spectrum"
    freq: float  # [Hz]
    freq_baseline: float  # [Hz]
    freq_error: float  # (f − f_b)/f_b [-]
    damping: float  # [-]
    damping_baseline: float  # [-]
    damping_error: float  # ζ − ζ_b [-]
    checkpoints: list[float]  # [s]
    amplitude_ratio: list[float]  # A/A_b at the checkpoints [-]
    limit_cycle: bool
    judged: bool  # False: the record cannot show this mode (see ``reasons``)
    valid: bool
    reasons: list[str]


def _check(f0: float, band: float) -> None:
    if not (math.isfinite(f0) and f0 > 0.0):
        raise ValueError(f"mode frequency must be finite and > 0 Hz, got {f0!r}")
    if not (math.isfinite(band) and band > 0.0):
        raise ValueError(f"band must be finite and > 0, got {band!r}")


def window_edge(f0: float, band: float) -> float:
    """3/(π·B), B = f0·(1+band) − f0/(1+band): what each end of a record loses to the
    band-pass's transients [s]."""
    _check(f0, band)
    return 3.0 / (math.pi * (f0 * (1.0 + band) - f0 / (1.0 + band)))


def needed(f0: float, band: float) -> float:
    """The shortest free response in which the mode can be judged: two periods inside the
    window [s]."""
    return 2.0 / f0 + 2.0 * window_edge(f0, band)


def _slope(t: NDArray[np.float64], y: NDArray[np.float64]) -> float:
    """Least-squares slope of y(t)."""
    tc = t - t.mean()
    return float(np.dot(tc, y - y.mean()) / np.dot(tc, tc))


def _problem(t: NDArray[np.float64], x: NDArray[np.float64], f0: float, band: float,
             shortest: float) -> str:
    """Why this record cannot show the mode, or ""."""
    if t.ndim != 1 or t.shape != x.shape:
        raise ValueError("t and x must be 1-D arrays of the same length")
    if t.size < 64 or not t[-1] - t[0] >= shortest:
        return f"the record is too short for it (it needs {shortest:.0f} s)"
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x))):
        return "samples are missing (not finite) in the record"
    steps = np.diff(t)
    dt = float(np.median(steps))
    if not (dt > 0.0 and np.allclose(steps, dt, rtol=1e-6, atol=1e-9)):
        return "the record's time steps are not uniform"
    if f0 * (1.0 + band) >= 0.5 / dt:
        return (f"its band (up to {f0 * (1.0 + band):.3g} Hz) reaches the Nyquist frequency "
                f"{0.5 / dt:.3g} Hz")
    return ""


def _empty(problem: str, n: int, start: float = math.nan,
           end: float = math.nan) -> ModeResponse:
    nan = math.nan
    return {"problem": problem, "freq": nan, "damping": nan, "damping_late": nan,
            "decay_early": nan, "decay_late": nan, "quarter": nan, "amplitude": [nan] * n,
            "amplitude_start": nan, "amplitude_late": nan, "start": start, "end": end}


def mode_response(t: ArrayLike, x: ArrayLike, f0: float, *, at: Sequence[float] = (),
                  band: float = 0.3) -> ModeResponse:
    """Frequency, damping and envelope of the mode near ``f0`` in a free response.

    Parameters
    ----------
    t, x : array_like
        Time [s] (a uniform step) and the signal (e.g. x_P [m]).
    f0 : float
        The mode's frequency [Hz] (from the model: the band is centred on it).
    at : sequence of float
        Checkpoints [s] for the envelope (mean over one period about each); nan for one the
        window does not reach.
    band : float
        Relative half-width of the band-pass (edges f0/(1+band), f0·(1+band)).

    Returns
    -------
    ModeResponse
        With ``problem`` set (and nan figures) when the record cannot show the mode.
    """
    _check(f0, band)
    tt = np.asarray(t, dtype=np.float64)
    xx = np.asarray(x, dtype=np.float64)
    problem = _problem(tt, xx, f0, band, needed(f0, band))
    if problem:
        return _empty(problem, len(at))
    edge = window_edge(f0, band)
    start, end = float(tt[0]) + edge, float(tt[-1]) - edge
    fs = 1.0 / float(np.median(np.diff(tt)))
    sos = signal.butter(ORDER, [f0 / (1.0 + band), f0 * (1.0 + band)], btype="bandpass", fs=fs,
                        output="sos")
    z = signal.hilbert(signal.sosfiltfilt(sos, xx - xx.mean()))
    inside = (tt >= start) & (tt <= end)
    tw, ew = tt[inside], np.abs(z)[inside]
    pw = np.unwrap(np.angle(z))[inside]
    a0 = float(np.mean(ew[tw <= tw[0] + 1.0 / f0]))
    if not a0 > ROUNDING * float(np.max(np.abs(xx))):
        return _empty("there is no motion in it", len(at), start, end)
    # frequency and damping where the mode is alive: up to the last time its envelope stood
    # above DEAD of its start (a strongly damped mode leaves only the band-pass's ringing)
    fit = slice(0, int(np.flatnonzero(ew >= DEAD * a0)[-1]) + 1)
    log_e = np.log(np.maximum(ew, np.finfo(float).tiny))
    nan = math.nan
    if tw[fit][-1] - tw[0] >= 2.0 / f0:
        freq = _slope(tw[fit], pw[fit]) / (2.0 * math.pi)
        damping = -_slope(tw[fit], log_e[fit]) / (2.0 * math.pi * freq)  # ζ = −σ/(2πf)
    else:
        freq = damping = nan
    q = 0.25 * (end - start)
    quarter_means = [float(np.mean(ew[(tw >= start + i * q) & (tw <= start + (i + 1) * q)]))
                     for i in range(4)]
    early = math.log(quarter_means[0] / quarter_means[1]) / q  # σ_early [1/s]
    late = math.log(quarter_means[2] / quarter_means[3]) / q  # σ_late [1/s]
    half = 0.5 / f0
    amplitude = []
    for c in at:
        near = (tw >= c - half) & (tw <= c + half)
        ok = start + half <= c <= end - half and bool(near.any())
        amplitude.append(float(np.mean(ew[near])) if ok else nan)
    omega = 2.0 * math.pi * (freq if math.isfinite(freq) else f0)
    return {"problem": "", "freq": freq, "damping": damping, "damping_late": late / omega,
            "decay_early": early, "decay_late": late, "quarter": q, "amplitude": amplitude,
            "amplitude_start": a0, "amplitude_late": quarter_means[3], "start": start,
            "end": end}


def spectral_response(x: ArrayLike, fs: float, f0: float, *, band: float = 0.3,
                      checkpoints: int = 0) -> ModeResponse:
    """The mode near ``f0`` in a forced response: the frequency of the signal's own Welch PSD
    peak within the band (refined by a parabola through the log-power of the peak bin and its
    neighbours), and the amplitude √(2·∫P df) over the band, repeated for each of
    ``checkpoints``; no damping."""
    _check(f0, band)
    xx = np.asarray(x, dtype=np.float64)
    if not (math.isfinite(fs) and fs > 0.0):
        raise ValueError(f"fs must be finite and > 0 Hz, got {fs!r}")
    shortest = 4.0 / f0  # four periods: a peak to speak of
    problem = _problem(np.arange(xx.size) / fs, xx, f0, band, shortest)
    if problem:
        return _empty(problem.replace("too short for it", "too short for its spectrum"),
                      checkpoints)
    f, p = welch_psd(xx, fs)
    lo, hi = f0 / (1.0 + band), f0 * (1.0 + band)
    idx = np.flatnonzero((f >= lo) & (f <= hi))
    if idx.size == 0 or not np.max(p[idx]) > 0.0:
        return _empty("there is no motion in it", checkpoints)
    i = int(idx[np.argmax(p[idx])])
    freq = float(f[i])
    if 0 < i < f.size - 1 and np.all(p[i - 1:i + 2] > 0.0):
        a, b, c = np.log(p[i - 1:i + 2])
        denom = a - 2.0 * b + c
        if denom < 0.0:  # a maximum: the vertex of the parabola
            freq += 0.5 * (a - c) / denom * float(f[1] - f[0])
    df = float(f[1] - f[0])
    amp = math.sqrt(2.0 * float(np.sum(p[idx])) * df)
    return {"problem": "", "freq": freq, "damping": math.nan, "damping_late": math.nan,
            "decay_early": math.nan, "decay_late": math.nan, "quarter": math.nan,
            "amplitude": [amp] * checkpoints, "amplitude_start": amp, "amplitude_late": amp,
            "start": math.nan, "end": math.nan}


def judge_mode(run: ModeResponse, base: ModeResponse, *, mode: int, freq_model: float,
               checkpoints: Sequence[float], tolerances: Tolerances,
               free: bool) -> ModeVerdict:
    """A mode of the run against the baseline's: errors, limit cycle and the verdict, with a
    sentence for each tolerance exceeded (or for why the mode cannot be judged)."""
    name = f"mode {mode + 1} ({freq_model:.3f} Hz)"
    nan = math.nan
    verdict: ModeVerdict = {
        "mode": mode, "freq_model": freq_model,
        "method": "free response" if free else "spectrum", "freq": run["freq"],
        "freq_baseline": base["freq"], "freq_error": nan, "damping": run["damping"],
        "damping_baseline": base["damping"], "damping_error": nan,
        "checkpoints": list(checkpoints), "amplitude_ratio": [nan] * len(checkpoints),
        "limit_cycle": False, "judged": False, "valid": False, "reasons": []}
    problem = base["problem"] or (run["problem"] if run["problem"] != "there is no motion in it"
                                  else "")
    if problem:
        who = "the baseline's record" if base["problem"] else "the run's record"
        verdict["reasons"] = [f"{name}: not judged: {problem} ({who})"]
        return verdict
    reasons: list[str] = []
    dead = bool(run["problem"]) or not run["amplitude_late"] >= DEAD * base["amplitude_late"]
    if dead:
        reasons.append(f"{name}: died out: over the last quarter its envelope is under "
                       f"{100 * DEAD:g} % of the baseline's (no frequency or damping to "
                       "measure)")
        verdict["freq"] = verdict["damping"] = nan
    fb = base["freq"]
    freq_error = (run["freq"] - fb) / fb if not dead else nan
    damping_error = run["damping"] - base["damping"] if not dead else nan
    if free and not dead:
        early, late, late_base = run["decay_early"], run["decay_late"], base["decay_late"]
        stopped = (late < STOPPED * late_base and late < STOPPED * early
                   and (late_base - late) * run["quarter"] >= DRIFT)
        growing = -late * run["quarter"] >= DRIFT
        verdict["limit_cycle"] = bool(stopped or growing)
        if verdict["limit_cycle"]:
            what = ("grows (unstable, or a limit cycle building up)" if growing
                    else "stops decaying")
            reasons.append(
                f"{name}: limit cycle: its envelope {what} (late damping ratio "
                f"{run['damping_late']:+.4f}, the baseline's {base['damping_late']:+.4f}; "
                f"amplitude {run['amplitude_late']:.3g} over the last quarter)")
    if not dead and not math.isfinite(freq_error):
        reasons.append(f"{name}: no frequency could be measured")
    elif not dead and abs(freq_error) > tolerances["frequency"]:
        reasons.append(f"{name}: frequency {run['freq']:.3f} Hz against the baseline's "
                       f"{fb:.3f} Hz ({100 * freq_error:+.1f} %, tolerance "
                       f"±{100 * tolerances['frequency']:g} %)")
    if free and math.isfinite(damping_error) and abs(damping_error) > tolerances["damping"]:
        reasons.append(f"{name}: damping ratio {run['damping']:.4f} against the "
                       f"baseline's {base['damping']:.4f} (tolerance "
                       f"±{tolerances['damping']:g})")
    ratios = []
    unreached = []
    for c, a, b in zip(checkpoints, run["amplitude"], base["amplitude"], strict=True):
        # the baseline's own envelope there must stand above what has died out of it
        shown = math.isfinite(a) and math.isfinite(b) and b >= DEAD * base["amplitude_start"]
        ratios.append(a / b if shown else nan)
        if not (math.isfinite(a) and math.isfinite(b)):
            unreached.append(c)
        elif shown and abs(a / b - 1.0) > tolerances["amplitude"]:
            reasons.append(f"{name}: amplitude {a / b:.2f}× the baseline's at {c:g} s "
                           f"(tolerance ±{100 * tolerances['amplitude']:g} %)")
    verdict.update({"freq_error": freq_error, "damping_error": damping_error,
                    "amplitude_ratio": ratios, "reasons": reasons})
    if unreached and not reasons:
        half = 0.5 / freq_model
        verdict["reasons"] = [
            f"{name}: not judged: the record does not show its envelope at "
            f"{', '.join(f'{c:g}' for c in unreached)} s (it does from "
            f"{base['start'] + half:.0f} to {base['end'] - half:.0f} s)"]
        return verdict
    verdict["judged"] = True
    verdict["valid"] = not reasons
    return verdict


def saturation_fraction(theta: ArrayLike, dt: float, limit: float) -> float:
    """Fraction of the steps in which the motor angle moved at its speed limit
    (|Δθ|/dt ≥ 0.99·limit) [-]; nan without two finite samples."""
    th = np.asarray(theta, dtype=np.float64)
    th = th[np.isfinite(th)]
    if th.size < 2 or not (limit > 0.0 and dt > 0.0):
        return math.nan
    rate = np.abs(np.diff(th)) / dt
    return float(np.mean(rate >= 0.99 * limit))
