"""Replay: a recorded run's measurements back through the estimation and control, offline.

The replay backend (DESIGN §2) feeds the sensor values of a recorded test, sample by sample and
as fast as the blocks go, through the same stages the test ran
(:class:`rthm.runtime.loop.Estimation`: observers 11.3 and 10.3, predictor 9.6;
:class:`rthm.runtime.loop.Actuation`: controller 8.2 + 8.3), with the recorded configuration or one
with other ``predictor``, ``observer`` or ``controller`` settings. A replay cannot move the
recorded mass, so it is open loop: it recomputes the estimates (``theta_w``, ``theta_w_pred``,
``x_P_hat``, ``x_pred``, ``force_hat``) and the motor command the controller would have sent, for
the recorded measurements, force references and measured loop latencies. With unchanged settings it
reproduces the recorded estimates and commands bit for bit. (In a distributed log, a ``latency``
message is taken to have reached the estimation before the next sample; one that came later shows
up as a ``horizon_sub`` difference in ``estimates``.)

Sources
-------
- A MIL run directory (``rthm run``): ``config.toml`` and ``timeseries.csv`` (floats written
  with ``%.17g``, so they read back exactly). The encoder angle is the recorded ``theta_w``
  (θ̂_w = θ_e without the bias observer); with the bias observer on, θ_e is recovered by
  inverting the observer step and rounding to the encoder's quantum.
- An MCAP log of ``rthm launch`` (a ``.mcap`` file, or a directory holding ``log/run_*.mcap``):
  the ``state`` stream (calibrated measurements), or else the raw ``sense`` frames through the
  calibration; references and recorded commands from ``motor_cmd``, the latency fed to the
  horizon from ``latency``, the recorded estimates from ``predicted``, the configuration from
  the log's ``rthm`` metadata record. The samples replayed are those the estimation processed
  (the ``t`` of each ``predicted`` message).

Open-loop KPIs (``replay_kpis.json``)
-------------------------------------
- ``prediction``: error of θ̂_w,pred(t) against the wheel angle θ̂_w(t + h) actually reached a
  horizon later (cubic interpolation between samples) [rad], and in force units
  ``(k_s/r)·error`` [N], the force error a feedforward (8.2) with that prediction error makes;
  also against a fixed delay ``d`` (``--delay``, default the recorded horizon), which ranks
  horizons by how well they anticipate the same delay, and the recorded prediction's errors.
- ``command``: the replayed command minus the recorded one [rad] and ``(k_s/r)·Δθ_M`` [N].
- ``estimates``: per estimate, the largest difference from the recorded values and whether they
  are identical; ``reproduced`` is true when all are.
- ``force``: the recorded force MSE (12.1, measured vs reference; a replay cannot change it),
  and the force observer's rms error against the 10 Hz low-passed measured force.
"""

from __future__ import annotations

import argparse
import json
import math
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline

from rthm.blocks import kpis
from rthm.blocks.observers import BiasObserver
from rthm.cases import initial_tension
from rthm.config import Config, ConfigError, from_dict, load_toml, parse_override
from rthm.results.output import write_csv
from rthm.rig.interface import SensorFrame, calibration_of, rest_position
from rthm.runtime.loop import Actuation, Estimation, Measurement, Sensing
from rthm.transport import messages

REPLAYABLE = ("predictor", "observer", "controller")
"""Sections a replay may change: the rest (rig, loop, load...) made the recording."""
ESTIMATES = ("theta_w", "theta_w_pred", "x_P_hat", "x_pred", "force_hat", "horizon",
             "horizon_sub")
COMMANDS = ("force_ff", "theta_M_cmd")
Array = np.ndarray


