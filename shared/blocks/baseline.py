"""Fully numerical reference systems a hybrid test is judged against [13.1].

:class:`CoupledBaseline` is the emulated system of Fig. 5.1a / 13.1a (the thesis built it in
Simulink); :func:`ideal_force_response` is the physical mass under an ideal force actuator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import eigh

from .substructure import LinearSubstructure, discretize_zoh


def simulate_lti(
    A: np.ndarray, B: np.ndarray, u: np.ndarray, x0: np.ndarray, dt: float
) -> np.ndarray:
    """States of ``ẋ = A x + B u`` at each sample, input held over each step (exact ZOH).

    ``x[0] = x0``, ``x[k+1] = Ad x[k] + Bd u[k]`` (:func:`discretize_zoh`).

    Parameters
    ----------
    A, B : (n, n) and (n, p) continuous matrices.
    u : (N, p) input samples, or (N,) when p = 1.
    x0 : (n,) initial state.
    dt : sample period [s], > 0.

    Returns
    -------
    (N, n) array: row k is the state at sample k, before input k is applied.
    """
    Ad, Bd = discretize_zoh(A, B, dt)
    u = np.asarray(u, dtype=float)
    if u.ndim == 1:
        u = u[:, np.newaxis]
    if u.ndim != 2 or u.shape[1] != Bd.shape[1]:
        raise ValueError(f"u must have shape (N, {Bd.shape[1]}) (got {u.shape})")
    x = np.array(x0, dtype=float)
    if x.shape != (Ad.shape[0],):
        raise ValueError(f"x0 must have shape ({Ad.shape[0]},) (got {x.shape})")
    forcing = u @ Bd.T  # Bd u[k] for every k
    states = np.empty((u.shape[0], x.size))
    for k in range(u.shape[0]):
        states[k] = x
        x = Ad @ x + forcing[k]  # x[k+1] = Ad x[k] + Bd u[k]
    return states


def _positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be > 0 and finite (got {value})")


def _non_negative(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be >= 0 and finite (got {value})")


def _check_physical(m_P: float, k_P: float, b_P: float, g: float, dt: float) -> None:
    for name, value in (("m_P", m_P), ("k_P", k_P), ("dt", dt)):
        _positive(f"baseline.{name}", value)
    _non_negative("baseline.b_P", b_P)
    if not math.isfinite(g):
        raise ValueError(f"baseline.g must be finite (got {g})")


def _states(A: np.ndarray, B: np.ndarray, F_ext: np.ndarray, g: float, x0: np.ndarray,
            dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(F_ext, states)``: the coupled system's response to ``F_ext`` and gravity, held."""
    F_ext = np.asarray(F_ext, dtype=float)
    if F_ext.ndim != 1:
        raise ValueError(f"F_ext must be 1-D (got shape {F_ext.shape})")
    u = np.column_stack([F_ext, np.full_like(F_ext, g)])
    return F_ext, simulate_lti(A, B, u, x0, dt)


