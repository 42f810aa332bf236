"""The outcome of one run: resolved configuration, loop signals with units, baseline and KPIs."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class RunResult:
    """Everything a run produced, before it is written to disk.

    ``signals`` and ``baseline`` map a signal name to a 1-D array sampled at the loop period;
    each holds ``"t"`` [s]. ``units`` gives the SI unit of every signal name in either map.
    Signal names (those present depend on the mode):

    - ``force_ref`` [N]: reference force (load case or numerical substructure), not predicted
    - ``force_ff`` [N]: reference used by the feedforward (predicted when prediction is on)
    - ``force_meas`` [N]: force ring through its calibration (7.2)
    - ``force_hat`` [N]: force observer estimate (10.3)
    - ``force_true`` [N]: true wire tension (virtual rig only)
    - ``theta_w`` [rad]: wheel angle estimate; ``theta_w_pred`` [rad]: its prediction h ahead
    - ``theta_M_cmd`` [rad]: motor command; ``theta_M`` [rad]: measured motor angle
    - ``x_P`` [m]: true physical mass position (virtual rig); ``x_P_hat`` [m]: its estimate
    - ``x_us`` [m]: ultrasound position; ``x_N`` [m]: numerical mass position; ``F_ext`` [N]
    - ``horizon`` [s]: predictor horizon in use
    Baseline (fully numerical reference, Fig. 5.1a / 13.1a): ``t``, ``x_P``, and in hybrid mode
    ``x_N`` and ``F_N``; in force-tracking modes ``force`` (the ideal actuator's force).
    """

    case: str
    mode: str
    config: dict[str, Any]
    signals: dict[str, np.ndarray]
    units: dict[str, str]
    baseline: dict[str, np.ndarray] = field(default_factory=dict)
    kpis: dict[str, Any] = field(default_factory=dict)
