"""Closed forms the thesis uses to predict what a test will show, and their figures.

Pure functions of the rig, loop and predictor parameters: delay as added damping (12.3), the
coupled modes of the baseline (Fig. 5.1a) and of wheel and mass (10.4), the frequency response of
the polynomial predictor (9.6) and of the force-actuation loop (Fig. 8.3). ``analysis_summary``
and ``analysis_figures`` evaluate them for one resolved configuration.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import scipy.linalg
import scipy.optimize
from numpy.typing import ArrayLike

from rthm.blocks.predictor import polynomial_weights
from rthm.blocks.scaling import FroudeScale
from rthm.results.figures import layout
from rthm.runtime import models

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt

__all__ = [
    "SUMMARY_FIELDS",
    "analysis_figures",
    "analysis_summary",
    "coupled_frequencies",
    "delay_damping",
    "force_tracking_response",
    "predictor_error",
    "wheel_mass_mode",
]

#: Frequencies [Hz] at which ``analysis_summary`` reports the predictor's gain and phase error.
PREDICTOR_CHECK_FREQS = (0.1, 0.5, 1.0, 2.0, 3.0)

#: Unit and meaning of every key ``analysis_summary`` returns, in the order to show them.
SUMMARY_FIELDS: dict[str, tuple[str, str]] = {
    "pure_delay": (
        "s",
        "pure delay of the local (θ_w feedforward) path: T/2 + computation + motor dead time",
    ),
    "network_round_trip": (
        "s",
        "2 × network.delay; on the substructure path only, compensated by horizon + measured age",
    ),
    "lag_delay": ("s", "phase delay of the motor lag at f0_P, φ/ω0 (9.1)"),
    "equivalent_delay": ("s", "equivalent delay at f0_P, h_eq = φ/ω0 + h (9.1)"),
    "damping_physical": ("–", "damping ratio of the physical substructure ζ_P"),
    "damping_added_no_prediction": (
        "–",
        "added damping at the equivalent delay, no prediction (12.3)",
    ),
    "horizon": ("s", "configured predictor horizon"),
    "net_delay": ("s", "equivalent delay − horizon"),
    "damping_added": ("–", "added damping at the net delay (12.3); negative: energy fed in"),
    "damping_total": ("–", "ζ_P + added damping; negative means unstable"),
    "stable": ("", "ζ_P + added damping > 0"),
    "horizon_stability_limit": ("s", "horizon at which the added damping reaches −ζ_P"),
    "coupled_frequencies": ("Hz", "natural frequencies of the baseline, Fig. 5.1a"),
    "wheel_mass_mode": ("Hz", "coupled wheel + mass mode, motor disabled (10.4)"),
    "predictor_freqs": ("Hz", "frequencies of the predictor check"),
    "predictor_gain": ("–", "predictor gain |H| at those frequencies"),
    "predictor_phase_error": ("deg", "predictor phase error ∠H − ωh at those frequencies"),
    "tracking_bandwidth": ("Hz", "−3 dB bandwidth of F/F_ref (8.3.2); null if none below 100 Hz"),
    "mode_frequencies": ("Hz", "each mode's frequency in the loop (hybrid_modes: the predictor, "
                         "the delays, the motor lag, the wheel's inertia and its viscous "
                         "friction left uncompensated; Coulomb friction left out)"),
    "mode_frequency_shifts": ("–", "each mode's frequency in the loop relative to the "
                              "baseline's, minus 1"),
    "mode_damping": ("–", "each mode's damping ratio in the loop; negative means unstable"),
    "mode_damping_added": ("–", "each mode's damping ratio in the loop minus the baseline's"),
}

_DEFAULTS: dict[str, dict[str, float]] = {
    "rig": {
        "m_P": 1.84,
        "k_P": 20.098,
        "zeta_P": 0.0003,
        "k_s": 0.3499,
        "r": 0.05,
        "J_w": 1.875e-4,
        "motor_dead_time": 0.019,
        "motor_lag": 0.013,
        "friction_coulomb": 1.0e-3,
        "friction_viscous": 2.0e-4,
    },
    "loop": {"period": 0.02, "computation_delay": 0.004},
    "network": {"delay": 0.0},
    "predictor": {"degree": 3, "samples": 6, "horizon": 0.046},
    "controller": {"kp": 0.0, "ki": 0.0, "kd": 0.0, "derivative_tau": 0.01,
                   "friction_coulomb": 0.0, "friction_viscous": 0.0},
    "substructure": {"m_N": 0.5, "f0_N": 0.1, "zeta_N": 0.002, "scale": 1.0},
}

_BODE_FREQS = np.logspace(-2.0, 1.0, 600)
_BANDWIDTH_SEARCH_MAX = 100.0


def delay_damping(*, h: float, k_s: float, r: float, m_P: float, f0: float) -> float:
    """Damping ratio a loop delay adds to the physical mass (12.3).

    A delay ``h`` in the wheel-angle path leaves a force error ``(k_s/r²)(x(t) − x(t−h)) ≈
    (h k_s/r²)·ẋ`` (9.7), a viscous damper of coefficient ``h k_s/r²``, so

        ζ_added = h·k_s / (2 r² ω0 m_P),   ω0 = 2π f0                 (12.3)

    Parameters
    ----------
    h : float
        Net delay [s]; negative when the predictor over-predicts.
    k_s : float
        Clock-spring stiffness [N·m/rad].
    r : float
        Wheel radius [m].
    m_P : float
        Physical mass [kg].
    f0 : float
        Natural frequency of the physical substructure [Hz].

    Returns
    -------
    float
        Added damping ratio [–]; negative means energy is fed into the mass.
    """
    omega0 = 2.0 * math.pi * f0
    return h * k_s / (2.0 * r**2 * omega0 * m_P)  # (12.3)


def coupled_frequencies(*, m_P: float, k_P: float, m_N: float, k_N: float) -> np.ndarray:
    """Undamped natural frequencies of the two-mass baseline of Fig. 5.1a.

    Solves ``K φ = ω² M φ`` with ``M = diag(m_P, m_N)`` and
    ``K = [[k_P + k_N, −k_N], [−k_N, k_N]]`` (the physical mass hangs on ``k_P``, the numerical
    mass on ``k_N`` below it, 5.1–5.2).

    Parameters
    ----------
    m_P, m_N : float
        Physical and numerical masses [kg].
    k_P, k_N : float
        Physical and numerical stiffnesses [N/m].

    Returns
    -------
    numpy.ndarray
        The two natural frequencies [Hz], ascending.
    """
    mass = np.diag([m_P, m_N])
    stiffness = np.array([[k_P + k_N, -k_N], [-k_N, k_N]])
    omega_sq = scipy.linalg.eigh(stiffness, mass, eigvals_only=True)  # det(K − ω²M) = 0
    return np.sort(np.sqrt(np.clip(omega_sq, 0.0, None)) / (2.0 * math.pi))


def wheel_mass_mode(*, k_P: float, k_s: float, r: float, m_P: float, m_w_eff: float) -> float:
    """Frequency of the mass and wheel moving together on the stiff wire, motor held (10.4).

        f = (1/2π) √((k_P + k_s/r²) / (m_P + m_w,eff))                   (10.4)

    Parameters
    ----------
    k_P : float
        Physical stiffness [N/m].
    k_s : float
        Clock-spring stiffness [N·m/rad]; ``k_s/r²`` is its translational stiffness [N/m].
    r : float
        Wheel radius [m].
    m_P : float
        Physical mass [kg].
    m_w_eff : float
        Wheel inertia as a mass at the wire, ``J_w/r²`` [kg] (the thesis used the wheel mass).

    Returns
    -------
    float
        Natural frequency [Hz].
    """
    return math.sqrt((k_P + k_s / r**2) / (m_P + m_w_eff)) / (2.0 * math.pi)  # (10.4)


def predictor_error(
    *, degree: int, samples: int, horizon: float, dt: float, freqs: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Gain and phase error of the fixed-step polynomial predictor (9.6).

    With a constant step the least-squares fit is the FIR filter ``ŷ(t_n + h) = Σ_k w_k
    y[n − (m−1−k)]`` (weights from ``polynomial_weights``, oldest first), so for ``y = e^{jωt}``

        H(e^{jωT}) = Σ_k w_k e^{−jω(m−1−k)T},   ideal: H = e^{jωh}

    Parameters
    ----------
    degree : int
        Polynomial degree n.
    samples : int
        Number of samples m in the fit.
    horizon : float
        Prediction horizon h [s].
    dt : float
        Sample period T [s].
    freqs : array_like
        Frequencies [Hz], ascending for a meaningful unwrap.

    Returns
    -------
    gain : numpy.ndarray
        ``|H|`` [–]; 1 for an ideal predictor.
    phase_error : numpy.ndarray
        ``∠H − ωh`` [deg], unwrapped along ``freqs``; 0 for an ideal predictor, positive when the
        predictor leads more than ``h``.
    """
    f = np.asarray(freqs, dtype=float)
    omega = 2.0 * np.pi * f.ravel()
    weights = np.asarray(polynomial_weights(degree, samples, horizon, dt), dtype=float)
    lags = (samples - 1 - np.arange(samples)) * dt  # age of each sample [s], oldest first
    response = np.exp(-1j * np.outer(omega, lags)) @ weights  # H(e^{jωT})
    error = response * np.exp(-1j * omega * horizon)  # H·e^{−jωh}: 1 when ideal
    phase = np.unwrap(np.angle(error)) if error.size else np.angle(error)
    return np.abs(response).reshape(f.shape), np.degrees(phase).reshape(f.shape)


