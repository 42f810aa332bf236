"""The actuator's equivalent delay measured online (rthm.blocks.actuator_delay).

Against closed forms and an independent simulation (scipy's lsim of the lag), in MIL on the
virtual rig, and on the emulated hardware in real time at 9600 and 115200 baud with motor
dead times of 10, 19 and 30 ms, where the reference is the emulator's own truth: the phase
delay at the command's frequency between the commanded angle (at its sample time) and the
true motor angle, from a least-squares sine fit (not the estimator's cross-correlation).
``make test`` runs one of those experiments (115200 baud, 19 ms) with a bound on behaviour
(5 ms); every setting to its target (2 ms) is ``make bench``'s.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from scipy import signal
from test_distributed import QUALITY_PRIORITY

from rthm.blocks.actuator_delay import ActuatorDelayEstimator, ActuatorDelayParams
from rthm.cases import resolve
from rthm.config import Config
from rthm.runtime import mil

F = 0.5  # Hz: near the physical mode (0.52 Hz)
W = 2 * math.pi * F


def equivalent_delay(*, period: float, transport: float, dead: float, lag: float) -> float:
    """Phase delay at W of hold (T/2) → transport → dead time → first-order lag [s]."""
    return period / 2 + transport + dead + math.atan(W * lag) / W


def simulated_motor(*, period: float, transport: float, dead: float, lag: float,
                    duration: float, amplitude: float = 0.3,
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Commands θ_cmd(k·T) = A sin(W k T), held, moved by ``transport + dead`` and lagged
    (scipy.signal.lsim on a 0.1 ms grid); returns (command times, commands, motor on the
    fine grid)."""
    tk = np.arange(0.0, duration, period)
    cmd = amplitude * np.sin(W * tk)
    fine = np.arange(0.0, duration, 1e-4)
    idx = np.searchsorted(tk, fine - transport - dead, side="right") - 1
    held = np.where(idx >= 0, cmd[np.maximum(idx, 0)], 0.0)
    if lag > 0:
        _, motor, _ = signal.lsim(([1.0], [lag, 1.0]), held, fine)
    else:
        motor = held
    return tk, cmd, np.asarray(motor)


def feed(est: ActuatorDelayEstimator, tk: np.ndarray, cmd: np.ndarray, fine: np.ndarray,
         motor: np.ndarray, *, read_times: np.ndarray) -> None:
    for t, c in zip(tk, cmd, strict=True):
        est.command(float(t), float(c))
    j = 0
    for t in read_times:
        est.position(float(t), float(np.interp(t, fine, motor)))
        while j < tk.size and tk[j] <= t:
            j += 1
        est.update(float(t))


@pytest.mark.parametrize(("dead", "lag"), [(0.010, 0.013), (0.019, 0.013), (0.030, 0.0),
                                           (0.030, 0.030)])
def test_the_estimate_is_the_phase_delay_of_hold_dead_time_and_lag(dead: float,
                                                                   lag: float) -> None:
    T, transport = 0.02, 0.004
    tk, cmd, motor = simulated_motor(period=T, transport=transport, dead=dead, lag=lag,
                                     duration=12.0)
    fine = np.arange(0.0, 12.0, 1e-4)
    est = ActuatorDelayEstimator(initial=0.0)
    # read back at irregular times, as POS answers come (every 20-40 ms)
    rng = np.random.default_rng(1)
    reads = np.cumsum(rng.uniform(0.02, 0.04, 500))
    feed(est, tk, cmd, fine, motor, read_times=reads[reads < 12.0])
    want = equivalent_delay(period=T, transport=transport, dead=dead, lag=lag)
    assert est.state.valid >= 10
    assert est.state.delay == pytest.approx(want, abs=0.0005), (est.state, want)


