"""Numerical substructure: any LTI state-space model, discretised exactly with a zero-order hold.

The thesis substructure is the lower mass-spring-damper of Fig. 5.1a, eq. (5.1)-(5.2) [5.2];
:func:`mass_spring_damper` builds it, :func:`two_body` a second body hung from it, and
:class:`LinearSubstructure` is the plug-in point for others (by name: :mod:`rthm.runtime.models`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm


def _frozen(a: np.ndarray) -> np.ndarray:
    """A read-only float copy of ``a``."""
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


def _check_dt(dt: float, name: str) -> None:
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"{name} must be > 0 and finite (got {dt})")


def discretize_zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``ẋ = A x + B u``.

    With the input held over one step, ``x[k+1] = Ad x[k] + Bd u[k]`` where

        expm([[A, B], [0, 0]]·dt) = [[Ad, Bd], [0, I]],

    i.e. ``Ad = e^{A dt}`` and ``Bd = ∫₀^dt e^{A s} ds · B``.

    Parameters
    ----------
    A : (n, n) continuous state matrix [1/s].
    B : (n, p) continuous input matrix.
    dt : sample period [s], > 0.

    Returns
    -------
    (Ad, Bd) : (n, n) and (n, p) discrete matrices.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A must be square 2-D (got shape {A.shape})")
    if B.ndim != 2 or B.shape[0] != A.shape[0]:
        raise ValueError(f"B must be 2-D with {A.shape[0]} rows (got shape {B.shape})")
    _check_dt(dt, "dt")
    n, p = B.shape
    augmented = np.zeros((n + p, n + p))
    augmented[:n, :n] = A
    augmented[:n, n:] = B
    phi = expm(augmented * dt)  # [[Ad, Bd], [0, I]]
    return phi[:n, :n], phi[:n, n:]


@dataclass(frozen=True, kw_only=True)
class LinearSubstructure:
    """Continuous LTI model ``ẋ = A x + B u``, ``y = C x + D u``, stepped exactly at ``dt``.

    The state ``x`` is a value owned by the caller; :meth:`step` returns the next one. Matrices
    are stored as read-only copies.

    Parameters
    ----------
    A, B, C, D : (n, n), (n, p), (q, n), (q, p) continuous matrices.
    dt : sample period [s], > 0.

    Attributes
    ----------
    Ad, Bd : ZOH-discretised matrices (:func:`discretize_zoh`).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float
    Ad: np.ndarray = field(init=False, repr=False, compare=False)
    Bd: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("A", "B", "C", "D"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        _check_dt(self.dt, "substructure.dt")
        Ad, Bd = discretize_zoh(self.A, self.B, self.dt)  # also checks A and B
        n, p = self.B.shape
        if self.C.ndim != 2 or self.C.shape[1] != n:
            raise ValueError(f"substructure.C must have shape (q, {n}) (got {self.C.shape})")
        q = self.C.shape[0]
        if self.D.shape != (q, p):
            raise ValueError(f"substructure.D must have shape ({q}, {p}) (got {self.D.shape})")
        object.__setattr__(self, "Ad", _frozen(Ad))
        object.__setattr__(self, "Bd", _frozen(Bd))

    @property
    def n_states(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_inputs(self) -> int:
        return int(self.B.shape[1])

    @property
    def n_outputs(self) -> int:
        return int(self.C.shape[0])

    def equilibrium(self, u: np.ndarray) -> np.ndarray:
        """The state at rest under the constant input ``u``: ``A x + B u = 0``."""
        u = np.asarray(u, dtype=float)
        if u.shape != (self.n_inputs,):
            raise ValueError(f"u must have shape ({self.n_inputs},) (got {u.shape})")
        return np.asarray(np.linalg.solve(self.A, -(self.B @ u)), dtype=float)

    def output(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Output at the current sample: ``y = C x + D u``."""
        x, u = self._check(x, u)
        return self.C @ x + self.D @ u

    def step(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One sample: ``y[k] = C x[k] + D u[k]``, ``x[k+1] = Ad x[k] + Bd u[k]``.

        Returns
        -------
        (x_next, y) : next state, and the output at the current sample (before the update).
        """
        x, u = self._check(x, u)
        return self.Ad @ x + self.Bd @ u, self.C @ x + self.D @ u

    def _check(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.shape != (self.n_states,):
            raise ValueError(f"x must have shape ({self.n_states},) (got {x.shape})")
        if u.shape != (self.n_inputs,):
            raise ValueError(f"u must have shape ({self.n_inputs},) (got {u.shape})")
        return x, u


def msd_coefficients(m: float, f0: float, zeta: float) -> tuple[float, float]:
    """Stiffness and damping of a mass-spring-damper from its natural frequency and damping ratio.

    ``k = m (2π f0)²`` [N/m], ``b = 2 ζ √(k m)`` [N s/m].

    Parameters
    ----------
    m : mass [kg], > 0.
    f0 : undamped natural frequency [Hz], > 0.
    zeta : damping ratio [-], ≥ 0.
    """
    if not (math.isfinite(m) and m > 0):
        raise ValueError(f"m must be > 0 and finite (got {m})")
    if not (math.isfinite(f0) and f0 > 0):
        raise ValueError(f"f0 must be > 0 and finite (got {f0})")
    if not (math.isfinite(zeta) and zeta >= 0):
        raise ValueError(f"zeta must be >= 0 and finite (got {zeta})")
    k = m * (2 * math.pi * f0) ** 2
    return k, 2 * zeta * math.sqrt(k * m)


def _check_msd(m_N: float, k_N: float, b_N: float) -> None:
    if not (math.isfinite(m_N) and m_N > 0):
        raise ValueError(f"substructure.m_N must be > 0 and finite (got {m_N})")
    if not (math.isfinite(k_N) and k_N > 0):
        raise ValueError(f"substructure.k_N must be > 0 and finite (got {k_N})")
    if not (math.isfinite(b_N) and b_N >= 0):
        raise ValueError(f"substructure.b_N must be >= 0 and finite (got {b_N})")


def mass_spring_damper(*, m_N: float, k_N: float, b_N: float, dt: float) -> LinearSubstructure:
    """The thesis numerical substructure, eq. (5.1)-(5.2).

    State ``[x_N, v_N]`` [m, m/s], inputs ``[F_ext, x_P, g]`` [N, m, m/s²], output ``F_N`` [N]::

        m_N ẍ_N = F_ext + m_N g − b_N ẋ_N − k_N (x_N − x_P)        (5.1)
        F_N     = k_N (x_N − x_P)   (force on the physical mass)      (5.2)

    Positions point down (along gravity). The x_P entry of B is ``+k_N/m_N``, as Newton's law
    above gives; the printed matrix (5.1) shows ``−k_N/m_N``, a sign slip.

    Parameters
    ----------
    m_N : mass [kg], > 0.
    k_N : spring stiffness [N/m], > 0.
    b_N : absolute damping [N s/m], ≥ 0.
    dt : sample period [s], > 0.
    """
    _check_msd(m_N, k_N, b_N)
    # ẍ_N = (F_ext + m_N g − b_N ẋ_N − k_N (x_N − x_P)) / m_N   (5.1)
    A = np.array([[0.0, 1.0], [-k_N / m_N, -b_N / m_N]])
    B = np.array([[0.0, 0.0, 0.0], [1.0 / m_N, k_N / m_N, 1.0]])
    C = np.array([[k_N, 0.0]])  # F_N = k_N x_N − k_N x_P   (5.2)
    D = np.array([[0.0, -k_N, 0.0]])
    return LinearSubstructure(A=A, B=B, C=C, D=D, dt=dt)


def two_body(*, m_N: float, k_N: float, b_N: float, m_2: float, k_2: float, b_2: float,
             dt: float) -> LinearSubstructure:
    """Two numerical bodies in series: the thesis' mass on its spring to the physical mass
    (5.1), with a second body hung from it on a spring of its own (e.g. a moored pair).

    State ``[x_N, v_N, x_2, v_2]`` [m, m/s, m, m/s], inputs ``[F_ext, x_P, g]`` [N, m, m/s²],
    output ``F_N`` [N]; F_ext acts on the first body::

        m_N ẍ_N = F_ext + m_N g − b_N ẋ_N − k_N (x_N − x_P) + k_2 (x_2 − x_N) + b_2 (ẋ_2 − ẋ_N)
        m_2 ẍ_2 =        m_2 g − k_2 (x_2 − x_N) − b_2 (ẋ_2 − ẋ_N)
        F_N     = k_N (x_N − x_P)   (force on the physical mass, 5.2)

    The second body's damper is across its spring (a stiff link moves the two bodies as one,
    and damps nothing of their common motion); the first body's is absolute, as in (5.1).

    Parameters
    ----------
    m_N, k_N, b_N : first body's mass [kg], its spring to the physical mass [N/m] and its
        absolute damping [N s/m].
    m_2, k_2, b_2 : second body's mass [kg], its spring to the first [N/m] and the damping
        across that spring [N s/m].
    dt : sample period [s], > 0.
    """
    _check_msd(m_N, k_N, b_N)
    for name, value, low in (("m_2", m_2, 0.0), ("k_2", k_2, 0.0)):
        if not (math.isfinite(value) and value > low):
            raise ValueError(f"substructure.{name} must be > 0 and finite (got {value})")
    if not (math.isfinite(b_2) and b_2 >= 0):
        raise ValueError(f"substructure.b_2 must be >= 0 and finite (got {b_2})")
    A = np.array([
        [0.0, 1.0, 0.0, 0.0],
        [-(k_N + k_2) / m_N, -(b_N + b_2) / m_N, k_2 / m_N, b_2 / m_N],
        [0.0, 0.0, 0.0, 1.0],
        [k_2 / m_2, b_2 / m_2, -k_2 / m_2, -b_2 / m_2],
    ])
    B = np.array([[0.0, 0.0, 0.0], [1.0 / m_N, k_N / m_N, 1.0], [0.0, 0.0, 0.0],
                  [0.0, 0.0, 1.0]])
    C = np.array([[k_N, 0.0, 0.0, 0.0]])
    D = np.array([[0.0, -k_N, 0.0]])
    return LinearSubstructure(A=A, B=B, C=C, D=D, dt=dt)


def equilibrium(m_N: float, k_N: float, x_P: float, F_ext: float, g: float) -> np.ndarray:
    """Static state ``[x_N, 0]`` of (5.1): ``x_N = x_P + (F_ext + m_N g) / k_N`` [m]."""
    _check_msd(m_N, k_N, 0.0)
    return np.array([x_P + (F_ext + m_N * g) / k_N, 0.0])