@dataclass
class Recording:
    """A recorded run's inputs to estimation and control, one entry per loop sample.

    Attributes
    ----------
    source, kind : where it came from; ``"mil"`` (run directory) or ``"mcap"`` (log)
    config : the recorded configuration
    t : sample times [s]
    theta_e, x_us, force_meas, theta_M : calibrated measurements [rad, m, N, rad]
    force_ref : force reference the actuation used at each sample [N] (NaN: none)
    active : whether the actuation computed a command at the sample
    running : whether the feedforward reference went through the reference predictor
        (``running`` state; ``armed`` holds the pretension as it is)
    latency : latency fed to the horizon estimator after the sample [s] (NaN: none)
    horizon : actuator delay of the local path the estimation used [s]
    adaptive : whether the substructure's horizon added the measured latency
    enable_theta_M : motor angle the controller was armed with (None: the first sample's)
    recorded : recorded estimates and commands by name (those the source holds)
    test_start : a log's test start [s, rig time] (:func:`rthm.logs.tools.test_start`; None:
        a run directory, in test time already, or a log without one)
    """

    source: str
    kind: str
    config: Config
    t: Array
    theta_e: Array
    x_us: Array
    force_meas: Array
    theta_M: Array
    force_ref: Array
    active: Array
    running: Array
    latency: Array
    horizon: float
    adaptive: bool
    enable_theta_M: float | None = None
    recorded: dict[str, Array] = field(default_factory=dict)
    test_start: float | None = None  # rig time of the test's start in a log (operator mode)

    def __len__(self) -> int:
        return int(self.t.size)


def _x_ref(config: Config) -> float:
    """Start position the encoder is referenced to (as the MIL runner and the services)."""
    return rest_position(config.rig, initial_tension(config),
                         attached=config.run.mode != "free_decay")


# -- MIL run directory ----------------------------------------------------------------------------
def _read_csv(path: Path) -> dict[str, Array]:
    try:
        with path.open() as fh:
            names = fh.readline().strip().split(",")
            data = np.loadtxt(fh, delimiter=",", ndmin=2)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot read {path}: {exc}") from None
    if data.shape[1] != len(names):
        raise ConfigError(f"{path}: {data.shape[1]} columns for {len(names)} names")
    return {name: data[:, i].copy() for i, name in enumerate(names)}


def encoder_angle(theta_w: Array, x_us: Array, config: Config) -> Array:
    """θ_e behind a recorded θ̂_w: the same values without the bias observer.

    With it, ``θ̂_w = θ_e + b̂[n]`` and ``b̂[n] = a·b̂[n−1] + (1 − a)(θ_us − θ_e)`` (11.1) give
    ``θ_e = (θ̂_w − (1 − a)·θ_us)/a − b̂[n−1]``, or ``θ_e = θ̂_w − b̂[n−1]`` for a sample the
    outlier gate (``observer.us_gate``) skipped. Each candidate is rounded to the encoder
    quantum 2π/(4096·O_wheel/O_encoder) (7.1) and kept if stepping the observer with it gives
    the recorded θ̂_w bit for bit (else the first candidate is kept, and the replay reports the
    difference).
    """
    if not config.observer.bias_enabled:
        return theta_w.copy()
    obs = BiasObserver(gain=config.observer.bias_gain, dt=config.loop.period)
    cal = calibration_of(config.rig)
    a = obs.pole
    quantum = 2.0 * math.pi / cal.counts_per_rev
    x_ref, r = _x_ref(config), config.rig.r
    gate = getattr(config.observer, "us_gate", 0.0) / r  # [rad], as Estimation applies it

    def step(bias: float, theta_e: float, theta_us: float) -> tuple[float, float]:
        if gate > 0 and abs(theta_us - theta_e - bias) > gate:
            theta_us = math.nan  # an outlier: the bias holds
        return obs.step(bias, theta_e=theta_e, theta_us=theta_us)

    out = np.empty_like(theta_w)
    bias = 0.0  # Estimation starts from b̂ = 0 (the encoder is referenced to the start)
    for k, (tw, xu) in enumerate(zip(theta_w.tolist(), x_us.tolist(), strict=True)):
        theta_us = (xu - x_ref) / r
        guesses = [tw - bias]
        if math.isfinite(theta_us):
            guesses.insert(0, (tw - (1.0 - a) * theta_us) / a - bias)
        counts = [round(g / quantum) + d for g in guesses for d in (0, -1, 1)]
        chosen = None
        for n in counts:
            theta_e = cal.wheel_angle(n)
            new_bias, estimate = step(bias, theta_e, theta_us)
            if estimate == tw:
                chosen = (theta_e, new_bias)
                break
        if chosen is None:
            theta_e = cal.wheel_angle(counts[0])
            chosen = (theta_e, step(bias, theta_e, theta_us)[0])
        out[k], bias = chosen
    return out