def locked_experiment(*, dead: float, every: int,
                      runs: list[tuple[float, float | None]]) -> list[float]:
    """Targets every 20 ms, of which every ``every``-th goes to the drive (a line that carries
    fewer), each taken 4 ms (+ up to 3 ms of jitter) after its sample and held; the motor
    (dead time, 13 ms lag: scipy's lsim) read back once a hold, ``phase`` after the target was
    taken, by an estimator given ``lag``, for each (phase, lag) of ``runs``. Returns each
    estimate's error against the motor's phase delay at W from the commands, by a sine fit
    of the simulated motor."""
    T, tau, duration = 0.02, 0.013, 9.0
    rng = np.random.default_rng(2)
    tk = np.arange(0.0, duration, T)[::every]
    cmd = 0.3 * np.sin(W * tk)
    taken = tk + 0.004 + rng.uniform(0.0, 0.003, tk.size)
    fine = np.arange(0.0, duration, 2e-4)
    idx = np.searchsorted(taken, fine - dead, side="right") - 1
    held = np.where(idx >= 0, cmd[np.maximum(idx, 0)], 0.0)
    _, motor, _ = signal.lsim(([1.0], [tau, 1.0]), held, fine)
    late = fine > 3.0
    want = ((-sine_phase(fine[late], np.asarray(motor)[late])) % (2 * math.pi)) / W
    errors = []
    for phase, lag in runs:
        est = ActuatorDelayEstimator(initial=0.0, lag=lag)
        for t, c, a in zip(tk, cmd, taken, strict=True):
            est.command(float(t), float(c), float(a))
        for a in taken + dead + phase:
            if a < duration:
                est.position(float(a), float(np.interp(a, fine, motor)))
                est.update(float(a))
        assert est.state.valid >= 5
        assert est.locked  # one read-back a hold, at one point of it
        errors.append(est.state.delay - want)
    return errors


@pytest.mark.parametrize("every", [1, 2])
@pytest.mark.parametrize("dead", [0.010, 0.019, 0.030])
def test_read_backs_locked_to_the_hold_are_read_through_the_lag(dead: float,
                                                                 every: int) -> None:
    """One read-back a hold, always at one point of it (9600 baud: one LA + M + POS batch
    every 40 ms; MIL: the motor read at the ticks): the hold model with the motor's lag is
    within 0.3 ms of the closed form at every phase, where the plain model is off by up to
    half a hold."""
    phases = (0.0, 0.006, 0.013)
    plain = locked_experiment(dead=dead, every=every, runs=[(p, None) for p in phases])
    held = locked_experiment(dead=dead, every=every, runs=[(p, 0.013) for p in phases])
    assert max(abs(e) for e in held) < 0.0003, held
    assert max(abs(e) for e in plain) > 0.0008, plain  # what the hold model is for


def line_experiment(*, dead: float = 0.019, tau: float = 0.013, lag: float | None = 0.013,
                    drop: tuple[int, ...] = (), spread: float = 0.0, duration: float = 10.0,
                    seed: int = 1) -> tuple[float, ActuatorDelayEstimator]:
    """A 9600-baud line: every 40 ms a batch takes the newest target (20 ms loop, 4 ms
    transport), but not the batches n with n % 5 in ``drop`` (irregular holds, the same in
    every window); the motor (dead time, lag τ: scipy's lsim) read back 12 ms after each
    acknowledgement, plus up to ``spread`` of the hold at random. Returns (the motor's phase
    delay at W from the commands by a sine fit, the estimator)."""
    rng = np.random.default_rng(seed)
    tk = np.arange(0.0, duration, 0.02)
    cmd = 0.3 * np.sin(W * tk)
    taken, sent = [], []
    for n, s in enumerate(np.arange(0.04, duration, 0.04)):
        i = int(np.searchsorted(tk + 0.004, s, side="right")) - 1
        if n % 5 not in drop and (not sent or i > sent[-1]):
            taken.append(s + 0.002)
            sent.append(i)
    ta, idx = np.asarray(taken), np.asarray(sent)
    fine = np.arange(0.0, duration, 2e-4)
    k = np.searchsorted(ta, fine - dead, side="right") - 1
    held = np.where(k >= 0, cmd[idx[np.maximum(k, 0)]], 0.0)
    _, motor, _ = signal.lsim(([1.0], [tau, 1.0]), held, fine) if tau > 0 else (0, held, 0)
    motor = np.asarray(motor)
    est = ActuatorDelayEstimator(initial=0.046, lag=lag)
    for a, i in zip(ta, idx, strict=True):
        est.command(float(tk[i]), float(cmd[i]), float(a))
        r = a + 0.012 + spread * 0.04 * rng.random()
        if r < duration:
            est.position(float(r), float(np.interp(r, fine, motor)))
        est.update(float(a))
    late = fine > 3.0
    return ((-sine_phase(fine[late], motor[late])) % (2 * math.pi)) / W, est


