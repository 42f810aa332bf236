"""System identification of the rig from recorded arrays: each parameter with its uncertainty.

Pure functions on whole records (no I/O, no clock), each returning a small frozen dataclass
with the estimate and its standard error:

- :func:`force_ring` — force-ring calibration ``F = aV + b`` from known weights (7.2.3, eq. 7.2);
- :func:`spring_stiffness` — clock-spring stiffness from ``k_s(θ_M − θ_w) = F·r`` (6.1.3);
- :func:`free_decay` — natural frequency, damping ratio, stiffness and damping of the physical
  substructure from a free decay (A.1–A.2);
- :func:`motor_step` — dead time and first-order lag of the motor from a step (9.2.1, Fig. 9.6);
- :func:`loop_delay_from_decay` — the loop's equivalent (net) delay from a following-mode decay,
  by fitting the delay-differential equation (9.7).

Standard errors come from the covariance of the least-squares problem,
``cov = s²·(JᵀJ)⁻¹`` with ``s² = SSR/(n − p)`` (J the design matrix or the Jacobian at the
optimum), i.e. they assume independent residuals. Where residuals are correlated (model error in
a fitted time series) they understate the uncertainty; the docstrings say so.

:func:`write_rig_config` writes identified values into a TOML configuration file. Bad input
(too few samples, no variation, no oscillation, mismatched lengths) raises
:class:`rthm.config.ConfigError` (a ``ValueError``) with one line saying what is wrong.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg
import scipy.optimize
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from rthm.config import SECTIONS, ConfigError, from_dict, to_toml

__all__ = [
    "DecayFit",
    "DelayFit",
    "ForceRingFit",
    "MotorFit",
    "StiffnessFit",
    "decay_model",
    "force_ring",
    "free_decay",
    "loop_delay_from_decay",
    "motor_step",
    "motor_step_model",
    "simulate_dde",
    "spring_stiffness",
    "write_rig_config",
]

Array = NDArray[np.float64]


# -- input checks --------------------------------------------------------------------------
def _array(name: str, values: ArrayLike, min_len: int) -> Array:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be numbers") from None
    if arr.ndim != 1:
        raise ConfigError(f"{name} must be one-dimensional (got shape {arr.shape})")
    if arr.size < min_len:
        raise ConfigError(f"{name}: too few samples ({arr.size}; at least {min_len} needed)")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} must be finite (found NaN or inf)")
    return arr


def _same_length(names: tuple[str, ...], *arrays: Array) -> None:
    sizes = {a.size for a in arrays}
    if len(sizes) > 1:
        got = ", ".join(f"{n} {a.size}" for n, a in zip(names, arrays, strict=True))
        raise ConfigError(f"{' and '.join(names)} must have the same length (got {got})")


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise ConfigError(f"{name} must be finite and > 0 (got {value!r})")
    return value


def _time_step(t: Array) -> float:
    """The constant sample step of ``t`` [s]; ConfigError if it is not uniform."""
    steps = np.diff(t)
    dt = float(np.mean(steps))
    if not (dt > 0.0 and np.all(steps > 0.0)) or float(np.ptp(steps)) > 1e-6 * dt + 1e-12:
        raise ConfigError("t must be strictly increasing with a constant step")
    return dt


def _covariance(jac: Array, residual: Array) -> Array:
    """``s²·(JᵀJ)⁻¹`` with ``s² = SSR/(n − p)`` (pseudo-inverse if J is rank-deficient)."""
    n, p = jac.shape
    dof = max(n - p, 1)
    s2 = float(residual @ residual) / dof
    return s2 * np.linalg.pinv(jac.T @ jac)


def _se(cov: Array, i: int) -> float:
    return math.sqrt(max(float(cov[i, i]), 0.0))


# -- force ring (7.2.3) --------------------------------------------------------------------
@dataclass(frozen=True)
class ForceRingFit:
    """Force-ring calibration ``F = a·V + b`` (7.2).

    Attributes
    ----------
    a, b : slope [N/V] and offset [N]
    a_se, b_se : their standard errors [N/V], [N]
    residual_rms : rms of ``F − (aV + b)`` [N]
    n : number of (V, F) pairs
    """

    a: float
    b: float
    a_se: float
    b_se: float
    residual_rms: float
    n: int

    def force(self, voltage: ArrayLike) -> Array:
        """Bridge voltage [V] → force [N], F = aV + b (7.2)."""
        return self.a * np.asarray(voltage, dtype=np.float64) + self.b


def _line(
    x: Array, y: Array, *, through_origin: bool
) -> tuple[float, float, float, float, Array]:
    """Ordinary least squares ``y = c₁x + c₀`` → (c₁, c₀, se₁, se₀, residual)."""
    design = x[:, None] if through_origin else np.column_stack([x, np.ones_like(x)])
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    residual = y - design @ coef
    cov = _covariance(design, residual)
    if through_origin:
        return float(coef[0]), 0.0, _se(cov, 0), 0.0, residual
    return float(coef[0]), float(coef[1]), _se(cov, 0), _se(cov, 1), residual


def force_ring(voltages: ArrayLike, forces: ArrayLike) -> ForceRingFit:
    """Calibrate the force ring from known weights: least squares ``F = a·V + b`` (7.2.3, 7.2).

    The forces are the known loads (weights × g) and the independent-variable roles follow the
    thesis: F is regressed on V. Noise on V biases ``|a|`` low by the ratio var(noise)/var(V)
    (errors in variables), so average the voltage over each load before fitting when the bridge
    is noisy.

    Parameters
    ----------
    voltages : array_like
        Bridge voltages [V], at least 3 and not all equal.
    forces : array_like
        Known forces [N], same length.

    Returns
    -------
    ForceRingFit
        ``a`` [N/V], ``b`` [N], their standard errors from the regression covariance, the rms
        residual [N].
    """
    v = _array("voltages", voltages, 3)
    f = _array("forces", forces, 3)
    _same_length(("voltages", "forces"), v, f)
    if float(np.ptp(v)) == 0.0:
        raise ConfigError("voltages do not vary: load the ring with different weights")
    a, b, a_se, b_se, residual = _line(v, f, through_origin=False)  # F = aV + b  (7.2)
    return ForceRingFit(
        a=a, b=b, a_se=a_se, b_se=b_se,
        residual_rms=float(np.sqrt(np.mean(residual**2))), n=int(v.size),
    )


# -- clock spring (6.1.3) ------------------------------------------------------------------
@dataclass(frozen=True)
class StiffnessFit:
    """Clock-spring stiffness from ``k_s(θ_M − θ_w) = F·r`` (6.1.3).

    Attributes
    ----------
    k_s, k_s_se : stiffness and its standard error [N·m/rad]
    offset, offset_se : force at zero deflection and its standard error [N] (0 through the
        origin)
    residual_rms : rms of the force residual [N]
    n : number of points
    through_origin : whether the line was forced through (0, 0)
    r : wheel radius used [m]
    """

    k_s: float
    k_s_se: float
    offset: float
    offset_se: float
    residual_rms: float
    n: int
    through_origin: bool
    r: float

    def force(self, deflection: ArrayLike) -> Array:
        """Deflection θ_M − θ_w [rad] → wire force [N], F = (k_s/r)·Δθ + offset."""
        return self.k_s / self.r * np.asarray(deflection, dtype=np.float64) + self.offset


def spring_stiffness(
    deflection_rad: ArrayLike,
    force_N: ArrayLike,
    r: float,
    *,
    through_origin: bool = False,
) -> StiffnessFit:
    """Clock-spring stiffness from the spring's deflection against the wire force (6.1.3).

    At rest ``k_s(θ_M − θ_w) = F·r``, so ``F = (k_s/r)·Δθ``: the slope of the least-squares line
    of F against Δθ = θ_M − θ_w, times r, is k_s (the thesis: slope 6.9974 N/rad, k_s = 0.3499
    N·m/rad). Record it with the wire held fixed, stepping the motor angle.

    The line has an intercept by default: the zero of Δθ is wherever the motor and wheel encoders
    were zeroed, and the force sensor has an offset of its own; forced through the origin, either
    offset would turn into a slope error. The intercept costs one degree of freedom. Use
    ``through_origin=True`` only when Δθ = 0 is known to be the unloaded spring and F has no
    offset.

    Parameters
    ----------
    deflection_rad : array_like
        ``θ_M − θ_w`` [rad]; measure θ_w too, the wire stretches under load and turns the wheel.
    force_N : array_like
        Wire force [N], same length.
    r : float
        Wheel radius [m].
    through_origin : bool
        Fit ``F = (k_s/r)·Δθ`` without an intercept.

    Returns
    -------
    StiffnessFit
        ``k_s`` [N·m/rad] and its standard error ``r·se(slope)`` from the regression covariance.
    """
    d = _array("deflection", deflection_rad, 3)
    f = _array("force", force_N, 3)
    _same_length(("deflection", "force"), d, f)
    r = _positive("r", r)
    if float(np.ptp(d)) == 0.0:
        raise ConfigError("deflection does not vary: step the motor angle")
    slope, offset, slope_se, offset_se, residual = _line(d, f, through_origin=through_origin)
    return StiffnessFit(
        k_s=slope * r,  # k_s = r·dF/dΔθ  (6.1.3)
        k_s_se=slope_se * r,
        offset=offset, offset_se=offset_se,
        residual_rms=float(np.sqrt(np.mean(residual**2))), n=int(d.size),
        through_origin=through_origin, r=r,
    )


# -- free decay (A.1-A.2) ------------------------------------------------------------------
@dataclass(frozen=True)
class DecayFit:
    """Physical substructure from a free decay (A.1–A.2).

    Attributes
    ----------
    f0, f0_se : undamped natural frequency [Hz]
    f_d, f_d_se : damped natural frequency [Hz]
    zeta, zeta_se : damping ratio from the regression of ln(peak amplitude) on time [-]
    k, k_se : stiffness ``ω0²·m`` [N/m]
    b, b_se : damping coefficient ``2ζω0·m`` [N·s/m]
    m : mass used [kg]
    equilibrium : position the oscillation decays to (unit of x)
    amplitude, phase : of the fitted waveform ``c + A·e^(−σt')·cos(ω_d t' + φ)``, t' = t − t[0]
    zeta_waveform, zeta_waveform_se : ζ from the least-squares waveform fit, a cross-check
    n_peaks : maxima in the regression
    peak_times, peak_amplitudes : those maxima [s] and their heights above equilibrium
    residual_rms : rms of x − waveform fit over the samples kept (unit of x)
    n_outliers : samples left out as outliers (over 5 robust standard deviations off)
    t_start : time of the first sample, the origin of the waveform [s]
    """

    f0: float
    f0_se: float
    f_d: float
    f_d_se: float
    zeta: float
    zeta_se: float
    k: float
    k_se: float
    b: float
    b_se: float
    m: float
    equilibrium: float
    amplitude: float
    phase: float
    zeta_waveform: float
    zeta_waveform_se: float
    n_peaks: int
    peak_times: tuple[float, ...]
    peak_amplitudes: tuple[float, ...]
    residual_rms: float
    n_outliers: int
    t_start: float


def decay_model(t: ArrayLike, fit: DecayFit) -> Array:
    """The fitted waveform ``c + A·e^(−ζω0 t')·cos(ω_d t' + φ)``, t' = t − t_start (A.1)."""
    tt = np.asarray(t, dtype=np.float64) - fit.t_start
    omega_d = 2.0 * math.pi * fit.f_d
    z = fit.zeta_waveform
    sigma = z * omega_d / math.sqrt(1.0 - z**2) if abs(z) < 1.0 else 0.0  # σ = ζω0
    return fit.equilibrium + fit.amplitude * np.exp(-sigma * tt) * np.cos(omega_d * tt + fit.phase)