@dataclass(frozen=True, kw_only=True)
class CoupledBaseline:
    """Two mass-spring-dampers in series, all numerical (Fig. 5.1a / 13.1a).

    Positions point down, each measured from where its spring is unstretched (the physical
    mass's own weight is taken as balanced by its spring, as on the rig)::

        m_P ẍ_P = −k_P x_P − b_P ẋ_P + k_N (x_N − x_P)
        m_N ẍ_N = F_ext + m_N g − b_N ẋ_N − k_N (x_N − x_P)        (5.1)
        F_N     = k_N (x_N − x_P)                                   (5.2)

    i.e. ``M q̈ + C q̇ + K q = [0, F_ext + m_N g]`` with ``q = [x_P, x_N]``.
    State ``[x_P, v_P, x_N, v_N]`` [m, m/s, m, m/s], inputs ``[F_ext, g]`` [N, m/s²].

    Parameters
    ----------
    m_P, k_P, b_P : physical mass [kg], stiffness [N/m], damping [N s/m].
    m_N, k_N, b_N : numerical mass [kg], stiffness [N/m], absolute damping [N s/m].
    g : gravity [m/s²].
    dt : sample period [s].
    """

    m_P: float
    k_P: float
    b_P: float
    m_N: float
    k_N: float
    b_N: float
    g: float
    dt: float

    def __post_init__(self) -> None:
        _check_physical(self.m_P, self.k_P, self.b_P, self.g, self.dt)
        for name in ("m_N", "k_N"):
            _positive(f"baseline.{name}", getattr(self, name))
        _non_negative("baseline.b_N", self.b_N)

    def mass_matrix(self) -> np.ndarray:
        """``M = diag(m_P, m_N)`` [kg]."""
        return np.diag([self.m_P, self.m_N])

    def stiffness_matrix(self) -> np.ndarray:
        """``K = [[k_P + k_N, −k_N], [−k_N, k_N]]`` [N/m]."""
        return np.array([[self.k_P + self.k_N, -self.k_N], [-self.k_N, self.k_N]])

    def damping_matrix(self) -> np.ndarray:
        """``C = diag(b_P, b_N)`` [N s/m] (both dampers absolute)."""
        return np.diag([self.b_P, self.b_N])

    def natural_frequencies(self) -> np.ndarray:
        """Undamped natural frequencies [Hz], ascending: ``K v = ω² M v``, ``f = ω / 2π``."""
        omega_sq = eigh(self.stiffness_matrix(), self.mass_matrix(), eigvals_only=True)
        return np.sqrt(np.clip(omega_sq, 0.0, None)) / (2 * math.pi)

    def state_space(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous ``(A, B)`` for state ``[x_P, v_P, x_N, v_N]`` and inputs ``[F_ext, g]``."""
        M_inv = np.diag(1.0 / np.diag(self.mass_matrix()))
        A = np.zeros((4, 4))
        A[0::2, 1::2] = np.eye(2)  # ẋ = v
        A[1::2, 0::2] = -M_inv @ self.stiffness_matrix()  # v̇ = −M⁻¹ K q − M⁻¹ C q̇ + …
        A[1::2, 1::2] = -M_inv @ self.damping_matrix()
        B = np.zeros((4, 2))
        B[3] = [1.0 / self.m_N, 1.0]  # (F_ext + m_N g) / m_N on the numerical mass
        return A, B

    def equilibrium(self, F_ext: float) -> np.ndarray:
        """State at rest under constant ``F_ext`` [N]: ``K q = [0, F_ext + m_N g]``, ``q̇ = 0``."""
        q = np.linalg.solve(self.stiffness_matrix(), [0.0, F_ext + self.m_N * self.g])
        return np.array([q[0], 0.0, q[1], 0.0])

    def simulate(self, F_ext: np.ndarray, x0: np.ndarray) -> dict[str, np.ndarray]:
        """Response to ``F_ext`` [N] sampled at ``dt`` and held, from state ``x0``.

        Returns
        -------
        ``"x_P"``, ``"v_P"``, ``"x_N"``, ``"v_N"`` [m, m/s] and ``"F_N"`` [N] (5.2), each the
        length of ``F_ext``, value at each sample before that sample's update.
        """
        _, states = _states(*self.state_space(), F_ext, self.g, x0, self.dt)
        x_P, v_P, x_N, v_N = states.T
        return {
            "x_P": x_P,
            "v_P": v_P,
            "x_N": x_N,
            "v_N": v_N,
            "F_N": self.k_N * (x_N - x_P),  # (5.2)
        }


@dataclass(frozen=True, kw_only=True)
class LinearCoupledBaseline:
    """The physical mass-spring-damper coupled to any numerical substructure, all numerical.

    The substructure is a :class:`~rthm.blocks.substructure.LinearSubstructure` with inputs
    ``[F_ext, x_P, g]`` and output F_N, the force on the physical mass (5.2), as the hybrid
    test runs it; here it is closed on the physical mass instead of the rig::

        m_P ẍ_P = −k_P x_P − b_P ẋ_P + F_N,      F_N = C z + D [F_ext, x_P, g]
        ż       = A z + B [F_ext, x_P, g]

    State ``[x_P, v_P, z…]``, inputs ``[F_ext, g]``. For the thesis substructure this is
    :class:`CoupledBaseline`.

    Parameters
    ----------
    substructure : the numerical model (in the scale of the physical one).
    m_P, k_P, b_P : physical mass [kg], stiffness [N/m], damping [N s/m].
    g : gravity [m/s²].
    dt : sample period [s].
    """

    substructure: LinearSubstructure
    m_P: float
    k_P: float
    b_P: float
    g: float
    dt: float

    def __post_init__(self) -> None:
        _check_physical(self.m_P, self.k_P, self.b_P, self.g, self.dt)
        sub = self.substructure
        if sub.n_inputs != 3 or sub.n_outputs != 1:
            raise ValueError("the substructure must take [F_ext, x_P, g] and give F_N "
                             f"(got {sub.n_inputs} inputs, {sub.n_outputs} outputs)")

    def state_space(self) -> tuple[np.ndarray, np.ndarray]:
        """Continuous ``(A, B)`` for state ``[x_P, v_P, z…]`` and inputs ``[F_ext, g]``."""
        sub = self.substructure
        n = sub.n_states
        Cn, Dn = sub.C[0], sub.D[0]
        A = np.zeros((2 + n, 2 + n))
        A[0, 1] = 1.0
        A[1, 0] = (-self.k_P + Dn[1]) / self.m_P
        A[1, 1] = -self.b_P / self.m_P
        A[1, 2:] = Cn / self.m_P
        A[2:, 0] = sub.B[:, 1]
        A[2:, 2:] = sub.A
        B = np.zeros((2 + n, 2))
        B[1] = [Dn[0] / self.m_P, Dn[2] / self.m_P]
        B[2:, 0], B[2:, 1] = sub.B[:, 0], sub.B[:, 2]
        return A, B

    def natural_frequencies(self) -> np.ndarray:
        """The coupled modes' frequencies [Hz], ascending: ``|λ|/2π`` of each oscillating
        eigenvalue pair of the state matrix (the undamped frequency of a lightly damped
        mode)."""
        lam = np.linalg.eigvals(self.state_space()[0])
        return np.sort(np.abs(lam[lam.imag > 0.0])) / (2 * math.pi)

    def equilibrium(self, F_ext: float) -> np.ndarray:
        """State at rest under constant ``F_ext`` [N]."""
        A, B = self.state_space()
        return np.asarray(np.linalg.solve(A, -(B @ np.array([F_ext, self.g]))), dtype=float)

    def simulate(self, F_ext: np.ndarray, x0: np.ndarray) -> dict[str, np.ndarray]:
        """Response to ``F_ext`` [N] sampled at ``dt`` and held, from state ``x0``: ``"x_P"``,
        ``"v_P"``, each body's position ``"x_N"``, ``"x_N2"``, … (every second state of the
        substructure) and ``"F_N"`` [N], value at each sample before that sample's update."""
        F_ext, states = _states(*self.state_space(), F_ext, self.g, x0, self.dt)
        sub = self.substructure
        z = states[:, 2:]
        inputs = np.column_stack([F_ext, states[:, 0], np.full_like(F_ext, self.g)])
        out = {"x_P": states[:, 0], "v_P": states[:, 1],
               "F_N": z @ sub.C[0] + inputs @ sub.D[0]}
        for i in range(0, sub.n_states, 2):
            out["x_N" if i == 0 else f"x_N{i // 2 + 1}"] = z[:, i]
        return out


def ideal_force_response(
    m: float,
    k: float,
    b: float,
    force: np.ndarray,
    dt: float,
    x0: float = 0.0,
    v0: float = 0.0,
) -> dict[str, np.ndarray]:
    """A mass-spring-damper under an ideal actuator: ``m ẍ = −k x − b ẋ + F``.

    ``force`` [N] is sampled at ``dt`` [s] and held (exact ZOH). Returns ``"x"`` [m] and
    ``"v"`` [m/s] at each sample, before that sample's update.
    """
    _positive("m", m)
    _non_negative("k", k)
    _non_negative("b", b)
    A = np.array([[0.0, 1.0], [-k / m, -b / m]])
    B = np.array([[0.0], [1.0 / m]])
    states = simulate_lti(A, B, np.asarray(force, dtype=float), np.array([x0, v0]), dt)
    return {"x": states[:, 0], "v": states[:, 1]}
