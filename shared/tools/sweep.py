"""Parameter sweeps over both cores: a grid of overrides, one MIL run each, a table, a heat map."""

from __future__ import annotations

import difflib
import itertools
import math
import multiprocessing as mp
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rthm.config import Config, ConfigError, parse_override

DEFAULT_METRIC = {
    "force_tracking": "force_mse",
    "decay": "decay.zeta",
    "free_decay": "decay.zeta",
    "hybrid": "x_P_nrmse",
}


def parse_grid(text: str) -> tuple[str, list[Any]]:
    """``section.key=v1,v2,...`` → (key, values); each value read as TOML."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not raw.strip() or "." not in key:
        raise ConfigError(f"--grid needs section.key=v1,v2,... (got {text!r})")
    values = [parse_override(f"{key}={v}")[1] for v in raw.split(",")]
    return key, values


def parse_grids(texts: Sequence[str]) -> list[tuple[str, list[Any]]]:
    """Every ``--grid``; a key may be given once only."""
    grid = [parse_grid(text) for text in texts]
    seen: set[str] = set()
    for key, _ in grid:
        if key in seen:
            raise ConfigError(f"--grid {key} is given twice: list all its values in one --grid")
        seen.add(key)
    return grid


def lookup(kpis: dict[str, Any], dotted: str) -> Any:
    """The KPI value ``dotted`` names: tables by key, lists by index (``validity.modes.1.freq``
    is the second mode's frequency); None where there is none."""
    value: Any = kpis
    for part in dotted.split("."):
        if isinstance(value, dict) and part in value:
            value = value[part]
        elif isinstance(value, list) and part.isascii() and part.isdigit() \
                and int(part) < len(value):
            value = value[int(part)]
        else:
            return None
    return value


def kpi_names(kpis: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted names of every value in a KPI table that is not itself a table."""
    names: list[str] = []
    for key, value in kpis.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            names += kpi_names(value, f"{name}.")
        else:
            names.append(name)
    return names


def check_metrics(kpis: dict[str, Any], metrics: Sequence[str], *, mode: str) -> None:
    """Every metric must name a KPI value (not a table) that a run of this case produces."""
    known = kpi_names(kpis)
    for metric in metrics:
        table = lookup(kpis, metric)
        if metric in known or (table is not None and not isinstance(table, dict | list)):
            continue
        if isinstance(table, dict):
            raise ConfigError(
                f"--metric/--also: {metric!r} is a table of KPIs; name one of "
                f"{', '.join(kpi_names(table, f'{metric}.'))}"
            )
        close = difflib.get_close_matches(metric, known, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(
            f"--metric/--also: no KPI {metric!r} in run.mode = {mode}{hint}; "
            f"known: {', '.join(known)} (an element of a list by its index, e.g. "
            "validity.modes.1.freq)"
        )


def _job(args: tuple[Config, str]) -> dict[str, Any]:
    from rthm.runtime import mil

    config, case = args
    return mil.run(config, case=case).kpis


def run_grid(
    base: Config,
    grid: Sequence[tuple[str, list[Any]]],
    *,
    case: str,
    jobs: int | None = None,
    metrics: Sequence[str] = (),
    progress: Callable[[float], None] | None = None,
) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """Run every point of the grid; returns (point, kpis) in grid order.

    Every point is validated before any runs. The first point runs alone, and ``metrics`` are
    checked against its KPIs (:func:`check_metrics`) before the others start.
    """
    keys = [k for k, _ in grid]
    combos = itertools.product(*(values for _, values in grid))
    points = [dict(zip(keys, combo, strict=True)) for combo in combos]
    configs = [base.replace(p) for p in points]  # validates every point before running any
    jobs = jobs or min(len(points), os.cpu_count() or 1)
    results: list[dict[str, Any]] = []

    def done(kpis: dict[str, Any]) -> None:
        results.append(kpis)
        if progress:
            progress(len(results) / len(configs))

    if not configs:
        return []
    first = _job((configs[0], case))
    check_metrics(first, metrics, mode=configs[0].run.mode)
    done(first)
    rest = [(cfg, case) for cfg in configs[1:]]
    if jobs <= 1 or len(rest) <= 1:
        for job in rest:
            done(_job(job))
    else:
        with mp.get_context("fork").Pool(min(jobs, len(rest))) as pool:
            for kpis in pool.imap(_job, rest):
                done(kpis)
    return list(zip(points, results, strict=True))


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.6g}"
    return str(value)


def write_tables(
    rows: list[tuple[dict[str, Any], dict[str, Any]]],
    metrics: Sequence[str],
    out: Path,
) -> tuple[Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    keys = list(rows[0][0]) if rows else []
    header = [*keys, *metrics]
    lines_csv = [",".join(header)]
    lines_md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for point, kp in rows:
        cells = [_fmt(point[k]) for k in keys] + [_fmt(lookup(kp, m)) for m in metrics]
        lines_csv.append(",".join(cells))
        lines_md.append("| " + " | ".join(cells) + " |")
    csv_path, md_path = out / "sweep.csv", out / "sweep.md"
    csv_path.write_text("\n".join(lines_csv) + "\n")
    md_path.write_text("\n".join(lines_md) + "\n")
    return csv_path, md_path


def pivot_markdown(
    rows: list[tuple[dict[str, Any], dict[str, Any]]], metric: str
) -> str | None:
    """For a two-key grid, the metric as a table: first key down, second key across."""
    if not rows or len(rows[0][0]) != 2:
        return None
    k1, k2 = list(rows[0][0])
    v1 = list(dict.fromkeys(p[k1] for p, _ in rows))
    v2 = list(dict.fromkeys(p[k2] for p, _ in rows))
    table = {(p[k1], p[k2]): lookup(kp, metric) for p, kp in rows}
    lower_is_better = "mse" in metric or "error" in metric
    mark = "; **bold** marks the lowest of each column" if lower_is_better else ""
    lines = [f"{metric}: {k1} (rows) x {k2} (columns){mark}", ""]
    lines.append("| " + " | ".join([f"{k1} \\ {k2}", *map(_fmt, v2)]) + " |")
    lines.append("|" + "---|" * (len(v2) + 1))
    best: dict[Any, Any] = {}
    for b in v2:
        vals = [(table[(a, b)], a) for a in v1 if isinstance(table[(a, b)], int | float)]
        vals = [(v, a) for v, a in vals if math.isfinite(v)]
        if vals and lower_is_better:
            best[b] = min(vals)[1]
    for a in v1:
        cells = [_fmt(a)]
        for b in v2:
            cell = _fmt(table[(a, b)])
            cells.append(f"**{cell}**" if best.get(b) == a else cell)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_heatmap(
    rows: list[tuple[dict[str, Any], dict[str, Any]]], metric: str, out: Path
) -> Path | None:
    """Heat map of a metric over a two-key grid (log colour scale when all values are > 0)."""
    if not rows or len(rows[0][0]) != 2:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    k1, k2 = list(rows[0][0])
    v1 = list(dict.fromkeys(p[k1] for p, _ in rows))
    v2 = list(dict.fromkeys(p[k2] for p, _ in rows))
    grid = np.full((len(v1), len(v2)), np.nan)
    for p, kp in rows:
        value = lookup(kp, metric)
        if isinstance(value, int | float) and not isinstance(value, bool):
            grid[v1.index(p[k1]), v2.index(p[k2])] = float(value)
    fig, ax = plt.subplots(figsize=(1.2 * len(v2) + 3, 0.5 * len(v1) + 2))
    positive = np.all(grid[np.isfinite(grid)] > 0) and np.isfinite(grid).any()
    im = ax.imshow(grid, aspect="auto", cmap="viridis", norm=LogNorm() if positive else None)
    ax.set_xticks(range(len(v2)), [_fmt(v) for v in v2])
    ax.set_yticks(range(len(v1)), [_fmt(v) for v in v1])
    ax.set_xlabel(k2)
    ax.set_ylabel(k1)
    for i in range(len(v1)):
        for j in range(len(v2)):
            if np.isfinite(grid[i, j]):
                ax.text(j, i, f"{grid[i, j]:.3g}", ha="center", va="center", color="w", fontsize=8)
    fig.colorbar(im, ax=ax, label=metric)
    ax.set_title(f"{metric} over {k1} x {k2}")
    fig.tight_layout()
    path = out / "heatmap.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
