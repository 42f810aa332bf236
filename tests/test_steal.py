"""The launcher's measure of CPU time the host takes from a virtual machine during a test, and
how it attributes latency spikes to it (rthm.launcher.launch.StealMeter)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from rthm.launcher.launch import STOLEN, StealMeter, cpu_steal


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/stat is Linux's")
def test_cpu_steal_reads_a_counter_that_never_goes_back() -> None:
    first = cpu_steal()
    assert first is not None and first >= 0.0
    second = cpu_steal()
    assert second is not None and second >= first


def _meter(stolen: list[float]) -> StealMeter:
    meter = StealMeter(clock=lambda: 0.0)
    meter.seconds = [(float(i + 1), s) for i, s in enumerate(stolen)]  # second i ends at i + 1
    return meter


def test_spikes_in_a_stolen_second_are_attributed_and_the_others_are_not() -> None:
    # ten seconds, the host took 0.2 s in the fourth (t in [3, 4]) only
    meter = _meter([0.0, 0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    t = np.arange(0.0, 10.0, 0.02)
    latency = np.full(t.size, 0.003)
    latency[np.searchsorted(t, 3.5)] = 0.022  # in the stolen second
    latency[np.searchsorted(t, 8.5)] = 0.025  # four seconds away from it
    k = meter.kpis(t, latency, 10.0)
    assert k is not None
    assert k["total"] == pytest.approx(0.2)
    assert k["seconds"] == 1 and k["max_per_second"] == pytest.approx(0.2)
    assert k["spikes"] == 2 and k["spikes_in_stolen_seconds"] == 1


def test_no_steal_attributes_nothing() -> None:
    meter = _meter([STOLEN / 2] * 5)  # below the threshold: the counter's own tick
    t = np.arange(0.0, 5.0, 0.02)
    latency = np.full(t.size, 0.003)
    latency[10] = 0.05
    k = meter.kpis(t, latency, 5.0)
    assert k is not None and k["seconds"] == 0 and k["spikes"] == 1
    assert k["spikes_in_stolen_seconds"] == 0


def test_no_measurement_gives_none() -> None:
    assert StealMeter(clock=lambda: 0.0).kpis(np.zeros(0), np.zeros(0), 10.0) is None


def test_a_spike_in_a_clean_second_next_to_a_stolen_one_is_not_attributed() -> None:
    meter = _meter([0.0, 0.0, 0.0, 0.2, 0.0, 0.0])  # only (3, 4] stolen
    t = np.arange(0.0, 6.0, 0.02)
    latency = np.full(t.size, 0.003)
    for at in (2.1, 4.9, 4.05):  # clean, clean, within SPIKE_REACH after the stolen second
        latency[np.searchsorted(t, at)] = 0.03
    k = meter.kpis(t, latency, 6.0)
    assert k is not None and k["spikes"] == 3 and k["spikes_in_stolen_seconds"] == 1


def test_seconds_after_the_test_are_left_out() -> None:
    meter = _meter([0.0] * 10 + [0.3, 0.3])  # the clean-up's seconds 11 and 12 stolen
    t = np.arange(0.0, 10.0, 0.02)
    k = meter.kpis(t, np.full(t.size, 0.003), 10.0)
    assert k is not None and k["total"] == 0.0 and k["seconds"] == 0
