"""Numerical substructures by name (rthm.runtime.models): the registry, the two-body model
against closed forms and scipy, its coupled baseline, and a hybrid test of it in MIL."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import linalg, signal

from rthm.blocks.baseline import CoupledBaseline, LinearCoupledBaseline
from rthm.blocks.substructure import mass_spring_damper, msd_coefficients, two_body
from rthm.cases import initial_tension, resolve
from rthm.config import ConfigError, SubstructureConfig
from rthm.runtime import mil, models
from rthm.runtime.loop import NumericalSubstructure

M_P, K_P = 1.84, 20.098
G = 9.81


def chain_frequencies(m: list[float], k: list[float]) -> np.ndarray:
    """Undamped modes [Hz] of masses in series, k[0] to ground: K φ = ω² M φ (scipy)."""
    n = len(m)
    K = np.zeros((n, n))
    for i, ki in enumerate(k):
        K[i, i] += ki
        if i > 0:
            K[i - 1, i - 1] += ki
            K[i - 1, i] -= ki
            K[i, i - 1] -= ki
    return np.sqrt(linalg.eigh(K, np.diag(m), eigvals_only=True)) / (2 * math.pi)


def test_the_registry_names_every_choice_of_the_key() -> None:
    field = next(f for f in dataclasses.fields(SubstructureConfig) if f.name == "kind")
    assert set(field.metadata["choices"]) == set(models.MODELS)
    with pytest.raises(ValueError, match=r"unknown substructure\.kind"):
        models.build(dataclasses.replace(SubstructureConfig(), kind="three_body"), 0.02)
    with pytest.raises(ConfigError, match=r"substructure\.kind"):
        resolve("hybrid_case1", ["substructure.kind=three_body"])


def test_the_thesis_model_by_name_is_the_one_it_was() -> None:
    s = SubstructureConfig(f0_N=0.2)
    k_N, b_N = msd_coefficients(s.m_N, s.f0_N, s.zeta_N)
    direct = mass_spring_damper(m_N=s.m_N, k_N=k_N, b_N=b_N, dt=0.02)
    named = models.build(s, 0.02)
    for name in ("A", "B", "C", "D", "Ad", "Bd"):
        np.testing.assert_array_equal(getattr(named, name), getattr(direct, name))


def test_two_body_modes_are_the_chains() -> None:
    s = SubstructureConfig(kind="two_body", m_N=0.5, f0_N=0.1, m_2=0.25, f0_2=0.3)
    k_N = s.m_N * (2 * math.pi * s.f0_N) ** 2
    k_2 = s.m_2 * (2 * math.pi * s.f0_2) ** 2
    got = models.coupled_frequencies(s, m_P=M_P, k_P=K_P)
    np.testing.assert_allclose(got, chain_frequencies([M_P, s.m_N, s.m_2], [K_P, k_N, k_2]),
                               rtol=1e-6)
    # a vanishing second body on a stiff spring leaves the thesis' two modes (and its own)
    tiny = dataclasses.replace(SubstructureConfig(f0_N=0.1), kind="two_body", m_2=1e-7,
                               f0_2=40.0)
    thesis = models.coupled_frequencies(SubstructureConfig(f0_N=0.1), m_P=M_P, k_P=K_P)
    np.testing.assert_allclose(models.coupled_frequencies(tiny, m_P=M_P, k_P=K_P)[:2], thesis,
                               rtol=1e-5)


def test_two_body_hangs_as_statics_says() -> None:
    m_N, m_2, k_N, k_2, F = 0.5, 0.25, 0.2, 0.9, 3.0
    sub = two_body(m_N=m_N, k_N=k_N, b_N=0.01, m_2=m_2, k_2=k_2, b_2=0.01, dt=0.02)
    x = sub.equilibrium(np.array([F, 0.1, G]))
    assert x[2] - x[0] == pytest.approx(m_2 * G / k_2)
    assert x[1] == x[3] == 0.0
    assert float(sub.output(x, np.array([F, 0.1, G]))[0]) == pytest.approx((m_N + m_2) * G + F)
    _, cfg = resolve("hybrid_two_body")
    assert initial_tension(cfg) == pytest.approx((cfg.substructure.m_N + cfg.substructure.m_2)
                                                 * G)


def test_the_coupled_baseline_of_the_thesis_model_is_the_closed_form_one() -> None:
    m_N = 0.5
    k_N, b_N = msd_coefficients(m_N, 0.2, 0.002)
    closed = CoupledBaseline(m_P=M_P, k_P=K_P, b_P=0.002, m_N=m_N, k_N=k_N, b_N=b_N, g=G,
                             dt=0.02)
    generic = LinearCoupledBaseline(substructure=mass_spring_damper(m_N=m_N, k_N=k_N, b_N=b_N,
                                                                    dt=0.02),
                                    m_P=M_P, k_P=K_P, b_P=0.002, g=G, dt=0.02)
    np.testing.assert_allclose(generic.equilibrium(1.0), closed.equilibrium(1.0), atol=1e-12)
    load = np.r_[np.zeros(50), np.full(2000, 3.0)]
    a = closed.simulate(load, closed.equilibrium(0.0))
    b = generic.simulate(load, generic.equilibrium(0.0))
    for name in ("x_P", "x_N", "F_N"):
        np.testing.assert_allclose(b[name], a[name], rtol=0, atol=1e-9)
    np.testing.assert_allclose(generic.natural_frequencies(), closed.natural_frequencies(),
                               rtol=1e-4)


def test_the_two_body_baseline_is_scipys_lsim() -> None:
    s = SubstructureConfig(kind="two_body", m_N=0.5, f0_N=0.1, m_2=0.25, f0_2=0.3)
    base = models.coupled_baseline(s, m_P=M_P, k_P=K_P, b_P=0.002, g=G, dt=0.02)
    A, B = base.state_space()
    n = 3000
    load = np.r_[np.zeros(100), np.full(n - 100, 3.0)]
    x0 = base.equilibrium(0.0)
    out = base.simulate(load, x0)
    t = np.arange(n) * 0.02
    _, y, _ = signal.lsim((A, B, np.eye(A.shape[0]), np.zeros((A.shape[0], 2))),
                          np.column_stack([load, np.full(n, G)]), t, X0=x0, interp=False)
    np.testing.assert_allclose(out["x_P"], y[:, 0], atol=1e-9)
    np.testing.assert_allclose(out["x_N"], y[:, 2], atol=1e-9)
    np.testing.assert_allclose(out["x_N2"], y[:, 4], atol=1e-9)


def test_the_loop_steps_the_model_the_table_names() -> None:
    _, cfg = resolve("hybrid_two_body")
    sub = NumericalSubstructure(cfg, x_P0=0.3)
    assert sub.model.n_states == 4
    out = sub.step(0.0, 0.3, 0.046)
    # at rest: the force holds both bodies and the offset
    assert out.force == pytest.approx((cfg.substructure.hanging_mass) * G + cfg.load.offset,
                                      rel=1e-9)


def test_a_two_body_hybrid_test_in_mil_has_three_modes_judged_against_its_baseline() -> None:
    _, cfg = resolve("hybrid_two_body", ["run.duration=120"])
    r = mil.run(cfg)
    k = r.kpis
    assert k["coupled_frequencies"] == pytest.approx([0.0901, 0.3313, 0.5287], abs=1e-4)
    modes = k["validity"]["modes"]
    assert [m["mode"] for m in modes] == [0, 1, 2]
    # the two low modes follow the baseline; the physical one is judged too
    for m in modes[:2]:
        assert m["judged"] and abs(m["freq_error"]) < 0.01, m
    assert modes[2]["judged"]
    assert k["x_N_nrmse"] < 0.02
    assert "x_N2" in r.baseline
