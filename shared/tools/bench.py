"""``rthm bench mil``: speed of the model-in-the-loop runner, as figures, not pass/fail.

Measures in one run:

- a baseline: the fully numerical coupled system (exact ZOH steps at the loop period) over the
  same 300 s, for a ratio that does not depend on how fast this machine is today;
- the 300 s moving-mass chirp (``moving_chirp``) with default settings on one core, as a
  real-time factor (simulated seconds per wall second);
- the Table 12.1 grid, 9 horizons x 5 frequencies of 60 s each on the fixed mass, over both
  cores, as wall time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

TABLE_12_1_H = [0.0, 0.01, 0.02, 0.03, 0.035, 0.04, 0.045, 0.05, 0.06]
TABLE_12_1_F = [0.1, 0.5, 1.0, 2.0, 3.0]


def main(args: argparse.Namespace) -> int:
    from rthm.blocks.baseline import CoupledBaseline
    from rthm.cases import resolve
    from rthm.runtime import mil
    from rthm.tools import sweep

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    duration = 30.0 if args.quick else 300.0
    grid_duration = 6.0 if args.quick else 60.0
    figures: dict[str, float] = {}

    base = CoupledBaseline(m_P=1.84, k_P=20.1, b_P=0.01, m_N=0.5, k_N=0.197, b_N=0.0013,
                           g=9.81, dt=0.02)
    n = int(duration / 0.02)
    w0 = time.perf_counter()
    base.simulate(np.full(n, 3.0), base.equilibrium(0.0))
    figures["baseline_wall_s"] = time.perf_counter() - w0

    _, chirp = resolve("moving_chirp", [f"run.duration={duration}"])
    w0 = time.perf_counter()
    result = mil.run(chirp, case="moving_chirp")
    wall = time.perf_counter() - w0
    figures["chirp_sim_s"] = duration
    figures["chirp_wall_s"] = wall
    figures["chirp_real_time_factor"] = duration / wall
    figures["chirp_vs_baseline_cost"] = wall / max(figures["baseline_wall_s"], 1e-9)
    figures["chirp_physics_steps_per_s"] = duration / chirp.rig.dt / wall
    del result

    _, fixed = resolve("fixed_sine", [f"run.duration={grid_duration}"])
    grid = [("predictor.horizon", TABLE_12_1_H), ("load.frequency", TABLE_12_1_F)]
    w0 = time.perf_counter()
    rows = sweep.run_grid(fixed, grid, case="fixed_sine")
    figures["grid_runs"] = len(rows)
    figures["grid_wall_s"] = time.perf_counter() - w0
    figures["grid_sim_s"] = len(rows) * grid_duration
    figures["grid_cores"] = min(len(rows), os.cpu_count() or 1)

    (out / "bench.json").write_text(json.dumps(figures, indent=2) + "\n")
    lines = [
        "| figure | value |",
        "|---|---|",
        *(f"| {k} | {v:.4g} |" if isinstance(v, float) and math.isfinite(v) else f"| {k} | {v} |"
          for k, v in figures.items()),
    ]
    (out / "bench.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(
        f"\nmoving-mass chirp {duration:g} s: {figures['chirp_real_time_factor']:.0f}x real time "
        f"on one core ({figures['chirp_vs_baseline_cost']:.0f}x the cost of the numerical "
        f"baseline)\nTable 12.1 grid ({figures['grid_runs']} runs x {grid_duration:g} s): "
        f"{figures['grid_wall_s']:.1f} s wall on {figures['grid_cores']} cores"
    )
    return 0