@pytest.mark.parametrize(("drop", "spread"), [((2,), 0.0), ((1, 3), 0.0), ((), 0.42)])
def test_the_hold_model_follows_a_line_that_drops_batches_or_half_locks(
        drop: tuple[int, ...], spread: float) -> None:
    """Irregular holds (one or two batches in five not sent: 40, 80 and 120 ms holds) and
    read-backs spread over part of the hold (mean resultant length ≈ 0.7): within 0.5 ms of
    the sine-fit truth, on one model the whole run."""
    truth, est = line_experiment(drop=drop, spread=spread)
    assert est.state.valid >= 5 and est.locked
    assert est.state.delay == pytest.approx(truth, abs=0.0005), (est.state, truth)


def test_a_motor_too_fast_for_its_hold_gives_no_estimate_rather_than_a_wrong_one() -> None:
    """τ = 2 ms against 40 ms holds read at one point: the step's place in the hold cannot be
    told (a plain estimate is off by up to 20 ms): the typed horizon stays."""
    _, est = line_experiment(tau=0.002, lag=0.002)
    assert est.state.valid == 0 and est.state.delay == 0.046


def test_a_delay_beyond_the_search_gives_no_estimate() -> None:
    """A 150 ms dead time puts the motor's delay at 205 ms, beyond the 200 ms search (and the
    actuator stream's range): no window is accepted, the published delay stays in range."""
    truth, est = line_experiment(dead=0.150)
    assert truth > 0.2
    assert est.state.valid == 0 and 0.0 <= est.state.delay <= 0.2


def test_read_backs_spread_over_the_hold_use_the_plain_model_and_no_lag() -> None:
    """Spread read-backs need no lag: with a lag 3 ms off the estimate is the same."""
    T, transport, dead = 0.02, 0.004, 0.019
    tk, cmd, motor = simulated_motor(period=T, transport=transport, dead=dead, lag=0.013,
                                     duration=12.0)
    fine = np.arange(0.0, 12.0, 1e-4)
    reads = np.cumsum(np.random.default_rng(1).uniform(0.005, 0.015, 3000))
    results = []
    for lag in (None, 0.013, 0.010):
        est = ActuatorDelayEstimator(initial=0.0, lag=lag)
        for t, c in zip(tk, cmd, strict=True):
            est.command(float(t), float(c), float(t + transport))
        for t in reads[reads < 12.0]:
            est.position(float(t), float(np.interp(t, fine, motor)))
            est.update(float(t))
        assert not est.locked
        results.append(est.state.delay)
    want = equivalent_delay(period=T, transport=transport, dead=dead, lag=0.013)
    assert results[0] == pytest.approx(want, abs=0.0005)
    assert results[1] == results[2] == results[0]


@pytest.mark.parametrize("lag", [-0.001, 1.0, math.nan])
def test_a_bad_lag_is_refused(lag: float) -> None:
    with pytest.raises(ValueError, match="lag"):
        ActuatorDelayEstimator(initial=0.046, lag=lag)