def read_run_dir(path: Path) -> Recording:
    """A MIL run directory: ``config.toml`` and ``timeseries.csv``."""
    config = from_dict(load_toml(path / "config.toml"))
    cols = _read_csv(path / "timeseries.csv")
    need = ("t", "theta_w", "x_us", "force_meas", "theta_M", "force_ref")
    missing = [n for n in need if n not in cols]
    if missing:
        raise ConfigError(f"{path / 'timeseries.csv'} lacks the columns {', '.join(missing)}")
    n = cols["t"].size
    mode = config.run.mode
    hybrid = mode == "hybrid"
    recorded = {k: cols[k] for k in (*ESTIMATES, *COMMANDS) if k in cols}
    return Recording(
        source=str(path), kind="mil", config=config, t=cols["t"],
        theta_e=encoder_angle(cols["theta_w"], cols["x_us"], config), x_us=cols["x_us"],
        force_meas=cols["force_meas"], theta_M=cols["theta_M"], force_ref=cols["force_ref"],
        active=np.full(n, mode != "free_decay"), running=np.full(n, True),
        latency=cols["age"] if hybrid and "age" in cols else np.full(n, np.nan),
        horizon=config.predictor.horizon, adaptive=config.predictor.adaptive,
        recorded=recorded,
    )


# -- MCAP log -------------------------------------------------------------------------------------
def _config_of_log(paths: Sequence[Path]) -> Config:
    from rthm.logs.tools import read_metadata

    for name, entries in read_metadata(paths):
        if name == "rthm" and "config" in entries:
            try:
                return from_dict(tomllib.loads(entries["config"]))
            except tomllib.TOMLDecodeError as exc:
                raise ConfigError(f"{paths[0]}: the configuration in the log is not TOML: "
                                  f"{exc}") from None
    raise ConfigError(f"{paths[0]}: no rthm metadata record with the configuration "
                      "(pass --config CASE_OR_TOML)")


def _first_by_t(t: Array) -> dict[float, int]:
    """Index of the first message of each sample time."""
    out: dict[float, int] = {}
    for i, ti in enumerate(t.tolist()):
        out.setdefault(ti, i)
    return out


