"""From a test's raw log to a run result: every schema-valid message of the MCAP segments
(:func:`rthm.logs.tools.read_valid`, the one reader), on the loop's grid, with the baseline and
KPIs of any run (:mod:`rthm.runtime.evaluate`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rthm.config import Config, ConfigError
from rthm.logs.tools import first_start, read_valid
from rthm.transport.bus import epoch_run


def model_times(force_ref: dict[str, np.ndarray] | None,
                predicted: dict[str, np.ndarray] | None) -> np.ndarray:
    """The model time of each logged force reference: its echoed sample time ``t`` plus the
    ``horizon_sub`` of the predicted sample of that time (nan where that sample is not in the
    log)."""
    if force_ref is None:
        return np.zeros(0)
    t_ref = np.asarray(force_ref["t"], dtype=float)
    if predicted is None or "horizon_sub" not in predicted or not predicted["t"].size:
        return np.full(t_ref.size, np.nan)
    order = np.argsort(predicted["t"], kind="stable")
    tp = np.asarray(predicted["t"], dtype=float)[order]
    h = np.asarray(predicted["horizon_sub"], dtype=float)[order]
    idx = np.minimum(np.searchsorted(tp, t_ref), tp.size - 1)
    same = tp[idx] == t_ref  # the echo carries the sample's own time, bit for bit
    return np.where(same, t_ref + h[idx], np.nan)


def test_start(streams: dict[str, dict[str, np.ndarray]], run: str = "") -> float:
    """The rig time the test began at (:func:`rthm.logs.tools.first_start` on the log's
    ``control``, of run ``run`` when given); 0 when the log holds none. An operator at the
    console starts the test when ready, so its time 0 is there, not at the rig clock's 0."""
    control = streams.get("control")
    if control is None:
        return 0.0
    start = first_start(control["t"], control["command"].tolist(), control["source"].tolist(),
                        control["run"].tolist(), run)
    return 0.0 if start is None else start