def test_too_little_motion_teaches_nothing_and_keeps_the_typed_horizon() -> None:
    est = ActuatorDelayEstimator(initial=0.046)
    for k in range(600):
        t = k * 0.02
        est.command(t, 0.4 + 1e-4 * math.sin(W * t))
        est.position(t, 0.4 + 1e-4 * math.sin(W * (t - 0.03)))
        est.update(t)
    assert est.state.delay == 0.046 and est.state.valid == 0 and est.state.rejected > 10


def test_a_motor_that_does_not_follow_its_command_is_not_believed() -> None:
    rng = np.random.default_rng(3)
    est = ActuatorDelayEstimator(initial=0.046)
    for k in range(600):
        t = k * 0.02
        est.command(t, 0.3 * math.sin(W * t))
        est.position(t, 0.3 * rng.standard_normal())
        est.update(t)
    assert est.state.valid == 0 and est.state.delay == 0.046


@pytest.mark.parametrize("gain", [0.9, 1.06])
def test_a_motor_that_does_not_follow_one_to_one_is_not_believed(gain: float) -> None:
    """Well correlated but scaled (a speed-limited or slipping drive): no estimate."""
    est = ActuatorDelayEstimator(initial=0.046)
    for k in range(600):
        t = k * 0.02
        est.command(t, 0.3 * math.sin(W * t))
        est.position(t, gain * 0.3 * math.sin(W * (t - 0.03)))
        est.update(t)
    assert est.state.valid == 0 and est.state.delay == 0.046
    assert est.state.correlation > 0.999  # the correlation alone would have let it through


def test_the_first_measurement_replaces_the_guess_then_changes_are_rate_limited() -> None:
    p = ActuatorDelayParams()
    T = 0.02
    est = ActuatorDelayEstimator(initial=0.0, params=p)
    history: list[tuple[float, float]] = []
    for k in range(round(30.0 / T)):
        t = k * T
        delay = 0.030 if t < 15.0 else 0.060  # the motor gets 30 ms slower at 15 s
        est.command(t, 0.3 * math.sin(W * t))
        est.position(t, 0.3 * math.sin(W * (t - delay)))
        history.append((t, est.update(t).delay))
    before = [d for t, d in history if 8.0 < t < 15.0]
    assert before == pytest.approx([0.030] * len(before), abs=2e-4)
    steps = np.diff([d for _, d in history])
    assert np.max(np.abs(steps[round(8.0 / T):])) <= p.max_rate * T + 1e-12
    assert history[-1][1] == pytest.approx(0.060, abs=2e-4)  # it got there in the end


def test_the_search_near_the_last_shift_finds_what_the_whole_range_finds() -> None:
    """The coarse search spans ``band`` either side of the last accepted shift (the rig loop's
    work), and the whole range when the peak is at the band's edge: a motor 50 ms slower at
    15 s is found as the whole search finds it, window by window."""
    T = 0.02
    narrow = ActuatorDelayEstimator(initial=0.0)
    whole = ActuatorDelayEstimator(initial=0.0, params=ActuatorDelayParams(band=0.0))
    raws: list[tuple[float, float]] = []
    for k in range(round(30.0 / T)):
        t = k * T
        delay = 0.030 if t < 15.0 else 0.080
        for est in (narrow, whole):
            est.command(t, 0.3 * math.sin(W * t))
            est.position(t, 0.3 * math.sin(W * (t - delay)))
        a, b = narrow.update(t), whole.update(t)
        raws.append((a.raw, b.raw))
    seen = [(a, b) for a, b in raws if not (math.isnan(a) and math.isnan(b))]
    assert seen == [(a, b) for a, b in seen if a == b]  # the same, window by window
    assert narrow.state.delay == pytest.approx(0.080, abs=2e-4)


class _Deferred:
    """An executor whose jobs run when the test says (a worker thread's result, late)."""

    def __init__(self) -> None:
        self.jobs: list[tuple[Future[object], Callable[..., object], tuple[object, ...]]] = []

    def submit(self, fn: Callable[..., object], *args: object) -> Future[object]:
        future: Future[object] = Future()
        self.jobs.append((future, fn, args))
        return future

    def run(self) -> None:
        for future, fn, args in self.jobs:
            try:
                future.set_result(fn(*args))
            except Exception as exc:
                future.set_exception(exc)
        self.jobs.clear()


