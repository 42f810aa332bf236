"""What went wrong in a run, with its times: loop-latency spikes, force-error spikes, samples
lost on the way to the log, loop overruns, a measured actuator delay the horizon could not
follow (outside its band), and a fault that ended the run. The report and the terminal summary
lead with these next to the validity verdict (a run can keep its modes and still have had a
moment nobody should miss)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from rthm.blocks.kpis import lowpass
from rthm.runtime.result import RunResult

FORCE_CUTOFF = 10.0  # Hz: the measured force is low-passed before it is compared (12.1)
LATENCY_FACTOR = 5.0  # a latency spike: above this many times the run's median …
LATENCY_MARGIN = 0.010  # … and this far above it [s]
FORCE_SIGMAS = 6.0  # a force-error spike: beyond this many robust σ of the force error …
FORCE_FLOOR = 0.3  # … and beyond this [N]
SHOWN = 5  # events listed by name; the rest counted


def _events(t: np.ndarray, above: np.ndarray, value: np.ndarray) -> list[tuple[float, float]]:
    """(start time, peak value) of each run of consecutive samples where ``above`` holds."""
    if not above.any():
        return []
    edges = np.flatnonzero(np.diff(np.concatenate(([0], above.astype(np.int8), [0]))))
    return [(float(t[a]), float(np.nanmax(value[a:b]))) for a, b in
            zip(edges[::2], edges[1::2], strict=True)]


def latency_spikes(t: np.ndarray, latency: np.ndarray) -> tuple[float, list[tuple[float, float]]]:
    """The spike threshold [s] and the spikes (start time, peak latency [s])."""
    ok = np.isfinite(latency)
    if not ok.any():
        return math.nan, []
    median = float(np.median(latency[ok]))
    limit = max(LATENCY_FACTOR * median, median + LATENCY_MARGIN)
    return limit, _events(t, np.where(ok, latency, -np.inf) > limit, latency)


def force_spikes(t: np.ndarray, error: np.ndarray) -> tuple[float, list[tuple[float, float]]]:
    """The threshold [N] and the spikes of |force error| (start time, peak |error| [N])."""
    ok = np.isfinite(error)
    if not ok.any():
        return math.nan, []
    e = np.abs(error - np.median(error[ok]))
    sigma = 1.4826 * float(np.median(e[ok]))  # robust σ: the MAD of a normal distribution
    limit = max(FORCE_SIGMAS * sigma, FORCE_FLOOR)
    return limit, _events(t, np.where(ok, e, -np.inf) > limit, np.abs(error))


def find(signals: Mapping[str, np.ndarray], kpis: Mapping[str, Any],
         force_error: np.ndarray | None) -> list[dict[str, Any]]:
    """Each kind of anomaly the run had: ``{"kind", "count", "text", "times"}``, the most
    serious first (a fault that ended the run, lost samples, loop overruns, a horizon held
    at its band, latency, force)."""
    found: list[dict[str, Any]] = []
    t = np.asarray(signals["t"], dtype=float)
    ended = kpis.get("ended")
    if isinstance(ended, Mapping):
        found.append({"kind": "ended", "count": 1, "times": [float(ended["t"])],
                      "text": f"the run ended early at t = {float(ended['t']):.2f} s: "
                              f"{ended['cause']}"})
    samples = kpis.get("samples")
    if isinstance(samples, Mapping):
        lost = int(samples.get("expected", 0)) - int(samples.get("logged", 0))
        gaps = [float(g) for g in samples.get("gaps", [])]
        if lost > 0 or gaps:
            where = "" if not gaps else " (gaps at t = " + ", ".join(
                f"{g:.2f}" for g in gaps[:SHOWN]) + (" …" if len(gaps) > SHOWN else "") + " s)"
            text = (f"{lost} of {samples.get('expected')} loop samples missing from the log "
                    f"(an overrun or a lost message){where}" if lost > 0 else
                    f"{len(gaps)} gap(s) in the logged loop samples (an overrun or a lost "
                    f"message){where}")
            found.append({"kind": "samples", "count": max(lost, len(gaps)), "times": gaps,
                          "text": text})
    overruns = kpis.get("overruns")
    if isinstance(overruns, Mapping):
        for loop, o in overruns.items():
            if isinstance(o, Mapping) and o.get("count"):
                times = [float(x) for x in o.get("times", [])]
                listed = ", ".join(f"{x:.2f}" for x in times[:SHOWN]) + (
                    " …" if len(times) > SHOWN else "")
                found.append({"kind": "overruns", "count": int(o["count"]), "times": times,
                              "text": f"{o['count']}{'' if o.get('complete', True) else '+'} "
                                      f"period(s) overrun by the {loop} loop (at t = {listed} s)"})
    held = horizon_held(t, signals, kpis)
    if held is not None:
        found.append(held)
    if "latency" in signals:
        limit, spikes = latency_spikes(t, np.asarray(signals["latency"], dtype=float))
        if spikes:
            listed = ", ".join(f"{1e3 * v:.0f} ms at {s:.1f} s" for s, v in spikes[:SHOWN])
            found.append({"kind": "latency", "count": len(spikes),
                          "times": [s for s, _ in spikes],
                          "text": f"{len(spikes)} loop-latency spike(s) above "
                                  f"{1e3 * limit:.0f} ms: {listed}"
                                  + (" …" if len(spikes) > SHOWN else "")})
    if force_error is not None:
        limit, spikes = force_spikes(t, np.asarray(force_error, dtype=float))
        if spikes:
            listed = ", ".join(f"{v:.2f} N at {s:.1f} s" for s, v in spikes[:SHOWN])
            found.append({"kind": "force", "count": len(spikes),
                          "times": [s for s, _ in spikes],
                          "text": f"{len(spikes)} force-error spike(s) beyond {limit:.2f} N: "
                                  f"{listed}" + (" …" if len(spikes) > SHOWN else "")})
    return found


def horizon_held(t: np.ndarray, signals: Mapping[str, np.ndarray],
                 kpis: Mapping[str, Any]) -> dict[str, Any] | None:
    """The measured actuator delay outside the band the local horizon may follow it in
    (``predictor.horizon`` ± ``predictor.horizon_band``), with the horizon measured: the
    horizon was held at the band's edge, short of what the rig needs. None if it was not."""
    meter = kpis.get("actuator_delay")
    band = _band(meter)
    if band is None or meter is None or "actuator_delay" not in signals \
            or not meter["windows"]:
        return None  # typed, nothing measured, or a kpis.json from before the band
    lo, hi = band
    delay = np.asarray(signals["actuator_delay"], dtype=float)
    # before the first window the signal is the typed guess (clamped to the 0.2 s search)
    changed = np.flatnonzero(np.isfinite(delay) & (delay != delay[0])) if delay.size \
        else np.zeros(0, dtype=int)
    measured = np.zeros(delay.size, dtype=bool)
    if changed.size:
        measured[int(changed[0]):] = True
    out = measured & np.isfinite(delay) & ((delay > hi + 1e-9) | (delay < lo - 1e-9))
    if not out.any():
        return None
    starts = [s for s, _ in _events(t, out, delay)]
    step = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    worst = float(delay[out][np.argmax(np.abs(delay[out] - (lo + hi) / 2))])
    return {"kind": "horizon", "count": len(starts), "times": starts,
            "text": f"the measured actuator delay left the horizon's band "
                    f"{1e3 * lo:.0f}-{1e3 * hi:.0f} ms (predictor.horizon ± "
                    f"predictor.horizon_band) for {step * int(out.sum()):.1f} s from "
                    f"t = {starts[0]:.1f} s, up to {1e3 * worst:.1f} ms: the horizon was held "
                    f"at the band's edge instead of making up the rig's delay; type "
                    f"predictor.horizon nearer the measurement"}