def _parabola_vertex(x: Array, i: int, half_width: int) -> tuple[float, float]:
    """Sub-sample (index, value) of the extremum at i: vertex of the LS parabola over ±w."""
    w = min(half_width, i, x.size - 1 - i)
    if w < 1:
        return float(i), float(x[i])
    k = np.arange(-w, w + 1, dtype=np.float64)
    c2, c1, c0 = np.polyfit(k, x[i - w : i + w + 1], 2)
    if c2 == 0.0 or abs(c1 / (2.0 * c2)) > w:
        return float(i), float(x[i])
    return i - c1 / (2.0 * c2), c0 - c1**2 / (4.0 * c2)


def _outliers(residual: Array, floor: float, threshold: float = 5.0) -> NDArray[np.bool_]:
    """Samples more than ``threshold`` robust standard deviations (1.4826·MAD) off.

    ``floor`` is the smallest deviation that counts (a clean record's residual is rounding).
    """
    centre = float(np.median(residual))
    scale = 1.4826 * float(np.median(np.abs(residual - centre)))
    return np.asarray(np.abs(residual - centre) > max(threshold * scale, floor))


def _spectral_peak(x: Array, fs: float) -> float:
    """Frequency [Hz] of the largest bin above 0 Hz of the zero-padded periodogram (parabolic).

    No taper: a decay is largest at the start of the record, where a window would be zero.
    """
    n_fft = 1 << max(int(np.ceil(np.log2(8 * x.size))), 4)
    spectrum = np.abs(np.fft.rfft(x - x.mean(), n_fft))
    i = int(np.argmax(spectrum[1:])) + 1
    index, _ = _parabola_vertex(spectrum, i, 1)
    return float(max(index, 1.0) * fs / n_fft)