def force_tracking_response(
    freqs: ArrayLike,
    *,
    dead_time: float,
    lag: float,
    sampling_period: float,
    computation_delay: float,
    k_s: float,
    r: float,
    kp: float = 0.0,
    ki: float = 0.0,
    kd: float = 0.0,
    derivative_tau: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop frequency responses of the force actuation (Fig. 8.3).

    Motor, position loop and loop delays as one block, the sampling taken as a pure delay of half
    the period (9.2.1):

        G(s) = e^{−s(dead_time + computation_delay + T/2)} / (lag·s + 1)

    PID on the force error in rad/N, ``C(s) = kp + ki/s + kd·s/(derivative_tau·s + 1)``; the
    command is feedforward (8.2) plus feedback (8.3), the force is the spring law (8.1):

        θ_M = G·(F_ref·r/k_s + θ_w + C·(F_ref − F)),   F = (k_s/r)(θ_M − θ_w)

    so that

        T_ref  = F/F_ref = G(1 + (k_s/r)C) / (1 + (k_s/r)GC)      [–]
        T_dist = F/θ_w  = (k_s/r)(G − 1) / (1 + (k_s/r)GC)        [N/rad]

    Parameters
    ----------
    freqs : array_like
        Frequencies [Hz]; must be non-zero where ``ki ≠ 0``.
    dead_time : float
        Motor dead time [s].
    lag : float
        Motor first-order lag time constant [s].
    sampling_period : float
        Loop period T [s].
    computation_delay : float
        Computation delay [s].
    k_s : float
        Clock-spring stiffness [N·m/rad].
    r : float
        Wheel radius [m].
    kp, ki, kd : float
        PID gains [rad/N], [rad/(N·s)], [rad·s/N].
    derivative_tau : float
        Time constant of the derivative filter [s].

    Returns
    -------
    T_ref : numpy.ndarray
        Complex response from force reference to applied force [–].
    T_dist : numpy.ndarray
        Complex response from wheel angle (the disturbance) to applied force [N/rad].
    """
    f = np.asarray(freqs, dtype=float)
    if ki != 0.0 and np.any(f == 0.0):
        raise ValueError("force_tracking_response: f = 0 is a pole of the integral term")
    s = 2j * np.pi * f
    delay = dead_time + computation_delay + sampling_period / 2.0  # sampling as a T/2 delay
    plant = np.exp(-s * delay) / (lag * s + 1.0)  # G(s)
    with np.errstate(divide="ignore", invalid="ignore"):
        integral = ki / s if ki != 0.0 else np.zeros_like(s)
    control = kp + integral + kd * s / (derivative_tau * s + 1.0)  # C(s) [rad/N]
    gain = k_s / r  # [N/rad]
    loop = 1.0 + gain * plant * control
    t_ref = plant * (1.0 + gain * control) / loop
    t_dist = gain * (plant - 1.0) / loop
    return t_ref, t_dist


def _section(config: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    section = config.get(name)
    return section if isinstance(section, Mapping) else {}


def _param(config: Mapping[str, Any], section: str, key: str) -> float:
    value = _section(config, section).get(key, _DEFAULTS[section][key])
    try:
        return float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{section}.{key} must be a number, got {value!r}") from exc


class _Params:
    """The configuration values the closed forms need, with the thesis defaults."""

    def __init__(self, config: Mapping[str, Any]) -> None:
        p = _param
        self.m_P = p(config, "rig", "m_P")
        self.k_P = p(config, "rig", "k_P")
        self.f0_P = math.sqrt(self.k_P / self.m_P) / (2.0 * math.pi)
        self.zeta_P = p(config, "rig", "zeta_P")
        self.k_s = p(config, "rig", "k_s")
        self.r = p(config, "rig", "r")
        self.J_w = p(config, "rig", "J_w")
        self.dead_time = p(config, "rig", "motor_dead_time")
        self.lag = p(config, "rig", "motor_lag")
        self.period = p(config, "loop", "period")
        self.computation_delay = p(config, "loop", "computation_delay")
        self.network_delay = p(config, "network", "delay")
        self.degree = int(p(config, "predictor", "degree"))
        self.samples = int(p(config, "predictor", "samples"))
        self.horizon = p(config, "predictor", "horizon")
        self.kp = p(config, "controller", "kp")
        self.ki = p(config, "controller", "ki")
        self.kd = p(config, "controller", "kd")
        self.derivative_tau = p(config, "controller", "derivative_tau")
        # m_N, f0_N are full scale when substructure.scale = λ > 1: the rig sees them in model
        # scale, mass / λ³ and frequency · √λ (4.1.5.1)
        froude = FroudeScale(p(config, "substructure", "scale"))
        self.m_N = froude.mass_to_model(p(config, "substructure", "m_N"))
        self.f0_N = froude.frequency_to_model(p(config, "substructure", "f0_N"))

    @property
    def omega0(self) -> float:
        return 2.0 * math.pi * self.f0_P

    def pure_delay(self) -> float:
        """Delay of the local path, the wheel angle into the feedforward (9.2.1.1).

        Sampling T/2 + computation + motor dead time. The network is not in this path: it
        delays only the substructure's reference, which the predictor compensates by horizon +
        measured age (DESIGN §4), so it does not enter the damping of (12.3).
        """
        return self.period / 2.0 + self.computation_delay + self.dead_time

    def network_round_trip(self) -> float:
        return 2.0 * self.network_delay  # up and down, on the substructure path only

    def lag_delay(self) -> float:
        return math.atan(self.omega0 * self.lag) / self.omega0  # φ/ω of 1/(lag·s + 1)

    def equivalent_delay(self) -> float:
        return self.lag_delay() + self.pure_delay()  # h_eq = φ/ω + h (9.1)

    def damping(self, h: float) -> float:
        return delay_damping(h=h, k_s=self.k_s, r=self.r, m_P=self.m_P, f0=self.f0_P)

    def tracking(self, freqs: ArrayLike, *, feedback: bool = True) -> tuple[np.ndarray, np.ndarray]:
        gains = (
            {"kp": self.kp, "ki": self.ki, "kd": self.kd, "derivative_tau": self.derivative_tau}
            if feedback
            else {}
        )
        return force_tracking_response(
            freqs,
            dead_time=self.dead_time,
            lag=self.lag,
            sampling_period=self.period,
            computation_delay=self.computation_delay,
            k_s=self.k_s,
            r=self.r,
            **gains,
        )

    @property
    def has_feedback(self) -> bool:
        return any(g != 0.0 for g in (self.kp, self.ki, self.kd))


def _tracking_bandwidth(params: _Params) -> float | None:
    """First frequency where |T_ref| falls to −3 dB (8.3.2), or None below 100 Hz."""
    level = 1.0 / math.sqrt(2.0)
    grid = np.logspace(-3.0, math.log10(_BANDWIDTH_SEARCH_MAX), 4000)
    magnitude = np.abs(params.tracking(grid)[0])
    below = np.flatnonzero(magnitude < level)
    if below.size == 0 or below[0] == 0:
        return None
    i = int(below[0])

    def excess(f: float) -> float:
        return float(np.abs(params.tracking(np.array([f]))[0][0])) - level

    return float(scipy.optimize.brentq(excess, grid[i - 1], grid[i], xtol=1e-9))


def analysis_summary(config: Mapping[str, Any]) -> dict[str, Any]:
    """Evaluate the closed forms for one resolved configuration.

    Parameters
    ----------
    config : mapping
        Nested configuration, e.g. ``{"rig": {"m_P": 1.84, ...}, "loop": {"period": 0.02}}``.
        Missing sections or keys take the thesis values (``rig``: m_P, k_P, zeta_P, k_s, r, J_w,
        motor_dead_time, motor_lag; ``loop``: period, computation_delay; ``network``: delay, one
        way; ``predictor``: degree, samples, horizon; ``controller``: kp, ki, kd, derivative_tau;
        ``substructure``: m_N, f0_N, zeta_N, scale — with ``scale`` = λ > 1 the full-scale m_N
        and f0_N are taken to model scale first, 4.1.5.1).

    Returns
    -------
    dict
        Plain floats, bools, lists and None (JSON-serialisable); keys, units and meanings are
        listed in ``SUMMARY_FIELDS``. The wheel inertia enters as ``m_w,eff = J_w/r²``.

    Raises
    ------
    ValueError
        If a parameter that is present is not a number.
    """
    p = _Params(config)
    k_P = p.m_P * p.omega0**2
    k_N = p.m_N * (2.0 * math.pi * p.f0_N) ** 2
    h_eq = p.equivalent_delay()
    net_delay = h_eq - p.horizon
    added = p.damping(net_delay)
    # ζ_P + h_net·k_s/(2r²ω0 m_P) = 0  →  h = h_eq + ζ_P·2r²ω0 m_P/k_s
    horizon_limit = h_eq + p.zeta_P * 2.0 * p.r**2 * p.omega0 * p.m_P / p.k_s
    gain, phase_error = predictor_error(
        degree=p.degree,
        samples=p.samples,
        horizon=p.horizon,
        dt=p.period,
        freqs=PREDICTOR_CHECK_FREQS,
    )
    modes = hybrid_modes(config)
    return {
        "pure_delay": p.pure_delay(),
        "network_round_trip": p.network_round_trip(),
        "lag_delay": p.lag_delay(),
        "equivalent_delay": h_eq,
        "damping_physical": p.zeta_P,
        "damping_added_no_prediction": p.damping(h_eq),
        "horizon": p.horizon,
        "net_delay": net_delay,
        "damping_added": added,
        "damping_total": p.zeta_P + added,
        "stable": bool(p.zeta_P + added > 0.0),
        "horizon_stability_limit": horizon_limit,
        "coupled_frequencies": _coupled_frequencies(config, p, k_P, k_N),
        "wheel_mass_mode": wheel_mass_mode(
            k_P=k_P, k_s=p.k_s, r=p.r, m_P=p.m_P, m_w_eff=p.J_w / p.r**2
        ),
        "predictor_freqs": [float(f) for f in PREDICTOR_CHECK_FREQS],
        "predictor_gain": [float(g) for g in gain],
        "predictor_phase_error": [float(e) for e in phase_error],
        "tracking_bandwidth": _tracking_bandwidth(p),
        # a mode whose root was lost: null (JSON has no nan)
        "mode_frequencies": [_or_none(m["freq"]) for m in modes],
        "mode_frequency_shifts": [_or_none(m["freq_shift"]) for m in modes],
        "mode_damping": [_or_none(m["damping"]) for m in modes],
        "mode_damping_added": [_or_none(m["damping_added"]) for m in modes],
    }


def _or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _loop_response(p: _Params, config: Mapping[str, Any],
                   extra_delay: float) -> Callable[[complex], complex]:
    """Q(s): what the actuation makes of the mass's motion (the predictor's response, then
    the sampling T/2, the computation, the motor's dead time and lag); 1 for an ideal loop."""
    kind = str(_section(config, "predictor").get("kind", "polynomial"))
    delay = p.pure_delay() + extra_delay
    if kind == "polynomial" and p.horizon > 0:
        w = polynomial_weights(p.degree, p.samples, p.horizon, p.period)
        ages = (p.samples - 1 - np.arange(p.samples)) * p.period

        def lead(s: complex) -> complex:
            return complex(np.sum(w * np.exp(-s * ages)))
    else:  # a model's prediction: taken as exact, a pure lead by the horizon
        def lead(s: complex) -> complex:
            return complex(np.exp(s * p.horizon))

    def q(s: complex) -> complex:
        return lead(s) * complex(np.exp(-s * delay)) / (1.0 + s * p.lag)

    return q


def hybrid_modes(config: Mapping[str, Any], *, extra_delay: float = 0.0,
                 amplitude: float | None = None) -> list[dict[str, float]]:
    """Each coupled mode of the hybrid test as the loop changes it: its frequency and damping
    ratio against the baseline's (the design aid of issue 12).

    The physical mass feels, instead of the substructure's force F_N = G(s)·x (G from the
    model ``substructure.kind`` names, in model scale; 0 outside ``run.mode = hybrid``, where
    the force is a load case and the mass's own mode is the one), the tension the actuation
    makes:

        (m_P + J_w/r²)·s² + b_P·s + k_P − G(s)·Q(s) − (k_s/r²)·(Q(s) − 1) + (c_v + c_c)·s = 0

    - Q(s), the loop's response to the mass's motion: the predictor (the polynomial's exact
      response Σ w_k e^{−s(m−1−k)T}; a model's taken as the pure lead e^{sh}), the sampling
      T/2, the computation, the motor's dead time (``extra_delay`` more: the virtual rig's
      physics step, −rig.dt, docs/virtual-rig.md) and its first-order lag. Both the
      substructure's reference and the feedforward's wheel angle go through it; the second
      term is (12.3)'s force error, (k_s/r²)(x(t − h_net) − x(t)), in general form.
    - J_w/r², the wheel's inertia, which the spring accelerates with the mass (the
      feedforward does not ask for it: the physical mode about 1.6 % lower on the thesis rig).
    - c_v = (rig.friction_viscous − controller.friction_viscous)/r², the wheel's viscous
      friction left uncompensated, seen at the wire.
    - c_c = 4·τ_c/(π·r²·A·ω), the Coulomb friction left uncompensated as the equivalent
      damper of a motion of ``amplitude`` A [m] at the mode (describing function); left out
      when ``amplitude`` is None.

    With the mass clamped (``rig.mass_fixed``) there is no mode: []. In a free decay the wire
    is detached and the loop does not touch the mass: the baseline's mode.

    The roots are followed by Newton's method from the baseline's (Q = 1, no friction), the
    loop's terms brought in over ten steps.

    Returns
    -------
    list of dict, one per mode, ascending: ``freq_baseline``, ``freq`` [Hz], ``freq_shift``
    (relative), ``damping_baseline``, ``damping``, ``damping_added`` [–].
    """
    p = _Params(config)
    rig = _section(config, "rig")
    mode = str(_section(config, "run").get("mode", "hybrid"))
    if amplitude is not None and not (math.isfinite(amplitude) and amplitude > 0):
        raise ValueError(f"amplitude must be > 0 m and finite (got {amplitude!r})")
    if rig.get("mass_fixed", False) is True:
        return []  # a clamped mass has no mode
    if mode == "hybrid":
        sub = {k: v for k, v in _section(config, "substructure").items()
               if not isinstance(v, Mapping)}
        try:
            table = models.table({k: v if k == "kind" else float(v) for k, v in sub.items()})
            model = models.build(table, p.period, scale=table.scale)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"substructure: {exc}") from exc
        A, B, C, D = model.A, model.B[:, 1], model.C[0], float(model.D[0, 1])
    else:  # a load case: the force does not follow the mass, the mass's own mode only
        table = None
        A, B, C, D = np.zeros((0, 0)), np.zeros(0), np.zeros(0), 0.0
    n = A.shape[0]
    k_P = p.m_P * p.omega0**2
    b_P = 2.0 * p.zeta_P * math.sqrt(k_P * p.m_P)
    c_v = max(_param(config, "rig", "friction_viscous")
              - _param(config, "controller", "friction_viscous"), 0.0) / p.r**2
    tau_c = max(_param(config, "rig", "friction_coulomb")
                - _param(config, "controller", "friction_coulomb"), 0.0)
    stiff = p.k_s / p.r**2

    def G(s: complex) -> complex:
        if n == 0:
            return complex(D)
        return complex(C @ np.linalg.solve(s * np.eye(n) - A, B) + D)

    loop = _loop_response(p, config, extra_delay)

    def f(s: complex, weight: float) -> complex:
        q = 1.0 + weight * (loop(s) - 1.0)
        damper = weight * c_v
        if amplitude is not None and tau_c > 0:
            damper += weight * 4.0 * tau_c / (math.pi * p.r**2 * amplitude * max(abs(s.imag),
                                                                                   1e-9))
        mass = p.m_P + weight * p.J_w / p.r**2
        return (mass * s * s + (b_P + damper) * s + k_P - G(s) * q - stiff * (q - 1.0))

    # the baseline's modes: its state matrix's oscillating eigenvalues (the mass alone in a
    # load case)
    if table is not None:
        base = models.coupled_baseline(table, m_P=p.m_P, k_P=k_P, b_P=b_P, g=0.0,
                                       dt=p.period).state_space()[0]
    else:
        base = np.array([[0.0, 1.0], [-k_P / p.m_P, -b_P / p.m_P]])
    roots = sorted((lam for lam in np.linalg.eigvals(base) if lam.imag > 0), key=abs)
    # wire detached (free decay): the loop does not touch the mass
    last = 0.0 if mode == "free_decay" else 1.0
    out = []
    found: list[complex] = []
    for lam0 in roots:
        lam = complex(lam0)
        for step in range(1, 11):
            weight = last * step / 10.0
            for _ in range(50):
                eps = 1e-7 * max(abs(lam), 1.0)
                value = f(lam, weight)
                slope = (f(lam + eps, weight) - f(lam - eps, weight)) / (2 * eps)
                move = value / slope
                lam -= move
                if abs(move) < 1e-12 * max(abs(lam), 1.0):
                    break
        f_base, f_run = abs(lam0) / (2 * math.pi), abs(lam) / (2 * math.pi)
        z_base, z_run = -lam0.real / abs(lam0), -lam.real / abs(lam)
        lost = (not np.isfinite(lam) or abs(f(lam, last)) > 1e-6 * max(abs(f(lam0, last)), 1.0)
                or lam.imag <= 1e-9 * abs(lam)  # fell onto a real root: no longer a mode
                or any(abs(lam - other) <= 1e-6 * abs(lam) for other in found))
        if lost:  # the root was lost on the way (or is another mode's): not predicted
            lam = complex(math.nan, math.nan)
        else:
            found.append(lam)
        f_base, f_run = abs(lam0) / (2 * math.pi), abs(lam) / (2 * math.pi)
        z_base, z_run = -lam0.real / abs(lam0), -lam.real / abs(lam)
        out.append({"freq_baseline": float(f_base), "freq": float(f_run),
                    "freq_shift": float(f_run / f_base - 1.0),
                    "damping_baseline": float(z_base), "damping": float(z_run),
                    "damping_added": float(z_run - z_base)})
    return out