def test_a_search_run_off_the_loop_gives_what_the_inline_one_gives() -> None:
    """The rig service runs each window's search in a worker thread and takes its outcome at a
    later update: the same windows and estimate as inline; a reset() while one is out throws
    it away; a search that raises counts as rejected and never reaches the caller."""
    T = 0.02
    deferred = _Deferred()
    inline = ActuatorDelayEstimator(initial=0.046, lag=0.013)
    off = ActuatorDelayEstimator(initial=0.046, lag=0.013, runner=deferred)  # type: ignore[arg-type]
    for k in range(round(12.0 / T)):
        t = k * T
        for est in (inline, off):
            est.command(t, 0.3 * math.sin(W * t), t + 0.004)
            est.position(t, 0.3 * math.sin(W * (t - 0.046)))
        inline.update(t)
        off.update(t)
        deferred.run()  # done before the next sample: taken by its update
    assert off.state.valid == inline.state.valid and off.state.rejected == inline.state.rejected
    assert off.state.delay == pytest.approx(inline.state.delay, abs=2e-4)
    last_raw, rejected = off.state.raw, off.state.rejected
    assert math.isfinite(last_raw)
    off._next = -math.inf
    off.update(12.0)  # a search goes out, and raises
    assert len(deferred.jobs) == 1
    deferred.jobs = [(f, lambda *_: 1 / 0, a) for f, _, a in deferred.jobs]
    deferred.run()
    off.update(12.02)
    assert off.state.rejected == rejected + 1 and off.state.raw == last_raw
    before = off.state.valid + off.state.rejected
    off._next = -math.inf
    off.update(12.04)  # a search goes out …
    assert len(deferred.jobs) == 1
    off.reset()  # … the drive is disabled before it comes back
    deferred.run()
    off.update(12.06)
    assert off.state.valid + off.state.rejected == before  # not counted
    pool = ThreadPoolExecutor(1)
    pool.shutdown()
    off.runner, off._next = pool, -math.inf  # the rig service closed while its loop runs on
    off.update(12.08)  # no RuntimeError from the shut pool: it estimates no more
    assert off.stopped and off.state.valid + off.state.rejected == before


@pytest.mark.parametrize("bad", [{"window": 0.0}, {"max_delay": 3.0}, {"min_correlation": 0.0},
                                 {"median": 0}, {"every": math.nan}, {"band": -0.01}])
