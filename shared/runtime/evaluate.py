"""The baseline and the KPIs of a run, whatever produced it (the model-in-the-loop runner, the
launcher's collection of a distributed test, a replay): one place, so a figure means the same
everywhere.

The baseline is the fully numerical reference of each mode (Fig. 5.1a / 13.1a, or an ideal
actuator); the KPIs compare a run's signals with it and with the reference force (12.1, RTHS
criteria J1-J3, PSD peaks, decay damping A.2).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from rthm.blocks import kpis, modes
from rthm.blocks.baseline import ideal_force_response
from rthm.config import Config, ValidityConfig
from rthm.rig.virtual import VirtualRig
from rthm.runtime import models
from rthm.runtime.result import RunResult

# the SI unit of every signal a run or its baseline holds
UNITS = {
    "t": "s", "force_ref": "N", "force_ff": "N", "force_meas": "N", "force_hat": "N",
    "force_true": "N", "theta_w": "rad", "theta_w_pred": "rad", "theta_M_cmd": "rad",
    "theta_M": "rad", "x_P": "m", "x_P_hat": "m", "x_us": "m", "x_N": "m", "x_N2": "m",
    "F_ext": "N",
    "horizon": "s", "horizon_sub": "s", "latency": "s", "age": "s", "F_N": "N", "force": "N",
    "actuator_delay": "s",
}


def baseline_signals(
    c: Config, t: np.ndarray, ld: np.ndarray, k_P: float, tension0: float
) -> dict[str, np.ndarray]:
    """The fully numerical reference of each mode (Fig. 5.1a / 13.1a, or an ideal actuator)."""
    rp = c.rig
    T = c.loop.period
    b_P = 2.0 * rp.zeta_P * math.sqrt(k_P * rp.m_P)
    mode = c.run.mode
    if mode == "hybrid":
        s = c.substructure
        # the baseline runs in model scale: Froude-scaled numerical parameters
        base = models.coupled_baseline(s, m_P=rp.m_P, k_P=k_P, b_P=b_P, g=s.g, dt=T)
        x0 = base.equilibrium(float(c.load.offset))
        out = base.simulate(ld, x0)
        return {"t": t, **{k: v for k, v in out.items() if k.startswith("x_") or k == "F_N"}}
    if mode == "free_decay" or rp.mass_fixed:
        if rp.mass_fixed:
            return {"t": t, "force": ld.copy(), "x_P": np.zeros_like(t)}
        x0 = rp.x0
        out = ideal_force_response(rp.m_P, k_P, b_P, np.zeros_like(t), T, x0=x0, v0=0.0)
        return {"t": t, "x_P": out["x"]}
    # force tracking or decay on the moving mass: the ideal actuator applies exactly F_ref
    x_start = tension0 / k_P + (rp.x0 if mode == "decay" else 0.0)
    out = ideal_force_response(rp.m_P, k_P, b_P, ld, T, x0=x_start, v0=0.0)
    return {"t": t, "x_P": out["x"], "force": ld.copy()}


def _decay_kpis(
    t: np.ndarray, x: np.ndarray, T: float, zeta_physical: float | None = None
) -> dict[str, Any]:
    """Damping and frequency from successive peaks (A.2), and the regime of the decay.

    With the physical damping ratio given, ``added_damping`` is what the loop adds; the decay
    is ``unstable`` when that is negative (the actuator feeds energy in, 12.1.2) or the
    oscillation grows, ``over-damped`` when the first swing past the equilibrium stays under
    2 % of the release offset, ``damped`` otherwise. ``zeta`` is the logarithmic decrement
    (A.2), which needs two peaks; ``zeta_estimate`` falls back on the first swing's overshoot.
    """
    x_eq = float(np.mean(x[-max(10, x.size // 10):]))
    d: dict[str, Any] = dict(kpis.decay_parameters(t, x - x_eq))
    dev = np.abs(x - x_eq)
    n_end = max(1, round(10.0 / T))
    start, end = float(np.max(dev[:n_end])), float(np.max(dev[-n_end:]))
    d["amplitude_ratio_end"] = end / start if start > 0.0 else math.nan
    # the largest swing past the equilibrium, relative to the release offset
    x_rel = x - x_eq
    side = math.copysign(1.0, float(x_rel[0])) if x_rel[0] != 0 else 1.0
    d["overshoot"] = max(0.0, float(np.max(-side * x_rel))) / abs(float(x_rel[0])) \
        if x_rel[0] != 0 else math.nan
    zeta = d.get("zeta")
    measured = isinstance(zeta, float) and math.isfinite(zeta)
    if zeta_physical is not None:  # always present, so that sweeps can ask for it
        d["added_damping"] = zeta - zeta_physical if isinstance(zeta, float) and measured \
            else math.nan
    # with fewer than two peaks (A.2 needs two) the first swing still gives ζ:
    # overshoot = exp(−πζ/√(1−ζ²))
    overshoot = d["overshoot"]
    if measured:
        d["zeta_estimate"] = zeta
    elif math.isfinite(overshoot) and 0.0 < overshoot < 1.0:
        log_os = math.log(overshoot)
        d["zeta_estimate"] = -log_os / math.sqrt(math.pi**2 + log_os**2)
    else:
        d["zeta_estimate"] = math.nan
    growing = d["amplitude_ratio_end"] > 1.0 or (measured and d.get("added_damping", 0.0) < 0.0)
    no_swing = not math.isfinite(overshoot) or overshoot < 0.02
    d["regime"] = "unstable" if growing else "over-damped" if no_swing else "damped"
    return d


def _max_lag(cfg: dict[str, Any]) -> float:
    """Cross-correlation search window: under half the shortest period of the load (J1)."""
    ld = cfg["load"]
    f_max = {"sine": ld["frequency"], "chirp": max(ld["f_start"], ld["f_end"])}.get(ld["kind"])
    return 0.25 if f_max is None else min(0.25, 0.45 / f_max)


def compute_kpis(result: RunResult, *, k_P: float, rig: VirtualRig | None = None) -> dict[str, Any]:
    """KPIs of a run (12.1, A.2, RTHS J1-J3, PSD comparison with the baseline)."""
    s, b = result.signals, result.baseline
    cfg = result.config
    T = cfg["loop"]["period"]
    fs = 1.0 / T
    out: dict[str, Any] = {}
    finite = all(
        bool(np.all(np.isfinite(v[~np.isnan(v)]))) for v in s.values()
    )
    out["all_finite"] = finite
    mode = result.mode
    if mode != "free_decay":
        ref, meas = s["force_ref"], s["force_meas"]
        ok = np.isfinite(ref)
        if int(ok.sum()) < 32:
            # a run a fault ended at once (an e-stop at the start): too little to filter
            out["force_metrics"] = f"too few samples with a reference ({int(ok.sum())})"
        else:
            out["force_mse"] = kpis.force_mse(ref[ok], meas[ok], fs)
            filt = kpis.lowpass(meas[ok], fs)
            out["force_peak_error"] = kpis.peak_error(ref[ok], filt)
            if np.ptp(ref[ok]) > 1e-9:  # a constant reference has no range, delay or shape
                out["force_nrmse"] = kpis.nrmse(ref[ok], filt)
                out["rths"] = kpis.rths_criteria(ref[ok], filt, fs, max_lag=_max_lag(cfg))
        out["wire_tension_min"] = float(np.nanmin(s["force_true"]))
        out["wire_tension_max"] = float(np.nanmax(s["force_true"]))
        if rig is not None:
            out["wire_tension_min"] = min(out["wire_tension_min"], rig.min_tension)
            out["wire_tension_max"] = max(out["wire_tension_max"], rig.max_tension)
        cmd = s["theta_M_cmd"]
        rate = np.abs(np.diff(cmd)) / T
        out["command_rate_max"] = float(np.nanmax(rate)) if rate.size else 0.0
    x = s["x_P"]
    if mode in ("decay", "free_decay"):
        zeta_P = cfg["rig"]["zeta_P"] if mode == "decay" else None
        out["decay"] = _decay_kpis(s["t"], x, T, zeta_P)
        if "x_P" in b:
            out["baseline_decay"] = _decay_kpis(b["t"], b["x_P"], T)
    if "x_P" in b and not cfg["rig"]["mass_fixed"]:
        out["x_P_nrmse"] = kpis.nrmse(b["x_P"], x)
        f, P = kpis.welch_psd(x, fs)
        fb, Pb = kpis.welch_psd(b["x_P"], fs)
        out["x_P_psd_peaks"] = kpis.psd_peaks(f, P, n=4, fmax=5.0)
        out["baseline_psd_peaks"] = kpis.psd_peaks(fb, Pb, n=4, fmax=5.0)
        if mode == "hybrid":
            freqs = models.coupled_frequencies(models.table(cfg["substructure"]),
                                               m_P=cfg["rig"]["m_P"], k_P=k_P)
            out["coupled_frequencies"] = freqs
            ratios = kpis.psd_peak_ratios(f, P, Pb, freqs)
            out["psd_peak_ratios"] = ratios
            out["psd_ratio_low_mode"] = ratios[0]["ratio"]
            out["psd_ratio_high_mode"] = ratios[-1]["ratio"]
            out["validity"] = validity(s, b, cfg, freqs)
            if "x_N" in b:
                out["x_N_nrmse"] = kpis.nrmse(b["x_N"], s["x_N"])
            lat = s["latency"]
            out["latency_mean"] = float(np.nanmean(lat)) if np.isfinite(lat).any() \
                else math.nan  # no reference ever came back
            if "age" in s:
                out["age_mean"] = float(np.nanmean(s["age"]))
    return out


def validity(s: dict[str, np.ndarray], b: dict[str, np.ndarray], cfg: dict[str, Any],
             freqs: list[float]) -> dict[str, Any]:
    """Per-mode verdicts of a hybrid run against its baseline (:mod:`rthm.blocks.modes`) on
    x_P, and the time the motor spent at its speed limit: ``{"verdict", "valid", "reasons",
    "modes", "saturation"}``. The verdict is "valid", "not valid" (a mode out of its tolerances,
    a limit cycle, the motor saturated) or "not judged" (the record cannot show a mode, e.g. it
    is too short for the lowest mode's band-pass, and nothing else failed).

    A step (or constant) load leaves a free response from the step on (``load.t0``): each
    mode's frequency, damping and envelope are followed in time. Any other load is forced: each
    mode is judged on its spectrum."""
    # a configuration logged before [validity] existed gets its defaults
    v = {**dataclasses.asdict(ValidityConfig()), **cfg.get("validity", {})}
    tol: modes.Tolerances = {"frequency": v["frequency"], "damping": v["damping"],
                             "amplitude": v["amplitude"]}
    duration = float(cfg["run"]["duration"])
    checkpoints = [c * duration for c in v["checkpoints"]]
    free = cfg["load"]["kind"] in ("step", "constant")
    t = s["t"]
    T = cfg["loop"]["period"]
    after = t >= (cfg["load"]["t0"] if cfg["load"]["kind"] == "step" else t[0])
    x, xb = s["x_P"], b["x_P"]
    verdicts: list[modes.ModeVerdict] = []
    for i, f0 in enumerate(freqs):
        # samples missing from x (a gap) make the mode not judged: dropping them would join
        # the record across the gap and shift its phase
        if free:
            run = modes.mode_response(t[after], x[after], f0, at=checkpoints, band=v["band"])
            base = modes.mode_response(t[after], xb[after], f0, at=checkpoints,
                                       band=v["band"])
        else:
            run = modes.spectral_response(x, 1.0 / T, f0, band=v["band"],
                                          checkpoints=len(checkpoints))
            base = modes.spectral_response(xb, 1.0 / T, f0, band=v["band"],
                                           checkpoints=len(checkpoints))
        verdicts.append(modes.judge_mode(run, base, mode=i, freq_model=f0,
                                         checkpoints=checkpoints, tolerances=tol, free=free))
    reasons = [r for m in verdicts for r in m["reasons"]]
    rig = cfg["rig"]
    at_limit = modes.saturation_fraction(s["theta_M"], T, rig["motor_speed_max"]) \
        if "theta_M" in s else math.nan
    saturated = math.isfinite(at_limit) and at_limit > v["saturation"]
    if saturated:
        reasons.append(f"the motor ran at its speed limit ({rig['motor_speed_max']:g} rad/s) "
                       f"{100 * at_limit:.1f} % of the time (tolerance "
                       f"{100 * v['saturation']:g} %): the rig cannot follow the reference")
    failed = saturated or any(m["judged"] and not m["valid"] for m in verdicts)
    judged = all(m["judged"] for m in verdicts)
    verdict = "not valid" if failed else "valid" if judged else "not judged"
    return {"verdict": verdict, "valid": verdict == "valid", "reasons": reasons,
            "modes": verdicts,
            "saturation": {"speed_fraction": at_limit, "speed_max": rig["motor_speed_max"]}}
