"""Typed run configuration: TOML or built-in case → frozen dataclasses, validated at load.

A configuration has one table per section (``run``, ``rig``, ``loop``, ``network``,
``predictor``, ``observer``, ``controller``, ``substructure``, ``load``). Every key carries its
unit, its default (the thesis rig) and its admissible range in the field metadata; that metadata
is the single source for validation, ``rthm config show`` and ``docs/configuration.md``.

Bad input fails before anything runs, with one line naming the key::

    ConfigError: rig.m_P must be > 0 kg (got -1.0)
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from rthm.blocks.scaling import FroudeScale


class ConfigError(ValueError):
    """A configuration value or key is wrong; the message names the key."""


def _p(
    default: Any,
    unit: str,
    doc: str,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    choices: tuple[str, ...] | None = None,
) -> Any:
    """A configuration field with its unit, documentation and admissible range."""
    meta = {"unit": unit, "doc": doc, "lo": lo, "hi": hi, "lo_open": lo_open, "hi_open": hi_open,
            "choices": choices}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


param = _p
"""A field of any configuration table (case, service, zenoh, deployment, hardware): its
default, unit, meaning and admissible range, in one place. :func:`section_from_dict`
validates a table of such fields, :func:`reference_table` documents it."""


MODES = ("hybrid", "force_tracking", "decay", "free_decay")


@dataclass(frozen=True)
class RunConfig:
    mode: str = _p(
        "hybrid",
        "-",
        "what the loop does: `hybrid` (numerical substructure closes the loop, Ch. 13), "
        "`force_tracking` (follow a load-case force, 12.1.1/12.1.3), `decay` (following mode: "
        "hold `load.offset` as pretension and release the mass from `rig.x0`, 12.1.2), "
        "`free_decay` (wire detached, A.1)",
        choices=MODES,
    )
    duration: float = _p(200.0, "s", "length of the run, at least 16 loop periods (the "
                         "zero-phase low-pass of the force KPIs needs 16 samples)", lo=0.0,
                         lo_open=True, hi=1e6)
    seed: int = _p(1, "-", "seed of every random source (noise, outliers, jitter, loss, sea state)",
                   lo=0)


@dataclass(frozen=True)
class RigConfig:
    # physical substructure [A.1]
    m_P: float = _p(1.840, "kg", "physical mass (Table A.1: 1.840 or 1.0)", lo=0.0, lo_open=True)
    k_P: float = _p(20.098, "N/m", "physical spring stiffness: 1.840 kg at f0 = 0.526 Hz "
                    "(Table 13.1); the spring is kept when the mass changes (A.1: 1.0 kg gives "
                    "0.71 Hz)", lo=0.0, lo_open=True)
    zeta_P: float = _p(0.0003, "-", "damping ratio of the physical substructure", lo=0.0, hi=10.0)
    mass_fixed: bool = _p(False, "-", "clamp the mass (force tracking on a fixed mass, 12.1.1; "
                          "only with run.mode force_tracking)")
    x0: float = _p(0.0, "m", "initial offset of the mass from its equilibrium (decay tests: "
                   "non-zero in run.mode decay and free_decay)", lo=-0.5, hi=0.5)
    # transmission [6.1]
    k_s: float = _p(0.3499, "Nm/rad", "clock-spring stiffness (6.1.3)", lo=0.0, lo_open=True)
    r: float = _p(0.05, "m", "wheel radius (6.1.2.2)", lo=0.0, lo_open=True)
    J_w: float = _p(1.875e-4, "kg m^2", "wheel inertia (0.15 kg disc of 0.05 m: m r^2/2)",
                    lo=0.0, lo_open=True)
    k_wire: float = _p(5000.0, "N/m", "axial stiffness of the FireLine wire (stiff: the wheel "
                       "follows the mass; wheel-on-wire mode ~42 Hz)", lo=0.0, lo_open=True)
    c_wire: float = _p(2.0, "N s/m", "axial wire damping (~5 % on the wheel-on-wire mode)", lo=0.0)
    friction_coulomb: float = _p(0.001, "Nm", "Coulomb friction torque on the wheel (11.2)",
                                 lo=0.0)
    friction_viscous: float = _p(2.0e-4, "Nm s/rad", "viscous friction on the wheel", lo=0.0)
    # motor and motion controller [7.3, 9.2.1]
    motor_dead_time: float = _p(0.019, "s", "pure dead time before the motor moves (Fig. 9.6)",
                                lo=0.0, hi=1.0)
    motor_lag: float = _p(0.013, "s", "first-order lag of the position-controlled motor after "
                          "the dead time (0 = none)", lo=0.0, hi=1.0)
    motor_speed_max: float = _p(5.0, "rad/s", "output-shaft speed limit of the positioning "
                                "(not given in the thesis; see docs/virtual-rig.md)", lo=0.0,
                                lo_open=True)
    motor_torque_max: float = _p(1.3, "Nm", "output torque limit (Table 7.1: 44 mNm x 43 x 0.7)",
                                 lo=0.0, lo_open=True)
    motor_resolution: float = _p(3.5682e-5, "rad", "motor position read-back quantum "
                                 "(4096 counts x 43:1)", lo=0.0)
    # sensors [7.2]
    encoder_ppr: int = _p(4096, "1/rev", "encoder pulses per revolution of its own wheel (7.2.2)",
                          lo=1)
    encoder_ratio: float = _p(5.0, "-", "O_wheel/O_encoder, circumference ratio (7.1)",
                              lo=0.0, lo_open=True)
    encoder_slip: float = _p(0.0, "-", "fraction of wheel motion the encoder loses inside its "
                             "slip zone (11.3; 0 = no slip)", lo=0.0, hi=1.0)
    encoder_slip_zone: list[float] = _p([0.0, 0.0], "rad", "wheel-angle interval [a, b] "
                                        "where the encoder slips")
    encoder_slip_direction: int = _p(0, "-", "slip only while the wheel turns this way: +1 "
                                     "(winding in), -1 (paying out), 0 (both): one-way slip "
                                     "makes the drift the bias observer removes", lo=-1, hi=1)
    us_distance: float = _p(0.60, "m", "ultrasound sensor to mass at x = 0 (HC-SR04: 0.02-4 m)",
                            lo=0.02, hi=4.0)
    us_noise: float = _p(0.002, "m", "ultrasound noise standard deviation", lo=0.0)
    us_outlier_prob: float = _p(0.01, "-", "probability that a reading hits a nearby object",
                                lo=0.0, hi=1.0)
    force_cal_a: float = _p(-47.279, "N/V", "force-ring calibration slope, F = aV + b (7.2); "
                            "non-zero")
    force_cal_b: float = _p(16.350, "N", "force-ring calibration offset (7.2)")
    bridge_noise: float = _p(0.0014, "V", "force-ring bridge voltage noise standard deviation",
                             lo=0.0)
    vib_freqs: list[float] = _p([17.5, 33.0], "Hz", "transmission vibrations seen in the "
                                "force spectra (wheel/spring ~18 Hz, wire ~33 Hz, 10.4)")
    vib_amplitudes: list[float] = _p([0.06, 0.04], "N", "rms force of each vibration")
    vib_damping: float = _p(0.02, "-", "damping ratio of the vibration resonators", lo=0.0,
                            lo_open=True, hi=1.0)
    dt: float = _p(0.001, "s", "physics integration step (>= 1 kHz; divides loop.period; "
                   "short enough for the stiffest mode: rig.dt·ω < 0.5 for the wheel on wire and "
                   "spring, ω² = (k_wire·r² + k_s)/J_w, and for the mass on the wire, "
                   "ω² = (k_wire + k_P)/m_P)", lo=1e-6, hi=0.001)


@dataclass(frozen=True)
class LoopConfig:
    period: float = _p(0.02, "s", "control period (LabVIEW timed loop, 7.1.3); below 0.05 s: "
                       "the 10 Hz low-pass of the force KPIs (12.1) needs a sampling rate above "
                       "20 Hz", lo=1e-5, hi=0.05, hi_open=True)
    computation_delay: float = _p(0.004, "s", "from sampling to the command reaching the motor "
                                  "controller (9.2.1)", lo=0.0, hi=1.0)


@dataclass(frozen=True)
class NetworkConfig:
    delay: float = _p(0.0, "s", "one-way dead time rig side <-> substructure (each way)",
                      lo=0.0, hi=10.0)
    jitter: float = _p(0.0, "s", "standard deviation of the one-way delay (truncated at 0)",
                       lo=0.0, hi=10.0)
    loss: float = _p(0.0, "-", "probability that a message is lost (each way)", lo=0.0, hi=0.99)


@dataclass(frozen=True)
class PredictorConfig:
    kind: str = _p("polynomial", "-", "the predictor (rthm.runtime.predictors): polynomial, the "
                   "thesis' least-squares extrapolation of the wheel angle (9.6); kalman, a Kalman "
                   "filter on the physical mass's model (rig.m_P, rig.k_P, rig.zeta_P) driven by "
                   "the observed tension, propagated over the horizon", choices=("polynomial",
                                                                                "kalman"))
    force_noise: float = _p(0.5, "N", "kalman: standard deviation of the force the mass's "
                            "model leaves out (friction, a model a little off); larger trusts "
                            "the samples more", lo=0.001, hi=100.0)
    position_noise: float = _p(0.00005, "m", "kalman: standard deviation of the measured "
                               "position (encoder and observers); at least 0.1 µm (a filter "
                               "that takes the samples for exact loses its speed estimate to "
                               "rounding)",
                               lo=1e-7, hi=1.0)
    degree: int = _p(3, "-", "polynomial degree n (odd; 3 in the thesis, 9.3.1)", lo=0, hi=10)
    samples: int = _p(6, "-", "number of samples m in the least-squares fit (> degree)", lo=1,
                      hi=1000)
    horizon: float = _p(0.046, "s", "extrapolation time h (0 = no prediction; 12.3.1)", lo=0.0,
                        hi=1.0)
    horizon_source: str = _p("measured", "-", "measured: the local horizon is the actuator's "
                             "equivalent delay measured online from commanded vs read-back "
                             "motor angle (starting from `horizon`); typed: `horizon` as given",
                             choices=("measured", "typed"))
    horizon_band: float = _p(0.035, "s", "a measured horizon stays within this much of "
                             "`horizon` (a foreign or biased measurement cannot take it "
                             "further; widen it once a rig's delay is known)", lo=0.0, hi=0.2)
    horizon_rate: float = _p(0.005, "s/s", "largest rate of change of a measured horizon",
                             lo=0.0, lo_open=True, hi=1.0)
    predict_reference: bool = _p(True, "-", "also extrapolate a load-case force reference "
                                 "(command prediction, 12.1.3)")
    adaptive: bool = _p(True, "-", "predict the substructure's input by horizon + the measured "
                        "loop latency (DESIGN §4); false: by horizon + fixed_latency")
    fixed_latency: float = _p(0.0, "s", "the latency term of a fixed horizon (adaptive off), "
                              "e.g. the loop latency measured with no added delay", lo=0.0,
                              hi=5.0)
    latency_window: int = _p(25, "-", "samples in the running median of the measured latency",
                             lo=1, hi=10000)
    latency_rate: float = _p(0.05, "s/s", "largest rate of change of the latency estimate",
                             lo=0.0, lo_open=True, hi=10.0)


@dataclass(frozen=True)
class ObserverConfig:
    force_cutoff: float = _p(1.0, "Hz", "cut-off of L(s) in the force observer (10.3)",
                             lo=0.0, lo_open=True)
    bias_enabled: bool = _p(False, "-", "use the encoder-slip bias observer (11.3)")
    bias_gain: float = _p(0.1, "1/s", "bias observer gain L (11.3.1)", lo=0.0)
    us_gate: float = _p(0.02, "m", "the bias observer skips an ultrasound sample this far from "
                        "its estimate (an outlier, 7.2.1); 0 = no gate", lo=0.0)


@dataclass(frozen=True)
class ControllerConfig:
    kp: float = _p(0.0, "rad/N", "proportional gain on F_ref - F_hat (8.3; 0 = open loop)",
                   lo=0.0)
    ki: float = _p(0.0, "rad/(N s)", "integral gain", lo=0.0)
    kd: float = _p(0.0, "rad s/N", "derivative gain", lo=0.0)
    derivative_tau: float = _p(0.01, "s", "time constant of the derivative filter", lo=0.0)
    pid_limit: float = _p(0.2, "rad", "bound on the feedback term (anti-windup)", lo=0.0)
    force_min: float = _p(0.5, "N", "minimum wire tension (the wire can only pull); the load "
                          "(force_tracking, decay) and the initial tension (hybrid) must not go "
                          "below it", lo=0.0)
    force_max: float = _p(20.0, "N", "maximum force (7.3: forces up to 20 N)", lo=0.0,
                          lo_open=True)
    friction_coulomb: float = _p(0.0, "Nm", "friction compensation: the wheel's Coulomb "
                                 "friction torque, added to the feedforward at the predicted "
                                 "wheel speed (rthm.blocks.friction; 0 = off; the virtual rig's "
                                 "is rig.friction_coulomb)", lo=0.0, hi=0.1)
    friction_viscous: float = _p(0.0, "Nm s/rad", "friction compensation: the wheel's viscous "
                                 "friction (0 = off; the virtual rig's is rig.friction_viscous)",
                                 lo=0.0, hi=0.1)
    friction_speed: float = _p(0.05, "rad/s", "friction compensation: the wheel speed over "
                               "which the Coulomb term's sign is smoothed (tanh)", lo=0.001,
                               hi=10.0)
    rate_max: float = _p(8.0, "rad/s", "slew limit of the motor command; the force window "
                         "[force_min, force_max] has priority (the command jumps into it when "
                         "it is out of slew reach)", lo=0.0, lo_open=True)


@dataclass(frozen=True)
class SubstructureConfig:
    m_N: float = _p(0.5, "kg", "numerical mass (Table 13.1)", lo=0.0, lo_open=True)
    f0_N: float = _p(0.1, "Hz", "natural frequency of the numerical substructure (Case I 0.1, "
                     "Case II 0.2)", lo=0.0, lo_open=True)
    zeta_N: float = _p(0.002, "-", "damping ratio of the numerical substructure", lo=0.0, hi=10.0)
    g: float = _p(9.81, "m/s^2", "gravity on the numerical mass (5.1)", lo=0.0)
    scale: float = _p(1.0, "-", "Froude ratio: the numerical model runs in full scale with "
                      "m_N, f0_N given in full scale when > 1 (4.1.5.1)", lo=0.0, lo_open=True)
    kind: str = _p("msd", "-", "numerical model (rthm.runtime.models): msd, the thesis' "
                   "mass-spring-damper (5.1); two_body, a second body (m_2) hung from m_N on a "
                   "spring of its own", choices=("msd", "two_body"))
    m_2: float = _p(0.25, "kg", "two_body: the second body's mass", lo=0.0, lo_open=True)
    f0_2: float = _p(0.3, "Hz", "two_body: natural frequency of the second body on its spring "
                     "to the first, sqrt(k_2/m_2)/2pi", lo=0.0, lo_open=True)
    zeta_2: float = _p(0.002, "-", "two_body: damping ratio of the second body on its spring "
                       "(the damper across it)", lo=0.0, hi=10.0)

    @property
    def hanging_mass(self) -> float:
        """The numerical mass the physical one holds at rest [kg] (full scale)."""
        return self.m_N + self.m_2 if self.kind == "two_body" else self.m_N


@dataclass(frozen=True)
class ValidityConfig:
    frequency: float = _p(0.01, "-", "a valid hybrid test keeps each coupled mode's frequency "
                          "within this fraction of the baseline's", lo=0.0, hi=1.0)
    damping: float = _p(0.005, "-", "... its damping ratio within this much of the baseline's "
                        "(free responses: a step or no load)", lo=0.0, hi=1.0)
    amplitude: float = _p(0.2, "-", "... its amplitude envelope within this fraction of the "
                          "baseline's at every checkpoint", lo=0.0, hi=10.0)
    checkpoints: list[float] = _p([0.25, 0.5, 0.75], "-", "where the envelopes are compared, "
                                  "as fractions of run.duration (50, 100 and 150 s of a 200 s "
                                  "run)")
    band: float = _p(0.3, "-", "each mode is isolated by a band-pass from f/(1+band) to "
                     "f·(1+band) about its frequency f", lo=0.05, hi=0.9)
    saturation: float = _p(0.01, "-", "the largest fraction of the run the motor may spend at "
                           "its speed limit (rig.motor_speed_max)", lo=0.0, hi=1.0)


LOAD_KINDS = ("constant", "step", "sine", "chirp", "jonswap")


@dataclass(frozen=True)
class LoadConfig:
    kind: str = _p("step", "-", "load case: constant, step, sine, chirp, jonswap",
                   choices=LOAD_KINDS)
    offset: float = _p(0.0, "N", "constant part (pretension in force tracking and decay)")
    amplitude: float = _p(3.0, "N", "step size, sine or chirp amplitude")
    t0: float = _p(0.0, "s", "time of the step", lo=0.0)
    frequency: float = _p(0.5, "Hz", "sine frequency", lo=0.0, lo_open=True)
    f_start: float = _p(0.1, "Hz", "chirp start frequency", lo=0.0, lo_open=True)
    f_end: float = _p(3.0, "Hz", "chirp end frequency", lo=0.0, lo_open=True)
    chirp_method: str = _p("linear", "-", "chirp sweep: linear or logarithmic",
                           choices=("linear", "logarithmic"))
    hs: float = _p(1.0, "N", "JONSWAP significant amplitude 4 sqrt(m0) of the force", lo=0.0)
    tp: float = _p(5.0, "s", "JONSWAP peak period", lo=0.0, lo_open=True)
    gamma: float = _p(3.3, "-", "JONSWAP peak enhancement", lo=1.0, hi=20.0)


SECTIONS: dict[str, type] = {
    "run": RunConfig,
    "rig": RigConfig,
    "loop": LoopConfig,
    "network": NetworkConfig,
    "predictor": PredictorConfig,
    "observer": ObserverConfig,
    "controller": ControllerConfig,
    "substructure": SubstructureConfig,
    "load": LoadConfig,
    "validity": ValidityConfig,
}


_BOUNDS: dict[str, tuple[float | None, float]] = {
    # upper bounds (and lower ones where the key had none) for keys whose physics gives no
    # sharp limit: far beyond any bench of this kind, they only refuse nonsense (a load of
    # 9.2e18 N, a wire of 1e300 N/m) before it reaches the physics or a motor
    "run.seed": (None, 2.0**63 - 1),
    "rig.m_P": (None, 1e3), "rig.k_P": (None, 1e6), "rig.k_s": (None, 1e4), "rig.r": (None, 1.0),
    "rig.J_w": (None, 10.0), "rig.k_wire": (None, 1e8), "rig.c_wire": (None, 1e5),
    "rig.friction_coulomb": (None, 100.0), "rig.friction_viscous": (None, 100.0),
    "rig.motor_speed_max": (None, 1e3), "rig.motor_torque_max": (None, 1e4),
    "rig.motor_resolution": (None, 1.0), "rig.encoder_ppr": (None, 1e7),
    "rig.encoder_ratio": (None, 1e3), "rig.us_noise": (None, 1.0),
    "rig.force_cal_a": (-1e5, 1e5), "rig.force_cal_b": (-1e5, 1e5),
    "rig.bridge_noise": (None, 10.0),
    "observer.force_cutoff": (None, 1e3), "observer.bias_gain": (None, 1e3),
    "observer.us_gate": (None, 10.0),
    "controller.kp": (None, 100.0), "controller.ki": (None, 1e4), "controller.kd": (None, 100.0),
    "controller.derivative_tau": (None, 10.0), "controller.pid_limit": (None, 100.0),
    "controller.force_min": (None, 1e3), "controller.force_max": (None, 1e3),
    "controller.rate_max": (None, 1e3),
    "substructure.m_N": (None, 1e12), "substructure.f0_N": (None, 100.0),
    "substructure.m_2": (None, 1e12), "substructure.f0_2": (None, 100.0),
    "substructure.g": (None, 100.0), "substructure.scale": (None, 1e3),
    "load.offset": (-1e12, 1e12), "load.amplitude": (-1e12, 1e12), "load.t0": (None, 1e6),
    "load.frequency": (None, 1e3), "load.f_start": (None, 1e3), "load.f_end": (None, 1e3),
    "load.hs": (None, 1e12), "load.tp": (None, 1e4),
}


def _bound(sections: Mapping[str, type]) -> None:
    for section, cls in sections.items():
        for f in fields(cls):
            key = f"{section}.{f.name}"
            if key in _BOUNDS:
                lo, hi = _BOUNDS[key]
                meta = dict(f.metadata)
                meta["hi"] = hi
                if lo is not None and meta.get("lo") is None:
                    meta["lo"] = lo
                f.metadata = types.MappingProxyType(meta)


_bound(SECTIONS)


@dataclass(frozen=True)
class Config:
    """A whole, validated run configuration."""

    run: RunConfig = field(default_factory=RunConfig)
    rig: RigConfig = field(default_factory=RigConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    observer: ObserverConfig = field(default_factory=ObserverConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    substructure: SubstructureConfig = field(default_factory=SubstructureConfig)
    load: LoadConfig = field(default_factory=LoadConfig)
    validity: ValidityConfig = field(default_factory=ValidityConfig)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {name: dataclasses.asdict(getattr(self, name)) for name in SECTIONS}

    def replace(self, overrides: Mapping[str, Any]) -> Config:
        """A new configuration with dotted-key overrides applied and validated."""
        return from_dict(merge(self.to_dict(), overrides))


def merge(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Deep-merge ``overrides`` (nested tables or dotted keys) into a copy of ``base``."""
    out: dict[str, Any] = {k: dict(v) if isinstance(v, Mapping) else v for k, v in base.items()}
    for key, value in overrides.items():
        if "." in key:
            section, _, name = key.partition(".")
            value = {name: value}
            key = section
        if isinstance(value, Mapping):
            if key not in out or not isinstance(out[key], Mapping):
                out[key] = {}
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def _suggest(name: str, options: list[str], prefix: str = "") -> str:
    """`` (did you mean 'PREFIXclosest'?)`` for the closest of ``options``, or ""."""
    close = difflib.get_close_matches(name, options, n=1)
    return f" (did you mean {prefix + close[0]!r}?)" if close else ""


