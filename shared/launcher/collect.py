"""From a test's raw log to a run result: every schema-valid message of the MCAP segments
(unfinished ones recovered), on the loop's grid, with the baseline and KPIs of any run
(:mod:`rthm.runtime.evaluate`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rthm.config import Config, ConfigError
from rthm.transport import messages


def read_valid(files: list[Path]) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, int]]:
    """Every message of the log that passes its stream's schema, as float columns per stream.

    The logger stores payloads untouched, malformed ones included: they are counted per
    stream and left out here, exactly as the services drop them. A segment the logger could
    not finish (killed, a full disk) is read up to its last complete record (recovered into a
    temporary file first, as ``rthm log recover`` does).
    """
    import tempfile

    from mcap.reader import make_reader

    from rthm.logs.tools import check_file, recover

    rows: dict[str, list[dict[str, Any]]] = {}
    bad: dict[str, int] = {}
    for original in files:
        with tempfile.TemporaryDirectory(prefix="rthm-recover-") as scratch:
            path = original
            try:
                check_file(original, complete=True)
            except ConfigError:
                path = recover(original, Path(scratch) / original.name).out
            _read_valid_file(path, rows, bad, make_reader)
    columns: dict[str, dict[str, np.ndarray]] = {}
    for stream, msgs in rows.items():
        names = ["t", *(f.name for f in messages.STREAMS[stream].fields if f.kind is not str)]
        columns[stream] = {n: np.array([float(m[n]) for m in msgs]) for n in names}
        for f in messages.STREAMS[stream].fields:
            if f.kind is str:
                columns[stream][f.name] = np.array([m[f.name] for m in msgs])
    return columns, bad


def _read_valid_file(path: Path, rows: dict[str, list[dict[str, Any]]], bad: dict[str, int],
                     make_reader: Any) -> None:
    with path.open("rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages():
            try:
                stream = messages.stream_of(channel.topic)
            except messages.DecodeError:
                continue
            if stream not in messages.STREAMS or channel.topic.count("/") != 2:
                continue
            try:
                rows.setdefault(stream, []).append(messages.decode(stream, message.data))
            except messages.DecodeError:
                bad[stream] = bad.get(stream, 0) + 1


def collect(out: Path, config: Config, case: str) -> Any:
    """Build a RunResult from the logger's MCAP file: the loop signals on the state grid."""
    from rthm.cases import initial_tension, load_signal
    from rthm.runtime.evaluate import UNITS, baseline_signals, compute_kpis
    from rthm.runtime.result import RunResult

    files = sorted((out / "log").glob("run_*.mcap"))
    if not files:
        raise ConfigError(f"no log written under {out / 'log'}")
    streams, bad = read_valid(files)
    T = config.loop.period
    if "predicted" not in streams or "motor_cmd" not in streams:
        raise ConfigError("the log holds no loop data (predicted/motor_cmd missing)")
    tp = streams["predicted"]["t"]
    keep = (tp >= -1e-9) & (tp < config.run.duration - 1e-9)
    t = tp[keep]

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
        # the numerical mass as the actuation used it: the force reference's echo time
        sig["x_N"] = on_grid("force_ref", "x_N")
        sig["F_ext"] = on_grid("force_ref", "F_ext")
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
    result.kpis["samples"] = {"expected": round(config.run.duration / T), "logged": int(t.size)}
    result.kpis["log_bad_payloads"] = bad
    lat = sig.get("latency")
    if lat is not None and np.isfinite(lat).any():
        p50, p90, p99, p999 = np.nanpercentile(lat, [50, 90, 99, 99.9])
        result.kpis["latency"] = {
            "median": float(p50), "p90": float(p90), "p99": float(p99), "p999": float(p999),
            "max": float(np.nanmax(lat)), "t_max": float(t[int(np.nanargmax(lat))]),
            "age_median": float(np.nanmedian(sig["age"])),
        }
    actuator = streams.get("actuator")
    if actuator is not None and actuator["t"].size:
        last = int(np.argmax(actuator["t"]))
        result.kpis["actuator_delay"] = {
            "source": config.predictor.horizon_source,
            **{k: float(actuator[k][last]) for k in ("delay", "raw", "correlation")},
            **{k: int(actuator[k][last]) for k in ("windows", "rejected")},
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
