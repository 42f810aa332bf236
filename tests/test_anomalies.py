"""What a report and the terminal summary flag next to the verdict (rthm.results.anomalies),
and the test-time origin an operator's start sets (the substructure's hold and t0)."""

from __future__ import annotations

import numpy as np

from rthm.cases import resolve
from rthm.results import anomalies
from rthm.results.output import summary_lines
from rthm.runtime.loop import NumericalSubstructure


def test_latency_spikes_are_found_with_their_times() -> None:
    t = np.arange(0.0, 60.0, 0.004)
    rng = np.random.default_rng(3)
    latency = 0.003 + 0.0003 * rng.standard_normal(t.size)
    for start, peak in ((12.0, 0.081), (40.0, 0.030)):
        i = round(start / 0.004)
        latency[i:i + 5] = peak
    limit, spikes = anomalies.latency_spikes(t, latency)
    assert 0.012 < limit < 0.016  # median + 10 ms beats 5 × median here
    assert [round(s, 3) for s, _ in spikes] == [12.0, 40.0]
    assert [v for _, v in spikes] == [0.081, 0.030]
    # a latency that never leaves its noise has none
    assert anomalies.latency_spikes(t, 0.003 + 0.0003 * rng.standard_normal(t.size))[1] == []


def test_force_error_spikes_beyond_the_robust_spread() -> None:
    t = np.arange(0.0, 20.0, 0.02)
    error = 0.03 * np.sin(2 * np.pi * 0.5 * t)
    error[500:503] = [0.4, -0.7, 0.2]
    limit, spikes = anomalies.force_spikes(t, error)
    assert limit == anomalies.FORCE_FLOOR  # 6 robust σ of a 0.03 N sine (0.19 N) is below
    assert len(spikes) == 1 and spikes[0][0] == t[500] and spikes[0][1] == 0.7


def test_find_orders_the_kinds_and_the_summary_prints_them() -> None:
    t = np.arange(0.0, 10.0, 0.02)
    latency = np.full(t.size, 0.003)
    latency[100] = 0.2
    kpis = {"samples": {"expected": 500, "logged": 497, "gaps": [3.0]},
            "ended": {"cause": "E-STOP at the console", "t": 9.5}}
    found = anomalies.find({"t": t, "latency": latency}, kpis, None)
    assert [a["kind"] for a in found] == ["ended", "samples", "latency"]
    assert "3 of 500 loop samples" in found[1]["text"] and "3.00" in found[1]["text"]
    assert "200 ms at 2.0 s" in found[2]["text"]
    lines = summary_lines({}, found)
    assert len(lines) == 3 and all(line.strip().startswith("anomaly") for line in lines)
    assert anomalies.find({"t": t}, {}, None) == []
    loops = {"overruns": {"rig": {"count": 3, "times": [1.5, 7.25], "complete": True},
                          "sensing": {"count": 0, "times": [], "complete": True}}}
    found = anomalies.find({"t": t}, loops, None)
    assert [a["kind"] for a in found] == ["overruns"]  # the quiet loop is not named
    assert found[0]["text"] == "3 period(s) overrun by the rig loop (at t = 1.50, 7.25 s)"


def test_a_measured_delay_beyond_the_horizon_band_is_named_with_its_time() -> None:
    """MIL on a rig whose actuator is 57 ms (30 ms dead time) with the horizon typed at 40 ±
    10 ms: the horizon can follow the measurement to 50 ms only. A band that holds it, or a
    typed horizon, is not an anomaly."""
    from rthm.runtime import mil

    def run(*sets: str) -> list[dict[str, object]]:
        _, cfg = resolve("moving_sine", ["run.duration=12", "rig.motor_dead_time=0.030",
                                         "predictor.horizon=0.040", *sets])
        return anomalies.of_result(mil.run(cfg))

    held = [a for a in run("predictor.horizon_source=measured", "predictor.horizon_band=0.01")
            if a["kind"] == "horizon"]
    assert len(held) == 1
    text = str(held[0]["text"])
    assert "band 30-50 ms" in text and "from t = 2.5 s" in text and "up to 57.0 ms" in text
    assert not [a for a in run("predictor.horizon_source=measured") if a["kind"] == "horizon"]
    assert not [a for a in run("predictor.horizon_source=typed", "predictor.horizon_band=0.01")
                if a["kind"] == "horizon"]
    # a typed horizon beyond the 0.2 s search: the estimator starts at 0.2 s, below the band,
    # and measures nothing here (a 57 ms rig): nothing measured left the band
    assert not [a for a in run("predictor.horizon_source=measured", "predictor.horizon=0.25")
                if a["kind"] == "horizon"]


def test_the_substructure_holds_at_rest_before_the_start_and_counts_time_from_it() -> None:
    _, config = resolve("hybrid_case1", ["run.duration=20"])
    x_P0 = 0.244
    late = NumericalSubstructure(config, x_P0=x_P0)
    rest = late.x.copy()
    for k in range(200):  # four seconds armed before the operator's start
        out = late.hold(-4.0 + 0.02 * k, x_P0 + 1e-3 * np.sin(k))
        assert out.force == out.force  # a force for the reference buffer, finite
    assert np.array_equal(late.x, rest) and late.last_t is None  # not one step taken
    on_time = NumericalSubstructure(config, x_P0=x_P0)
    t0 = 123.46  # the start's t on the rig clock
    for k in range(300):
        x = x_P0 + 0.01 * np.sin(0.3 * k)
        a = on_time.step(0.02 * k, x, 0.046)
        b = late.step(t0 + 0.02 * k, x, 0.046, t0=t0)
        assert abs(a.force - b.force) < 1e-9 and abs(a.t_model - b.t_model) < 1e-9
        assert abs(a.F_ext - b.F_ext) < 1e-9


def test_a_held_model_catches_up_to_its_lead_at_the_start() -> None:
    """The substructure learns of the start only with it: its first step runs the model from
    rest at model time 0 to the sample's model time t − t0 + horizon_sub, each step with its
    own load, as a model that had run from the start would (here: one stepped sample by sample
    with no horizon, from the same rest)."""
    _, config = resolve("hybrid_case1", ["run.duration=20"])  # a 3 N step load at t = 0
    T, x_P0, t0 = config.loop.period, 0.244, 57.3
    held = NumericalSubstructure(config, x_P0=x_P0)
    held.hold(t0 - T, x_P0)
    first = held.step(t0, x_P0, 3 * T, t0=t0, catch_up=True)
    ran = NumericalSubstructure(config, x_P0=x_P0)
    for k in range(3):
        ran.step(k * T, x_P0, 0.0)
    same = ran.step(3 * T, x_P0, 0.0)
    assert abs(first.t_model - 3 * T) < 1e-12
    assert abs(first.force - same.force) < 1e-9 and abs(first.x_N - same.x_N) < 1e-12
    rest = NumericalSubstructure(config, x_P0=x_P0)
    assert abs(held.position() - rest.position()) > 1e-5  # it moved: the load acted