def _coerce(key: str, value: Any, f: dataclasses.Field[Any]) -> Any:
    """Check the type of one value against its field; ints are accepted for floats."""
    kind = f.type if isinstance(f.type, str) else f.type.__name__
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false (got {value!r})")
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} must be an integer (got {value!r})")
        return value
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key} must be a number (got {value!r})")
        try:
            value = float(value)
        except OverflowError:  # an integer beyond any float
            raise ConfigError(f"{key} must be finite (got an integer of {len(str(value))} "
                              "digits)") from None
        if not math.isfinite(value):
            raise ConfigError(f"{key} must be finite (got {value!r})")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string (got {value!r})")
        return value
    if kind == "list[float]":
        if not isinstance(value, list | tuple) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in value
        ):
            raise ConfigError(f"{key} must be a list of finite numbers (got {value!r})")
        return [float(v) for v in value]
    if kind in ("tuple[str, ...]", "list[str]"):
        if not isinstance(value, list | tuple) or not all(isinstance(v, str) and v
                                                          for v in value):
            raise ConfigError(f"{key} must be a list of non-empty strings (got {value!r})")
        return tuple(value) if kind.startswith("tuple") else list(value)
    raise AssertionError(f"unhandled field type {kind} for {key}")


def _check_range(key: str, value: Any, meta: Mapping[str, Any]) -> None:
    unit = meta["unit"]
    unit_s = "" if unit == "-" else f" {unit}"
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{key} must be one of {', '.join(choices)} (got {value!r})")
    if isinstance(value, bool) or not isinstance(value, int | float):
        return
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None:
        if meta.get("lo_open") and not value > lo:
            raise ConfigError(f"{key} must be > {lo:g}{unit_s} (got {value!r})")
        if not meta.get("lo_open") and not value >= lo:
            raise ConfigError(f"{key} must be >= {lo:g}{unit_s} (got {value!r})")
    if hi is not None:
        if meta.get("hi_open") and not value < hi:
            raise ConfigError(f"{key} must be < {hi:g}{unit_s} (got {value!r})")
        if not meta.get("hi_open") and not value <= hi:
            raise ConfigError(f"{key} must be <= {hi:g}{unit_s} (got {value!r})")