def collect(out: Path, config: Config, case: str) -> Any:
    """Build a RunResult from the logger's MCAP file: the loop signals on the state grid."""
    from rthm.cases import initial_tension, load_signal
    from rthm.runtime.evaluate import UNITS, baseline_signals, compute_kpis
    from rthm.runtime.loop import horizon_band, on_model_time
    from rthm.runtime.result import RunResult

    files = sorted((out / "log").glob("run_*.mcap"))
    if not files:
        raise ConfigError(f"no log written under {out / 'log'}")
    streams, bad = read_valid(files)
    T = config.loop.period
    if "predicted" not in streams or "motor_cmd" not in streams:
        raise ConfigError("the log holds no loop data (predicted/motor_cmd missing)")
    t0 = test_start(streams, epoch_run(out / "services" / "epoch.json"))
    tp = streams["predicted"]["t"]
    logged = np.unique(tp[(tp >= t0 - 1e-9) & (tp < t0 + config.run.duration - 1e-9)])
    # the loop's grid, whole: a sample lost on the way to the log (a dropped message, a
    # stalled host) is a row held from the one before, not a gap that would shift the
    # baseline (simulated a period a row) and every later row against it
    t = logged[0] + T * np.arange(round((logged[-1] - logged[0]) / T) + 1) if logged.size \
        else logged

    def on_grid(stream: str, name: str, *, interp: bool = False) -> np.ndarray:
        data = streams.get(stream)
        if data is None or name not in data:
            return np.full(t.size, np.nan)
        ts, vs = data["t"], data[name]
        order = np.argsort(ts, kind="stable")
        ts, vs = ts[order], vs[order]
        if interp:
            return np.interp(t, ts, vs)
        idx = np.searchsorted(ts, t - 1e-9)
        hit = (idx < ts.size) & (np.abs(ts[np.minimum(idx, ts.size - 1)] - t) < 0.5 * T)
        out_ = np.full(t.size, np.nan)
        out_[hit] = vs[idx[hit]]
        return out_

    sig: dict[str, np.ndarray] = {"t": t - t[0] if t.size else t}
    sig["force_ref"] = on_grid("motor_cmd", "force_ref")
    sig["force_ff"] = on_grid("motor_cmd", "force_ff")
    sig["force_meas"] = on_grid("predicted", "force_meas")
    sig["force_hat"] = on_grid("predicted", "force_hat")
    # the virtual rig knows the true state; hardware only what its sensors say, so there the
    # KPIs judge the estimates (x̂_P of the bias observer, the force ring's force)
    has_truth = "truth" in streams
    sig["force_true"] = on_grid("truth", "tension", interp=True) if has_truth \
        else on_grid("predicted", "force_meas")
    sig["theta_w"] = on_grid("predicted", "theta_w")
    sig["theta_w_pred"] = on_grid("predicted", "theta_w_pred")
    sig["theta_M_cmd"] = on_grid("motor_cmd", "angle")
    sig["theta_M"] = on_grid("predicted", "theta_M")
    sig["x_P"] = on_grid("truth", "x_P", interp=True) if has_truth \
        else on_grid("predicted", "x_P_hat")
    sig["x_P_hat"] = on_grid("predicted", "x_P_hat")
    sig["x_us"] = on_grid("state", "x_us")
    sig["horizon"] = on_grid("predicted", "horizon")
    if "actuator" in streams:
        sig["actuator_delay"] = on_grid("actuator", "delay", interp=True)
    if config.run.mode == "hybrid":
        sig["horizon_sub"] = on_grid("predicted", "horizon_sub")
        sig["latency"] = on_grid("latency", "latency")
        sig["age"] = on_grid("latency", "age")
        # the numerical mass at the model's time each output stands for: the echoed sample
        # time plus the horizon_sub that sample was predicted by (SubstructureOutput)
        ref = streams.get("force_ref")
        t_model = model_times(ref, streams.get("predicted"))
        for name in ("x_N", "F_ext"):
            sig[name] = np.full(t.size, np.nan) if ref is None or name not in ref else \
                on_model_time(t, t_model, ref[name])
    for name, values in sig.items():  # hold the last value over lost samples
        if name != "t" and np.isnan(values).any() and not np.isnan(values).all():
            valid = ~np.isnan(values)
            idx = np.where(valid, np.arange(values.size), 0)
            np.maximum.accumulate(idx, out=idx)
            first = int(np.argmax(valid))
            values[first:] = values[idx[first:]]
            values[:first] = values[first]
    ts = sig["t"]
    baseline = baseline_signals(config, ts, load_signal(config, ts), config.rig.k_P,
                         initial_tension(config))
    result = RunResult(case=case, mode=config.run.mode, config=config.to_dict(), signals=sig,
                       units={k: UNITS[k] for k in (*sig, *baseline) if k in UNITS},
                       baseline=baseline)
    result.kpis = compute_kpis(result, k_P=config.rig.k_P)
    # where the log skips samples of the loop's grid (an overrun, a lost message), test time
    skips = np.flatnonzero(np.diff(logged) > 1.5 * T) if logged.size > 1 else np.zeros(0, int)
    result.kpis["samples"] = {"expected": round(config.run.duration / T),
                              "logged": int(logged.size),
                              "gaps": [float(logged[i] - t[0]) + T for i in skips[:50]]}
    result.kpis["log_bad_payloads"] = bad
    lat = sig.get("latency")
    if lat is not None and np.isfinite(lat).any():
        p50, p90, p99, p999 = np.nanpercentile(lat, [50, 90, 99, 99.9])
        result.kpis["latency"] = {
            "median": float(p50), "p90": float(p90), "p99": float(p99), "p999": float(p999),
            "max": float(np.nanmax(lat)), "t_max": float(sig["t"][int(np.nanargmax(lat))]),
            "age_median": float(np.nanmedian(sig["age"])),
        }
    actuator = streams.get("actuator")
    if actuator is not None and actuator["t"].size:
        last = int(np.argmax(actuator["t"]))
        result.kpis["actuator_delay"] = {
            "source": config.predictor.horizon_source,
            **{k: float(actuator[k][last]) for k in ("delay", "raw", "correlation")},
            **{k: int(actuator[k][last]) for k in ("windows", "rejected")},
            "band": list(horizon_band(config.predictor.horizon, config.predictor.horizon_band)),
        }
    result.kpis["physical_state"] = "true (virtual rig)" if has_truth \
        else "estimated (x_P_hat, force ring)"
    cmd_delay = on_grid("truth", "cmd_delay", interp=True) if has_truth \
        else on_grid("drive", "cmd_delay", interp=True)
    if np.isfinite(cmd_delay).any():
        result.kpis["command_delay"] = {
            "median": float(np.nanmedian(cmd_delay)),
            "p90": float(np.nanpercentile(cmd_delay, 90)),
        }
    return result
