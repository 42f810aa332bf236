"""Replay of recorded runs through the estimation and control blocks, offline and open loop.

Acceptance ("Real hardware"): a replay with unchanged parameters reproduces the recorded
estimates exactly (bit for bit: the MIL writes ``%.17g``, msgpack keeps float64); with another
predictor horizon it produces a different KPI, printed and in ``replay_kpis.json``. Recordings:
MIL run directories, and MCAP logs written with :class:`rthm.logs.writer.LogWriter` in the
services' schemas by a loop that calls the stages in the services' order.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from rthm.cases import initial_tension, resolve
from rthm.config import Config, ConfigError, to_toml
from rthm.logs.writer import LogWriter, run_metadata
from rthm.results.output import write_run
from rthm.rig.virtual import VirtualRig
from rthm.runtime import mil
from rthm.runtime.loop import Actuation, Estimation, NumericalSubstructure, Sensing
from rthm.tools import replay
from rthm.transport import messages

ESTIMATES = ("theta_w", "theta_w_pred", "x_P_hat", "force_hat", "horizon")


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="rthm")
    sub = parser.add_subparsers(dest="command", required=True)
    replay.add_parser(sub)
    args = parser.parse_args(argv)
    return int(args.func(args))


def _columns(path: Path) -> dict[str, np.ndarray]:
    with path.open() as fh:
        names = fh.readline().strip().split(",")
        data = np.loadtxt(fh, delimiter=",", ndmin=2)
    return {n: data[:, i] for i, n in enumerate(names)}


def _mil_run(tmp: Path, case: str, *overrides: str) -> Path:
    name, config = resolve(case, overrides)
    out = tmp / name
    write_run(mil.run(config, case=name), out, report=False)
    return out


@pytest.fixture(scope="module")
def hybrid_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # with a network delay, so that the measured latency moves the substructure's horizon
    return _mil_run(tmp_path_factory.mktemp("mil"), "hybrid_case1", "run.duration=30",
                    "network.delay=0.01", "network.jitter=0.002")


# -- MIL run directories ------------------------------------------------------------------------
def test_unchanged_parameters_reproduce_the_recording_bit_for_bit(
    hybrid_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    assert _main(["replay", str(hybrid_run), "--out", str(tmp_path)]) == 0
    recorded = _columns(hybrid_run / "timeseries.csv")
    replayed = _columns(tmp_path / "replay.csv")
    assert np.ptp(recorded["horizon_sub"]) > 0.01  # the latency path is exercised
    for name in (*ESTIMATES, "horizon_sub", "theta_M_cmd", "force_ff"):
        assert replayed[name].tobytes() == recorded[name].tobytes(), name
    kpis = json.loads((tmp_path / "replay_kpis.json").read_text())
    assert kpis["reproduced"] is True and kpis["changes"] == {}
    assert kpis["command"]["max_abs_difference"] == 0.0
    assert kpis["prediction"]["rmse"] == kpis["prediction"]["recorded_rmse"]
    assert "identical to the recording" in capsys.readouterr().out


def test_another_horizon_gives_another_reported_kpi(
    hybrid_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    same, other = tmp_path / "same", tmp_path / "other"
    assert _main(["replay", str(hybrid_run), "--out", str(same)]) == 0
    printed_same = capsys.readouterr().out
    assert _main(["replay", str(hybrid_run), "--out", str(other),
                  "--set", "predictor.horizon=0.03"]) == 0
    printed_other = capsys.readouterr().out
    a = json.loads((same / "replay_kpis.json").read_text())
    b = json.loads((other / "replay_kpis.json").read_text())
    assert b["changes"] == {"predictor.horizon": 0.03}
    assert b["prediction"]["horizon"] == 0.03
    # judged against the same delay (the recorded horizon), a shorter horizon falls short
    assert b["prediction"]["rmse_at_delay"] > 5 * a["prediction"]["rmse_at_delay"]
    assert b["prediction"]["rmse"] != a["prediction"]["rmse"]
    assert b["command"]["rms_difference"] > 0.0
    assert b["reproduced"] is False
    assert b["estimates"]["theta_w"]["identical"] is True  # the observer input is unchanged
    assert b["estimates"]["theta_w_pred"]["identical"] is False
    line = next(s for s in printed_other.splitlines() if "h = 0.03 s" in s)
    assert f"{b['prediction']['rmse']:.6g}" in line
    assert "h = 0.046 s" in printed_same


@pytest.mark.parametrize(
    ("case", "overrides"),
    [
        ("fixed_sine", ()),  # force tracking: the reference predictor feeds the feedforward
        ("decay_following", ()),
        ("free_decay", ()),  # no command at all
        # bias observer on a slipping encoder: θ_e is recovered from the recorded θ̂_w
        ("moving_sine", ("observer.bias_enabled=true", "observer.bias_gain=0.5",
                         "rig.encoder_slip=0.05", "rig.encoder_slip_zone=[0.0, 3.0]")),
    ],
)
def test_every_mode_replays_exactly(case: str, overrides: tuple[str, ...],
                                    tmp_path: Path) -> None:
    run = _mil_run(tmp_path, case, "run.duration=10", *overrides)
    _, out, kpis = replay.run_replay(run)
    assert kpis["reproduced"] is True, kpis["estimates"]
    recorded = _columns(run / "timeseries.csv")
    for name in (*ESTIMATES, "theta_M_cmd", "force_ff"):
        assert np.array_equal(out[name], recorded[name], equal_nan=True), name


def test_observer_settings_change_the_observer_kpi(hybrid_run: Path) -> None:
    _, _, base = replay.run_replay(hybrid_run)
    _, _, slow = replay.run_replay(hybrid_run, ["observer.force_cutoff=0.1"])
    assert slow["estimates"]["force_hat"]["identical"] is False
    assert slow["estimates"]["theta_w_pred"]["identical"] is True
    assert slow["force"]["force_hat_rmse"] != base["force"]["force_hat_rmse"]
    assert slow["force"]["force_mse_recorded"] == base["force"]["force_mse_recorded"]


def test_prediction_kpi_is_zero_for_a_cubic_wheel_motion() -> None:
    """The cubic least-squares predictor (9.6) extrapolates a cubic exactly."""
    config = Config()
    t = np.arange(200) * config.loop.period
    theta = 0.2 + 0.5 * t - 0.3 * t**2 + 0.04 * t**3
    n = t.size
    rec = replay.Recording(
        source="synthetic", kind="mil", config=config, t=t, theta_e=theta,
        x_us=np.zeros(n), force_meas=np.zeros(n), theta_M=np.zeros(n),
        force_ref=np.full(n, np.nan), active=np.zeros(n, dtype=bool),
        running=np.ones(n, dtype=bool), latency=np.full(n, np.nan),
        horizon=0.046, adaptive=False,
    )
    out = replay.replay(rec, config)
    kpis = replay.replay_kpis(rec, config, out)
    assert kpis["prediction"]["samples"] > 150
    assert kpis["prediction"]["rmse"] < 1e-9
    assert kpis["prediction"]["force_rmse"] == pytest.approx(
        config.rig.k_s / config.rig.r * kpis["prediction"]["rmse"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--set", "rig.m_P=2.0"], "replay cannot change rig.m_P"),
        (["--set", "loop.period=0.01"], "replay cannot change loop.period"),
        (["--set", "predictor.horizon=-1"], "predictor.horizon must be"),
        (["--delay", "-0.1"], "--delay must be >= 0"),
    ],
)
def test_bad_overrides_are_one_clear_error(hybrid_run: Path, tmp_path: Path,
                                           args: list[str], message: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        _main(["replay", str(hybrid_run), "--out", str(tmp_path), *args])


def test_missing_source(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such run directory or log"):
        replay.load_recording(tmp_path / "nothing")
    with pytest.raises(ConfigError, match=r"neither timeseries\.csv nor log"):
        replay.load_recording(tmp_path)


# -- MCAP logs ----------------------------------------------------------------------------------
def _record(config: Config, stem: Path, *, streams: tuple[str, ...],
            lost: frozenset[int] = frozenset(), start: float | None = None,
            ) -> tuple[Path, dict]:
    """A hybrid loop on the virtual rig, published as the services would, into an MCAP log.

    Order per sample (as sensing, estimation, actuation, substructure): raw frame → ``sense``;
    calibrated → ``state``; estimation step → ``predicted``; the reference computed from the
    previous sample (one period of loop latency) → command → ``motor_cmd``; the latency →
    ``latency``, fed to the estimation before the next sample; substructure step →
    ``force_ref``. With ``start``, the orchestrating launcher's start at that rig time goes
    on ``control`` first (an operator's Start). Returns the file and the estimates as the loop
    computed them.
    """
    c = config
    T = c.loop.period
    tension = initial_tension(c)
    rig = VirtualRig(c.rig, seed=c.run.seed, duration=c.run.duration + 1.0, tension=tension)
    x_ref = rig.initial_position
    sensing = Sensing(rig.calibration)
    estimation = Estimation(c, x_ref=x_ref, adaptive=c.predictor.adaptive)
    sub = NumericalSubstructure(c, x_P0=x_ref)
    actuation = Actuation(c)
    rig.enable()
    seq: Counter[str] = Counter()
    clock = [0]
    truth: dict[str, list[float]] = {k: [] for k in (*ESTIMATES, "x_pred", "horizon_sub",
                                                     "theta_M_cmd")}
    writer = LogWriter(stem, metadata=run_metadata(config_toml=to_toml(c.to_dict())),
                       drain_interval=0.0)

    def publish(stream: str, t: float, **values: object) -> None:
        if stream in streams and not (stream == "predicted" and round(t / T) in lost):
            payload = messages.encode(stream, seq=seq[stream], t=t, **values)
            writer.enqueue(f"rthm/lab/{stream}", payload, clock[0])
        seq[stream] += 1
        clock[0] += 1000

    if start is not None:
        writer.enqueue("rthm/lab/control", messages.encode(
            "control", seq=0, t=start, command="start", source="orchestrator@lab", run="r"), 0)
    pending: tuple[float, float] | None = None
    force_ref = tension
    for k in range(round(c.run.duration / T)):
        tk = k * T
        f = rig.read(tk)
        publish("sense", tk, counter=f.counter, encoder_count=f.encoder_count,
                us_echo=f.us_echo, bridge_voltage=f.bridge_voltage,
                motor_position=f.motor_position)
        m = sensing.measure(f)
        publish("state", m.t, theta_e=m.theta_e, x_us=m.x_us, force_meas=m.force_meas,
                theta_M=m.theta_M, period=T)
        e = estimation.step(m)
        publish("predicted", e.t, theta_w=e.theta_w, theta_w_pred=e.theta_w_pred,
                x_P_hat=e.x_P_hat, x_pred=e.x_pred, force_hat=e.force_hat,
                force_meas=e.force_meas, theta_M=e.theta_M, horizon=e.horizon,
                horizon_sub=e.horizon_sub)
        if pending is not None:
            t_echo, force_ref = pending
        force_ff = actuation.feedforward_reference(force_ref)
        cmd = actuation.step(e, force_ref, force_ff)
        publish("motor_cmd", e.t, angle=cmd, enabled=True, state="running",
                force_ref=force_ref, force_ff=force_ff)
        if pending is not None:
            age = tk - t_echo
            publish("latency", e.t, latency=age, age=age, latency_smoothed=age)
            estimation.update_latency(age)
        out = sub.step(e.t, e.x_pred, e.horizon_sub)
        publish("force_ref", e.t, force_ref=out.force, x_N=out.x_N, F_ext=out.F_ext)
        pending = (e.t, out.force)
        for name in truth:
            truth[name].append(cmd if name == "theta_M_cmd" else getattr(e, name))
        rig.command(cmd, tk + c.loop.computation_delay)
        rig.advance(tk + T)
    writer.close()
    (path,) = writer.files
    return path, {k: np.array(v) for k, v in truth.items()}


ALL_STREAMS = ("sense", "state", "predicted", "force_ref", "motor_cmd", "latency")


@pytest.fixture(scope="module")
def hybrid_config() -> Config:
    return resolve("hybrid_case1", ["run.duration=12"])[1]


@pytest.mark.parametrize("streams", [ALL_STREAMS, tuple(s for s in ALL_STREAMS if s != "state")],
                         ids=["state", "sense-only"])
def test_mcap_log_replays_exactly(streams: tuple[str, ...], hybrid_config: Config,
                                  tmp_path: Path) -> None:
    path, truth = _record(hybrid_config, tmp_path / "log" / "run", streams=streams)
    rec, out, kpis = replay.run_replay(path)
    assert rec.kind == "mcap" and len(rec) == 600
    assert np.ptp(truth["horizon_sub"]) > 0.01  # the measured latency moved the horizon
    for name, values in truth.items():
        assert out[name].tobytes() == values.tobytes(), name
    assert kpis["reproduced"] is True, kpis["estimates"]
    assert set(kpis["estimates"]) >= {"x_pred", "horizon_sub", "theta_M_cmd"}


def test_mcap_log_with_another_horizon(hybrid_config: Config, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = _record(hybrid_config, tmp_path / "log" / "run", streams=ALL_STREAMS)
    assert _main(["replay", str(tmp_path)]) == 0  # the launch layout: DIR/log/run_*.mcap
    base = json.loads((tmp_path / "replay" / "replay_kpis.json").read_text())
    assert base["reproduced"] is True and base["kind"] == "mcap"
    assert _main(["replay", str(path), "--set", "predictor.horizon=0.06"]) == 0
    out = path.with_name("run_replay")
    other = json.loads((out / "replay_kpis.json").read_text())
    assert other["prediction"]["rmse_at_delay"] != base["prediction"]["rmse_at_delay"]
    assert other["estimates"]["x_pred"]["identical"] is False
    assert "h = 0.06 s" in capsys.readouterr().out
    cols = _columns(out / "replay.csv")
    assert {"recorded_theta_w_pred", "theta_w_pred", "x_pred"} <= set(cols)
    assert not math.isnan(cols["theta_M_cmd"][0])
    assert "t_test" not in cols  # no start in this log: rig time is the only time


def test_a_replay_of_an_operators_log_carries_its_test_time(hybrid_config: Config,
                                                            tmp_path: Path) -> None:
    """An operator started the test at rig time 3.46 s: replay.csv has t_test = t − 3.46."""
    path, _ = _record(hybrid_config, tmp_path / "log" / "run", streams=ALL_STREAMS,
                      start=3.46)
    rec, out, _ = replay.run_replay(path)
    assert rec.test_start == 3.46
    csv_path, _ = replay.write_replay(rec, out, {}, tmp_path / "replay")
    cols = _columns(csv_path)
    np.testing.assert_allclose(cols["t_test"], cols["t"] - 3.46)


def test_a_sample_lost_on_the_way_to_the_log_keeps_the_grid(hybrid_config: Config,
                                                           tmp_path: Path) -> None:
    """Three predicted samples missing from the log (at 2, 4.5 and 7 s): the launcher's
    collection still puts every row on the loop's grid, so the baseline and the per-mode
    verdicts see uniform steps and the rows after a loss keep their times."""
    from rthm.launcher.collect import collect

    T = hybrid_config.loop.period
    lost = frozenset({round(2.0 / T), round(4.5 / T), round(7.0 / T)})
    _record(hybrid_config, tmp_path / "log" / "run", streams=ALL_STREAMS, lost=lost)
    result = collect(tmp_path, hybrid_config, "hybrid_case1")
    t = result.signals["t"]
    assert t.size == round(hybrid_config.run.duration / T)
    np.testing.assert_allclose(np.diff(t), T, rtol=0, atol=1e-9)
    assert result.kpis["samples"]["logged"] == t.size - 3
    assert all(m["reasons"] == [] or "uniform" not in " ".join(m["reasons"])
               for m in result.kpis["validity"]["modes"])
    # the baseline at the rows after the losses is the baseline of those times
    grid = np.arange(round(hybrid_config.run.duration / T)) * T
    np.testing.assert_allclose(result.baseline["x_P"], _baseline_x_P(hybrid_config, grid),
                               rtol=0, atol=1e-12)


def _baseline_x_P(config: Config, t: np.ndarray) -> np.ndarray:
    from rthm.cases import load_signal
    from rthm.runtime.evaluate import baseline_signals

    return baseline_signals(config, t, load_signal(config, t), config.rig.k_P,
                            initial_tension(config))["x_P"]