def section_from_dict(name: str, cls: type, data: Mapping[str, Any]) -> Any:
    """One table of ``cls`` (fields made with :func:`param`) from ``data``: unknown keys, wrong
    types, non-finite numbers and values out of range are one :class:`ConfigError` line
    naming ``name.key``; missing keys take their defaults."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"[{name}] must be a table (got {data!r})")
    known = {f.name: f for f in fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in known:
            raise ConfigError(f"unknown key {name}.{key}{_suggest(key, list(known), name + '.')}")
        f = known[key]
        value = _coerce(f"{name}.{key}", value, f)
        _check_range(f"{name}.{key}", value, f.metadata)
        kwargs[key] = value
    return cls(**kwargs)


def from_dict(data: Mapping[str, Any]) -> Config:
    """Build and validate a configuration from nested tables (missing keys take defaults)."""
    sections: dict[str, Any] = {}
    for name, table in data.items():
        if name not in SECTIONS:
            hint = _suggest(name, list(SECTIONS)) or f" (sections: {', '.join(SECTIONS)})"
            raise ConfigError(f"unknown section [{name}]{hint}")
        sections[name] = section_from_dict(name, SECTIONS[name], table)
    config = Config(**sections)
    validate(config)
    return config


def validate(c: Config) -> None:
    """Checks that involve more than one key."""
    if c.predictor.degree >= c.predictor.samples:
        raise ConfigError(
            f"predictor.degree must be < predictor.samples "
            f"(got degree {c.predictor.degree} >= samples {c.predictor.samples})"
        )
    ratio = c.loop.period / c.rig.dt
    if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
        raise ConfigError(
            f"loop.period must be a whole multiple of rig.dt (got {c.loop.period} / {c.rig.dt})"
        )
    if c.loop.computation_delay >= c.loop.period:
        raise ConfigError(
            f"loop.computation_delay must be < loop.period "
            f"(got {c.loop.computation_delay} >= {c.loop.period})"
        )
    if c.controller.force_min >= c.controller.force_max:
        raise ConfigError(
            f"controller.force_min must be < controller.force_max "
            f"(got {c.controller.force_min} >= {c.controller.force_max})"
        )
    max_force_motor = c.rig.motor_torque_max / c.rig.r
    if c.controller.force_max > max_force_motor:
        raise ConfigError(
            f"controller.force_max must be <= rig.motor_torque_max / rig.r = "
            f"{max_force_motor:.3g} N (got {c.controller.force_max})"
        )
    if not all(0.0 < x < 1.0 for x in c.validity.checkpoints) or \
            list(c.validity.checkpoints) != sorted(set(c.validity.checkpoints)):
        raise ConfigError("validity.checkpoints must be increasing fractions of run.duration "
                          f"in (0, 1) (got {list(c.validity.checkpoints)})")
    if len(c.rig.vib_freqs) != len(c.rig.vib_amplitudes):
        raise ConfigError(
            f"rig.vib_amplitudes must have one entry per rig.vib_freqs "
            f"(got {len(c.rig.vib_amplitudes)} for {len(c.rig.vib_freqs)})"
        )
    nyquist = 0.5 / c.rig.dt
    for f in c.rig.vib_freqs:
        if not 0.0 < f < nyquist:
            raise ConfigError(f"rig.vib_freqs must lie in (0, {nyquist:g}) Hz (got {f})")
    for a in c.rig.vib_amplitudes:
        if a < 0.0:
            raise ConfigError(f"rig.vib_amplitudes must be >= 0 N (got {a})")
    if len(c.rig.encoder_slip_zone) != 2:
        raise ConfigError(
            f"rig.encoder_slip_zone must be [start, end] (got {c.rig.encoder_slip_zone})"
        )
    if c.load.kind == "chirp" and c.load.chirp_method == "logarithmic" and (
        c.load.f_start == c.load.f_end
    ):
        raise ConfigError("load.f_end must differ from load.f_start for a logarithmic chirp")
    _check_duration(c)
    if c.rig.force_cal_a == 0.0:
        raise ConfigError("rig.force_cal_a must be non-zero: the force ring reads F = aV + b "
                          "(got 0.0)")
    _check_mode(c)
    _check_integration_step(c)
    _check_reference(c)


#: Fewest samples a run needs: the 4th-order zero-phase low-pass of the force KPIs pads the
#: signal by 3·(2·sections + 1) = 15 samples on each side (``scipy.signal.sosfiltfilt``).
MIN_SAMPLES = 16

#: Largest ``rig.dt·ω`` accepted for the stiffest mode of the semi-implicit Euler step (it goes
#: unstable at 2; below 0.5 its frequency error stays under about 1 %).
MAX_DT_OMEGA = 0.5


def _check_duration(c: Config) -> None:
    shortest = MIN_SAMPLES * c.loop.period
    if round(c.run.duration / c.loop.period) < MIN_SAMPLES:
        raise ConfigError(
            f"run.duration must be >= {MIN_SAMPLES} loop periods = {shortest:g} s: the force KPIs' "
            f"zero-phase low-pass needs {MIN_SAMPLES} samples (got {c.run.duration:g})"
        )


def _check_mode(c: Config) -> None:
    """Keys that only make sense in some modes."""
    mode = c.run.mode
    if c.rig.mass_fixed and mode != "force_tracking":
        raise ConfigError(
            f"rig.mass_fixed = true needs run.mode = force_tracking (12.1.1): run.mode = {mode} "
            f"needs the physical mass to move"
        )
    if c.predictor.kind == "kalman" and (c.rig.mass_fixed or mode == "free_decay"):
        why = "rig.mass_fixed = true" if c.rig.mass_fixed else "run.mode = free_decay"
        raise ConfigError(
            f"predictor.kind = kalman models the physical mass moving on the wire; with {why} "
            "the wheel does not follow that model: use predictor.kind = polynomial"
        )
    if mode in ("decay", "free_decay") and c.rig.x0 == 0.0:
        raise ConfigError(
            f"rig.x0 must be non-zero in run.mode = {mode}: the mass is released from x0 off its "
            f"rest position, and from x0 = 0 there is nothing to decay (got 0.0)"
        )


def _suggest_dt(c: Config, omega: float) -> str:
    """A round rig.dt (1, 2, 2.5, 4 or 5 × 10^k s) that divides loop.period and keeps
    rig.dt·ω < MAX_DT_OMEGA, as advice in a message."""
    limit = MAX_DT_OMEGA / omega
    period = c.loop.period
    for k in range(math.floor(math.log10(limit)), -7, -1):
        for m in (5.0, 4.0, 2.5, 2.0, 1.0):
            dt = m * 10.0**k
            ratio = period / dt
            if dt < limit and dt >= 1e-6 and abs(ratio - round(ratio)) <= 1e-9 * ratio:
                return f"use a smaller rig.dt, e.g. {dt:g} s"
    return "no rig.dt >= 1e-06 s is short enough: lower the stiffness or raise the inertia"


def _check_integration_step(c: Config) -> None:
    """Semi-implicit Euler stability of the rig's stiffest modes: rig.dt·ω < MAX_DT_OMEGA."""
    rig = c.rig
    attached = c.run.mode != "free_decay"
    # wheel on the clock spring and, attached, on the wire: ω² = (k_wire·r² + k_s)/J_w
    k_wheel = rig.k_s + (rig.k_wire * rig.r**2 if attached else 0.0)
    omega = math.sqrt(k_wheel / rig.J_w)
    if rig.dt * omega >= MAX_DT_OMEGA:
        terms = "rig.k_wire·rig.r² + rig.k_s" if attached else "rig.k_s"
        raise ConfigError(
            f"rig.dt = {rig.dt:g} s is too long for the wheel: rig.dt·√(({terms})/rig.J_w) = "
            f"{rig.dt * omega:.3g} must be < {MAX_DT_OMEGA:g} (semi-implicit Euler); "
            f"{_suggest_dt(c, omega)}"
        )
    if rig.mass_fixed:
        return
    # mass on its spring and, attached, on the wire: ω² = (k_wire + k_P)/m_P
    k_mass = rig.k_P + (rig.k_wire if attached else 0.0)
    omega = math.sqrt(k_mass / rig.m_P)
    if rig.dt * omega >= MAX_DT_OMEGA:
        terms = "rig.k_wire + rig.k_P" if attached else "rig.k_P"
        raise ConfigError(
            f"rig.dt = {rig.dt:g} s is too long for the mass: rig.dt·√(({terms})/rig.m_P) = "
            f"{rig.dt * omega:.3g} must be < {MAX_DT_OMEGA:g} (semi-implicit Euler); "
            f"{_suggest_dt(c, omega)}"
        )