def _coupled_frequencies(config: Mapping[str, Any], p: _Params, k_P: float,
                         k_N: float) -> list[float]:
    """The baseline's modes: (5.1) coupled to the physical mass, or the model
    ``substructure.kind`` names (:mod:`rthm.runtime.models`)."""
    sub = dict(config.get("substructure") or {})
    if sub.get("kind", "msd") == "msd":
        return [float(f) for f in coupled_frequencies(m_P=p.m_P, k_P=k_P, m_N=p.m_N, k_N=k_N)]
    try:
        table = models.table({k: v if k == "kind" else float(v) for k, v in sub.items()})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"substructure: {exc}") from exc
    return models.coupled_frequencies(table, m_P=p.m_P, k_P=k_P)


def _bode_figure(p: _Params, path: Path) -> None:
    f = _BODE_FREQS
    cases = [("feedforward only", False)]
    if p.has_feedback:
        cases.append((f"feedforward + PID (kp={p.kp:g}, ki={p.ki:g}, kd={p.kd:g})", True))
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
    try:
        for label, feedback in cases:
            t_ref, t_dist = p.tracking(f, feedback=feedback)
            for col, response in enumerate((t_ref, t_dist)):
                axes[0, col].semilogx(f, 20.0 * np.log10(np.abs(response)), label=label)
                axes[1, col].semilogx(f, np.degrees(np.unwrap(np.angle(response))), label=label)
        bandwidth = _tracking_bandwidth(p)
        if bandwidth is not None and bandwidth <= f[-1]:
            axes[0, 0].axvline(bandwidth, color="0.4", ls=":", label=f"−3 dB: {bandwidth:.2f} Hz")
        axes[0, 0].axhline(-3.0, color="0.6", lw=0.8, ls="--")
        axes[0, 0].set_title("Force tracking  F/F_ref")
        axes[0, 1].set_title("Disturbance  F/θ_w")
        axes[0, 0].set_ylabel("magnitude [dB]")
        axes[0, 1].set_ylabel("magnitude [dB re 1 N/rad]")
        for col in range(2):
            axes[1, col].set_ylabel("phase [deg]")
            axes[1, col].set_xlabel("frequency [Hz]")
            for row in range(2):
                axes[row, col].grid(True, which="both", alpha=0.3)
            axes[0, col].legend(fontsize=8)
        delay = p.dead_time + p.computation_delay + p.period / 2.0
        fig.suptitle(
            f"Force actuation model (Fig. 8.3): delay {delay * 1e3:.1f} ms "
            f"(dead time + computation + T/2), lag {p.lag * 1e3:.1f} ms"
        )
        layout(fig, rows=2, cols=2, suptitle=True)
        fig.savefig(path, dpi=110)
    finally:
        plt.close(fig)


