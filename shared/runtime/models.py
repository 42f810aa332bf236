"""The numerical substructures by name: ``substructure.kind`` picks one from :data:`MODELS`.

A model is a :class:`~rthm.blocks.substructure.LinearSubstructure` with inputs
``[F_ext, x_P, g]`` and output F_N (the force on the physical mass, 5.2), built from the
``[substructure]`` table. The MIL runner and the substructure service step it
(:class:`rthm.runtime.loop.NumericalSubstructure`), the baseline closes it on the physical mass
(:class:`~rthm.blocks.baseline.LinearCoupledBaseline`), ``rthm analyze`` and the per-mode
verdicts take their coupled modes from that baseline. Adding one: a factory in
:mod:`rthm.blocks.substructure`, a builder here and one line in :data:`MODELS` (and its name in
the choices of ``substructure.kind``).

The thesis' ``msd`` keeps its own closed forms (:class:`~rthm.blocks.baseline.CoupledBaseline`,
the equilibrium of (5.1)), which give the very bytes they gave before models had names.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from rthm.blocks.baseline import CoupledBaseline, LinearCoupledBaseline
from rthm.blocks.substructure import (
    LinearSubstructure,
    mass_spring_damper,
    msd_coefficients,
    two_body,
)
from rthm.config import SubstructureConfig

Builder = Callable[[SubstructureConfig, float, float], LinearSubstructure]


def _msd(s: SubstructureConfig, dt: float, lam: float) -> LinearSubstructure:
    m_N = s.m_N / lam**3
    k_N, b_N = msd_coefficients(m_N, s.f0_N * math.sqrt(lam), s.zeta_N)
    return mass_spring_damper(m_N=m_N, k_N=k_N, b_N=b_N, dt=dt)


def _two_body(s: SubstructureConfig, dt: float, lam: float) -> LinearSubstructure:
    m_N, m_2 = s.m_N / lam**3, s.m_2 / lam**3
    k_N, b_N = msd_coefficients(m_N, s.f0_N * math.sqrt(lam), s.zeta_N)
    k_2, b_2 = msd_coefficients(m_2, s.f0_2 * math.sqrt(lam), s.zeta_2)
    return two_body(m_N=m_N, k_N=k_N, b_N=b_N, m_2=m_2, k_2=k_2, b_2=b_2, dt=dt)


#: ``substructure.kind`` → builder ``(table, dt [s], scale)``: the model with its masses divided
#: by scale³ and its frequencies multiplied by √scale (1: as the table gives them, full scale)
MODELS: dict[str, Builder] = {
    "msd": _msd,
    "two_body": _two_body,
}


def build(s: SubstructureConfig, dt: float, *, scale: float = 1.0) -> LinearSubstructure:
    """The model ``s.kind`` names, stepped at ``dt``; ``scale`` > 1 gives it in model scale
    (Froude, 4.1.5.1), 1 in the table's full scale."""
    try:
        builder = MODELS[s.kind]
    except KeyError:
        raise ValueError(f"unknown substructure.kind {s.kind!r} (known: "
                         f"{', '.join(sorted(MODELS))})") from None
    return builder(s, dt, scale)


def rest_state(s: SubstructureConfig, model: LinearSubstructure, F_ext: float, x_P: float,
               g: float, *, scale: float = 1.0) -> np.ndarray:
    """The state at rest of ``model`` (built with ``scale``) under ``F_ext`` with the physical
    mass at ``x_P``."""
    if s.kind == "msd":  # (5.1) at rest, as before models had names
        m_N = s.m_N / scale**3
        k_N, _ = msd_coefficients(m_N, s.f0_N * math.sqrt(scale), s.zeta_N)
        return np.array([x_P + (F_ext + m_N * g) / k_N, 0.0])
    return model.equilibrium(np.array([F_ext, x_P, g]))


def table(d: dict[str, object] | SubstructureConfig) -> SubstructureConfig:
    """The ``[substructure]`` table of a logged configuration (keys it lacks: defaults)."""
    if isinstance(d, SubstructureConfig):
        return d
    names = {f.name for f in dataclasses.fields(SubstructureConfig)}
    return SubstructureConfig(**{k: v for k, v in d.items() if k in names})


def coupled_baseline(s: SubstructureConfig, *, m_P: float, k_P: float, b_P: float, g: float,
                     dt: float) -> CoupledBaseline | LinearCoupledBaseline:
    """The model closed on the physical mass, in model scale: the hybrid test's baseline."""
    lam = s.scale
    if s.kind == "msd":
        m_N = s.m_N / lam**3
        k_N, b_N = msd_coefficients(m_N, s.f0_N * math.sqrt(lam), s.zeta_N)
        return CoupledBaseline(m_P=m_P, k_P=k_P, b_P=b_P, m_N=m_N, k_N=k_N, b_N=b_N, g=g,
                               dt=dt)
    return LinearCoupledBaseline(substructure=build(s, dt, scale=lam), m_P=m_P, k_P=k_P,
                                 b_P=b_P, g=g, dt=dt)


def coupled_frequencies(s: SubstructureConfig, *, m_P: float, k_P: float) -> list[float]:
    """The coupled structure's undamped modes [Hz], ascending (Fig. 5.1a): every damping
    ratio of the table (``zeta_*``) and the physical one left out."""
    undamped = dataclasses.replace(s, **{f.name: 0.0 for f in dataclasses.fields(s)
                                         if f.name.startswith("zeta")})
    base = coupled_baseline(undamped, m_P=m_P, k_P=k_P, b_P=0.0, g=0.0, dt=1.0)
    return [float(v) for v in base.natural_frequencies()]