def _load_range(c: Config) -> tuple[tuple[str, float], tuple[str, float]] | None:
    """((expression, lowest), (expression, highest)) of a deterministic load [N]; None: random."""
    ld = c.load
    if ld.kind == "constant":
        return ("load.offset", ld.offset), ("load.offset", ld.offset)
    if ld.kind == "step":
        # F = offset before t0, offset + amplitude from t0 on (the step is on at t == t0)
        values = []
        if ld.t0 > 0.0:
            values.append(("load.offset", ld.offset))
        if ld.t0 < c.run.duration:
            values.append(("load.offset + load.amplitude", ld.offset + ld.amplitude))
        return min(values, key=lambda v: v[1]), max(values, key=lambda v: v[1])
    if ld.kind in ("sine", "chirp"):
        a = abs(ld.amplitude)
        return ("load.offset − |load.amplitude|", ld.offset - a), (
            "load.offset + |load.amplitude|", ld.offset + a
        )
    return None  # jonswap: Gaussian, no bound


def _constant_load(value: float) -> None:
    raise ConfigError(
        f"run.mode = force_tracking on the moving mass needs a load that varies (got a constant "
        f"{value:g} N): the mass would not move and its motion KPIs are undefined; use "
        f"run.mode = decay, rig.mass_fixed = true or a load with an amplitude"
    )


