"""``rthm identify``: rig identification from a CSV file or a run directory (a thin shell).

Each subcommand reads its columns, calls one pure function of :mod:`rthm.tools.identify`, prints the
result with its standard error, writes ``identify_<kind>.json`` and ``identify_<kind>.png`` (data
against fit) and, with ``--write-config FILE``, puts the result into a rig configuration file:

=============  ==========================================  ==================================
kind           reads (default columns)                     writes to the configuration
=============  ==========================================  ==================================
force-ring     voltage, force (known loads)                rig.force_cal_a, rig.force_cal_b
spring         theta_M − theta_w, force_meas               rig.k_s
decay          t, x_P (free decay, wire detached)          rig.m_P, rig.k_P, rig.zeta_P
motor-step     t, theta_M_cmd, theta_M (one step)          rig.motor_dead_time, rig.motor_lag
loop-delay     t, x_P (decay in following mode)            predictor.horizon = horizon + h
=============  ==========================================  ==================================

INPUT is a CSV file with a header line of column names (rthm's ``timeseries.csv`` layout) or a
run directory holding ``timeseries.csv`` and ``config.toml``; the parameters a fit needs (mass,
radius, k_s, ...) come from options, else from ``--config FILE``, else from the run directory's
``config.toml``. Wire it into a parser with :func:`add_parser`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rthm.config import Config, ConfigError
from rthm.tools import identify

__all__ = ["add_parser", "read_columns"]

KINDS = ("force-ring", "spring", "decay", "motor-step", "loop-delay")


# -- input ---------------------------------------------------------------------------------
def read_columns(path: Path, names: list[str]) -> dict[str, np.ndarray]:
    """Named columns of a CSV file with a header line, rows where all of them are finite.

    Raises
    ------
    ConfigError
        The file is missing or unreadable, or a column is not in its header.
    """
    try:
        with path.open() as fh:
            header = fh.readline()
    except FileNotFoundError:
        raise ConfigError(f"no such file: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read it: {exc}") from None
    columns = [c.strip().strip('"').lstrip("#").strip() for c in header.split(",")]
    for name in names:
        if name not in columns:
            raise ConfigError(
                f"{path}: no column {name!r} (columns: {', '.join(c for c in columns if c)})"
            )
    use = [columns.index(n) for n in names]
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, usecols=use, ndmin=2,
                          dtype=np.float64)
    except ValueError as exc:
        raise ConfigError(f"{path}: not a numeric CSV: {exc}") from None
    finite = np.all(np.isfinite(data), axis=1) if data.size else np.zeros(0, dtype=bool)
    data = data[finite]
    return {n: data[:, i] for i, n in enumerate(names)}


class _Input:
    """Where the data and the parameters come from, and where the outputs go."""

    def __init__(self, args: argparse.Namespace) -> None:
        source = Path(args.input)
        if source.is_dir():
            self.csv = source / "timeseries.csv"
            run_config = source / "config.toml"
            self.out = Path(args.out) if args.out else source
        else:
            self.csv = source
            run_config = None
            self.out = Path(args.out) if args.out else source.parent
        if not self.csv.exists():
            raise ConfigError(f"no such file: {self.csv}")
        config_path = Path(args.config) if args.config else run_config
        self.config: Config | None = None
        if config_path is not None and config_path.exists():
            from rthm.cases import resolve

            _, self.config = resolve(str(config_path))
        elif args.config:
            raise ConfigError(f"no such configuration file: {args.config}")

    def param(self, value: float | None, option: str, section: str, key: str) -> float:
        """An option's value, else the configuration's ``section.key``, else an error."""
        if value is not None:
            return float(value)
        if self.config is None:
            raise ConfigError(
                f"{option} is needed (or --config FILE, or a run directory with config.toml)"
            )
        return float(getattr(getattr(self.config, section), key))

    def window(self, cols: dict[str, np.ndarray], time: str, args: argparse.Namespace) -> None:
        """Keep the rows with ``--start <= t <= --end`` (in place)."""
        t = cols[time]
        keep = np.ones(t.size, dtype=bool)
        if args.start is not None:
            keep &= t >= args.start
        if args.end is not None:
            keep &= t <= args.end
        for name in cols:
            cols[name] = cols[name][keep]


# -- output --------------------------------------------------------------------------------
def _fmt(value: float, se: float | None = None, unit: str = "") -> str:
    text = f"{value:.6g}"
    if se is not None:
        text += f" ± {se:.2g}"
    return f"{text} {unit}".rstrip()


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _finish(
    args: argparse.Namespace,
    src: _Input,
    kind: str,
    fit: Any,
    lines: list[str],
    updates: dict[str, float],
    figure: Callable[[Path], None],
    extra: dict[str, Any] | None = None,
) -> int:
    """Print, write JSON and figure, and the configuration file if asked."""
    for line in lines:
        print(line)
    src.out.mkdir(parents=True, exist_ok=True)
    result = {
        "kind": kind,
        "input": str(src.csv),
        "result": dataclasses.asdict(fit),
        "config_updates": updates,
        **(extra or {}),
    }
    json_path = src.out / f"identify_{kind.replace('-', '_')}.json"
    json_path.write_text(json.dumps(_jsonable(result), indent=2, allow_nan=False) + "\n")
    fig_path = src.out / f"identify_{kind.replace('-', '_')}.png"
    figure(fig_path)
    print(f"result: {json_path}")
    print(f"figure: {fig_path}")
    if args.write_config:
        path = identify.write_rig_config(args.write_config, updates)
        keys = ", ".join(k if "." in k else f"rig.{k}" for k in updates)
        print(f"wrote {keys} to {path}")
    return 0


def _figure(path: Path, draw: Callable[[Any], None], *, rows: int = 2) -> None:
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, 1, figsize=(7.0, 2.6 * rows + 0.6), constrained_layout=True)
    try:
        draw(axes)
        fig.savefig(path, dpi=110)
    finally:
        plt.close(fig)


# -- subcommands ---------------------------------------------------------------------------
def cmd_force_ring(args: argparse.Namespace) -> int:
    src = _Input(args)
    cols = read_columns(src.csv, [args.voltage, args.force])
    v, f = cols[args.voltage], cols[args.force]
    fit = identify.force_ring(v, f)
    lines = [
        "force ring F = aV + b (7.2)",
        f"  a = {_fmt(fit.a, fit.a_se, 'N/V')}",
        f"  b = {_fmt(fit.b, fit.b_se, 'N')}",
        f"  residual rms {_fmt(fit.residual_rms, unit='N')} over {fit.n} points",
    ]

    def draw(axes: Any) -> None:
        order = np.argsort(v)
        axes[0].plot(v, f, ".", ms=3, label="data")
        axes[0].plot(v[order], fit.force(v[order]), "-", label=f"F = {fit.a:.4g} V + {fit.b:.4g}")
        axes[0].set(xlabel="bridge voltage [V]", ylabel="force [N]", title="Force ring (7.2)")
        axes[0].legend()
        axes[1].plot(v, f - fit.force(v), ".", ms=3)
        axes[1].set(xlabel="bridge voltage [V]", ylabel="residual [N]")

    return _finish(args, src, "force-ring", fit, lines,
                   {"force_cal_a": fit.a, "force_cal_b": fit.b}, lambda p: _figure(p, draw))


def cmd_spring(args: argparse.Namespace) -> int:
    src = _Input(args)
    r = src.param(args.radius, "--radius", "rig", "r")
    if args.deflection:
        cols = read_columns(src.csv, [args.deflection, args.force])
        d = cols[args.deflection]
    else:
        cols = read_columns(src.csv, [args.motor, args.wheel, args.force])
        d = cols[args.motor] - cols[args.wheel]  # θ_M − θ_w
    f = cols[args.force]
    fit = identify.spring_stiffness(d, f, r, through_origin=args.through_origin)
    lines = [
        "clock spring k_s(θ_M − θ_w) = F·r (6.1.3)",
        f"  k_s = {_fmt(fit.k_s, fit.k_s_se, 'N·m/rad')}",
        f"  force offset {_fmt(fit.offset, fit.offset_se, 'N')}"
        + (" (through the origin)" if fit.through_origin else ""),
        f"  residual rms {_fmt(fit.residual_rms, unit='N')} over {fit.n} points",
    ]

    def draw(axes: Any) -> None:
        order = np.argsort(d)
        axes[0].plot(d, f, ".", ms=3, label="data")
        axes[0].plot(d[order], fit.force(d[order]), "-", label=f"k_s = {fit.k_s:.4g} N·m/rad")
        axes[0].set(xlabel="θ_M − θ_w [rad]", ylabel="force [N]", title="Clock spring (6.1.3)")
        axes[0].legend()
        axes[1].plot(d, f - fit.force(d), ".", ms=3)
        axes[1].set(xlabel="θ_M − θ_w [rad]", ylabel="residual [N]")

    return _finish(args, src, "spring", fit, lines, {"k_s": fit.k_s},
                   lambda p: _figure(p, draw))


def cmd_decay(args: argparse.Namespace) -> int:
    src = _Input(args)
    m = src.param(args.mass, "--mass", "rig", "m_P")
    cols = read_columns(src.csv, [args.time, args.position])
    src.window(cols, args.time, args)
    t, x = cols[args.time], cols[args.position]
    fit = identify.free_decay(t, x, m)
    lines = [
        "physical substructure from a free decay (A.1-A.2)",
        f"  f0   = {_fmt(fit.f0, fit.f0_se, 'Hz')}   (damped f_d = {_fmt(fit.f_d, fit.f_d_se)})",
        f"  zeta = {_fmt(fit.zeta, fit.zeta_se)}   ({fit.n_peaks} maxima; waveform fit "
        f"{_fmt(fit.zeta_waveform, fit.zeta_waveform_se)})",
        f"  k    = {_fmt(fit.k, fit.k_se, 'N/m')}   (ω0²·m, m = {m:g} kg)",
        f"  b    = {_fmt(fit.b, fit.b_se, 'N·s/m')}   (2ζω0·m)",
    ]
    if fit.n_outliers:
        lines.append(f"  {fit.n_outliers} outliers left out")

    def draw(axes: Any) -> None:
        axes[0].plot(t, x, ".", ms=2, label="data")
        axes[0].plot(t, identify.decay_model(t, fit), "-", lw=1, label="fit")
        axes[0].set(xlabel="t [s]", ylabel=args.position,
                    title=f"Free decay: f0 = {fit.f0:.4f} Hz, ζ = {fit.zeta:.3g}")
        axes[0].legend()
        pt, pa = np.array(fit.peak_times), np.array(fit.peak_amplitudes)
        sigma = fit.zeta * 2.0 * math.pi * fit.f0
        line = np.log(pa).mean() - sigma * (pt - pt.mean())
        axes[1].plot(pt, np.log(pa), "o", ms=3, label="maxima")
        axes[1].plot(pt, line, "-", label="ln A = ln A₁ − ζω0 t (A.2)")
        axes[1].set(xlabel="t [s]", ylabel="ln(peak height)")
        axes[1].legend()

    updates = {"m_P": m, "k_P": fit.k, "zeta_P": fit.zeta}
    return _finish(args, src, "decay", fit, lines, updates, lambda p: _figure(p, draw))


def cmd_motor_step(args: argparse.Namespace) -> int:
    src = _Input(args)
    cols = read_columns(src.csv, [args.time, args.command, args.angle])
    src.window(cols, args.time, args)
    t, cmd, ang = cols[args.time], cols[args.command], cols[args.angle]
    fit = identify.motor_step(t, cmd, ang, speed_max=args.speed_max)
    lines = [
        "motor step response (9.2.1, Fig. 9.6)",
        f"  dead time = {_fmt(fit.dead_time, fit.dead_time_se, 's')}",
        f"  lag       = {_fmt(fit.lag, fit.lag_se, 's')}",
        f"  step {fit.initial:.4g} -> {fit.final:.4g} rad at t = {fit.step_time:.4g} s; "
        f"residual rms {fit.residual_rms:.2g} rad",
    ]

    def draw(axes: Any) -> None:
        ax = axes[0] if isinstance(axes, np.ndarray) else axes
        u = t - fit.step_time
        fine = np.linspace(u[0], u[-1], 4000)
        ax.step(u, cmd, where="post", label="command")
        ax.plot(u, ang, ".", ms=3, label="angle")
        ax.plot(fine, identify.motor_step_model(fine + fit.step_time, fit), "-", lw=1,
                label=f"fit: dead {fit.dead_time * 1e3:.1f} ms, lag {fit.lag * 1e3:.1f} ms")
        ax.axvline(fit.dead_time, color="0.6", lw=0.8, ls="--")
        ax.set(xlabel="time after the command step [s]", ylabel="angle [rad]",
               title="Motor step (9.2.1)")
        ax.legend()

    updates = {"motor_dead_time": fit.dead_time, "motor_lag": fit.lag}
    return _finish(args, src, "motor-step", fit, lines, updates,
                   lambda p: _figure(p, draw, rows=1))


def cmd_loop_delay(args: argparse.Namespace) -> int:
    src = _Input(args)
    r = src.param(args.radius, "--radius", "rig", "r")
    if args.mass is not None:
        m = float(args.mass)
    else:
        # the wheel rides with the mass on the stiff wire: its inertia J_w/r² moves too (6.1.2)
        m = src.param(None, "--mass", "rig", "m_P") + src.param(None, "--mass", "rig", "J_w") / r**2
    k_P = src.param(args.k_P, "--k-P", "rig", "k_P")
    zeta_P = src.param(args.zeta_P, "--zeta-P", "rig", "zeta_P")
    k_s = src.param(args.k_s, "--k-s", "rig", "k_s")
    horizon = src.param(args.horizon, "--horizon", "predictor", "horizon")
    F0 = 0.0
    if args.fixed_equilibrium:
        F0 = src.param(args.pretension, "--pretension", "load", "offset")
    cols = read_columns(src.csv, [args.time, args.position])
    src.window(cols, args.time, args)
    t, x = cols[args.time], cols[args.position]
    fit = identify.loop_delay_from_decay(
        t, x, m=m, k_P=k_P, zeta_P=zeta_P, k_s=k_s, r=r, F0=F0,
        fit_equilibrium=not args.fixed_equilibrium, bounds=(0.0, args.max_delay),
    )
    total = horizon + fit.h
    lines = [
        "loop delay from a following-mode decay, DDE (9.7)",
        f"  net delay h = {_fmt(fit.h, fit.h_se, 's')}   (after a {horizon:g} s prediction)",
        f"  equivalent loop delay = horizon + h = {total:.4g} s",
        f"  added damping (12.3) {fit.added_damping:.3g}; residual rms {fit.residual_rms:.2g}",
    ]
    if fit.at_bound:
        lines.append("  warning: h is at a search bound (over-prediction, or raise --max-delay)")

    def draw(axes: Any) -> None:
        unit = identify.simulate_dde(t, h=fit.h, m=m, k_P=k_P, zeta_P=zeta_P, k_s=k_s, r=r,
                                     x0=1.0)  # released from 1, equilibrium 0
        model = fit.equilibrium + (fit.release - fit.equilibrium) * unit
        axes[0].plot(t, x, ".", ms=2, label="data")
        axes[0].plot(t, model, "-", lw=1, label=f"DDE (9.7), h = {fit.h * 1e3:.1f} ms")
        axes[0].set(xlabel="t [s]", ylabel=args.position, title="Following-mode decay")
        axes[0].legend()
        curve = np.array(fit.cost_curve)
        axes[1].plot(curve[:, 0] * 1e3, curve[:, 1], ".-")
        axes[1].axvline(fit.h * 1e3, color="0.5", ls="--", lw=0.8)
        axes[1].set(xlabel="h [ms]", ylabel="rms residual", yscale="log")

    updates = {"predictor.horizon": total}
    return _finish(args, src, "loop-delay", fit, lines, updates, lambda p: _figure(p, draw),
                   extra={"horizon": horizon, "equivalent_delay": total, "m": m})


# -- parser --------------------------------------------------------------------------------
def add_parser(subparsers: Any) -> None:
    """Add ``identify force-ring|spring|decay|motor-step|loop-delay`` to a subparsers action.

    Each subcommand sets ``func`` (``args.func(args) -> int``); bad input raises
    :class:`rthm.config.ConfigError`.
    """
    p = subparsers.add_parser(
        "identify", help="identify rig parameters from a CSV or a run directory",
        description="Identify rig parameters with their standard errors (rthm.tools.identify).",
    )
    sub = p.add_subparsers(dest="kind", required=True)

    def common(sp: argparse.ArgumentParser, *, timed: bool) -> None:
        sp.add_argument("input", help="CSV file with a header line, or a run directory "
                        "(timeseries.csv + config.toml)")
        sp.add_argument("--out", help="directory for identify_<kind>.json/.png "
                        "(default: next to the input)")
        sp.add_argument("--config", help="configuration TOML for the parameters "
                        "(default: the run directory's config.toml)")
        sp.add_argument("--write-config", metavar="FILE",
                        help="write the result into this rig configuration file")
        if timed:
            sp.add_argument("--time", default="t", metavar="COLUMN", help="time column [s]")
            sp.add_argument("--start", type=float, help="ignore samples before this time [s]")
            sp.add_argument("--end", type=float, help="ignore samples after this time [s]")

    sp = sub.add_parser("force-ring", help="F = aV + b from known loads (7.2.3)")
    common(sp, timed=False)
    sp.add_argument("--voltage", default="voltage", metavar="COLUMN", help="bridge voltage [V]")
    sp.add_argument("--force", default="force", metavar="COLUMN", help="known force [N]")
    sp.set_defaults(func=cmd_force_ring)

    sp = sub.add_parser("spring", help="clock-spring stiffness k_s (6.1.3)")
    common(sp, timed=False)
    sp.add_argument("--motor", default="theta_M", metavar="COLUMN", help="motor angle [rad]")
    sp.add_argument("--wheel", default="theta_w", metavar="COLUMN", help="wheel angle [rad]")
    sp.add_argument("--deflection", metavar="COLUMN",
                    help="θ_M − θ_w directly [rad] (instead of --motor and --wheel)")
    sp.add_argument("--force", default="force_meas", metavar="COLUMN", help="wire force [N]")
    sp.add_argument("--radius", type=float, help="wheel radius r [m] (default: rig.r)")
    sp.add_argument("--through-origin", action="store_true",
                    help="fit F = (k_s/r)·Δθ without an intercept")
    sp.set_defaults(func=cmd_spring)

    sp = sub.add_parser("decay", help="f0, ζ, k, b of the physical mass from a free decay (A.1)")
    common(sp, timed=True)
    sp.add_argument("--position", default="x_P", metavar="COLUMN", help="mass position [m]")
    sp.add_argument("--mass", type=float, help="oscillating mass [kg] (default: rig.m_P)")
    sp.set_defaults(func=cmd_decay)

    sp = sub.add_parser("motor-step", help="motor dead time and lag from one step (9.2.1); "
                        "the dead time counts from the sample that shows the new command")
    common(sp, timed=True)
    sp.add_argument("--command", default="theta_M_cmd", metavar="COLUMN",
                    help="commanded angle [rad]")
    sp.add_argument("--angle", default="theta_M", metavar="COLUMN", help="motor angle [rad]")
    sp.add_argument("--speed-max", type=float, help="slew limit of the drive [rad/s], when the "
                    "step is large enough to reach it")
    sp.set_defaults(func=cmd_motor_step)

    sp = sub.add_parser("loop-delay", help="net loop delay from a following-mode decay, DDE "
                        "(9.7); writes predictor.horizon = horizon + h")
    common(sp, timed=True)
    sp.add_argument("--position", default="x_P", metavar="COLUMN", help="mass position [m]")
    sp.add_argument("--mass", type=float,
                    help="moving mass [kg] (default: rig.m_P + rig.J_w/rig.r²)")
    sp.add_argument("--k-P", dest="k_P", type=float, help="physical stiffness [N/m]")
    sp.add_argument("--zeta-P", dest="zeta_P", type=float, help="physical damping ratio [-]")
    sp.add_argument("--k-s", dest="k_s", type=float, help="clock-spring stiffness [N·m/rad]")
    sp.add_argument("--radius", type=float, help="wheel radius r [m]")
    sp.add_argument("--horizon", type=float,
                    help="predictor horizon during the test [s] (default: predictor.horizon)")
    sp.add_argument("--fixed-equilibrium", action="store_true",
                    help="take the equilibrium F0/k_P instead of fitting it")
    sp.add_argument("--pretension", type=float,
                    help="F0 [N] with --fixed-equilibrium (default: load.offset)")
    sp.add_argument("--max-delay", type=float, default=0.1, help="upper bound of h [s]")
    sp.set_defaults(func=cmd_loop_delay)