def read_mcap(paths: Sequence[Path], config: Config | None = None) -> Recording:
    """Finished MCAP segments of one run (in order) → a :class:`Recording`."""
    from rthm.logs.tools import log_run, read_log, test_start

    if config is None:
        config = _config_of_log(paths)
    streams: dict[str, Any] = {}
    logged = read_log(paths)
    starts = test_start(logged, log_run(paths))
    for key, data in logged.items():
        try:
            name = messages.stream_of(key)
        except messages.DecodeError:
            continue
        if name in messages.STREAMS:
            if name in streams:
                raise ConfigError(f"{paths[0]}: streams of more than one rig ({key}); replay "
                                  "needs one")
            streams[name] = data
    T = config.loop.period

    def col(stream: str, name: str) -> Array:
        return np.asarray(streams[stream].fields[name], dtype=float)

    pred = streams.get("predicted")
    if "state" in streams:
        src, ts = "state", col("state", "t")
        meas = {k: col("state", k) for k in ("theta_e", "x_us", "force_meas", "theta_M")}
    elif "sense" in streams:
        src, ts = "sense", col("sense", "t")
        sensing = Sensing(calibration_of(config.rig))
        f = streams["sense"].fields
        rows = [sensing.measure(SensorFrame(
            t=float(f["t"][i]), counter=int(f["counter"][i]),
            encoder_count=int(f["encoder_count"][i]), us_echo=float(f["us_echo"][i]),
            bridge_voltage=float(f["bridge_voltage"][i]),
            motor_position=float(f["motor_position"][i]))) for i in range(ts.size)]
        meas = {k: np.array([getattr(m, k) for m in rows], dtype=float)
                for k in ("theta_e", "x_us", "force_meas", "theta_M")}
    else:
        raise ConfigError(f"{paths[0]}: the log has neither `state` nor `sense` messages")
    by_t = _first_by_t(ts)
    if pred is not None:
        grid = col("predicted", "t")
        keep = np.array([ti in by_t for ti in grid.tolist()], dtype=bool)
        if not keep.any():
            raise ConfigError(f"{paths[0]}: no `{src}` sample matches a `predicted` one")
        pick = np.array([by_t[ti] for ti in grid[keep].tolist()], dtype=int)
        rec_idx = np.flatnonzero(keep)
    else:  # no estimates recorded: every sample, or the raw frames on the loop period
        order = np.array(sorted(by_t.values()), dtype=int)
        if src == "sense":
            tt = ts[order]
            ticks = tt[0] + T * np.arange(math.floor((tt[-1] - tt[0]) / T + 1e-9) + 1)
            order = order[np.unique(np.searchsorted(tt, ticks + 1e-9, side="right") - 1)]
        pick, rec_idx = order, None
    t = ts[pick]
    n = t.size
    recorded: dict[str, Array] = {}
    if pred is not None and rec_idx is not None:
        for name in ESTIMATES:
            recorded[name] = col("predicted", name)[rec_idx]
    horizon = float(recorded["horizon"][0]) if "horizon" in recorded else config.predictor.horizon
    adaptive = config.predictor.adaptive
    if "horizon_sub" in recorded:  # a fixed-horizon estimation never moved h_sub off h
        adaptive = adaptive and not np.array_equal(recorded["horizon_sub"], recorded["horizon"])

    force_ref = np.full(n, np.nan)
    active = np.zeros(n, dtype=bool)
    running = np.zeros(n, dtype=bool)
    cmd = np.full(n, np.nan)
    ff = np.full(n, np.nan)
    index = {ti: k for k, ti in enumerate(t.tolist())}
    if "motor_cmd" in streams:
        seen: set[int] = set()
        states = streams["motor_cmd"].fields["state"]
        angle, ref, fff = (col("motor_cmd", k) for k in ("angle", "force_ref", "force_ff"))
        for i, ti in enumerate(col("motor_cmd", "t").tolist()):
            k = index.get(ti)
            if k is None or k in seen:
                continue  # not a replayed sample, or a repeat (the safe state re-publishes)
            seen.add(k)
            state = states[i]
            cmd[k] = angle[i]
            if state in ("armed", "running"):
                active[k] = True
                running[k] = state == "running"
                force_ref[k] = ref[i]
                ff[k] = fff[i]
        recorded["theta_M_cmd"] = np.where(active, cmd, np.nan)
        recorded["force_ff"] = np.where(active, ff, np.nan)
    latency = np.full(n, np.nan)
    if "latency" in streams:  # taken before the next sample: the newest since this one
        for ti, age in zip(col("latency", "t").tolist(), col("latency", "age").tolist(),
                           strict=True):
            k = int(np.searchsorted(t, ti, side="right")) - 1
            if k >= 0:
                latency[k] = age
    enable = None
    if active.any():
        first = int(np.argmax(active))
        enable = float(meas["theta_M"][pick][max(first - 1, 0)])  # the estimate held at arm
    return Recording(
        source=str(paths[0]), kind="mcap", config=config, t=t,
        theta_e=meas["theta_e"][pick], x_us=meas["x_us"][pick],
        force_meas=meas["force_meas"][pick], theta_M=meas["theta_M"][pick],
        force_ref=force_ref, active=active, running=running, latency=latency,
        horizon=horizon, adaptive=adaptive, enable_theta_M=enable, recorded=recorded,
        test_start=next(iter(starts.values())) if len(starts) == 1 else None,
    )


def load_recording(path: Path, *, config: Config | None = None) -> Recording:
    """A MIL run directory, an MCAP file, or a directory with ``log/run_*.mcap``."""
    if path.is_file() and path.suffix == ".mcap":
        return read_mcap([path], config)
    if path.is_dir():
        logs = sorted((path / "log").glob("run_*.mcap"))
        if logs:
            return read_mcap(logs, config)
        if (path / "timeseries.csv").exists():
            rec = read_run_dir(path)
            if config is not None:
                rec.config = config
            return rec
        raise ConfigError(f"{path}: neither timeseries.csv nor log/run_*.mcap inside")
    if not path.exists():
        raise ConfigError(f"no such run directory or log: {path}")
    raise ConfigError(f"{path}: not a run directory or an .mcap log")