LOAD_SANITY = 10.0
"""A hybrid load may saturate the force window (a stress test); this many times beyond it,
it is refused."""


def _check_reference(c: Config) -> None:
    """The reference must lie in the force window: the controller would clip it silently."""
    ctl = c.controller
    mode = c.run.mode
    if mode in ("force_tracking", "decay"):
        bounds = _load_range(c)
        if bounds is None:
            if mode == "force_tracking" and not c.rig.mass_fixed and c.load.hs == 0.0:
                _constant_load(c.load.offset)
            return
        (low_e, low), (high_e, high) = bounds
        if low < ctl.force_min:
            raise ConfigError(
                f"the load falls to {low_e} = {low:g} N, below controller.force_min = "
                f"{ctl.force_min:g} N (the wire can only pull; the controller would clip it): "
                f"raise load.offset or lower controller.force_min"
            )
        if high > ctl.force_max:
            raise ConfigError(
                f"the load rises to {high_e} = {high:g} N, above controller.force_max = "
                f"{ctl.force_max:g} N (the controller would clip it): lower load.offset or "
                f"load.amplitude"
            )
        if mode == "force_tracking" and not c.rig.mass_fixed and low == high:
            _constant_load(low)
    elif mode == "hybrid":
        s = c.substructure
        scale = FroudeScale(s.scale)
        # at rest F_N = (hanging mass)·g + F_ext (full scale) holds the physical mass; in model
        # scale:
        tension = float(scale.force_to_model(s.hanging_mass * s.g + scale.force(c.load.offset)))
        ld = c.load
        swing = abs(ld.amplitude) if ld.kind in ("step", "sine", "chirp") else \
            ld.hs if ld.kind == "jonswap" else 0.0
        peak = float(scale.force_to_model(s.hanging_mass * s.g
                                          + scale.force(abs(ld.offset) + swing)))
        if peak > LOAD_SANITY * ctl.force_max:
            # a load that saturates the force window is a stress test (the controller clips
            # it); one ten times beyond it is a typing error, not a test
            raise ConfigError(
                f"the load holds the numerical mass at up to {peak:.4g} N (model scale: "
                f"the numerical bodies' weight + |load.offset| + its swing), more than "
                f"{LOAD_SANITY:g} × controller.force_max = {ctl.force_max:g} N: lower the load"
            )
        if tension < ctl.force_min:
            raise ConfigError(
                f"the initial wire tension (the numerical bodies' weight + load.offset) = "
                f"{tension:g} N (model scale) is below controller.force_min = {ctl.force_min:g} N:"
                f" the wire would start slack; raise substructure.m_N, substructure.g or "
                f"load.offset"
            )