def _peaks(
    tt: Array, y: Array, fs: float, f_d: float, rel_floor: float
) -> tuple[Array, Array]:
    """Maxima of y (deviation from equilibrium) above ``rel_floor·max|y|``: times, heights."""
    period = fs / f_d  # [samples]
    idx, _ = signal.find_peaks(y, distance=max(1, int(0.75 * period)))
    floor = rel_floor * float(np.max(np.abs(y)))
    idx = idx[y[idx] > floor]
    half_width = max(1, round(0.1 * period))  # ±36° of the oscillation averages noise
    refined = [_parabola_vertex(y, int(i), half_width) for i in idx]
    times = np.array([tt[0] + r[0] / fs for r in refined])
    heights = np.array([r[1] for r in refined])
    keep = heights > 0.0
    return times[keep], heights[keep]


def free_decay(
    t: ArrayLike, x: ArrayLike, m: float, *, rel_floor: float = 0.05
) -> DecayFit:
    """Natural frequency, damping, stiffness and damping coefficient from a free decay (A.1–A.2).

    For ``ẍ + 2ζω0ẋ + ω0²x = 0`` (A.1) released from rest the response is
    ``x = c + A·e^(−ζω0 t)·cos(ω_d t + φ)``, ``ω_d = ω0·√(1 − ζ²)``. The procedure:

    1. ``ω_d`` from the peak of the zero-padded periodogram (parabolic interpolation), refined by
       a least-squares fit of that waveform (c, A, φ, ω_d, σ = ζω0) to the whole record
       (``scipy.optimize.least_squares``); ``se(f_d)`` from its covariance.
    2. ``σ = ζω0`` from the maxima (A.2): ``ln(x_max − c) = ln A₁ − σ(t − t₁)``, the slope of the
       least-squares line of ln peak height over time, each maximum refined by the vertex of a
       parabola over ±1/10 period; ``se(σ)`` from the regression covariance. Maxima below
       ``rel_floor`` of the largest excursion (noise) are ignored.
    3. The damped/undamped relation: ``ω0 = √(ω_d² + σ²)``, ``ζ = σ/ω0``.
    4. ``k = ω0²·m`` and ``b = 2ζω0·m = 2σ·m`` (A.1; the thesis prints ``b_P = 2ζ_Pω0``, which is
       ``b/m``: the mass is missing there). Errors propagate to first order with se(f_d) and
       se(σ) independent; m is taken as exact.

    Outliers (an ultrasound echo off a nearby object, 7.2.1) — samples more than 5 robust
    standard deviations off a 5-point running median, then off the fitted waveform — are left
    out of the fits and replaced by the waveform where maxima are picked.

    Parameters
    ----------
    t : array_like
        Sample times [s], constant step, from the release on.
    x : array_like
        Position (any length unit; k and b are per that unit, use metres).
    m : float
        Oscillating mass [kg].
    rel_floor : float
        Smallest usable peak, relative to the largest excursion, 0 ≤ rel_floor < 1.

    Returns
    -------
    DecayFit

    Raises
    ------
    ConfigError
        Too few samples, a non-uniform time step, or no oscillation: under 2 cycles at the
        spectral peak, a damped cosine explaining under half the variance, or under 3 maxima.
    """
    tt = _array("t", t, 16)
    xx = _array("x", x, 16)
    _same_length(("t", "x"), tt, xx)
    m = _positive("m", m)
    if not 0.0 <= rel_floor < 1.0:
        raise ConfigError(f"rel_floor must be in [0, 1) (got {rel_floor!r})")
    dt = _time_step(tt)
    fs = 1.0 / dt
    if float(np.ptp(xx)) == 0.0:
        raise ConfigError("no oscillation: x is constant")
    tau = tt - tt[0]
    # outliers (an ultrasound echo off a nearby object, 7.2.1): first against a running median,
    # then against the fitted waveform; they are left out of the fits and replaced by the
    # waveform when looking for maxima
    median = np.asarray(signal.medfilt(xx, 5), dtype=np.float64)
    floor = 1e-6 * float(np.ptp(xx))
    bad = _outliers(xx - median, floor)
    f_spec = _spectral_peak(np.where(bad, median, xx), fs)
    duration = float(tau[-1])
    if f_spec * duration < 2.0:
        raise ConfigError(
            f"no oscillation: the spectrum peaks at {f_spec:.3g} Hz, under 2 cycles in "
            f"{duration:.3g} s"
        )

    def design(omega: float, sigma: float) -> Array:
        env = np.exp(-sigma * tau)
        return np.column_stack([np.ones_like(tau), env * np.cos(omega * tau),
                                env * np.sin(omega * tau)])

    # linear start (c, A cos φ, −A sin φ) at the spectral frequency, σ from the peaks about c
    omega = 2.0 * math.pi * f_spec
    good = ~bad
    coef, *_ = np.linalg.lstsq(design(omega, 0.0)[good], xx[good], rcond=None)
    times, heights = _peaks(tt, np.where(bad, median, xx) - coef[0], fs, f_spec, rel_floor)
    sigma0 = 0.0
    if times.size >= 2:
        sigma0 = -float(np.polyfit(times, np.log(heights), 1)[0])
    coef, *_ = np.linalg.lstsq(design(omega, sigma0)[good], xx[good], rcond=None)

    def waveform(p: Array) -> Array:
        c, ca, cb, om, sg = p
        env = np.exp(-sg * tau)
        return np.asarray(c + env * (ca * np.cos(om * tau) + cb * np.sin(om * tau)))

    p = np.array([coef[0], coef[1], coef[2], omega, sigma0])
    for _ in range(2):  # fit, re-flag outliers against the fitted waveform, fit again
        keep = good

        def residual(p: Array, keep: NDArray[np.bool_] = keep) -> Array:
            return (waveform(p) - xx)[keep]

        sol = scipy.optimize.least_squares(residual, p, x_scale="jac", method="lm")
        p = np.asarray(sol.x)
        bad = _outliers(waveform(p) - xx, floor)
        good = ~bad
    c, ca, cb, omega_d, sigma_w = (float(v) for v in p)
    cov_w = _covariance(np.asarray(sol.jac), np.asarray(sol.fun))
    omega_d_se = _se(cov_w, 3)
    sigma_w_se = _se(cov_w, 4)
    if not omega_d > 0.0:
        raise ConfigError("no oscillation: the waveform fit found no positive frequency")
    kept = xx[good]
    explained = 1.0 - float(np.mean(np.asarray(sol.fun) ** 2)) / float(np.var(kept))
    if not explained > 0.5:
        raise ConfigError(
            f"no oscillation: a damped cosine explains {max(explained, 0.0):.0%} of the "
            "variance of x"
        )
    cleaned = np.where(bad, waveform(p), xx)

    # successive maxima about the fitted equilibrium: ln A = ln A₁ − ζω0 (t − t₁)  (A.2)
    times, heights = _peaks(tt, cleaned - c, fs, omega_d / (2.0 * math.pi), rel_floor)
    if times.size < 3:
        raise ConfigError(
            f"no oscillation: {times.size} maxima above the noise floor (at least 3 needed)"
        )
    slope, _, slope_se, _, _ = _line(times, np.log(heights), through_origin=False)
    sigma, sigma_se = -slope, slope_se

    omega0 = math.hypot(omega_d, sigma)  # ω_d = ω0·√(1 − ζ²)
    omega0_se = math.hypot(omega_d * omega_d_se, sigma * sigma_se) / omega0
    zeta = sigma / omega0
    # ζ = σ/√(ω_d² + σ²): ∂ζ/∂σ = ω_d²/ω0³, ∂ζ/∂ω_d = −σω_d/ω0³
    zeta_se = math.hypot(omega_d**2 * sigma_se, sigma * omega_d * omega_d_se) / omega0**3
    omega0_w = math.hypot(omega_d, sigma_w)
    zeta_w = sigma_w / omega0_w
    zeta_w_se = math.hypot(omega_d**2 * sigma_w_se, sigma_w * omega_d * omega_d_se) / omega0_w**3
    two_pi = 2.0 * math.pi
    return DecayFit(
        f0=omega0 / two_pi, f0_se=omega0_se / two_pi,
        f_d=omega_d / two_pi, f_d_se=omega_d_se / two_pi,
        zeta=zeta, zeta_se=zeta_se,
        k=omega0**2 * m, k_se=2.0 * omega0 * m * omega0_se,  # k = ω0²·m  (A.1)
        b=2.0 * sigma * m, b_se=2.0 * m * sigma_se,  # b = 2ζω0·m = 2σ·m
        m=m, equilibrium=c, amplitude=math.hypot(ca, cb), phase=math.atan2(-cb, ca),
        zeta_waveform=zeta_w, zeta_waveform_se=zeta_w_se,
        n_peaks=int(times.size),
        peak_times=tuple(float(v) for v in times),
        peak_amplitudes=tuple(float(v) for v in heights),
        residual_rms=float(np.sqrt(np.mean(np.asarray(sol.fun) ** 2))),
        n_outliers=int(np.count_nonzero(bad)),
        t_start=float(tt[0]),
    )