# -- replay ---------------------------------------------------------------------------------------
def replay_config(recorded: Config, overrides: Iterable[str]) -> tuple[Config, dict[str, Any]]:
    """The recorded configuration with ``section.key=value`` overrides of the replayable
    sections; (config, {key: value}) — anything else is a :class:`ConfigError`."""
    changes: dict[str, Any] = {}
    for text in overrides:
        key, value = parse_override(text)
        if key.partition(".")[0] not in REPLAYABLE:
            raise ConfigError(f"replay cannot change {key}: the recording fixed it (only "
                              f"{', '.join(s + '.*' for s in REPLAYABLE)})")
        changes[key] = value
    return (recorded.replace(changes) if changes else recorded), changes


def replay(rec: Recording, config: Config, *, changes: dict[str, Any] | None = None
           ) -> dict[str, Array]:
    """Every replayed estimate and command, as arrays over the recording's samples.

    Each sample: Estimation.step, then the latency measured after it, then the actuation's
    feedforward reference and command (the order of the MIL runner and of the services).
    """
    changes = changes or {}
    horizon = config.predictor.horizon if "predictor.horizon" in changes else rec.horizon
    adaptive = config.predictor.adaptive if "predictor.adaptive" in changes else rec.adaptive
    est = Estimation(config, x_ref=_x_ref(config), adaptive=adaptive, actuator_delay=horizon)
    act = Actuation(config)
    n = len(rec)
    out = {name: np.full(n, np.nan) for name in (*ESTIMATES, *COMMANDS)}
    if rec.enable_theta_M is not None and rec.active.any():
        act.enable(rec.enable_theta_M)
    for k in range(n):
        e = est.step(Measurement(
            t=float(rec.t[k]), theta_e=float(rec.theta_e[k]), x_us=float(rec.x_us[k]),
            force_meas=float(rec.force_meas[k]), theta_M=float(rec.theta_M[k])))
        if math.isfinite(rec.latency[k]):
            est.update_latency(float(rec.latency[k]))
        for name in ESTIMATES:
            out[name][k] = getattr(e, name)
        if rec.active[k]:
            force_ref = float(rec.force_ref[k])
            force_ff = act.feedforward_reference(force_ref) if rec.running[k] else force_ref
            out["force_ff"][k] = force_ff
            out["theta_M_cmd"][k] = act.step(e, force_ref, force_ff)
    return out


def _rms(x: Array) -> float:
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def _prediction_errors(t: Array, theta_w: Array, pred: Array, delay: float,
                       skip: int) -> Array:
    """θ̂_w,pred(t) − θ̂_w(t + delay) where t + delay is inside the record [rad]."""
    ok = np.isfinite(theta_w)
    if ok.sum() < 4 or delay < 0.0:
        return np.zeros(0)
    spline = CubicSpline(t[ok], theta_w[ok])
    valid = ok & np.isfinite(pred) & (t + delay <= t[ok][-1] + 1e-12)
    valid[:skip] = False
    return pred[valid] - spline(t[valid] + delay)


