"""Per-mode validity of a hybrid test: each coupled mode's frequency, damping and amplitude
envelope in the run and in its baseline, limit cycles, and a verdict against tolerances.

A hybrid test is valid when the rig and the numerical model together behave like the coupled
structure they stand for [13.1]: every coupled mode keeps its frequency, its damping and its
amplitude. A PSD peak ratio alone cannot tell a well-damped mode from a limit cycle at a shifted
frequency, so each mode is isolated and followed in time.

**Free response** (a step or no load: the Ch. 13 tests). A zero-phase Butterworth band-pass
around the mode's frequency f₀ (``scipy.signal.sosfiltfilt``, edges f₀/(1+b) and f₀(1+b))
isolates it; the analytic signal of the result (``scipy.signal.hilbert``) gives its amplitude
envelope A(t) and phase φ(t):

    x_k(t) = A(t)·cos φ(t),    f = φ'(t)/2π,    A(t) = A₀·exp(−ζ·2πf·t)

The frequency is the least-squares slope of φ over the assessed window, divided by 2π; the
damping ratio comes from the least-squares slope σ of ln A, ζ = −σ/(2πf): the logarithmic
decrement of (A.2) taken over every cycle at once. The window leaves out three time constants of
the band-pass, 3/(π·bandwidth), at each end (its start and end transients).

A **limit cycle** is an envelope that stops decaying where the baseline's still decays, or that
grows. Its late decay rate comes from the mean envelopes Ā₁, Ā₂ over the last two quarters of
the window (each of length q; a mean over many cycles is steadier than a fit through the
beating with the neighbouring modes): σ_late = ln(Ā₁/Ā₂)/q, and ζ_late = σ_late/(2πf). The run
stopped decaying when σ_late < σ_late,baseline/4 and (σ_late,baseline − σ_late)·q ≥ ln 1.03
(the run ends the last quarter at least 3 % above where the baseline's decay would have taken
it: a baseline with the thesis' ζ_P = 0.0003 decays by 5 % over the 48 s quarter of a 200 s
run); it grows when −σ_late·q ≥ ln 1.03. Both are judged only while Ā₂ is above 2 % of the
baseline's initial envelope (a mode that has died out is no limit cycle).

**Forced response** (sines, chirps, sea states): the mode is judged on its spectrum, each signal
at its own Welch PSD peak within ±b of f₀; the amplitude ratio is √(P_run/P_baseline); damping
and limit cycles are not assessed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from rthm.blocks.kpis import peak_power_near, welch_psd

__all__ = [
    "ModeResponse",
    "ModeVerdict",
    "Tolerances",
    "judge_mode",
    "mode_response",
    "saturation_fraction",
    "spectral_response",
]

STOPPED = 0.25  # late decay rate below this fraction of the baseline's: stopped decaying
DRIFT = math.log(1.03)  # ... by this much of ln A over the last quarter: beyond the ripple
ORDER = 4  # of the Butterworth band-pass: a lower mode 30 times larger stays out
DEAD = 0.05  # an envelope below this fraction of its start, or of the baseline's: died out
ALIVE = 0.02  # late amplitude above this fraction of the baseline's initial: not died out


class ModeResponse(TypedDict):
    """One mode of one signal (:func:`mode_response` or :func:`spectral_response`)."""

    freq: float  # [Hz]
    damping: float  # ζ over the window [-]; nan for a forced response
    damping_late: float  # ζ_late from the mean envelopes of the last two quarters [-]
    decay_late: float  # σ_late = ln(Ā₁/Ā₂)/q [1/s]
    quarter: float  # q, a quarter of the window [s]
    amplitude: list[float]  # envelope at the checkpoints [signal unit]; nan outside the window
    amplitude_start: float  # mean envelope over the window's first period
    amplitude_late: float  # Ā₂, the mean envelope over the window's last quarter
    start: float  # window [s]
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
    judged: bool  # False: the record cannot show this mode (too short, no motion)
    valid: bool
    reasons: list[str]


def _band(f0: float, band: float, fs: float) -> tuple[float, float]:
    if not (math.isfinite(f0) and f0 > 0.0):
        raise ValueError(f"mode frequency must be finite and > 0 Hz, got {f0!r}")
    if not (math.isfinite(band) and band > 0.0):
        raise ValueError(f"band must be finite and > 0, got {band!r}")
    lo, hi = f0 / (1.0 + band), f0 * (1.0 + band)
    if hi >= fs / 2.0:
        raise ValueError(f"mode band up to {hi:.3g} Hz is above the Nyquist frequency "
                         f"{fs / 2.0:.3g} Hz")
    return lo, hi


def _edge(f0: float, band: float = 0.3) -> float:
    """Three time constants of the band-pass about ``f0``, 3/(π·bandwidth) [s]: what each end
    of the record loses to its transients."""
    return 3.0 / (math.pi * (f0 * (1.0 + band) - f0 / (1.0 + band)))


def _slope(t: NDArray[np.float64], y: NDArray[np.float64]) -> float:
    """Least-squares slope of y(t)."""
    tc = t - t.mean()
    return float(np.dot(tc, y - y.mean()) / np.dot(tc, tc))


def mode_response(t: ArrayLike, x: ArrayLike, f0: float, *, at: Sequence[float] = (),
                  band: float = 0.3) -> ModeResponse:
    """Frequency, damping and envelope of the mode near ``f0`` in a free response.

    Parameters
    ----------
    t, x : array_like
        Time [s] (constant step) and the signal (e.g. x_P [m]).
    f0 : float
        The mode's frequency [Hz] (from the model: the band is centred on it).
    at : sequence of float
        Checkpoints [s] for the envelope (mean over one period about each).
    band : float
        Relative half-width of the band-pass (edges f0/(1+band), f0·(1+band)).

    Returns
    -------
    ModeResponse
        nan where the window is too short (under two periods) or the mode has no motion.
    """
    tt = np.asarray(t, dtype=np.float64)
    xx = np.asarray(x, dtype=np.float64)
    if tt.ndim != 1 or tt.shape != xx.shape:
        raise ValueError("t and x must be 1-D arrays of the same length")
    if not (np.all(np.isfinite(tt)) and np.all(np.isfinite(xx))):
        raise ValueError("t and x must be finite")
    nan = math.nan
    _band(f0, band, math.inf)  # f0 and band themselves; the Nyquist frequency below
    edge = _edge(f0, band)
    start, end = (float(tt[0]) + edge, float(tt[-1]) - edge) if tt.size else (nan, nan)
    empty: ModeResponse = {"freq": nan, "damping": nan, "damping_late": nan,
                           "decay_late": nan, "quarter": nan,
                           "amplitude": [nan] * len(at), "amplitude_start": nan,
                           "amplitude_late": nan, "start": start, "end": end}
    if tt.size < 64 or not end - start >= 2.0 / f0:  # too short for two periods after the edges
        _band(f0, band, 1.0 / float(tt[1] - tt[0]) if tt.size > 1 else math.inf)
        return empty
    fs = 1.0 / float(tt[1] - tt[0])
    lo, hi = _band(f0, band, fs)
    sos = signal.butter(ORDER, [lo, hi], btype="bandpass", fs=fs, output="sos")
    y = signal.sosfiltfilt(sos, xx - xx.mean())
    z = signal.hilbert(y)
    envelope = np.abs(z)
    phase = np.unwrap(np.angle(z))
    inside = (tt >= start) & (tt <= end)
    tw, ew, pw = tt[inside], envelope[inside], phase[inside]
    if not np.all(ew > 0.0):
        return empty
    first = tw <= tw[0] + 1.0 / f0
    a0 = float(np.mean(ew[first]))
    # frequency and damping where the mode is alive: up to the last time its envelope stood
    # above DEAD of its start (a strongly damped mode leaves only the band-pass's noise)
    alive = np.flatnonzero(ew >= DEAD * a0)
    fit = slice(0, int(alive[-1]) + 1)
    log_e = np.log(ew)
    if tw[fit][-1] - tw[0] >= 2.0 / f0:
        freq = _slope(tw[fit], pw[fit]) / (2.0 * math.pi)
        omega = 2.0 * math.pi * freq
        damping = -_slope(tw[fit], log_e[fit]) / omega  # ζ = −σ/(2πf)
    else:
        freq, omega, damping = nan, 2.0 * math.pi * f0, nan
    quarter = 0.25 * (end - start)
    a1 = float(np.mean(ew[(tw >= end - 2.0 * quarter) & (tw < end - quarter)]))
    late = tw >= end - quarter
    a2 = float(np.mean(ew[late]))
    decay_late = math.log(a1 / a2) / quarter  # σ_late [1/s]
    half = 0.5 / f0
    amplitude = []
    for c in at:
        near = (tw >= c - half) & (tw <= c + half)
        ok = start + half <= c <= end - half and bool(near.any())
        amplitude.append(float(np.mean(ew[near])) if ok else nan)
    return {"freq": freq, "damping": damping, "damping_late": decay_late / omega,
            "decay_late": decay_late, "quarter": quarter, "amplitude": amplitude,
            "amplitude_start": a0, "amplitude_late": a2,
            "start": start, "end": end}


def spectral_response(x: ArrayLike, fs: float, f0: float, *, band: float = 0.3,
                      checkpoints: int = 0) -> ModeResponse:
    """The mode near ``f0`` in a forced response: the frequency of the signal's own Welch PSD
    peak within the band, and √(peak power) as its amplitude (one value, repeated for each of
    ``checkpoints``); no damping."""
    xx = np.asarray(x, dtype=np.float64)
    _band(f0, band, fs)
    if xx.size / fs < 4.0 / f0:  # under four periods: no peak to speak of
        nan = math.nan
        return {"freq": nan, "damping": nan, "damping_late": nan, "decay_late": nan,
                "quarter": nan, "amplitude": [nan] * checkpoints, "amplitude_start": nan,
                "amplitude_late": nan, "start": nan, "end": nan}
    f, p = welch_psd(xx, fs)
    freq, power = peak_power_near(f, p, f0, rel_band=band)
    amp = math.sqrt(power)
    return {"freq": freq, "damping": math.nan, "damping_late": math.nan,
            "decay_late": math.nan, "quarter": math.nan, "amplitude": [amp] * checkpoints,
            "amplitude_start": amp, "amplitude_late": amp, "start": math.nan, "end": math.nan}


def judge_mode(run: ModeResponse, base: ModeResponse, *, mode: int, freq_model: float,
               checkpoints: Sequence[float], tolerances: Tolerances,
               free: bool) -> ModeVerdict:
    """A mode of the run against the baseline's: errors, limit cycle and the verdict, with a
    sentence for each tolerance exceeded."""
    fb = base["freq"]
    name = f"mode {mode + 1} ({freq_model:.3f} Hz)"
    nan = math.nan
    if not math.isfinite(fb):  # nothing to judge against
        short = not base["end"] - base["start"] >= 2.0 / freq_model
        need = 2.0 / freq_model + 2.0 * _edge(freq_model)  # two periods and both ends
        why = (f"the record after the step is too short for its band-pass (it needs "
               f"{need:.0f} s)" if short else "the baseline shows no motion in it")
        return {"mode": mode, "freq_model": freq_model,
                "method": "free response" if free else "spectrum", "freq": run["freq"],
                "freq_baseline": fb, "freq_error": nan, "damping": run["damping"],
                "damping_baseline": base["damping"], "damping_error": nan,
                "checkpoints": list(checkpoints), "amplitude_ratio": [nan] * len(checkpoints),
                "limit_cycle": False, "judged": False, "valid": False,
                "reasons": [f"{name}: not judged: {why}"]}
    freq_error = (run["freq"] - fb) / fb if fb > 0.0 else nan
    damping_error = run["damping"] - base["damping"]
    ratios = [a / b if b > 0.0 else nan
              for a, b in zip(run["amplitude"], base["amplitude"], strict=True)]
    reasons: list[str] = []
    limit_cycle = False
    if free:
        late, late_base = run["decay_late"], base["decay_late"]  # σ [1/s]
        stopped = late < STOPPED * late_base and (late_base - late) * run["quarter"] >= DRIFT
        growing = -late * run["quarter"] >= DRIFT
        alive = run["amplitude_late"] > ALIVE * base["amplitude_start"]
        limit_cycle = bool((stopped or growing) and alive)
        if limit_cycle:
            reasons.append(
                f"{name}: limit cycle: its envelope {'grows' if growing else 'stops decaying'} "
                f"(late damping ratio {run['damping_late']:+.4f}, the baseline's "
                f"{base['damping_late']:+.4f}; amplitude {run['amplitude_late']:.3g} over the "
                "last quarter)")
    dead = run["amplitude_late"] < DEAD * base["amplitude_late"]
    if dead or not math.isfinite(freq_error):
        reasons.append(f"{name}: died out: over the last quarter its envelope is below "
                       f"{100 * DEAD:g} % of the baseline's (no frequency or damping to "
                       "measure)")
        freq_error = damping_error = nan
    elif abs(freq_error) > tolerances["frequency"]:
        reasons.append(f"{name}: frequency {run['freq']:.3f} Hz against the baseline's "
                       f"{fb:.3f} Hz ({100 * freq_error:+.1f} %, tolerance "
                       f"±{100 * tolerances['frequency']:g} %)")
    if free and math.isfinite(damping_error) and abs(damping_error) > tolerances["damping"]:
        reasons.append(f"{name}: damping ratio {run['damping']:.4f} against the "
                       f"baseline's {base['damping']:.4f} (tolerance "
                       f"±{tolerances['damping']:g})")
    for c, r in zip(checkpoints, ratios, strict=True):
        if not math.isfinite(r):
            reasons.append(f"{name}: no amplitude at {c:g} s (outside the judged window "
                           f"{run['start']:.0f}-{run['end']:.0f} s)")
        elif abs(r - 1.0) > tolerances["amplitude"]:
            reasons.append(f"{name}: amplitude {r:.2f}× the baseline's at {c:g} s "
                           f"(tolerance ±{100 * tolerances['amplitude']:g} %)")
    return {"mode": mode, "freq_model": freq_model,
            "method": "free response" if free else "spectrum",
            "freq": run["freq"], "freq_baseline": fb, "freq_error": freq_error,
            "damping": run["damping"], "damping_baseline": base["damping"],
            "damping_error": damping_error, "checkpoints": list(checkpoints),
            "amplitude_ratio": ratios, "limit_cycle": limit_cycle, "judged": True,
            "valid": not reasons, "reasons": reasons}


def saturation_fraction(theta: ArrayLike, dt: float, limit: float) -> float:
    """Fraction of the steps in which the motor angle moved at its speed limit
    (|Δθ|/dt ≥ 0.99·limit) [-]; nan without two finite samples."""
    th = np.asarray(theta, dtype=np.float64)
    th = th[np.isfinite(th)]
    if th.size < 2 or not (limit > 0.0 and dt > 0.0):
        return math.nan
    rate = np.abs(np.diff(th)) / dt
    return float(np.mean(rate >= 0.99 * limit))