# -- motor step (9.2.1) --------------------------------------------------------------------
@dataclass(frozen=True)
class MotorFit:
    """Dead time and first-order lag of the position-controlled motor (9.2.1, Fig. 9.6).

    Attributes
    ----------
    dead_time, dead_time_se : time from the command step to the first motion [s]
    lag, lag_se : time constant of the first-order lag after the dead time [s]
    step_time : time of the first sample showing the new command [s]
    initial, final : angles before and after the step [rad]
    speed_max : slew limit used in the model [rad/s] (None: none)
    residual_rms : rms of angle − model [rad]
    n : samples fitted
    """

    dead_time: float
    dead_time_se: float
    lag: float
    lag_se: float
    step_time: float
    initial: float
    final: float
    speed_max: float | None
    residual_rms: float
    n: int


def _step_response(
    u: Array, dead_time: float, lag: float, initial: float, final: float,
    speed_max: float | None,
) -> Array:
    """Dead time, then a first-order lag (optionally slew-limited), at times u after the step."""
    s = u - dead_time  # time since the motion started
    delta = final - initial
    y = np.full_like(u, initial)
    moving = s > 0.0
    sm = s[moving]
    if speed_max is None or abs(delta) <= speed_max * lag:
        # θ = θ0 + Δ·(1 − e^(−s/τ))
        y[moving] = initial + delta * -np.expm1(-sm / lag)
        return y
    # slew-limited: ramp at v_max until the error is v_max·τ, then the lag's exponential
    sign = math.copysign(1.0, delta)
    t_ramp = (abs(delta) - speed_max * lag) / speed_max
    ramp = sm <= t_ramp
    y_moving = np.where(
        ramp,
        initial + sign * speed_max * sm,
        final - sign * speed_max * lag * np.exp(-(sm - t_ramp) / lag),
    )
    y[moving] = y_moving
    return y