def _predictor_figure(p: _Params, path: Path, measured: float | None = None) -> None:
    f = _BODE_FREQS
    horizons = sorted({0.035, 0.046, p.horizon, *([measured] if measured is not None else [])})
    fig, (ax_gain, ax_phase) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    try:
        for h in horizons:
            gain, phase_error = predictor_error(
                degree=p.degree, samples=p.samples, horizon=h, dt=p.period, freqs=f
            )
            label = f"h = {h * 1e3:.0f} ms" + (" (configured)" if h == p.horizon else
                                                " (measured)" if h == measured else "")
            ax_gain.loglog(f, gain, label=label)
            ax_phase.semilogx(f, phase_error, label=label)
        ax_gain.axhline(1.0, color="0.5", lw=0.8, ls="--")
        ax_phase.axhline(0.0, color="0.5", lw=0.8, ls="--")
        ax_gain.set_ylabel("gain |H| [–]")
        ax_phase.set_ylabel("phase error ∠H − ωh [deg]")
        ax_phase.set_xlabel("frequency [Hz]")
        ax_gain.set_title(
            f"Polynomial predictor (9.6): degree {p.degree}, {p.samples} samples, "
            f"T = {p.period * 1e3:.0f} ms"
        )
        for ax in (ax_gain, ax_phase):
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8)
        layout(fig, rows=2)
        fig.savefig(path, dpi=110)
    finally:
        plt.close(fig)


