"""Every logged signal at its own time: the numerical substructure's x_N and F_ext stand for
the model's time (the sample time plus the horizon the model was driven by), and the logs put
them there, in MIL and from a distributed run's log alike. The substructure's own output, the
sea state's F_ext and x_N at the default horizon each fail on a shift of one sample; the load
step's check fails on a shift of the horizon."""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

from rthm.cases import load_signal, resolve
from rthm.launcher.collect import model_times
from rthm.rig.interface import rest_position
from rthm.runtime import mil
from rthm.runtime.loop import NumericalSubstructure, on_model_time

H = 0.046  # s: a horizon as the defaults have it


def test_the_substructure_output_is_the_state_at_its_model_time() -> None:
    """Driven by a known x_P(t + h), the model's x_N at each output is scipy's lsim of (5.1)
    at that output's model time t + h (zero-order hold, as the thesis' model is stepped)."""
    _, cfg = resolve("hybrid_sea_state", ["run.duration=20"])
    s = cfg.substructure
    x_P0 = rest_position(cfg.rig, 7.0, attached=True)
    sub = NumericalSubstructure(cfg, x_P0=x_P0)
    x0 = sub.position()
    T = cfg.loop.period
    n = 600
    t_sample = np.arange(n) * T
    tau = t_sample + H

    def x_P(t: np.ndarray) -> np.ndarray:
        return x_P0 + 0.02 * np.sin(2 * math.pi * 0.5 * t)

    outs = [sub.step(float(ts), float(x_P(np.array([ts + H]))[0]), H) for ts in t_sample]
    np.testing.assert_array_equal([o.t_model for o in outs], tau)
    np.testing.assert_allclose([o.F_ext for o in outs], load_signal(cfg, tau), rtol=0, atol=1e-12)
    # (5.1) in continuous time, inputs [F_ext, x_P, g] held over each period
    w = 2 * math.pi * s.f0_N
    k, b = s.m_N * w**2, 2 * s.zeta_N * s.m_N * w
    A = [[0.0, 1.0], [-k / s.m_N, -b / s.m_N]]
    B = [[0.0, 0.0, 0.0], [1.0 / s.m_N, k / s.m_N, 1.0]]
    u = np.column_stack([load_signal(cfg, tau), x_P(tau), np.full(n, s.g)])
    _, ref, _ = signal.lsim((A, B, [[1.0, 0.0]], [[0.0, 0.0, 0.0]]), u, tau - tau[0],
                            X0=[x0, 0.0], interp=False)
    x_N = np.array([o.x_N for o in outs])
    step = float(np.max(np.abs(np.diff(ref))))
    assert step > 1e-5  # the mass moves: one sample's shift would show
    assert float(np.max(np.abs(x_N - ref))) < 1e-3 * step


def test_outputs_are_put_at_their_model_time() -> None:
    t = np.arange(0.0, 1.0, 0.02)
    t_model = t + 0.0471
    shuffled = np.random.default_rng(3).permutation(t.size)
    got = on_model_time(t, t_model[shuffled], np.sin(t_model)[shuffled])
    inside = (t >= t_model[0]) & (t <= t_model[-1])
    np.testing.assert_allclose(got[inside], np.sin(t[inside]), atol=0.02**2 / 8 + 1e-12)
    assert got[0] == np.sin(t_model[0])  # held before the first output
    assert np.isnan(on_model_time(t, np.full(3, np.nan), np.ones(3))).all()
    # two outputs for one model time: the first counts
    assert on_model_time(np.array([1.0]), np.array([0.0, 1.0, 1.0, 2.0]),
                         np.array([0.0, 5.0, 9.0, 2.0]))[0] == 5.0


def test_a_logged_force_reference_gets_the_model_time_of_its_sample() -> None:
    predicted = {"t": np.array([0.06, 0.0, 0.02, 0.04]),
                 "horizon_sub": np.array([0.053, 0.050, 0.051, 0.052])}
    force_ref = {"t": np.array([0.02, 0.0, 0.04, 0.08])}
    got = model_times(force_ref, predicted)
    np.testing.assert_array_equal(got[:3], [0.02 + 0.051, 0.0 + 0.050, 0.04 + 0.052])
    assert math.isnan(got[3])  # its sample is not in the log
    assert np.isnan(model_times(force_ref, None)).all()
    assert model_times(None, predicted).size == 0


def test_mil_logs_the_external_force_at_its_own_time() -> None:
    """Under the sea state, F_ext in the log is the load case at the row's time, to the error
    of linear interpolation between the model's outputs: a tenth of one sample's change."""
    _, cfg = resolve("hybrid_sea_state", ["run.duration=30"])
    r = mil.run(cfg)
    t = r.signals["t"]
    expected = load_signal(cfg, t)
    late = t > 1.0
    err = np.abs(r.signals["F_ext"] - expected)[late]
    one_sample = np.abs(np.diff(expected))[late[1:]]
    curvature = np.abs(np.diff(expected, 2))[late[2:]]
    assert float(err.max()) <= 0.25 * float(curvature.max()) + 1e-12
    assert float(one_sample.max()) > 10 * float(err.max())


def test_mil_logs_a_load_step_at_its_own_time() -> None:
    """Case I's step, moved off t = 0: F_ext is the load case at every row but at most one,
    beside the step, that interpolation puts between the levels (at the sample time the step
    came a horizon, 2-3 rows, early)."""
    _, cfg = resolve("hybrid_case1", ["run.duration=10", "load.t0=2.01"])
    r = mil.run(cfg)
    t = r.signals["t"]
    err = np.abs(r.signals["F_ext"] - load_signal(cfg, t))
    wrong = np.flatnonzero((err > 1e-9) & (t > 1.0))
    assert wrong.size <= 1, t[wrong]
    assert all(abs(t[i] - 2.01) < cfg.loop.period for i in wrong)


def test_at_the_default_horizon_x_N_is_closest_to_the_baseline_unshifted() -> None:
    """The sea state at h = 46 ms: the log's x_N against the baseline's is closer than the
    same log one sample early or late."""
    from rthm.blocks import kpis

    _, cfg = resolve("hybrid_sea_state", ["run.duration=40"])
    r = mil.run(cfg)
    base, log = r.baseline["x_N"][1:-1], r.signals["x_N"]
    aligned = kpis.nrmse(base, log[1:-1])
    early, late = kpis.nrmse(base, log[2:]), kpis.nrmse(base, log[:-2])
    assert aligned < 0.6 * min(early, late), (aligned, early, late)


def test_outside_hybrid_mode_the_substructure_gives_a_valid_reference() -> None:
    """The load case's reference, with the model's held state for x_N: a finite force_ref
    message (x_N nan would stop the service)."""
    from rthm.transport import messages

    for case in ("fixed_chirp", "decay_following", "free_decay"):
        _, cfg = resolve(case)
        sub = NumericalSubstructure(cfg, x_P0=0.3)
        out = sub.step(0.5, 0.3, 0.046)
        assert math.isfinite(out.x_N) and math.isfinite(out.force)
        messages.message("force_ref", seq=0, t=0.5, force_ref=out.force, x_N=out.x_N,
                         F_ext=0.0)