def motor_step_model(t: ArrayLike, fit: MotorFit) -> Array:
    """The fitted step response at times ``t`` [rad]."""
    u = np.asarray(t, dtype=np.float64) - fit.step_time
    return _step_response(u, fit.dead_time, fit.lag, fit.initial, fit.final, fit.speed_max)


def motor_step(
    t: ArrayLike,
    command: ArrayLike,
    angle: ArrayLike,
    *,
    speed_max: float | None = None,
) -> MotorFit:
    """Fit a dead time and a first-order lag to a motor step response (9.2.1, Fig. 9.6).

    Model, with ``t_s`` the first sample showing the new command and ``s = t − t_s − d``::

        θ(t) = θ0                          s ≤ 0   (dead time d: nothing moves)
        θ(t) = θ0 + (θ1 − θ0)(1 − e^(−s/τ))  s > 0   (first-order lag τ)

    With ``speed_max`` (the drive's slew limit, when the step is large enough to hit it:
    ``|θ1 − θ0|/τ > v_max``) the motion ramps at v_max until the remaining error is ``v_max·τ``
    and then follows the lag's exponential. The model is evaluated in closed form at the sample
    times; d, τ, θ0, θ1 are fitted by ``scipy.optimize.least_squares`` from a guess read off the
    record (first motion above 2 % of the step, 63 % rise). Standard errors from the
    covariance at the optimum; quantisation residuals are not independent, so take them as a
    lower bound. The dead time is resolved well below the sample period when the rise spans
    several samples.

    Parameters
    ----------
    t : array_like
        Sample times [s], increasing.
    command : array_like
        Commanded angle at each sample [rad]: one step (trim the record around it).
    angle : array_like
        Measured motor angle [rad].
    speed_max : float, optional
        Slew limit of the drive [rad/s].

    Returns
    -------
    MotorFit
    """
    tt = _array("t", t, 8)
    cmd = _array("command", command, 8)
    ang = _array("angle", angle, 8)
    _same_length(("t", "command", "angle"), tt, cmd, ang)
    if np.any(np.diff(tt) <= 0.0):
        raise ConfigError("t must be strictly increasing")
    if speed_max is not None:
        speed_max = _positive("speed_max", speed_max)
    change = np.flatnonzero(np.abs(cmd - cmd[0]) > 1e-9 * max(1.0, float(np.max(np.abs(cmd)))))
    if change.size == 0:
        raise ConfigError("command has no step")
    i = int(change[0])
    after = cmd[i:]
    step = float(cmd[i] - cmd[0])
    if float(np.ptp(after)) > 1e-6 * abs(step):
        raise ConfigError("command must hold one step: trim the record around it")
    if i < 2 or tt.size - i < 6:
        raise ConfigError("too few samples before or after the command step")
    t_s = float(tt[i])
    u = tt - t_s
    theta0 = float(np.mean(ang[:i]))
    n_tail = max(3, (tt.size - i) // 10)
    theta1 = float(np.mean(ang[-n_tail:]))
    delta = theta1 - theta0
    if abs(delta) <= 0.0 or abs(delta) < 0.05 * abs(step):
        raise ConfigError("the motor did not follow the step (no motion in angle)")
    progress = (ang - theta0) / delta
    moved = np.flatnonzero((progress > 0.02) & (u >= 0.0))
    risen = np.flatnonzero((progress > 1.0 - math.exp(-1.0)) & (u >= 0.0))
    if moved.size == 0 or risen.size == 0:
        raise ConfigError("the motor did not follow the step (no motion after it)")
    span = float(u[-1])
    d0 = max(float(u[moved[0]]) - float(np.mean(np.diff(tt))), 0.0)
    tau0 = min(max(float(u[risen[0]]) - d0, 1e-4), span)

    def residual(p: Array) -> Array:
        return _step_response(u, p[0], p[1], p[2], p[3], speed_max) - ang

    scale = max(abs(delta), 1e-12)
    sol = scipy.optimize.least_squares(
        residual, np.array([d0, tau0, theta0, theta1]),
        bounds=([0.0, 1e-6, -np.inf, -np.inf], [span, span, np.inf, np.inf]),
        x_scale=np.array([max(tau0, 1e-3), max(tau0, 1e-3), scale, scale]),
    )
    dead, lag, th0, th1 = (float(v) for v in sol.x)
    cov = _covariance(np.asarray(sol.jac), np.asarray(sol.fun))
    return MotorFit(
        dead_time=dead, dead_time_se=_se(cov, 0), lag=lag, lag_se=_se(cov, 1),
        step_time=t_s, initial=th0, final=th1, speed_max=speed_max,
        residual_rms=float(np.sqrt(np.mean(np.asarray(sol.fun) ** 2))), n=int(tt.size),
    )


# -- loop delay from a following-mode decay (9.4, eq. 9.7) ---------------------------------
@dataclass(frozen=True)
class DelayFit:
    """Net loop delay from a following-mode decay, fitted with the DDE (9.7).

    Attributes
    ----------
    h, h_se : net delay of the wheel-angle path after prediction, and its standard error [s]
    equilibrium : position the decay settles at (unit of x)
    release : position at the release, t[0] (unit of x)
    added_damping : the damping ratio h adds by (12.3), ``h·k_s/(2r²ω0m)`` [-]
    residual_rms : rms of x − DDE solution (unit of x)
    cost_curve : (h, rms residual) of the initial grid search, for plots
    at_bound : h ended within 1 % of the search interval from a bound (the true delay may lie
        outside it; over-prediction gives h ≈ 0)
    m, k_P, zeta_P, k_s, r : model parameters used
    n : samples fitted
    """

    h: float
    h_se: float
    equilibrium: float
    release: float
    added_damping: float
    residual_rms: float
    cost_curve: tuple[tuple[float, float], ...]
    at_bound: bool
    m: float
    k_P: float
    zeta_P: float
    k_s: float
    r: float
    n: int


_DDE_MAX_STEP = 0.002  # [s] integration step of the DDE, at most


def _dde_unit(
    n_out: int, dt: float, *, h: float, m: float, k_P: float, zeta_P: float, k_s: float,
    r: float,
) -> Array:
    """Deviation y(t) from equilibrium of (9.7), released from y = 1 with y = 1 before t = 0.

    ``ÿ + 2ζω0ẏ + ω0²y = a·d``, ``d = y(t − h) − y(t)``, ``a = k_s/(r²m)``: the state
    ``z = [y, ẏ]`` obeys ``ż = A z + B d``. Each step δ is discretised exactly for an input
    linear over the step (first-order hold): ``z⁺ = Φz + Γ0 d_k + Γ1 d_{k+1}``, from the matrix
    exponential of ``[[A, B, 0], [0, 0, 1], [0, 0, 0]]·δ``. The delayed value is read from the
    history buffer by linear interpolation. ``d_{k+1}`` holds the unknown y_{k+1} (and, when
    h < δ, so does its delayed part); the step is linear in it and solves for it. Holding the
    difference d rather than y(t − h) keeps the interpolation error proportional to ω·h: h = 0
    is the exact discretisation of the undelayed oscillator.
    """
    sub = max(1, math.ceil(dt / _DDE_MAX_STEP - 1e-9))
    delta = dt / sub
    omega0_sq = k_P / m
    a = k_s / (r**2 * m)
    two_zw = 2.0 * zeta_P * math.sqrt(omega0_sq)
    big = np.zeros((4, 4))
    big[0, 1] = 1.0
    big[1, 0] = -omega0_sq
    big[1, 1] = -two_zw
    big[1, 2] = a
    big[2, 3] = 1.0
    e = scipy.linalg.expm(big * delta)
    phi = e[:2, :2]
    g1 = e[:2, 3] / delta  # multiplies d_{k+1}
    g0 = e[:2, 2] - g1  # multiplies d_k
    lag = h / delta
    j = math.floor(lag)
    beta = lag - j  # h = (j + β)δ
    n_fine = (n_out - 1) * sub + 1
    pad = j + 2  # y(t ≤ 0) = 1: the constant history, stored ahead of the record
    y = [1.0] * (pad + n_fine)  # a list: scalar indexing in the loop is faster than numpy's
    p00, p01, p10, p11 = float(phi[0, 0]), float(phi[0, 1]), float(phi[1, 0]), float(phi[1, 1])
    a0, a1 = float(g0[0]), float(g0[1])
    b0, b1 = float(g1[0]), float(g1[1])
    w_old, w_new = beta, 1.0 - beta
    # d_{k+1} = known + c_new·y_{k+1}: c_new = −1, or −β when y(t_{k+1} − h) needs y_{k+1}
    c_new = -beta if j == 0 else -1.0
    denom = 1.0 - b0 * c_new
    yk, vk = 1.0, 0.0
    for k in range(pad, pad + n_fine - 1):
        # y(t_k − h), between samples k − j − 1 (weight β) and k − j (weight 1 − β)
        d_k = w_new * y[k - j] + w_old * y[k - j - 1] - yk
        known = w_old * yk if j == 0 else w_new * y[k + 1 - j] + w_old * y[k - j]
        y_new = (p00 * yk + p01 * vk + a0 * d_k + b0 * known) / denom
        d_next = known + c_new * y_new
        vk = p10 * yk + p11 * vk + a1 * d_k + b1 * d_next
        yk = y_new
        if not abs(yk) < 1e6:  # unstable for this h: no point integrating further
            y[k + 1 :] = [1e6] * (pad + n_fine - k - 1)
            break
        y[k + 1] = yk
    return np.asarray(y[pad::sub], dtype=np.float64)


def simulate_dde(
    t: ArrayLike,
    *,
    h: float,
    m: float,
    k_P: float,
    zeta_P: float,
    k_s: float,
    r: float,
    F0: float = 0.0,
    x0: float,
) -> Array:
    """Solve the following-mode decay (9.7) at the uniform times ``t``, released at t[0].

    ``m·ẍ + 2ζ_P√(k_P m)·ẋ + k_P·(x − F0/k_P) = −(k_s/r²)(x(t) − x(t − h))``, with the mass held
    at ``x0`` before the release (constant history) and released from rest. In rthm's
    convention (x grows toward the wheel, 6.1) the pretension F0 pulls the equilibrium to
    ``x = F0/k_P``; the thesis writes ``−F0/m_P`` with x positive the other way. The delay term
    is what the wheel-angle path leaves when it lags by h: the force error
    ``(k_s/r)(θ_w(t) − θ_w(t−h))`` with ``θ_w = x/r`` (9.4).

    Parameters
    ----------
    t : array_like
        Uniform sample times [s].
    h : float
        Delay [s], ≥ 0.
    m, k_P, zeta_P : float
        Moving mass [kg], stiffness [N/m], damping ratio [-] of the physical substructure.
    k_s, r : float
        Clock-spring stiffness [N·m/rad] and wheel radius [m].
    F0 : float
        Pretension [N].
    x0 : float
        Position at and before the release [m].

    Returns
    -------
    numpy.ndarray
        x(t) [m].
    """
    tt = _array("t", t, 2)
    dt = _time_step(tt)
    if not (math.isfinite(h) and h >= 0.0):
        raise ConfigError(f"h must be finite and >= 0 (got {h!r})")
    x_eq = F0 / _positive("k_P", k_P)
    unit = _dde_unit(tt.size, dt, h=h, m=_positive("m", m), k_P=k_P, zeta_P=zeta_P,
                     k_s=_positive("k_s", k_s), r=_positive("r", r))
    return x_eq + (x0 - x_eq) * unit


def loop_delay_from_decay(
    t: ArrayLike,
    x: ArrayLike,
    *,
    m: float,
    k_P: float,
    zeta_P: float,
    k_s: float,
    r: float,
    F0: float = 0.0,
    x0: float | None = None,
    fit_equilibrium: bool = True,
    bounds: tuple[float, float] = (0.0, 0.1),
) -> DelayFit:
    """Equivalent delay of the loop from a decay in following mode, by fitting (9.7).

    The DDE ``ẍ + 2ζ_Pω0ẋ + ω0²(x − x_eq) = −(k_s/(r²m))(x(t) − x(t − h))`` (9.7; see
    :func:`simulate_dde` for the sign of F0) is solved for each trial h with a fixed-step
    first-order-hold integration and a history buffer (scipy has no DDE solver), and h minimises
    the squared error to the measured decay: a grid over ``bounds`` (every 2.5 ms), then a
    bounded scalar search (Brent) around the best grid point. The DDE is linear, so for each h
    the equilibrium and the release amplitude enter linearly and are solved for by least
    squares (variable projection): an offset in the position sensor or the wheel's friction
    does not bias h. ``se(h)`` is from the covariance of the full problem (h, equilibrium,
    amplitude) at the optimum; the residuals of a real decay are correlated, so it is a lower
    bound.

    What h measures: the delay that, in the wheel-angle path of the feedforward (8.2), produces
    the observed decay — the loop's equivalent delay (sampling T/2, computation, motor dead time,
    the lag's phase delay at f0) minus what the predictor extrapolates, i.e. the *net* delay
    after prediction (the thesis: h ≈ 0.005 s with 0.04 s prediction, 0.045 s in total). Any
    other damping the DDE does not model (friction on the wheel) is lumped into it. A net
    advance (over-prediction) makes (9.7) an advanced equation that cannot be fitted: a record
    whose last fifth swings as much as its first (within 1 %) is refused; a marginal one gives
    h near the lower bound with ``at_bound`` True.

    Parameters
    ----------
    t, x : array_like
        Uniform sample times [s] from the release on, and the mass position [m].
    m : float
        Moving mass [kg]: m_P, plus the wheel's J_w/r² when the wheel rides with the mass.
    k_P, zeta_P : float
        Stiffness [N/m] and damping ratio [-] of the physical substructure (from
        :func:`free_decay`).
    k_s, r : float
        Clock-spring stiffness [N·m/rad], wheel radius [m].
    F0 : float
        Pretension [N]; sets the equilibrium F0/k_P only when ``fit_equilibrium`` is False.
    x0 : float, optional
        Release position [m]; fitted (as a linear parameter) when None.
    fit_equilibrium : bool
        Fit the equilibrium instead of taking F0/k_P.
    bounds : (float, float)
        Search interval of h [s], 0 ≤ lower < upper.

    Returns
    -------
    DelayFit
    """
    tt = _array("t", t, 16)
    xx = _array("x", x, 16)
    _same_length(("t", "x"), tt, xx)
    dt = _time_step(tt)
    m, k_P, k_s, r = (_positive(n, v) for n, v in (("m", m), ("k_P", k_P), ("k_s", k_s),
                                                    ("r", r)))
    if not (math.isfinite(zeta_P) and zeta_P >= 0.0):
        raise ConfigError(f"zeta_P must be finite and >= 0 (got {zeta_P!r})")
    lo, hi = (float(v) for v in bounds)
    if not (0.0 <= lo < hi and math.isfinite(hi)):
        raise ConfigError(f"bounds must satisfy 0 <= lower < upper (got {bounds!r})")
    if float(np.ptp(xx)) == 0.0:
        raise ConfigError("no decay: x is constant")
    fifth = max(2, xx.size // 5)
    if float(np.ptp(xx[-fifth:])) >= 0.99 * float(np.ptp(xx[:fifth])):
        raise ConfigError(
            "no decay: the oscillation does not decay (a net advance from over-prediction, or a "
            "limit cycle), which (9.7) with h >= 0 cannot fit"
        )
    x_eq_fixed = F0 / k_P
    params = {"m": m, "k_P": k_P, "zeta_P": zeta_P, "k_s": k_s, "r": r}

    def solve(h: float) -> tuple[Array, Array, float, float]:
        """(unit response, residual, equilibrium, release) with the linear parameters solved."""
        unit = _dde_unit(tt.size, dt, h=h, **params)
        # x = x_eq + (x_release − x_eq)·y = x_eq·(1 − y) + x_release·y
        if fit_equilibrium and x0 is None:
            design = np.column_stack([1.0 - unit, unit])
            coef, *_ = np.linalg.lstsq(design, xx, rcond=None)
            x_eq, x_rel = float(coef[0]), float(coef[1])
        elif fit_equilibrium:
            assert x0 is not None
            base = 1.0 - unit
            denom = float(base @ base)
            x_eq = float(base @ (xx - x0 * unit)) / denom if denom > 0.0 else x_eq_fixed
            x_rel = x0
        elif x0 is None:
            denom = float(unit @ unit)
            x_eq = x_eq_fixed
            x_rel = float(unit @ (xx - x_eq * (1.0 - unit))) / denom
        else:
            x_eq, x_rel = x_eq_fixed, x0
        model = x_eq * (1.0 - unit) + x_rel * unit
        return unit, model - xx, x_eq, x_rel

    def cost(h: float) -> float:
        res = solve(h)[1]
        return float(res @ res)

    grid = np.linspace(lo, hi, max(3, math.ceil((hi - lo) / 0.0025) + 1))
    costs = np.array([cost(float(h)) for h in grid])
    i = int(np.argmin(costs))
    a_, b_ = float(grid[max(i - 1, 0)]), float(grid[min(i + 1, grid.size - 1)])
    opt = scipy.optimize.minimize_scalar(
        cost, bounds=(a_, b_), method="bounded", options={"xatol": 1e-6}
    )
    h = float(opt.x) if float(opt.fun) <= float(costs[i]) else float(grid[i])
    unit, res, x_eq, x_rel = solve(h)
    # covariance of (h, x_eq, x_release): Jacobian columns ∂x/∂h (central difference), ∂x/∂x_eq,
    # ∂x/∂x_release (only those that were fitted)
    eps = 1e-4
    h_lo, h_hi = max(h - eps, 0.0), h + eps
    d_unit = (_dde_unit(tt.size, dt, h=h_hi, **params)
              - _dde_unit(tt.size, dt, h=h_lo, **params)) / (h_hi - h_lo)
    cols = [(x_rel - x_eq) * d_unit]
    if fit_equilibrium:
        cols.append(1.0 - unit)
    if x0 is None:
        cols.append(unit)
    cov = _covariance(np.column_stack(cols), res)
    omega0 = math.sqrt(k_P / m)
    tol = 0.01 * (hi - lo)
    return DelayFit(
        h=h, h_se=_se(cov, 0), equilibrium=x_eq, release=x_rel,
        added_damping=h * k_s / (2.0 * r**2 * omega0 * m),  # (12.3)
        residual_rms=float(np.sqrt(np.mean(res**2))),
        cost_curve=tuple(
            (float(g), math.sqrt(float(c) / tt.size)) for g, c in zip(grid, costs, strict=True)
        ),
        at_bound=h <= lo + tol or h >= hi - tol,
        m=m, k_P=k_P, zeta_P=zeta_P, k_s=k_s, r=r, n=int(tt.size),
    )


# -- configuration file --------------------------------------------------------------------
def write_rig_config(path: Path | str, updates: Mapping[str, float]) -> Path:
    """Write identified values into a TOML configuration file's ``[rig]`` table.

    The file is created if missing; other tables and keys are kept (comments are not: the file
    is rewritten by :func:`rthm.config.to_toml`, with each key's unit as a comment). A key
    without a dot goes to ``[rig]``; a dotted key (``predictor.horizon``) to its own table. The
    result is validated as an rthm configuration before anything is written, and written
    atomically (temporary file, then rename).

    Parameters
    ----------
    path : path-like
        The TOML file.
    updates : mapping
        ``{"k_s": 0.35, "force_cal_a": -47.3, ...}``.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    path = Path(path)
    data: dict[str, dict[str, Any]] = {}
    if path.exists():
        try:
            loaded = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read it as TOML: {exc}") from None
        for name, table in loaded.items():
            if not isinstance(table, dict):
                raise ConfigError(f"{path}: top-level key {name!r} is not a table")
            data[name] = dict(table)
    for key, value in updates.items():
        section, _, name = key.rpartition(".")
        section = section or "rig"
        if section not in SECTIONS:
            raise ConfigError(f"unknown section [{section}] for {key!r}")
        known = {f.name for f in dataclasses.fields(SECTIONS[section])}
        if name not in known:
            raise ConfigError(f"unknown key {section}.{name}")
        data.setdefault(section, {})[name] = float(value)
    from_dict(data)  # validate: ranges and cross-key checks, before writing anything
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("# rig configuration, updated by rthm identify\n" + to_toml(data))
    os.replace(tmp, path)
    return path
