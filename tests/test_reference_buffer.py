"""The actuation's reference buffer: a steady age whatever the network does (rthm.runtime.loop)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rthm.cases import resolve
from rthm.runtime import mil
from rthm.runtime.loop import ReferenceBuffer

T = 0.02


def force(t: float) -> float:
    """A smooth reference: the 0.1 and 0.53 Hz modes of Case I, a few newtons."""
    return 5.0 + 2.0 * math.sin(2 * math.pi * 0.1 * t) + 0.3 * math.sin(2 * math.pi * 0.53 * t)


def filled(times: list[float], round_trip: float) -> ReferenceBuffer:
    buf = ReferenceBuffer(T)
    for t in times:
        buf.add(t, t + round_trip, force(t), t)
    return buf


def test_on_the_grid_the_reference_is_the_one_echoing_n_periods_back() -> None:
    buf = filled([k * T for k in range(50)], 0.030)
    assert buf.periods == 2  # ceil((30 + 2 margin) / 20)
    ref = buf.at(49 * T + 2 * T)
    assert ref is not None and ref.kind == "exact"
    assert ref.t_echo == pytest.approx(49 * T) and ref.force == force(49 * T)
    assert ref.extra == pytest.approx(49 * T)


def test_an_off_grid_state_gets_the_force_interpolated_at_a_steady_age() -> None:
    """A state sampled 4 ms late (one stream period) used to take the reference a period
    older; now the age stays n·T and the force is the line between its neighbours, within
    the interpolation bound T²/8·max|f''|."""
    buf = filled([k * T for k in range(50)], 0.030)
    t_state = 45 * T + 0.004
    ref = buf.at(t_state)
    assert ref is not None and ref.kind == "interpolated"
    assert t_state - ref.t_echo == pytest.approx(2 * T)
    f0, f1 = force(43 * T), force(44 * T)
    assert ref.force == pytest.approx(f0 + 0.2 * (f1 - f0), rel=1e-12)
    curvature = 2.0 * (2 * math.pi * 0.1) ** 2 + 0.3 * (2 * math.pi * 0.53) ** 2
    assert abs(ref.force - force(t_state - 2 * T)) <= T**2 / 8 * curvature


@pytest.mark.parametrize("late", [1, 3, 5])
def test_a_late_reference_is_extrapolated_not_held(late: int) -> None:
    """References ``late`` periods late, at every point of 30 s of a Case I-like force: the
    age stays n·T, the force is the line through the two newest, inside the Lagrange bound
    L(L+1)T²/2·max|f''| everywhere, and ≥ 5× closer (RMS) than holding the newest (the age
    growing by ``late`` periods) would be."""
    curvature = 2.0 * (2 * math.pi * 0.1) ** 2 + 0.3 * (2 * math.pi * 0.53) ** 2
    n = 1500
    times = [k * T for k in range(n)]
    errors, held = [], []
    for k in range(10, n - late - 2):
        buf = filled(times[: k + 1], 0.030)  # newest echo k·T; the next ``late`` are missing
        t_state = times[k] + (late + 2) * T
        ref = buf.at(t_state)
        assert ref is not None and ref.kind == "extrapolated"
        assert t_state - ref.t_echo == pytest.approx(2 * T)
        f_prev, f_new = force(times[k - 1]), force(times[k])
        assert ref.force == pytest.approx(f_new + late * (f_new - f_prev), rel=1e-12)
        truth = force(times[k] + late * T)
        assert abs(ref.force - truth) <= late * (late + 1) * T**2 / 2 * curvature
        errors.append(ref.force - truth)
        held.append(f_new - truth)
    assert np.sqrt(np.mean(np.square(errors))) < 0.2 * np.sqrt(np.mean(np.square(held)))


def test_a_line_is_extrapolated_exactly_and_held_at_its_end_past_the_limit() -> None:
    buf = ReferenceBuffer(T, margin=0.002)
    for k in range(30):
        buf.add(k * T, k * T + 0.01, 1.0 + 3.0 * k * T)
    assert buf.periods == 1
    ref = buf.at(31 * T)  # target 30·T: one period beyond the newest
    assert ref is not None and ref.kind == "extrapolated"
    assert ref.force == pytest.approx(1.0 + 3.0 * 30 * T, rel=1e-12)
    at_limit = buf.at(29 * T + 6 * T)  # five periods beyond: the limit
    assert at_limit is not None and at_limit.kind == "extrapolated"
    for beyond in (6.5, 7, 20):  # past it: the line's value at the limit, no step back
        ref = buf.at(29 * T + (beyond + 1) * T)
        assert ref is not None and ref.kind == "held"
        assert ref.t_echo == pytest.approx(34 * T)
        assert ref.force == pytest.approx(at_limit.force, rel=1e-12)
        assert ref.force == pytest.approx(1.0 + 3.0 * 34 * T, rel=1e-12)
    assert buf.counts == {"exact": 0, "interpolated": 0, "extrapolated": 2, "held": 3}


def test_the_slope_is_never_taken_over_echoes_closer_than_half_a_period() -> None:
    """A stalled rig can deliver echoes one 4 ms frame (or less) apart; the line then goes
    through the newest and the newest at least T/2 older, so noise between close echoes is
    not amplified by (late / spacing)."""
    buf = ReferenceBuffer(T, margin=0.002)
    for k in range(10):
        buf.add(k * T, k * T + 0.01, 2.0)  # a steady 2 N
    buf.add(9 * T + 0.004, 9 * T + 0.014, 2.05)  # 50 mN of noise, 4 ms later
    buf.add(9 * T + 0.004 + 1e-12, 9 * T + 0.015, 1.95)  # and 1e-12 s after that
    ref = buf.at(9 * T + 0.004 + 4 * T)  # three periods late
    assert ref is not None and ref.kind == "extrapolated"
    # the line's base is at least T/2 older than the newest: |slope| <= 0.05 N / (T/2); over
    # the newest two echoes (1e-12 s apart) it would have been 5e10 N/s
    assert abs(ref.force - 1.95) <= 0.05 / (T / 2) * 3 * T + 1e-12
    assert abs(ref.force - 2.0) < 0.5
    lonely = ReferenceBuffer(T)
    lonely.add(1.0, 1.01, 3.0)
    lonely.add(1.001, 1.011, 3.5)  # no reference half a period older: hold the newest
    ref = lonely.at(1.001 + 2 * T)
    assert ref is not None and (ref.kind, ref.force) == ("held", 3.5)


def test_before_any_reference_there_is_none_and_old_states_get_the_oldest() -> None:
    buf = ReferenceBuffer(T)
    assert buf.at(1.0) is None
    buf.add(1.0, 1.0, 4.0)  # same-tick round trip (co-located)
    buf.add(0.5, 1.0, 9.0)  # an older echo arriving later is dropped
    assert buf.periods == 0
    ref = buf.at(0.9)
    assert ref is not None and (ref.kind, ref.force, ref.t_echo) == ("held", 4.0, 1.0)
    ref = buf.at(1.0)
    assert ref is not None and (ref.kind, ref.force) == ("exact", 4.0)


def test_a_median_at_a_period_boundary_does_not_flip_the_age() -> None:
    """Round trips alternating 17 and 19 ms (+2 ms margin: 19–21 ms) would switch the age
    between one and two periods; once up at two it stays until one period covers the median
    plus margin with 2 ms more to spare."""
    buf = ReferenceBuffer(T, window=5)
    for k in range(40):
        buf.add(k * T, k * T + (0.019 if k % 2 else 0.017), 1.0)
        if k >= 1:
            assert buf.periods == 2, k
    for k in range(40, 50):  # 16.5 ms + 2 ms margin + 2 ms: not yet
        buf.add(k * T, k * T + 0.0165, 1.0)
    assert buf.periods == 2
    for k in range(50, 60):  # 15.5 ms + 2 ms + 2 ms = 19.5 ms: one period covers it
        buf.add(k * T, k * T + 0.0155, 1.0)
    assert buf.periods == 1


def test_jittered_lossy_link_in_mil_keeps_the_age_steady() -> None:
    """10 ms ± 3 ms each way, 5 % loss: the age is n·T whenever a reference was at most five
    periods late, and the run agrees with a clean link of the same delay better than the
    half-percent level of the hybrid-vs-baseline error."""
    _, clean_cfg = resolve("hybrid_case1", ["network.delay=0.01", "run.duration=40"])
    _, rough_cfg = resolve("hybrid_case1", ["network.delay=0.01", "network.jitter=0.003",
                                            "network.loss=0.05", "run.duration=40"])
    clean, rough = mil.run(clean_cfg), mil.run(rough_cfg)
    age = rough.signals["age"][100:]
    values, counts = np.unique(np.round(age, 9), return_counts=True)
    steady = values[np.argmax(counts)]
    assert steady == pytest.approx(0.04)
    assert counts.max() / age.size > 0.99
    x_c, x_r = clean.signals["x_P"], rough.signals["x_P"]
    span = np.ptp(clean.baseline["x_P"])
    assert np.sqrt(np.mean((x_r - x_c) ** 2)) / span < 0.005
