"""``run.seed`` reaches every random source, and only through them: the force ring's noise and
transmission vibration, the ultrasound's noise and outliers, the irregular sea's phases and
the modelled network's jitter and loss. The same seed gives the same run, bit for bit."""

from __future__ import annotations

import numpy as np

from rthm.cases import resolve
from rthm.runtime import mil

NETWORK = ["network.delay=0.005", "network.jitter=0.002", "network.loss=0.02",
           "run.duration=30"]


def _run(case: str, seed: int, *extra: str) -> dict[str, np.ndarray]:
    _, cfg = resolve(case, [*extra, f"run.seed={seed}"])
    return mil.run(cfg).signals


def test_every_random_source_follows_the_seed() -> None:
    one, again, two = (_run("hybrid_sea_state", s, *NETWORK) for s in (1, 1, 2))
    for name in one:
        np.testing.assert_array_equal(one[name], again[name], err_msg=name)
    # the force ring (bridge noise, vibration), the ultrasound, the sea, the network
    for name in ("force_meas", "x_us", "F_ext", "latency"):
        assert not np.array_equal(one[name], two[name], equal_nan=True), name


def test_in_open_loop_following_no_random_source_moves_the_mass() -> None:
    """Following-mode decay with the thesis' open loop (kp = 0): the command is the wheel's
    encoder angle, predicted, plus a constant force; no noisy sensor is on that path, so the
    mass moves the same for any seed while the sensors' records differ. With force feedback
    (kp > 0) the force ring's noise reaches the motor, and the motion follows the seed."""
    base = ["run.duration=20"]
    a, b = (_run("decay_following", s, *base) for s in (1, 2))
    np.testing.assert_array_equal(a["x_P"], b["x_P"])
    assert not np.array_equal(a["force_meas"], b["force_meas"])
    assert not np.array_equal(a["x_us"], b["x_us"])
    fa, fb = (_run("decay_following", s, *base, "controller.kp=0.05") for s in (1, 2))
    assert not np.array_equal(fa["x_P"], fb["x_P"])
    assert float(np.max(np.abs(fa["x_P"] - fb["x_P"]))) < 1e-3  # noise, not another motion
