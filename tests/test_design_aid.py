"""The design aid (issue 12 item 5): each mode's frequency and damping in the loop, predicted
by ``rthm.results.analysis.hybrid_modes`` for a delay, friction and compensator, checked
against MIL on the virtual rig. The virtual rig's physics step advances the loop by about
rig.dt (docs/virtual-rig.md, the delay budget): the predictions here take it as
``extra_delay = −rig.dt``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rthm.blocks.baseline import CoupledBaseline
from rthm.cases import resolve
from rthm.results.analysis import analysis_summary, hybrid_modes
from rthm.runtime import mil

LINEAR = ["rig.friction_coulomb=0", "predictor.horizon_source=typed"]
COMPENSATED = ["controller.friction_viscous=2e-4"]


def test_an_ideal_loop_leaves_the_baseline_modes() -> None:
    """No delay, no lag, no friction, no wheel inertia, an exact predictor: the roots are the
    coupled baseline's eigenvalues."""
    _, cfg = resolve("hybrid_case1", ["rig.motor_dead_time=0", "rig.motor_lag=0",
                                      "loop.computation_delay=0", "predictor.horizon=0",
                                      "rig.friction_viscous=0", "rig.friction_coulomb=0"])
    d = cfg.to_dict()
    d["rig"]["J_w"] = 0.0  # no wheel (the rig's own check would refuse it for the physics)
    # the T/2 of the sampling is the one delay left: taken out as a negative extra delay
    modes = hybrid_modes(d, extra_delay=-cfg.loop.period / 2)
    s = cfg.substructure
    k_N = s.m_N * (2 * math.pi * s.f0_N) ** 2
    base = CoupledBaseline(m_P=cfg.rig.m_P, k_P=cfg.rig.k_P,
                           b_P=2 * cfg.rig.zeta_P * math.sqrt(cfg.rig.k_P * cfg.rig.m_P),
                           m_N=s.m_N, k_N=k_N, b_N=2 * s.zeta_N * math.sqrt(k_N * s.m_N),
                           g=0.0, dt=0.01)
    lam = np.linalg.eigvals(base.state_space()[0])
    lam = sorted((v for v in lam if v.imag > 0), key=abs)
    for m, v in zip(modes, lam, strict=True):
        assert m["freq"] == pytest.approx(abs(v) / (2 * math.pi), rel=1e-6)
        assert m["damping"] == pytest.approx(-v.real / abs(v), abs=1e-6)
        assert m["damping_added"] == pytest.approx(0.0, abs=1e-6)


def test_the_added_damping_is_12_3_for_a_pure_delay() -> None:
    """A delay only (no lag, no friction, no inertia): the physical mode's added damping is
    (12.3)'s h·k_s/(2 r² ω0 m_P) to first order."""
    _, cfg = resolve("decay_following", ["rig.motor_lag=0", "rig.friction_viscous=0",
                                         "rig.friction_coulomb=0", "predictor.horizon=0"])
    d = cfg.to_dict()
    d["rig"]["J_w"] = 0.0
    h = cfg.loop.period / 2 + cfg.loop.computation_delay + cfg.rig.motor_dead_time
    p = cfg.rig
    expected = h * p.k_s / (2 * p.r**2 * math.sqrt(p.k_P / p.m_P) * p.m_P)
    (mode,) = hybrid_modes(d)
    assert mode["damping_added"] == pytest.approx(expected, rel=0.05)


@pytest.mark.parametrize("horizon", [0.044, 0.045])
@pytest.mark.parametrize("compensated", [False, True])
def test_the_following_mode_decay_is_predicted(horizon: float, compensated: bool) -> None:
    """The following-mode decay (12.1.2), the wheel's Coulomb friction removed (its damping
    depends on the amplitude): frequency within 0.2 % and damping within 0.0015 of the decay
    MIL fits, with the rig's viscous friction left or compensated."""
    extra = [*LINEAR, f"predictor.horizon={horizon}", *(COMPENSATED if compensated else [])]
    _, cfg = resolve("decay_following", extra)
    (pred,) = hybrid_modes(cfg.to_dict(), extra_delay=-cfg.rig.dt)
    decay = mil.run(cfg).kpis["decay"]
    print(f"decay, h = {1e3 * horizon:g} ms, compensated {compensated}: predicted "
          f"{pred['freq']:.4f} Hz, ζ {pred['damping']:.5f}; MIL {decay['f0']:.4f} Hz, "
          f"ζ {decay['zeta']:.5f}")
    assert pred["freq"] == pytest.approx(decay["f0"], rel=0.002)
    assert abs(pred["damping"] - decay["zeta"]) < 0.0015


def test_past_the_stability_limit_both_say_unstable() -> None:
    _, cfg = resolve("decay_following", [*LINEAR, *COMPENSATED, "predictor.horizon=0.046"])
    (pred,) = hybrid_modes(cfg.to_dict(), extra_delay=-cfg.rig.dt)
    assert pred["damping"] < 0
    assert mil.run(cfg).kpis["decay"]["regime"] == "unstable"


@pytest.mark.parametrize(("case", "horizon"), [("hybrid_case1", 0.044),
                                               ("hybrid_case1", 0.0445),
                                               ("hybrid_two_body", 0.0445)])
def test_each_coupled_mode_of_a_hybrid_test_is_predicted(case: str, horizon: float) -> None:
    """Hybrid tests with the wheel's friction removed: every mode the MIL run's verdicts
    identify, its frequency within 0.7 % and its added damping (against the baseline's fit)
    within 0.003; the physical mode's prediction, 1.6 % low in frequency (mostly the wheel's
    inertia the feedforward leaves out), is what the runs show."""
    _, cfg = resolve(case, ["rig.friction_coulomb=0", "rig.friction_viscous=0",
                            "predictor.horizon_source=typed", f"predictor.horizon={horizon}"])
    pred = hybrid_modes(cfg.to_dict(), extra_delay=-cfg.rig.dt)
    judged = mil.run(cfg).kpis["validity"]["modes"]
    assert len(pred) == len(judged)
    compared = 0
    for p, m in zip(pred, judged, strict=True):
        if not (isinstance(m["freq"], float) and math.isfinite(m["freq"])):
            continue  # died out in the run: nothing to compare with
        added = m["damping"] - m["damping_baseline"]
        print(f"{case}, h = {1e3 * horizon:g} ms, mode {m['mode'] + 1}: predicted "
              f"{p['freq']:.4f} Hz, added ζ {p['damping_added']:+.5f}; MIL {m['freq']:.4f} Hz, "
              f"added ζ {added:+.5f}")
        assert p["freq"] == pytest.approx(m["freq"], rel=0.007)
        assert abs(p["damping_added"] - added) < 0.003
        compared += 1
    assert compared == len(judged)


def test_the_summary_carries_the_modes_and_a_clamped_mass_has_none() -> None:
    _, cfg = resolve("hybrid_two_body")
    summary = analysis_summary(cfg.to_dict())
    assert len(summary["mode_frequencies"]) == 3
    assert summary["mode_damping"][2] == pytest.approx(
        summary["damping_physical"] + summary["mode_damping_added"][2], abs=0.001)
    _, fixed = resolve("fixed_sine")
    assert analysis_summary(fixed.to_dict())["mode_frequencies"] == []