def test_bad_parameters_are_refused(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        ActuatorDelayParams(**bad)  # type: ignore[arg-type]


def test_a_typed_initial_beyond_the_search_is_refused() -> None:
    with pytest.raises(ValueError, match="initial"):
        ActuatorDelayEstimator(initial=0.5)


# -- MIL: the virtual rig -----------------------------------------------------------------------
def moving_sine(*sets: str) -> Config:
    """Table 12.2's force tracking on the moving mass (0.2 Hz, away from the 0.52 Hz mode)."""
    _, cfg = resolve("moving_sine", ["run.duration=30", *sets])
    return cfg


@pytest.mark.parametrize("dead", [0.010, 0.019, 0.030])
def test_mil_measures_the_virtual_rigs_delay_and_the_horizon_follows_it(dead: float) -> None:
    cfg = moving_sine(f"rig.motor_dead_time={dead}", "predictor.horizon_source=measured",
                      "predictor.horizon=0.046")
    result = mil.run(cfg)
    w = 2 * math.pi * cfg.load.frequency
    want = cfg.loop.period / 2 + cfg.loop.computation_delay + dead + \
        math.atan(w * cfg.rig.motor_lag) / w
    got = result.kpis["actuator_delay"]
    # MIL reads the motor at the ticks only, always at one phase of each target's hold: the
    # hold model reads it through the motor's lag. The closed form is for a linear motor;
    # this loop's limit cycle at the physical mode drives the motor near and into its speed
    # limit (5 rad/s), which the closed form leaves out: +0.6, +0.5 and -0.05 ms at 10, 19
    # and 30 ms, within the 2 ms the hardware estimate is held to (the plain model: +0.2,
    # +1.5, -1.0 ms)
    assert got["delay"] == pytest.approx(want, abs=0.002), (got, want)
    horizon = result.signals["horizon"]
    assert horizon[-1] == pytest.approx(got["delay"], abs=1e-4)  # the local path uses it
    assert horizon[0] == 0.046  # the typed value until the first window


def test_the_horizon_stays_in_its_band_and_moves_at_its_rate_whatever_it_is_told() -> None:
    """A foreign or runaway measurement (0.99 s, then alternating) moves the local horizon at
    predictor.horizon_rate at most, and never out of predictor.horizon ± horizon_band."""
    from rthm.runtime.loop import Estimation

    cfg = moving_sine("predictor.horizon_source=measured")
    p = cfg.predictor
    est = Estimation(cfg, x_ref=0.2)
    seen = []
    for k in range(2000):
        est.set_actuator_delay(0.99 if k < 1500 else (0.0 if k % 2 else 0.99))
        seen.append(est.horizon)
    step = p.horizon_rate * cfg.loop.period
    assert max(abs(b - a) for a, b in itertools.pairwise(seen)) <= step + 1e-4
    assert max(seen) == pytest.approx(p.horizon + p.horizon_band, abs=1e-4)
    est.set_actuator_delay(math.nan)
    assert est.horizon == seen[-1]


def test_the_estimation_service_refuses_an_actuator_message_from_the_future() -> None:
    """One message dated far ahead must not shadow the rig's own (an Inbox keeps the latest t)."""
    from test_groups import FakeSession

    from rthm.services.estimation import EstimationService
    from rthm.transport import messages
    from rthm.transport.bus import ServiceSettings

    cfg = moving_sine("predictor.horizon_source=measured")
    svc = EstimationService(ServiceSettings(rig="future"), cfg)
    svc.attach(FakeSession())
    svc.setup()
    state = {"theta_e": 0.0, "x_us": 0.2, "force_meas": 3.0, "theta_M": 0.4, "period": 0.02}
    svc.actuator.put_message(messages.message("actuator", seq=0, t=1e9, delay=0.19, raw=0.19,
                                              correlation=1.0, windows=1, rejected=0))
    for k in range(200):
        t = k * 0.02
        svc.actuator.put_message(messages.message("actuator", seq=k + 1, t=t, delay=0.05,
                                                  raw=0.05, correlation=1.0, windows=1,
                                                  rejected=0))
        svc.states.put_message(messages.message("state", seq=k, t=t, **state))
        svc.loop_once()
    assert svc.counters["future_actuator"] == 1
    assert svc.estimation.horizon == pytest.approx(0.05, abs=1e-4)


def test_a_typed_horizon_beyond_the_search_stays_until_something_is_measured() -> None:
    """The estimator searches up to 0.2 s and starts from min(horizon, 0.2); the horizon must
    not drift towards that clamped guess when nothing has been measured."""
    cfg = moving_sine("predictor.horizon_source=measured", "predictor.horizon=0.3",
                      "load.amplitude=0.001", "run.duration=5")
    result = mil.run(cfg)
    assert result.kpis["actuator_delay"]["windows"] == 0
    assert np.all(result.signals["horizon"] == 0.3)


def test_a_typed_horizon_is_not_touched() -> None:
    result = mil.run(moving_sine("rig.motor_dead_time=0.030", "predictor.horizon_source=typed"))
    assert np.all(result.signals["horizon"] == 0.046)
    assert result.kpis["actuator_delay"]["windows"] > 0  # measured all the same


# -- the emulated hardware, in real time --------------------------------------------------------
def sine_phase(t: np.ndarray, x: np.ndarray) -> float:
    """Phase [rad] of the W component of x(t), by least squares with offset and trend."""
    A = np.column_stack([np.sin(W * t), np.cos(W * t), np.ones_like(t), t - t.mean()])
    (a, b, _, _), *_ = np.linalg.lstsq(A, x, rcond=None)
    return math.atan2(b, a)


def emulated_experiment(baud: int, dead: float) -> dict[str, float]:
    """A 20 ms loop sends a 0.5 Hz sine through the FAULHABER driver to the emulator, as the
    rig service does, and feeds the estimator as the rig service does (the targets the line
    carried, at their sample time and their acknowledgement, through the hold model with the
    motor's lag; POS read-backs at the instant the controller took them; from 57600 baud
    the backend puts a POS of its own between the targets). Returns the estimate, the true
    equivalent delay (the phase of the emulator's motor angle against the commands), and the
    backend's count of its own POS exchanges."""
    from rthm.rig.emulated import EmulatedRig
    from rthm.rig.hardware import HardwareConfig, SerialBackend

    config = Config()
    config = dataclasses.replace(config, rig=dataclasses.replace(config.rig,
                                                                 motor_dead_time=dead))
    T, duration, amplitude = 0.02, EXPERIMENT, 0.3
    est = ActuatorDelayEstimator(initial=0.046, lag=config.rig.motor_lag)
    commands: list[tuple[float, float]] = []
    with EmulatedRig(config, HardwareConfig(motor_baudrate=baud), seed=4, line_time=True,
                     attached=False, truth_every=1) as rig:
        backend = SerialBackend(rig.hardware, clock=lambda m: m)
        backend.configure()
        try:
            rest = backend.read(time.monotonic()).motor_position
            backend.activate()
            start = next_tick = time.monotonic()
            seen = taken = -math.inf

            def poll() -> None:  # what the rig service takes from the drive at each tick
                nonlocal seen, taken
                backend.read(time.monotonic())
                drive = backend.drive()
                if drive is not None and drive["acknowledged"] > taken:
                    taken = drive["acknowledged"]  # the targets the line carried
                    est.command(drive["t_cmd"], drive["target"], taken)
                if drive is not None and drive["position_t"] > seen:
                    seen = drive["position_t"]
                    est.position(drive["position_t"], drive["position"])

            while next_tick < start + duration:
                next_tick += T
                while time.monotonic() < next_tick:  # the rig service's 1 ms poll
                    poll()
                    time.sleep(0.001)
                t = next_tick
                angle = rest + amplitude * math.sin(W * (t - start))
                backend.write(angle, t)
                commands.append((t, angle))
                poll()
                est.update(t)
            backend.deactivate()
            lone = backend.counters["positions"]
        finally:
            backend.close()
        truth = np.array([(row[5], row[3]) for row in rig.truth])
    tc = np.array(commands)
    keep = (truth[:, 0] > start + 4.0) & (truth[:, 0] < tc[-1, 0])
    phase_cmd = sine_phase(tc[:, 0] - start, tc[:, 1])
    phase_motor = sine_phase(truth[keep, 0] - start, truth[keep, 1])
    return {"estimate": est.state.delay, "truth": ((phase_cmd - phase_motor) % (2 * math.pi)) / W,
            "valid": est.state.valid, "correlation": est.state.correlation, "lone": lone}


EXPERIMENT = 9.0  # s of the emulated-hardware experiment


# make bench: side by side, two experiments at 57600 and 115200 baud gave the estimates and
# truths they give alone (within 0.3 ms, in two runs of all seven in pairs), so those run in
# pairs; at 9600 baud a pair moved the estimate 0.3-0.5 ms towards the edge of its 2 ms, so
# those run alone.
PAIRS = {(115200, 0.010): (115200, 0.019), (115200, 0.030): (57600, 0.019)}
Results = dict[tuple[int, float], dict[str, float]]
_DONE: dict[str, Results] = {"bench": {}, "test": {}}


def run_experiments(settings: list[tuple[int, float]], done: Results) -> None:
    """:func:`emulated_experiment` for each setting at once, each in a process of its own at
    QUALITY_PRIORITY (the driver and the emulator keep their real time whatever runs beside
    them; inside pytest's worker they would share its interpreter lock with threads of
    normal priority); the results go to ``done``."""
    code = ("import json, sys; sys.path.insert(0, sys.argv[1]); import test_actuator_delay as t; "
            "print(json.dumps(t.emulated_experiment(int(sys.argv[2]), float(sys.argv[3]))))")
    procs = [subprocess.Popen(
        [sys.executable, "-c", code, str(Path(__file__).parent), str(baud), repr(dead)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=(lambda: os.sched_setscheduler(0, os.SCHED_FIFO,
                                                  os.sched_param(QUALITY_PRIORITY)))
        if QUALITY_PRIORITY else None) for baud, dead in settings]
    try:
        results = [proc.communicate(timeout=120) for proc in procs]
    finally:  # none outlives its test, to run beside the next timing-bound one
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    for setting, proc, (out, err) in zip(settings, procs, results, strict=True):
        assert proc.returncode == 0, f"{setting}: {err[-3000:]}"
        done[setting] = json.loads(out.strip().splitlines()[-1])


def check_experiment(baud: int, dead: float, tolerance: float,
                     pairs: dict[tuple[int, float], tuple[int, float]], done: Results) -> None:
    """Runs the setting (with its partner in ``pairs`` beside it, unless that ran) and checks
    its estimate against its truth to ``tolerance`` [s]."""
    setting = (baud, dead)
    if setting not in done:
        partner = pairs.get(setting)
        run_experiments([setting] if partner is None or partner in done
                        else [setting, partner], done)
    r = done[setting]
    print(f"\n{baud} baud, dead time {1e3 * dead:.0f} ms: estimate "
          f"{1e3 * r['estimate']:.1f} ms, truth {1e3 * r['truth']:.1f} ms "
          f"({r['valid']} windows, correlation {r['correlation']:.4f})")
    # ~1 in 7 ms between the batches where the line has room, none at 9600
    if baud >= 57600:  # the backend's own POS between the targets
        assert r["lone"] > EXPERIMENT / 0.02, r["lone"]
    else:
        assert r["lone"] == 0, r["lone"]
    assert r["valid"] >= 3
    assert r["estimate"] == pytest.approx(r["truth"], abs=tolerance)


# make test: the estimator on the line as it behaves, at the rate the hardware deployments run
# (motor_run_baudrate), with the backend's own read-backs between the targets; a bound on
# behaviour (a wrong sign, a missed batch, a lost read-back is off by 10-40 ms), not on the
# figure. With the timing-bound tests (marker alone), by itself: beside a launch on emulated
# hardware, real-time experiments starved the kernel's pseudo-terminal workers and that
# launch's motion controller seemed not to answer; beside the 9600-baud experiment, a late
# answer once made the driver refuse its configuration ('OK' to POS).
@pytest.mark.zenoh
@pytest.mark.alone
def test_on_the_emulated_hardware_the_estimate_follows_the_truth() -> None:
    check_experiment(115200, 0.019, 0.005, {}, _DONE["test"])


# make bench: the figure and its target, every setting, at most two at a time and the
# 9600-baud ones alone, with nothing else running
@pytest.mark.zenoh
@pytest.mark.bench
@pytest.mark.parametrize(("baud", "dead"), [
    (115200, 0.010), (115200, 0.019), (115200, 0.030), (57600, 0.019),
    (9600, 0.010), (9600, 0.019), (9600, 0.030)])
def test_on_the_emulated_hardware_the_estimate_is_within_2_ms_of_the_truth(
        baud: int, dead: float) -> None:
    check_experiment(baud, dead, 0.002, PAIRS, _DONE["bench"])
