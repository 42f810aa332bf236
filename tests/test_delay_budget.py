"""The loop's delay budget at the physical mode, from the model, against MIL (docs/virtual-rig.md).

The closed form (``rthm analyze``: T/2 + computation + motor dead time + the lag's phase delay
at f0, 9.1) gives the equivalent delay of the actuation. The virtual rig's physics step takes
about one ``rig.dt`` off it: each step's torque uses the motor angle at the step's end. MIL
measures the budget as the horizon at which the following-mode decay's damping, linear in the
net delay (12.3) where the decay is well damped, reaches zero with the wheel friction removed.
"""

from __future__ import annotations

import numpy as np
import pytest

from rthm.cases import resolve
from rthm.results.analysis import analysis_summary
from rthm.runtime import mil

NO_FRICTION = ["rig.friction_coulomb=0", "rig.friction_viscous=0", "run.duration=40",
               "predictor.horizon_source=typed"]
HORIZONS = (0.036, 0.039, 0.042)  # s: well damped (ζ 0.03-0.1), where (12.3) is linear


def zero_damping_horizon(*extra: str) -> tuple[float, float]:
    """(horizon where the fitted damping line reaches zero [s], its slope [1/s])."""
    zetas = []
    for h in HORIZONS:
        _, cfg = resolve("decay_following", [*NO_FRICTION, f"predictor.horizon={h}", *extra])
        zetas.append(mil.run(cfg).kpis["decay"]["zeta"])
    slope, intercept = np.polyfit(HORIZONS, zetas, 1)
    return float(-intercept / slope), float(slope)


@pytest.mark.parametrize("dt", [0.001, 0.0005])
def test_the_measured_budget_is_the_closed_form_less_one_physics_step(dt: float) -> None:
    _, cfg = resolve("decay_following", [*NO_FRICTION, f"rig.dt={dt}"])
    s = analysis_summary(cfg.to_dict())
    T, rc = cfg.loop.period, cfg.rig
    closed = T / 2 + cfg.loop.computation_delay + rc.motor_dead_time + s["lag_delay"]
    assert s["equivalent_delay"] == pytest.approx(closed, abs=1e-12)
    measured, slope = zero_damping_horizon(f"rig.dt={dt}")
    # (12.3): dζ/dh = −k_s / (2 r² ω0 m_P)
    w0 = np.sqrt(rc.k_P / rc.m_P)
    assert slope == pytest.approx(-rc.k_s / (2 * rc.r**2 * w0 * rc.m_P), rel=0.05)
    h_eq = s["equivalent_delay"]
    print(f"rig.dt {dt * 1e3:g} ms: zero damping at h = {measured * 1e3:.2f} ms; closed form "
          f"{h_eq * 1e3:.2f} ms less one step {(h_eq - dt) * 1e3:.2f}")
    assert measured == pytest.approx(s["equivalent_delay"] - dt, abs=0.0003)
