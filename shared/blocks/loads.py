"""Load cases: deterministic and irregular force time series.

Pure functions of time: arrays of sample times ``t`` [s] in, arrays of load values out, same
shape. The unit of the result is the unit of ``amplitude``/``offset``/``hs`` (usually N, the
external force ``F_ext`` on the numerical substructure, DESIGN §1 "Test cases").

The thesis load cases are sines 0.1–3 Hz of 1.5 N, chirps 0.1→3 Hz over 300 s, and a 3 N step at
t = 0 (Tables 12.1–12.2, Ch. 13); the JONSWAP series provides irregular sea-state forcing.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["ChirpMethod", "chirp", "jonswap_series", "jonswap_spectrum", "sine", "step"]

ChirpMethod = Literal["linear", "logarithmic"]

_CHUNK = 4096  # samples per block in jonswap_series: bounds memory at _CHUNK × n_components


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def _positive(name: str, value: float) -> float:
    value = _finite(name, value)
    if value <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return value


def _times(t: ArrayLike) -> NDArray[np.float64]:
    times = np.asarray(t, dtype=np.float64)
    if not np.all(np.isfinite(times)):
        raise ValueError("t must be finite")
    return times


def step(
    t: ArrayLike, *, amplitude: float, t0: float = 0.0, offset: float = 0.0
) -> NDArray[np.float64]:
    """Step load.

    ``F(t) = offset + amplitude·H(t − t0)`` with the Heaviside step ``H(τ) = 1`` for ``τ ≥ 0``,
    so the step is **on at t == t0**.

    Parameters
    ----------
    t : array_like
        Sample times [s].
    amplitude : float
        Height of the step (unit of the load, e.g. N).
    t0 : float
        Switching time [s].
    offset : float
        Value before the step.

    Returns
    -------
    numpy.ndarray
        Load at ``t``, same shape as ``t``.
    """
    amplitude = _finite("amplitude", amplitude)
    t0 = _finite("t0", t0)
    offset = _finite("offset", offset)
    times = _times(t)
    return np.where(times >= t0, offset + amplitude, offset)  # F = offset + A·H(t − t0)


def sine(
    t: ArrayLike,
    *,
    amplitude: float,
    frequency: float,
    offset: float = 0.0,
    phase: float = 0.0,
) -> NDArray[np.float64]:
    """Harmonic load ``F(t) = offset + amplitude·sin(2π·frequency·t + phase)``.

    Parameters
    ----------
    t : array_like
        Sample times [s].
    amplitude : float
        Amplitude (unit of the load).
    frequency : float
        Frequency [Hz], > 0.
    offset : float
        Mean value.
    phase : float
        Phase at t = 0 [rad].

    Returns
    -------
    numpy.ndarray
        Load at ``t``, same shape as ``t``.
    """
    amplitude = _finite("amplitude", amplitude)
    frequency = _positive("frequency", frequency)
    offset = _finite("offset", offset)
    phase = _finite("phase", phase)
    times = _times(t)
    return offset + amplitude * np.sin(2.0 * np.pi * frequency * times + phase)


def _chirp_phase(
    times: NDArray[np.float64], f_start: float, f_end: float, duration: float, method: ChirpMethod
) -> NDArray[np.float64]:
    """Phase φ(t) [rad] of the sweep for 0 ≤ t ≤ duration (the formulas of scipy.signal.chirp)."""
    if method == "linear":
        # φ = 2π (f₀ t + ½ (f₁ − f₀) t² / T)
        return 2.0 * np.pi * (f_start * times + 0.5 * (f_end - f_start) / duration * times**2)
    if f_start == f_end:
        return 2.0 * np.pi * f_start * times
    # φ = 2π f₀ T / ln(f₁/f₀) · ((f₁/f₀)^(t/T) − 1)
    ratio = f_end / f_start
    return 2.0 * np.pi * f_start * duration / math.log(ratio) * (ratio ** (times / duration) - 1.0)


def chirp(
    t: ArrayLike,
    *,
    amplitude: float,
    f_start: float,
    f_end: float,
    duration: float,
    method: ChirpMethod = "linear",
    offset: float = 0.0,
) -> NDArray[np.float64]:
    """Sine sweep from ``f_start`` to ``f_end`` over ``duration``, then held at ``f_end``.

    ``F(t) = offset + amplitude·sin φ(t)`` with the instantaneous frequency ``φ'(t)/2π``

    - linear: ``f(t) = f₀ + (f₁ − f₀)·t/T``,
    - logarithmic: ``f(t) = f₀·(f₁/f₀)^(t/T)``,

    for ``0 ≤ t ≤ T`` (T = ``duration``). This is ``scipy.signal.chirp(t, f0, T, f1, method,
    phi=-90)`` (the −90° phase makes it a sine that starts at 0). For ``t > T`` the frequency is
    held at ``f₁``: ``φ(t) = φ(T) + 2π f₁ (t − T)`` (scipy would keep sweeping). For ``t < 0``
    the sweep has not started and the result is ``offset``.

    Parameters
    ----------
    t : array_like
        Sample times [s].
    amplitude : float
        Amplitude (unit of the load).
    f_start, f_end : float
        Start and end frequencies [Hz]; ≥ 0 for ``"linear"``, > 0 for ``"logarithmic"``.
    duration : float
        Sweep time T [s], > 0.
    method : {"linear", "logarithmic"}
        Frequency law.
    offset : float
        Mean value.

    Returns
    -------
    numpy.ndarray
        Load at ``t``, same shape as ``t``.
    """
    amplitude = _finite("amplitude", amplitude)
    offset = _finite("offset", offset)
    duration = _positive("duration", duration)
    if method == "linear":
        f_start = _finite("f_start", f_start)
        f_end = _finite("f_end", f_end)
        if f_start < 0.0:
            raise ValueError(f"f_start must be >= 0, got {f_start!r}")
        if f_end < 0.0:
            raise ValueError(f"f_end must be >= 0, got {f_end!r}")
    elif method == "logarithmic":
        f_start = _positive("f_start", f_start)
        f_end = _positive("f_end", f_end)
    else:
        raise ValueError(f"method must be 'linear' or 'logarithmic', got {method!r}")
    times = _times(t)
    sweep_times = np.clip(times, 0.0, duration)
    phase = _chirp_phase(sweep_times, f_start, f_end, duration, method)
    phase = phase + 2.0 * np.pi * f_end * (times - sweep_times)  # hold f₁ after T
    return np.where(times < 0.0, offset, offset + amplitude * np.sin(phase))


def _jonswap_shape(x: NDArray[np.float64], gamma: float) -> NDArray[np.float64]:
    """Un-normalised JONSWAP shape in x = f/fp: (5/16) x⁻⁵ e^(−5/4 x⁻⁴) · γ^r (x > 0)."""
    out = np.zeros_like(x)
    pos = x > 0.0
    xp = x[pos]
    sigma = np.where(xp <= 1.0, 0.07, 0.09)
    r = np.exp(-((xp - 1.0) ** 2) / (2.0 * sigma**2))
    with np.errstate(over="ignore", under="ignore"):
        out[pos] = 5.0 / 16.0 * xp**-5 * np.exp(-1.25 * xp**-4) * gamma**r
    return out


@lru_cache(maxsize=64)
def _jonswap_norm(gamma: float) -> float:
    """∫₀^∞ of the shape in x; 1/16 for γ = 1 (Pierson–Moskowitz), ≈ (1/16)/(1 − 0.287 ln γ)."""

    from scipy import integrate  # here: every service imports this module, few need quad

    def shape(x: float) -> float:
        return float(_jonswap_shape(np.array([x]), gamma)[0])

    lower, _ = integrate.quad(shape, 0.0, 1.0, limit=200, epsabs=0.0, epsrel=1e-11)
    upper, _ = integrate.quad(shape, 1.0, np.inf, limit=200, epsabs=0.0, epsrel=1e-11)
    return float(lower + upper)


def _check_sea_state(hs: float, tp: float, gamma: float) -> tuple[float, float, float]:
    hs = _finite("hs", hs)
    if hs < 0.0:
        raise ValueError(f"hs must be >= 0, got {hs!r}")
    tp = _positive("tp", tp)
    gamma = _finite("gamma", gamma)
    if gamma < 1.0:
        raise ValueError(f"gamma must be >= 1, got {gamma!r}")
    return hs, tp, gamma


def jonswap_spectrum(
    f: ArrayLike, *, hs: float, tp: float, gamma: float = 3.3
) -> NDArray[np.float64]:
    """One-sided JONSWAP variance spectrum S(f).

    With ``fp = 1/tp`` and ``x = f/fp``::

        S(f) = C(γ) · hs²/fp · (5/16) x⁻⁵ exp(−5/4 x⁻⁴) · γ^exp(−(x − 1)² / (2σ²))

    σ = 0.07 for f ≤ fp and 0.09 above; γ = 1 is the Pierson–Moskowitz spectrum. The constant
    ``C(γ)`` is computed by numerical integration so that ``m₀ = ∫₀^∞ S df = hs²/16`` exactly,
    i.e. ``hs = 4√m₀`` (close to the usual approximation ``C ≈ 1 − 0.287 ln γ``). S(f) = 0 for
    f ≤ 0.

    Parameters
    ----------
    f : array_like
        Frequencies [Hz].
    hs : float
        Significant height (unit u of the series it describes, e.g. N or m), ≥ 0.
    tp : float
        Peak period [s], > 0.
    gamma : float
        Peak enhancement factor, ≥ 1.

    Returns
    -------
    numpy.ndarray
        S(f) [u²/Hz], same shape as ``f``.
    """
    hs, tp, gamma = _check_sea_state(hs, tp, gamma)
    freqs = np.asarray(f, dtype=np.float64)
    if np.any(np.isnan(freqs)):
        raise ValueError("f must not contain NaN")
    fp = 1.0 / tp
    scale = hs**2 / (16.0 * fp * _jonswap_norm(gamma))  # makes ∫ S df = hs²/16
    x = np.atleast_1d(freqs / fp)
    return np.reshape(scale * _jonswap_shape(x, gamma), freqs.shape)


def jonswap_series(
    t: ArrayLike,
    *,
    hs: float,
    tp: float,
    gamma: float = 3.3,
    seed: int,
    f_min: float | None = None,
    f_max: float | None = None,
    n_components: int = 512,
) -> NDArray[np.float64]:
    """Irregular sea-state series by random-phase superposition of a JONSWAP spectrum.

    ::

        η(t) = Σᵢ aᵢ cos(2π fᵢ t + φᵢ),   aᵢ = √(2 S(fᵢ) Δf),   φᵢ ~ U[0, 2π)

    with ``n_components`` frequencies at the centres of equal bins of width
    ``Δf = (f_max − f_min)/n_components`` and phases drawn from
    ``numpy.random.default_rng(seed)``. The series has no constant component (zero mean), its
    variance over one repetition period ``1/Δf`` is ``Σ aᵢ²/2 ≈ ∫ S df ≈ (hs/4)²``, and it is a
    fixed function of time for a given seed, so any set of sample times (a whole record or one
    tick at a time) gives consistent values.

    Parameters
    ----------
    t : array_like
        Sample times [s].
    hs, tp, gamma : float
        Sea state, as in :func:`jonswap_spectrum`; the result has the unit of ``hs``.
    seed : int
        Seed of the random phases (explicit, for reproducibility).
    f_min, f_max : float, optional
        Frequency band [Hz]; default ``0.5/tp`` and ``5/tp`` (more than 99.8 % of the variance).
    n_components : int
        Number of harmonic components, ≥ 1.

    Returns
    -------
    numpy.ndarray
        η(t), same shape as ``t``.
    """
    hs, tp, gamma = _check_sea_state(hs, tp, gamma)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ValueError(f"seed must be an int, got {seed!r}")
    if isinstance(n_components, bool) or not isinstance(n_components, int | np.integer):
        raise ValueError(f"n_components must be an int, got {n_components!r}")
    if n_components < 1:
        raise ValueError(f"n_components must be >= 1, got {n_components!r}")
    fp = 1.0 / tp
    low = 0.5 * fp if f_min is None else _finite("f_min", f_min)
    high = 5.0 * fp if f_max is None else _finite("f_max", f_max)
    if low < 0.0:
        raise ValueError(f"f_min must be >= 0, got {low!r}")
    if high <= low:
        raise ValueError(f"f_max must be > f_min, got f_min={low!r}, f_max={high!r}")
    times = _times(t)

    df = (high - low) / n_components
    freqs = low + (np.arange(n_components) + 0.5) * df
    amplitudes = np.sqrt(2.0 * jonswap_spectrum(freqs, hs=hs, tp=tp, gamma=gamma) * df)
    phases = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, n_components)

    flat = times.ravel()
    out = np.empty_like(flat)
    omega = 2.0 * np.pi * freqs
    for start in range(0, flat.size, _CHUNK):
        block = flat[start : start + _CHUNK]
        # η(t) = Σ aᵢ cos(ωᵢ t + φᵢ)
        out[start : start + _CHUNK] = np.cos(np.outer(block, omega) + phases) @ amplitudes
    return out.reshape(times.shape)