def _damping_figure(p: _Params, path: Path, measured: float | None = None) -> None:
    horizons = np.linspace(0.0, 0.07, 281)
    h_eq = p.equivalent_delay()
    added = np.array([p.damping(h_eq - h) for h in horizons])
    limit = h_eq + p.zeta_P * 2.0 * p.r**2 * p.omega0 * p.m_P / p.k_s
    fig, ax = plt.subplots(figsize=(8, 4.8))
    try:
        ax.plot(horizons * 1e3, added, label="ζ_added (12.3) at h_eq − horizon")
        ax.axhline(
            -p.zeta_P, color="C3", ls="--", label=f"stability: ζ_added = −ζ_P = {-p.zeta_P:g}"
        )
        ax.axhline(0.0, color="0.5", lw=0.8)
        ax.axhspan(added.min() - 0.05, -p.zeta_P, color="C3", alpha=0.08, label="unstable")
        ax.set_ylim(added.min() - 0.02, added.max() + 0.02)
        ax.axvline(limit * 1e3, color="C3", ls=":", label=f"limit horizon {limit * 1e3:.1f} ms")
        ax.plot(
            [p.horizon * 1e3],
            [p.damping(h_eq - p.horizon)],
            "o",
            color="C1",
            label=f"configured {p.horizon * 1e3:.1f} ms",
        )
        if measured is not None:
            ax.plot([measured * 1e3], [p.damping(h_eq - measured)], "s", color="C2",
                    label=f"measured actuator delay {measured * 1e3:.1f} ms (end of run)")
        ax.set_xlabel("predictor horizon [ms]")
        ax.set_ylabel("added damping ratio [–]")
        ax.set_title(
            f"Delay as damping: h_eq = {h_eq * 1e3:.1f} ms at f0_P = {p.f0_P:g} Hz, "
            f"m_P = {p.m_P:g} kg"
        )
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        layout(fig, rows=1)
        fig.savefig(path, dpi=110)
    finally:
        plt.close(fig)


def analysis_figures(config: Mapping[str, Any], out_dir: Path, *,
                     measured: float | None = None) -> dict[str, Path]:
    """Write the analysis figures for one configuration.

    Parameters
    ----------
    config : mapping
        Nested configuration as for ``analysis_summary``.
    out_dir : pathlib.Path
        Directory to write into; created if missing.

    Returns
    -------
    dict
        ``{"bode": …/bode.png, "predictor": …/predictor.png, "damping": …/damping.png}``:
        Bode plots of F/F_ref and F/θ_w (Fig. 8.3), predictor gain and phase error for
        h ∈ {35 ms, 46 ms, configured, ``measured``}, and added damping (12.3) against the
        horizon, with the run's measured actuator delay marked when given.
    """
    p = _Params(config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "bode": out / "bode.png",
        "predictor": out / "predictor.png",
        "damping": out / "damping.png",
    }
    _bode_figure(p, paths["bode"])
    _predictor_figure(p, paths["predictor"], measured)
    _damping_figure(p, paths["damping"], measured)
    return paths