def replay_kpis(rec: Recording, config: Config, out: dict[str, Array], *,
                delay: float | None = None) -> dict[str, Any]:
    """Open-loop KPIs of a replay (see the module docstring)."""
    c = config
    gain = c.rig.k_s / c.rig.r  # F = (k_s/r)·Δθ at a held wheel (8.1)
    skip = c.predictor.samples  # the predictor passes θ̂_w through until it has m samples
    h = float(out["horizon"][0]) if len(rec) else math.nan
    d = rec.horizon if delay is None else delay
    err = _prediction_errors(rec.t, out["theta_w"], out["theta_w_pred"], h, skip)
    err_d = _prediction_errors(rec.t, out["theta_w"], out["theta_w_pred"], d, skip)
    prediction: dict[str, Any] = {
        "horizon": h, "rmse": _rms(err), "max_abs": float(np.max(np.abs(err))) if err.size
        else math.nan, "force_rmse": gain * _rms(err), "samples": int(err.size),
        "delay": d, "rmse_at_delay": _rms(err_d), "force_rmse_at_delay": gain * _rms(err_d),
    }
    rw, rp = rec.recorded.get("theta_w"), rec.recorded.get("theta_w_pred")
    if rw is not None and rp is not None:
        rh = rec.recorded["horizon"][0] if "horizon" in rec.recorded else rec.horizon
        prediction["recorded_rmse"] = _rms(_prediction_errors(rec.t, rw, rp, float(rh), skip))
        prediction["recorded_rmse_at_delay"] = _rms(_prediction_errors(rec.t, rw, rp, d, skip))
    result: dict[str, Any] = {"prediction": prediction}
    if "theta_M_cmd" in rec.recorded and rec.active.any():
        a, b = out["theta_M_cmd"], rec.recorded["theta_M_cmd"]
        both = np.isfinite(a) & np.isfinite(b)
        diff = a[both] - b[both]
        result["command"] = {
            "rms_difference": _rms(diff),
            "max_abs_difference": float(np.max(np.abs(diff))) if diff.size else math.nan,
            "force_rms_difference": gain * _rms(diff), "samples": int(diff.size),
        }
    estimates: dict[str, Any] = {}
    for name in (*ESTIMATES, *COMMANDS):
        if name not in rec.recorded:
            continue
        a, b = out[name], rec.recorded[name]
        both = np.isfinite(a) & np.isfinite(b)
        estimates[name] = {
            "identical": bool(np.array_equal(a, b, equal_nan=True)),
            "max_abs_difference": float(np.max(np.abs(a[both] - b[both]))) if both.any()
            else 0.0,
        }
    result["estimates"] = estimates
    result["reproduced"] = bool(estimates) and all(v["identical"] for v in estimates.values())
    fs = 1.0 / c.loop.period
    force: dict[str, Any] = {}
    ref, meas = rec.force_ref, rec.force_meas
    ok = np.isfinite(ref) & np.isfinite(meas)
    try:
        if ok.sum() > 30:
            force["force_mse_recorded"] = kpis.force_mse(ref[ok], meas[ok], fs)
        fin = np.isfinite(meas) & np.isfinite(out["force_hat"])
        if fin.sum() > 30:
            force["force_hat_rmse"] = _rms(out["force_hat"][fin] - kpis.lowpass(meas[fin], fs))
    except ValueError:  # too short to filter
        pass
    result["force"] = force
    return result