def _band(meter: Any) -> tuple[float, float] | None:
    """The horizon's band [s] of a measured ``actuator_delay`` KPI, or None."""
    if not isinstance(meter, Mapping) or meter.get("source") != "measured":
        return None
    band = meter.get("band")
    try:
        lo, hi = (float(x) for x in band)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        return None
    windows = meter.get("windows")
    if not (isinstance(windows, int | float) and math.isfinite(lo) and math.isfinite(hi)
            and lo <= hi):
        return None
    return lo, hi


def _force_rate(result: RunResult) -> float | None:
    """The sample rate [Hz] when the run's force error can be formed, else None: the
    reference and the measurement logged, 16 samples or more (the low-pass needs them), no
    gap in the measurement (it would smear)."""
    sig = result.signals
    if "force_ref" not in sig or "force_meas" not in sig:
        return None
    steps = np.diff(np.asarray(sig["t"], dtype=float))
    steps = steps[np.isfinite(steps) & (steps > 0)]
    meas = np.asarray(sig["force_meas"], dtype=float)
    if steps.size == 0 or meas.size < 16 or not np.isfinite(meas).all():
        return None
    return 1.0 / float(np.median(steps))


def force_error(result: RunResult) -> np.ndarray | None:
    """force_ref − the measured force low-passed at :data:`FORCE_CUTOFF` (12.1), or None."""
    fs = _force_rate(result)
    if fs is None:
        return None
    meas = np.asarray(result.signals["force_meas"], dtype=float)
    lp = meas if fs / 2.0 <= FORCE_CUTOFF else np.asarray(
        lowpass(meas, fs, cutoff=FORCE_CUTOFF, order=4), dtype=float)
    return np.asarray(result.signals["force_ref"], dtype=float) - lp


def of_result(result: RunResult) -> list[dict[str, Any]]:
    """:func:`find` for a run."""
    return find(result.signals, result.kpis, force_error(result))


def checked(result: RunResult) -> list[str]:
    """What :func:`of_result` looks for in this run, in words (a report's "no anomalies" line
    names only these)."""
    kpis, sig = result.kpis, result.signals
    out = ["early end"]
    if "samples" in kpis:
        out.append("lost samples")
    if "overruns" in kpis:
        out.append("loop overruns")
    if _band(kpis.get("actuator_delay")) is not None and "actuator_delay" in sig:
        out.append("a measured actuator delay outside the horizon's band")
    if "latency" in sig and np.isfinite(np.asarray(sig["latency"], dtype=float)).any():
        out.append("loop-latency spikes")
    if _force_rate(result) is not None:
        out.append("force-error spikes")
    return out
