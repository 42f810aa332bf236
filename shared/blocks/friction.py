"""Friction compensation of the wheel: the torque the identified Coulomb + viscous model says
friction takes, added to what the clock spring must deliver (the thesis' way on, §14.2: a
model-based controller).

The wheel turns on the clock spring and pulls the wire (8.1, with the wheel's friction, 11.2):

    J_w·θ̈_w = k_s·(θ_M − θ_w) − T·r − τ_f,    τ_f = τ_c·sgn(ω_w) + b_v·ω_w

The feedforward (8.2) sets ``k_s(θ_M − θ_w) = F·r``, so the tension falls short of F by
``τ_f/r``: a force against the wheel's motion, which is the physical mass's motion. Coulomb
friction τ_c is an equivalent damping that grows as the amplitude falls
(``c_eq = 4·τ_c/(π·r²·A·ω)`` for a motion of amplitude A [m] at ω; 0.001 N m on the thesis
rig's wheel is ζ ≈ 0.17 at 4 mm and 0.53 Hz, six hundred times the mass's own 0.0003): the
physical mode then sticks, slips and settles into a limit cycle at a shifted frequency. The
compensation asks the spring for the friction torque too,

    F_ff ← F_ff + τ̂_f(ω̂)/r,   τ̂_f(ω) = τ_c·tanh(ω/ω_s) + b_v·ω

at the wheel's speed ω̂ the predictor gives for the time the command acts (the difference of
two successive predictions, a period apart). The sign function is smoothed over ω_s: a
speed near zero (the mass at its turning points, or noise) then asks for a fraction of τ_c
instead of switching ±τ_c from one sample to the next.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class FrictionModel:
    """The identified friction of the wheel.

    Parameters
    ----------
    coulomb : τ_c [N m], ≥ 0.
    viscous : b_v [N m s/rad], ≥ 0.
    speed : ω_s, the speed over which the sign is smoothed [rad/s], > 0.
    """

    coulomb: float
    viscous: float
    speed: float

    def __post_init__(self) -> None:
        for name, value in (("coulomb", self.coulomb), ("viscous", self.viscous)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"friction {name} must be >= 0 and finite (got {value!r})")
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"friction speed must be > 0 and finite (got {self.speed!r})")

    @property
    def active(self) -> bool:
        return self.coulomb > 0 or self.viscous > 0

    def torque(self, omega: float) -> float:
        """τ̂_f(ω) [N m]; 0 for a speed that is not finite."""
        if not math.isfinite(omega):
            return 0.0
        return self.coulomb * math.tanh(omega / self.speed) + self.viscous * omega


class FrictionCompensator:
    """The force to add to the feedforward for the wheel's friction, from the predicted wheel
    angle of successive samples (explicit state: the last prediction and its time)."""

    def __init__(self, model: FrictionModel, *, r: float) -> None:
        if not (math.isfinite(r) and r > 0):
            raise ValueError(f"r must be > 0 and finite (got {r!r})")
        self.model = model
        self.r = r
        self.last: tuple[float, float] | None = None  # (t, θ̂_w(t + h))

    def force(self, t: float, theta_pred: float) -> float:
        """τ̂_f(ω̂)/r [N] for the sample at ``t`` whose predicted wheel angle is ``theta_pred``;
        0 for the first sample, one out of order or one that is not finite."""
        last, self.last = self.last, None
        if not (math.isfinite(t) and math.isfinite(theta_pred)):
            return 0.0
        self.last = (t, theta_pred)
        if last is None or not t > last[0]:
            return 0.0
        omega = (theta_pred - last[1]) / (t - last[0])
        return self.model.torque(omega) / self.r