# -- outputs --------------------------------------------------------------------------------------
def _clean(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def summary_lines(k: dict[str, Any]) -> list[str]:
    lines: list[str] = []

    def add(label: str, value: Any, unit: str = "") -> None:
        if isinstance(value, int | float) and not isinstance(value, bool):
            lines.append(f"  {label:<50} {value:.6g} {unit}".rstrip())

    p = k["prediction"]
    add(f"prediction RMSE vs theta_w(t + h), h = {p['horizon']:.4g} s", p["rmse"], "rad")
    add("  as feedforward force error (k_s/r)", p["force_rmse"], "N")
    add(f"prediction RMSE vs theta_w(t + {p['delay']:.4g} s)", p["rmse_at_delay"], "rad")
    add("  as feedforward force error (k_s/r)", p["force_rmse_at_delay"], "N")
    add("recorded prediction RMSE vs theta_w(t + h)", p.get("recorded_rmse"), "rad")
    cmd = k.get("command")
    if cmd:
        add("command RMS difference vs recorded", cmd["rms_difference"], "rad")
        add("  as force at a held wheel (k_s/r)", cmd["force_rms_difference"], "N")
        add("command max difference vs recorded", cmd["max_abs_difference"], "rad")
    f = k.get("force", {})
    add("force MSE, recorded (12.1)", f.get("force_mse_recorded"), "N^2")
    add("force observer RMSE vs low-passed measured force", f.get("force_hat_rmse"), "N")
    est = k.get("estimates", {})
    if est:
        same = [n for n, v in est.items() if v["identical"]]
        diff = [n for n, v in est.items() if not v["identical"]]
        lines.append(f"  {'identical to the recording':<50} {', '.join(same) or '-'}")
        if diff:
            lines.append(f"  {'different from the recording':<50} {', '.join(diff)}")
    return lines


def write_replay(rec: Recording, out: dict[str, Array], result: dict[str, Any],
                 folder: Path) -> tuple[Path, Path]:
    """``replay.csv`` (inputs, replayed and recorded columns) and ``replay_kpis.json``."""
    folder.mkdir(parents=True, exist_ok=True)
    cols: dict[str, Array] = {"t": rec.t, "theta_e": rec.theta_e, "x_us": rec.x_us,
                              "force_meas": rec.force_meas, "theta_M": rec.theta_M,
                              "force_ref": rec.force_ref}
    if rec.test_start is not None:  # the report's time, beside the log's rig time
        cols["t_test"] = rec.t - rec.test_start
    cols.update(out)
    cols.update({f"recorded_{k}": v for k, v in rec.recorded.items()})
    csv_path = folder / "replay.csv"
    write_csv(csv_path, cols)
    json_path = folder / "replay_kpis.json"
    json_path.write_text(json.dumps(_clean(result), indent=2, allow_nan=False) + "\n")
    return csv_path, json_path


def default_out(source: Path) -> Path:
    if source.is_file():
        return source.with_name(f"{source.stem.removesuffix('_000')}_replay")
    return source / "replay"


def run_replay(source: Path, overrides: Sequence[str] = (), *, config: Config | None = None,
               delay: float | None = None) -> tuple[Recording, dict[str, Array], dict[str, Any]]:
    """Load, replay and evaluate: (recording, replayed arrays, KPIs)."""
    rec = load_recording(source, config=config)
    cfg, changes = replay_config(rec.config, overrides)
    out = replay(rec, cfg, changes=changes)
    result: dict[str, Any] = {"source": rec.source, "kind": rec.kind, "samples": len(rec),
                              "changes": changes}
    result.update(replay_kpis(rec, cfg, out, delay=delay))
    return rec, out, result


# -- command line ---------------------------------------------------------------------------------
def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``rthm replay`` to the top-level sub-commands of the ``rthm`` parser."""
    sp = subparsers.add_parser(
        "replay", help="recompute estimates and commands of a recorded run, offline",
        description="Feed a recorded run's measurements through the observers, the predictor "
        "and the controller (open loop), with the recorded or overridden predictor/observer/"
        "controller settings; write replay.csv and replay_kpis.json and print the KPIs.")
    sp.add_argument("source", help="MIL run directory (timeseries.csv + config.toml), an .mcap "
                    "log, or a launch output directory (log/run_*.mcap)")
    sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a predictor, observer or controller key, e.g. "
                    "--set predictor.horizon=0.04")
    sp.add_argument("--out", help="output directory (default SOURCE/replay, or "
                    "<log stem>_replay next to an .mcap file)")
    sp.add_argument("--config", help="case or TOML to use instead of the recorded configuration")
    sp.add_argument("--delay", type=float, help="delay [s] the predictions are also judged "
                    "against (default: the recorded horizon)")
    sp.set_defaults(func=cmd_replay)


def cmd_replay(args: argparse.Namespace) -> int:
    source = Path(args.source)
    config = None
    if args.config:
        from rthm.cases import resolve

        config = resolve(args.config)[1]
    if args.delay is not None and not (math.isfinite(args.delay) and args.delay >= 0.0):
        raise ConfigError(f"--delay must be >= 0 s (got {args.delay})")
    rec, out, result = run_replay(source, args.set, config=config, delay=args.delay)
    folder = Path(args.out) if args.out else default_out(source)
    csv_path, json_path = write_replay(rec, out, result, folder)
    changes = ", ".join(f"{k}={v}" for k, v in result["changes"].items()) or "none"
    print(f"replay of {rec.source} ({rec.kind}, {len(rec)} samples; changes: {changes})")
    for line in summary_lines(result):
        print(line)
    print(f"wrote {csv_path} {json_path}")
    return 0
