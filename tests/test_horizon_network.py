"""Unit tests to the sample on virtual time: the latency estimate behind the substructure's
horizon (rthm.blocks.horizon, DESIGN §4) and the modelled network link of MIL runs
(rthm.blocks.network)."""

from __future__ import annotations

import math
import statistics

import numpy as np
import pytest

from rthm.blocks.horizon import HorizonEstimator
from rthm.blocks.network import DelayLine

# -- HorizonEstimator -----------------------------------------------------------------------

def _run(est: HorizonEstimator, samples: list[float], start: float = 0.0) -> list[float]:
    state, out = est.initial_state(start), []
    for s in samples:
        state, smoothed = est.step(state, s)
        out.append(smoothed)
    return out


def test_a_step_in_latency_is_followed_at_the_rate_limit_exactly() -> None:
    est = HorizonEstimator(dt=0.02, window=5, max_rate=0.05)  # 1 ms per sample at most
    out = _run(est, [0.010] * 30, start=0.0)
    # the median is 10 ms from the first sample on; L̂ climbs 1 ms per sample, then holds
    assert out[:12] == pytest.approx([1e-3 * (k + 1) for k in range(10)] + [0.010, 0.010])
    assert out[-1] == pytest.approx(0.010, abs=1e-15)


def test_the_median_ignores_an_outlier_that_fills_less_than_half_the_window() -> None:
    est = HorizonEstimator(dt=0.02, window=5, max_rate=10.0)  # no rate limit to speak of
    samples = [0.004] * 10 + [0.200, 0.200] + [0.004] * 10
    out = _run(est, samples, start=0.004)
    assert out == pytest.approx([0.004] * len(samples))  # two of five: never the median
    three = [0.004] * 10 + [0.200] * 3 + [0.004] * 10
    assert max(_run(est, three, start=0.004)) == pytest.approx(0.200)  # three of five: it is


def test_an_even_window_takes_the_mean_of_the_middle_two() -> None:
    est = HorizonEstimator(dt=0.02, window=4, max_rate=10.0)
    out = _run(est, [0.001, 0.002, 0.003, 0.010], start=0.0)
    assert out[-1] == pytest.approx(statistics.median([0.001, 0.002, 0.003, 0.010]))
    assert out[1] == pytest.approx(0.0015)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -0.001])
def test_a_non_finite_or_negative_sample_changes_nothing(bad: float) -> None:
    est = HorizonEstimator(dt=0.02, window=5, max_rate=0.05)
    state, _ = est.step(est.initial_state(0.003), 0.003)
    after, smoothed = est.step(state, bad)
    assert after == state and smoothed == state.latency


@pytest.mark.parametrize("kwargs", [{"dt": 0.0}, {"dt": math.nan}, {"dt": 0.02, "window": 0},
                                    {"dt": 0.02, "max_rate": 0.0}])
def test_bad_parameters_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        HorizonEstimator(**kwargs)  # type: ignore[arg-type]


def test_against_a_direct_rolling_median_with_a_rate_limit() -> None:
    rng = np.random.default_rng(3)
    samples = list(0.005 + 0.001 * rng.standard_normal(400) + 0.02 * (np.arange(400) > 200))
    est = HorizonEstimator(dt=0.02, window=7, max_rate=0.05)
    got = _run(est, samples)
    expect, latency = [], 0.0
    for k in range(len(samples)):
        target = float(np.median(samples[max(0, k - 6):k + 1]))
        latency += float(np.clip(target - latency, -0.001, 0.001))
        expect.append(latency)
    assert min(samples) >= 0.0  # (a negative sample is ignored: another test)
    assert got == pytest.approx(expect, abs=1e-15)


# -- DelayLine ------------------------------------------------------------------------------

def test_a_fixed_delay_delivers_each_message_exactly_that_late_in_order() -> None:
    line = DelayLine(delay=0.03, jitter=0.0, loss=0.0, rng=np.random.default_rng(0))
    for k in range(10):
        line.send(0.02 * k, k)
    assert line.receive(0.0499) == [0]  # sent at 0, due at 0.03; the next is due at 0.05
    got = line.receive_timed(1.0)
    assert [m for _, m in got] == list(range(1, 10))
    assert [a for a, _ in got] == pytest.approx([0.02 * k + 0.03 for k in range(1, 10)])
    assert line.sent == 10 and line.lost == 0 and line.receive(2.0) == []


def test_jitter_reorders_by_arrival_and_never_delivers_before_the_send() -> None:
    line = DelayLine(delay=0.001, jitter=0.01, loss=0.0, rng=np.random.default_rng(1))
    sent = {k: 0.002 * k for k in range(500)}
    for k, t in sent.items():
        line.send(t, k)
    got = line.receive_timed(10.0)
    arrivals = [a for a, _ in got]
    assert arrivals == sorted(arrivals)  # in arrival order
    assert all(a >= sent[k] for a, k in got)  # truncated at zero delay
    order = [k for _, k in got]
    assert order != sorted(order)  # 10 ms jitter on 2 ms spacing does reorder
    # the same seed draws the same delays: the delays are delay + jitter·N(0,1), cut at 0
    rng = np.random.default_rng(1)
    expect = {k: sent[k] + max(0.0, 0.001 + 0.01 * float(rng.standard_normal()))
              for k in range(500)}
    assert {k: a for a, k in got} == pytest.approx(expect)


def test_loss_drops_the_expected_share_and_counts_it() -> None:
    line = DelayLine(delay=0.0, jitter=0.0, loss=0.2, rng=np.random.default_rng(2))
    for k in range(5000):
        line.send(0.001 * k, k)
    delivered = line.receive(10.0)
    assert line.lost + len(delivered) == line.sent == 5000
    # binomial: 1000 ± 28 (1 sigma); 5 sigma either way
    assert abs(line.lost - 1000) < 5 * math.sqrt(5000 * 0.2 * 0.8)