def load_toml(path: Path, *, missing: str = "no such case or file",
              kind: str = "case file") -> dict[str, Any]:
    """Read a TOML file into nested tables, with one clear line on failure (``missing``:
    what a file that is not there is called; ``kind``: what the file should be)."""
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{missing}: {path}") from None
    except IsADirectoryError:
        raise ConfigError(f"{path} is a directory, not a {kind}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not UTF-8 text (TOML must be UTF-8): byte {exc.start}"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror or exc}") from None


def parse_override(text: str) -> tuple[str, Any]:
    """``key=value`` from the command line; the value is read as a TOML value when it parses."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or "." not in key:
        raise ConfigError(f"--set needs section.key=value (got {text!r})")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"')
        return f'"{escaped}"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def to_toml(data: Mapping[str, Mapping[str, Any]], *, comments: bool = True) -> str:
    """Write nested tables as TOML; floats use ``repr`` so that reading back is bit-exact."""
    lines: list[str] = []
    for name, table in data.items():
        cls = SECTIONS.get(name)
        meta = {f.name: f.metadata for f in fields(cls)} if cls else {}
        lines.append(f"[{name}]")
        for key, value in table.items():
            line = f"{key} = {_toml_value(value)}"
            if comments and key in meta and meta[key]["unit"] != "-":
                line += f"  # {meta[key]['unit']}"
            lines.append(line)
        lines.append("")
    return "\n".join(lines)


def _default_of(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    factory: Any = f.default_factory
    return factory()


def documentation() -> str:
    """Markdown reference of every key: unit, default, range, meaning."""
    out = [
        "# Configuration reference",
        "",
        "Generated from `rthm.config` by `rthm config docs`; a test keeps it in sync.",
        "A case file is TOML with these tables; every key is optional and defaults to the",
        "thesis rig. Override any key on the command line with `--set section.key=value`.",
        "",
    ]
    for name, cls in SECTIONS.items():
        out += reference_table(name, cls)
    return "\n".join(out)


def reference_table(name: str, cls: type, title: str | None = None) -> list[str]:
    """The Markdown reference of one table of :func:`param` fields: a heading, the class's
    docstring, then each key with its unit, default, range and meaning."""
    out = [f"## {title or f'[{name}]'}", ""]
    doc = (cls.__doc__ or "").strip()
    if doc and not doc.startswith(cls.__name__ + "("):
        out += [" ".join(doc.split()), ""]
    out.append("| key | unit | default | range | meaning |")
    out.append("|---|---|---|---|---|")
    for f in fields(cls):
        if "unit" not in f.metadata:
            continue  # not a key of the table (a nested table, filled in elsewhere)
        m = f.metadata
        default = _default_of(f)
        rng = ""
        if m["choices"]:
            rng = " / ".join(m["choices"])
        elif m["lo"] is not None or m["hi"] is not None:
            lo = "" if m["lo"] is None else f"{'>' if m['lo_open'] else '>='} {m['lo']:g}"
            hi = "" if m["hi"] is None else f"{'<' if m['hi_open'] else '<='} {m['hi']:g}"
            rng = ", ".join(s for s in (lo, hi) if s)
        out.append(f"| `{name}.{f.name}` | {m['unit']} | `{_toml_value(default)}` | {rng} "
                   f"| {m['doc']} |")
    out.append("")
    return out
