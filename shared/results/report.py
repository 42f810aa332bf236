"""One self-contained HTML report of a run: KPIs, figures, closed-form analysis, configuration.

``write_report`` writes PNG figures next to ``report.html`` and embeds them in it as base64 data
URIs, with inline CSS and no external links, so the HTML file alone can be mailed or archived.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

from rthm import __version__
from rthm.blocks.kpis import lowpass, psd_peaks, welch_psd
from rthm.results import anomalies
from rthm.results.analysis import SUMMARY_FIELDS, analysis_figures, analysis_summary
from rthm.results.figures import layout
from rthm.runtime.result import RunResult

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt
from matplotlib.axes import Axes
from matplotlib.figure import Figure

__all__ = ["write_report"]

#: Cut-off of the low-pass applied to the measured force before comparing it (12.1) [Hz].
FORCE_CUTOFF = anomalies.FORCE_CUTOFF
#: Plot at most about this many points per line; longer signals are decimated for drawing only.
MAX_PLOT_POINTS = 20_000
#: Highest frequency shown in the PSD [Hz] (the load cases reach 3 Hz).
PSD_MAX_FREQ = 5.0

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto;
       max-width: 1150px; color: #222; line-height: 1.4; padding: 0 1em; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { border-bottom: 2px solid #ddd; padding-bottom: 0.2em; margin-top: 1.8em; }
h3 { font-size: 1.05em; margin: 1.2em 0 0.3em 0; }
.meta { color: #666; font-size: 0.9em; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.92em; }
th, td { border: 1px solid #ddd; padding: 0.3em 0.7em; text-align: left; vertical-align: top; }
th { background: #f4f4f4; }
td.num { font-family: ui-monospace, Menlo, Consolas, monospace; }
tr:nth-child(even) td { background: #fafafa; }
figure { margin: 1.2em 0; }
figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { color: #555; font-size: 0.9em; }
details { margin: 1em 0; }
summary { cursor: pointer; font-weight: 600; }
pre { background: #f7f7f7; padding: 1em; overflow-x: auto; font-size: 0.85em; }
.note { color: #a33; }
.verdict { border: 2px solid; border-radius: 4px; padding: 0.6em 1em; margin: 1em 0; }
.verdict.valid { border-color: #2a7; background: #eefaf2; }
.verdict.invalid { border-color: #c33; background: #fdf0f0; }
.verdict ul { margin: 0.4em 0 0 0; }
.anomalies { border: 2px solid #d98b00; border-radius: 4px; padding: 0.6em 1em; margin: 1em 0;
             background: #fff8e8; }
.anomalies ul { margin: 0.4em 0 0 0; }
"""


def _number(value: float) -> str:
    if math.isnan(value) or math.isinf(value):
        return str(value)
    if value != 0.0 and (abs(value) >= 1e5 or abs(value) < 1e-3):
        return f"{value:.4e}"
    return f"{value:.5g}"


def _plain(value: Any) -> Any:
    """numpy scalars and arrays as Python values, paths as strings."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def _scalar_text(value: Any) -> str:
    value = _plain(value)
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return _number(value)
    return str(value)


def _list_text(values: Sequence[Any], limit: int = 12) -> str:
    shown = ", ".join(_scalar_text(v) for v in values[:limit])
    more = f", … ({len(values)} items)" if len(values) > limit else ""
    return f"[{shown}{more}]"


def _flatten(data: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, str]]:
    """(dotted key, text) rows: nested mappings become dotted keys, lists one row each."""
    for key, raw in data.items():
        name = f"{prefix}{key}"
        value = _plain(raw)
        if isinstance(value, Mapping):
            yield from _flatten(value, f"{name}.")
        elif isinstance(value, list | tuple):
            if any(isinstance(_plain(v), Mapping) for v in value):
                for i, item in enumerate(value):
                    item = _plain(item)
                    if isinstance(item, Mapping):
                        yield from _flatten(item, f"{name}[{i}].")
                    else:
                        yield f"{name}[{i}]", _scalar_text(item)
            else:
                yield name, _list_text([_plain(v) for v in value])
        else:
            yield name, _scalar_text(value)


KPI_INFO: dict[str, tuple[str, str, str]] = {
    # key (or the key before its first '.' or '['): group, unit, meaning
    "force_mse": ("Force tracking", "N²", "mean square of force_ref − the measured force "
                  "low-passed at 10 Hz (12.1)"),
    "force_peak_error": ("Force tracking", "N", "largest |force error|"),
    "force_nrmse": ("Force tracking", "-", "rms force error over the reference's range"),
    "rths": ("Force tracking", "s / -", "RTHS benchmark criteria: J1 the measured force's "
             "delay behind the reference (cross-correlation), J2 normalised rms error, J3 "
             "normalised peak error"),
    "x_P_nrmse": ("Against the numerical baseline", "-", "rms of x_P − baseline over the "
                  "baseline's range"),
    "x_N_nrmse": ("Against the numerical baseline", "-", "rms of x_N − baseline over the "
                  "baseline's range"),
    "psd_peak_ratios": ("Against the numerical baseline", "-", "x_P's PSD peak over the "
                        "baseline's near each coupled mode (each at its own peak)"),
    "psd_ratio_low_mode": ("Against the numerical baseline", "-", "PSD peak ratio, low mode"),
    "psd_ratio_high_mode": ("Against the numerical baseline", "-",
                            "PSD peak ratio, high (physical) mode"),
    "coupled_frequencies": ("Against the numerical baseline", "Hz",
                            "the coupled structure's mode frequencies"),
    "x_P_psd_peaks": ("Against the numerical baseline", "Hz, m²/Hz", "x_P's spectral peaks"),
    "baseline_psd_peaks": ("Against the numerical baseline", "Hz, m²/Hz",
                           "the baseline's spectral peaks"),
    "decay": ("Decay", "-", "log-decrement fit of the free decay (A.2)"),
    "wire_tension_min": ("Rig", "N", "lowest wire tension (slack below 0)"),
    "wire_tension_max": ("Rig", "N", "highest wire tension"),
    "command_rate_max": ("Rig", "rad/s", "fastest rate of the motor command"),
    "physical_state": ("Rig", "-", "where x_P comes from"),
    "latency_mean": ("Loop", "s", "mean loop latency (round trip on the rig clock)"),
    "age_mean": ("Loop", "s", "mean age of the force reference in use"),
    "latency": ("Loop", "s", "loop latency percentiles, its maximum and when"),
    "actuator_delay": ("Loop", "s", "the actuator's equivalent delay, measured online"),
    "command_delay": ("Loop", "s", "sample → motor command"),
    "samples": ("Loop", "-", "loop samples expected, logged, and gaps [s]"),
    "overruns": ("Loop", "-", "periods the rig's and the sensing's loops overran, and when [s]"),
    "host_steal": ("Host", "s", "CPU time the hypervisor took from the rig host"),
    "log_bad_payloads": ("Loop", "-", "malformed messages in the log, per stream"),
    "all_finite": ("Run", "-", "every signal finite"),
    "ended": ("Run", "-", "the fault that ended the run early, and when [s]"),
    "timing": ("Run", "s", "wall time of the run"),
}
KPI_GROUPS = ("Force tracking", "Against the numerical baseline", "Decay", "Loop", "Rig", "Host",
              "Run", "Other")


def _kpi_table(kpis: Mapping[str, Any]) -> str:
    """The KPIs in groups, each row with its unit and meaning (KPI_INFO)."""
    if not kpis:
        return "<p>No KPIs were computed for this run.</p>"
    groups: dict[str, list[str]] = {g: [] for g in KPI_GROUPS}
    for key, value in _flatten({k: v for k, v in kpis.items() if k != "validity"}):
        root = key.split(".", 1)[0].split("[", 1)[0]
        group, unit, meaning = KPI_INFO.get(key, KPI_INFO.get(root, ("Other", "", "")))
        first = key == root or not groups[group] or not groups[group][-1].startswith(
            f"<tr data-root='{root}'")
        groups[group].append(
            f"<tr data-root='{html.escape(root)}'><td>{html.escape(key)}</td>"
            f'<td class="num">{html.escape(value)}</td><td>{html.escape(unit)}</td>'
            f"<td>{html.escape(meaning) if first else ''}</td></tr>")
    parts = []
    for group, rows in groups.items():
        if rows:
            parts.append(f"<h3>{html.escape(group)}</h3><table><tr><th>KPI</th><th>value</th>"
                         "<th>unit</th><th>meaning</th></tr>" + "".join(rows) + "</table>")
    return "".join(parts)


def _summary_table(summary: Mapping[str, Any]) -> str:
    rows = []
    for key, value in summary.items():
        unit, meaning = SUMMARY_FIELDS.get(key, ("", ""))
        text = _list_text(value) if isinstance(value, list) else _scalar_text(value)
        rows.append(
            f"<tr><td>{html.escape(key)}</td><td class='num'>{html.escape(text)}</td>"
            f"<td>{html.escape(unit)}</td><td>{html.escape(meaning)}</td></tr>"
        )
    return (
        "<table><tr><th>quantity</th><th>value</th><th>unit</th><th>meaning</th></tr>"
        + "".join(rows)
        + "</table>"
    )


def _toml_value(value: Any) -> str:
    value = _plain(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return '"" # unset'
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return '"' + str(value) + '"'


def _toml_lines(config: Mapping[str, Any], table: str = "") -> list[str]:
    """TOML-like listing: scalars of a table first, then its sub-tables as [a.b] sections."""
    scalars = [(k, v) for k, v in config.items() if not isinstance(v, Mapping)]
    tables = [(k, v) for k, v in config.items() if isinstance(v, Mapping)]
    lines = [f"{k} = {_toml_value(v)}" for k, v in scalars]
    for key, sub in tables:
        name = f"{table}.{key}" if table else str(key)
        lines += ["", f"[{name}]", *_toml_lines(sub, name)]
    return lines


def _stride(n: int) -> int:
    return max(1, math.ceil(n / MAX_PLOT_POINTS))


def _plot(ax: Axes, t: np.ndarray, y: np.ndarray, **kwargs: Any) -> None:
    """Draw y(t), decimated to about MAX_PLOT_POINTS for drawing only."""
    step = _stride(t.size)
    ax.plot(t[::step], y[::step], **kwargs)


def _sample_rate(t: np.ndarray) -> float:
    steps = np.diff(t)
    steps = steps[np.isfinite(steps) & (steps > 0)]
    if steps.size == 0:
        raise ValueError("signals['t'] needs at least two increasing samples")
    return float(1.0 / np.median(steps))


def _lowpassed(x: np.ndarray, fs: float) -> np.ndarray:
    """Measured force low-passed at 10 Hz (12.1); unchanged if the Nyquist rate is lower."""
    if fs / 2.0 <= FORCE_CUTOFF or x.size < 16:  # the filter needs 16 samples
        return x
    return np.asarray(lowpass(x, fs, cutoff=FORCE_CUTOFF, order=4), dtype=float)


@contextmanager
def _figure(rows: int, *, height: float) -> Iterator[tuple[Figure, list[Axes]]]:
    """A figure of ``rows`` stacked panels sharing x, closed on exit whatever happens."""
    fig, axes = plt.subplots(rows, 1, figsize=(11, height * rows), sharex=True, squeeze=False)
    try:
        yield fig, list(axes[:, 0])
    finally:
        plt.close(fig)


def _save(fig: Figure, path: Path, *, suptitle: bool = False) -> Path:
    layout(fig, rows=len(fig.axes), suptitle=suptitle)  # one column of panels sharing x
    fig.savefig(path, dpi=110)
    return path


def _finish(ax: Axes, *, title: str, ylabel: str) -> None:
    ax.set_title(title)
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")


def _unit(result: RunResult, name: str, fallback: str) -> str:
    return result.units.get(name, fallback)


def _timeseries_figure(result: RunResult, force_lp: np.ndarray | None, path: Path) -> Path | None:
    """Forces (reference, low-passed measurement, true), then x_P and x_N against the baseline.

    x_P and x_N get a panel each: the numerical mass hangs under gravity (5.1), metres away from
    the physical one.
    """
    sig, base = result.signals, result.baseline
    t = sig["t"]
    has_force = force_lp is not None or "force_ref" in sig or "force_true" in sig
    positions = [n for n in ("x_P", "x_N") if n in sig or (n in base and "t" in base)]
    if not (has_force or positions):
        return None
    with _figure(int(has_force) + len(positions), height=3.4) as (fig, axes):
        panels = iter(axes)
        if has_force:
            ax = next(panels)
            if "force_ref" in sig:
                _plot(ax, t, sig["force_ref"], label="force_ref", color="k", lw=1.0, zorder=3)
            if force_lp is not None:
                label = f"force_meas, low-pass {FORCE_CUTOFF:g} Hz"
                _plot(ax, t, force_lp, label=label, color="C0")
            if "force_true" in sig:
                _plot(ax, t, sig["force_true"], label="force_true", color="C2", lw=0.8, alpha=0.8)
            _finish(ax, title="Force", ylabel=f"force [{_unit(result, 'force_ref', 'N')}]")
        for name, ax in zip(positions, panels, strict=False):
            color = "C0" if name == "x_P" else "C1"
            # the numerical mass hangs metres below: drawn about its rest, the offset named
            offset = 0.0
            if name == "x_N":
                for first in (base.get(name), sig.get(name)):
                    finite = np.asarray(first if first is not None else [], dtype=float)
                    finite = finite[np.isfinite(finite)]
                    if finite.size:
                        offset = float(finite[0])
                        break
            if name in sig:
                _plot(ax, t, np.asarray(sig[name], float) - offset,
                      label=f"{name} ({result.mode})", color=color)
            if name in base and "t" in base:
                _plot(
                    ax,
                    base["t"],
                    np.asarray(base[name], float) - offset,
                    label=f"{name} baseline",
                    color="k",
                    ls="--",
                    lw=1.0,
                    alpha=0.8,
                )
            unit = _unit(result, name, "m")
            title = f"{name}: physical mass position" if name == "x_P" else \
                f"x_N: numerical mass position about its rest ({offset:.3f} {unit})"
            _finish(ax, title=title, ylabel=f"{name} − rest [{unit}]" if offset else
                    f"{name} [{unit}]")
        axes[-1].set_xlabel("time [s]")
        fig.suptitle(f"{result.case} ({result.mode}): time series; dashed: numerical baseline")
        return _save(fig, path, suptitle=True)


def _loop_figure(result: RunResult, path: Path) -> Path | None:
    """The loop against time: latency (measured in a distributed run, modelled in MIL), the
    reference age in use and the two
    horizons [ms], latency spikes marked (rthm.results.anomalies)."""
    sig = result.signals
    if "latency" not in sig or not np.isfinite(sig["latency"]).any():
        return None
    t = np.asarray(sig["t"], dtype=float)
    with _figure(1, height=3.6) as (fig, axes):
        ax = axes[0]
        for name, label, color in (("latency", "loop latency", "C3"),
                                   ("age", "reference age in use", "C1"),
                                   ("horizon", "horizon (local path)", "C0"),
                                   ("horizon_sub", "horizon (substructure path)", "C2")):
            if name in sig:
                _plot(ax, t, 1e3 * np.asarray(sig[name], dtype=float), label=label,
                      color=color, lw=0.9)
        limit, spikes = anomalies.latency_spikes(t, np.asarray(sig["latency"], dtype=float))
        if spikes:
            ax.plot([s for s, _ in spikes], [1e3 * v for _, v in spikes], "v", color="C3",
                    ms=6, label=f"latency spikes (> {1e3 * limit:.0f} ms)")
        _finish(ax, title="Loop latency, reference age and horizons", ylabel="[ms]")
        ax.set_xlabel("time [s]")
        return _save(fig, path)


def _force_error_figure(result: RunResult, force_lp: np.ndarray, path: Path) -> Path:
    """force_ref − low-passed force_meas against time, rms in the legend (12.1)."""
    t = result.signals["t"]
    error = result.signals["force_ref"] - force_lp
    rms = float(np.sqrt(np.mean(error**2)))
    with _figure(1, height=3.6) as (fig, (ax,)):
        _plot(
            ax,
            t,
            error,
            color="C3",
            lw=0.8,
            label=f"force_ref − force_meas (low-passed), rms {rms:.4g} N",
        )
        ax.axhline(0.0, color="0.5", lw=0.8)
        ax.set_xlabel("time [s]")
        _finish(
            ax,
            title=f"{result.case} ({result.mode}): force error, measured force "
            f"low-passed at {FORCE_CUTOFF:g} Hz (12.1)",
            ylabel=f"force error [{_unit(result, 'force_ref', 'N')}]",
        )
        return _save(fig, path)


def _psd(x: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    f, pxx = welch_psd(x, fs)  # mean removed, 0.01 Hz resolution where the run allows
    return np.asarray(f, dtype=float), np.asarray(pxx, dtype=float)


def _peaks(f: np.ndarray, pxx: np.ndarray, count: int = 3) -> list[int]:
    """Indices of the up to ``count`` highest spectral peaks in (0, PSD_MAX_FREQ]."""
    band = (f > 0.0) & (f <= PSD_MAX_FREQ)
    if not np.any(pxx[band] > 0.0):
        return []
    floor = 1e-3 * float(np.max(pxx[band]))  # ignore ripples far below the main peaks
    peaks = psd_peaks(f, pxx, n=count, fmin=float(f[band][0]), fmax=PSD_MAX_FREQ)
    return sorted(int(np.searchsorted(f, pk["freq"])) for pk in peaks if pk["power"] >= floor)


_Series = tuple[str, np.ndarray, float]


def _psd_series(result: RunResult, fs: float) -> tuple[str, str, list[_Series], _Series | None]:
    """What the PSD shows: x_P against the baseline, or the force in fixed-mass modes."""
    sig, base = result.signals, result.baseline
    rig = result.config.get("rig")
    fixed = "fixed" in result.mode.lower() or (isinstance(rig, Mapping) and rig.get("mass_fixed"))
    if not fixed and "x_P" in sig:
        reference = None
        if "x_P" in base and "t" in base:
            reference = ("x_P baseline", base["x_P"], _sample_rate(base["t"]))
        return "x_P", _unit(result, "x_P", "m"), [("x_P", sig["x_P"], fs)], reference
    series = [(n, sig[n], fs) for n in ("force_meas", "force_true") if n in sig]
    if "force" in base and "t" in base:
        reference = ("force baseline", base["force"], _sample_rate(base["t"]))
    elif "force_ref" in sig:
        reference = ("force_ref", sig["force_ref"], fs)
    return "force", _unit(result, "force_meas", "N"), series, reference


def _psd_figure(result: RunResult, fs: float, path: Path) -> Path | None:
    """Welch PSD of the run against its reference, reference peaks marked."""
    quantity, unit, series, reference = _psd_series(result, fs)
    if not series:
        return None
    with _figure(1, height=4.5) as (fig, (ax,)):
        spectra = []
        for i, (label, x, rate) in enumerate(series):
            f, pxx = _psd(x, rate)
            spectra.append((f, pxx))
            ax.semilogy(f, pxx, color=f"C{i}", label=f"{label} ({result.mode})")
        f_pk, p_pk = spectra[0]
        what = "peak"
        if reference is not None:
            label, x, rate = reference
            f_pk, p_pk = _psd(x, rate)
            what = f"{label} peak"
            ax.semilogy(f_pk, p_pk, color="k", ls="--", lw=1.0, label=label)
        for j, i in enumerate(_peaks(f_pk, p_pk)):
            ax.plot(f_pk[i], p_pk[i], "v", color="C3", label=what if j == 0 else None)
            ax.annotate(
                f"{f_pk[i]:.3g} Hz",
                (f_pk[i], p_pk[i]),
                textcoords="offset points",
                xytext=(4, 6),
                fontsize=8,
                color="C3",
            )
        f_max = min(PSD_MAX_FREQ, fs / 2.0)
        ax.set_xlim(0.0, f_max)
        shown = np.concatenate([p[(f > 0) & (f <= f_max)] for f, p in [*spectra, (f_pk, p_pk)]])
        shown = shown[shown > 0.0]
        if shown.size:  # 12 decades below the highest peak is enough to read
            top = float(shown.max())
            ax.set_ylim(max(float(shown.min()), top * 1e-12) / 2.0, top * 20.0)
        ax.set_xlabel("frequency [Hz]")
        _finish(
            ax,
            title=f"{result.case} ({result.mode}): Welch PSD of {quantity}",
            ylabel=f"PSD of {quantity} [{unit}²/Hz]",
        )
        return _save(fig, path)


def _figure_html(path: Path, caption: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return (
        f'<figure><img src="data:image/png;base64,{data}" alt="{html.escape(path.name)}">'
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
    )


def _signals_table(result: RunResult) -> str:
    rows = "".join(
        f"<tr><td>{html.escape(name)}</td><td>{html.escape(result.units.get(name, '?'))}</td>"
        f"<td>{'signals' if name in result.signals else ''}"
        f"{' + ' if name in result.signals and name in result.baseline else ''}"
        f"{'baseline' if name in result.baseline else ''}</td></tr>"
        for name in dict.fromkeys([*result.signals, *result.baseline])
    )
    return f"<table><tr><th>signal</th><th>unit</th><th>in</th></tr>{rows}</table>"


def _ended_html(kpis: Mapping[str, Any]) -> list[str]:
    """A run a fault ended: what happened, and until when its data is complete."""
    ended = kpis.get("ended")
    if not isinstance(ended, Mapping):
        return []
    return [f'<p class="note"><strong>Incomplete run:</strong> {html.escape(str(ended["cause"]))}'
            f" (stopped at rig time {_number(float(ended['t']))} s; the data below ends there)."
            "</p>"]


def _anomalies_html(found: Sequence[Mapping[str, Any]], checked: Sequence[str]) -> list[str]:
    """The anomalies with their times, right under the verdict (rthm.results.anomalies)."""
    if not found:
        return [f'<p class="meta">No anomalies: no {", ".join(checked)}.</p>']
    items = "".join(f"<li>{html.escape(a['text'])}</li>" for a in found)
    return [f'<div class="anomalies"><strong>Anomalies</strong><ul>{items}</ul></div>']


def _what_ran(result: RunResult, fs: float, duration: float) -> str:
    """One line: the case, its mode, how long, where, and the horizon in use."""
    cfg = result.config
    pred = cfg.get("predictor", {}) if isinstance(cfg, Mapping) else {}
    where = ("distributed over Zenoh, the loop latency measured on the rig clock"
             if "samples" in result.kpis else "model in the loop (one process, virtual time)")
    horizon = pred.get("horizon")
    source = pred.get("horizon_source", "typed")
    hz = f"; predictor horizon {1e3 * float(horizon):.1f} ms ({source})" \
        if isinstance(horizon, int | float) else ""
    return (f'<p class="meta">Case <strong>{html.escape(result.case)}</strong>, '
            f"{html.escape(result.mode)} mode: {_number(duration)} s at {_number(fs)} Hz, "
            f"{html.escape(where)}{html.escape(hz)}.</p>")


def _validity_html(kpis: Mapping[str, Any]) -> list[str]:
    """The verdict of a hybrid run and its per-mode table (rthm.runtime.evaluate.validity)."""
    v = kpis.get("validity")
    if not isinstance(v, Mapping):
        return []
    word = str(v["verdict"]).capitalize()
    reasons = "".join(f"<li>{html.escape(r)}</li>" for r in v["reasons"])
    lead = (" — each coupled mode of x_P judged against the fully numerical baseline:"
            if reasons else " — each coupled mode of x_P keeps its frequency, damping and "
            "amplitude within the tolerances of [validity] of the fully numerical baseline.")
    kind = "valid" if v["valid"] else "invalid"
    head = (f'<div class="verdict {kind}"><strong>{word}</strong>{html.escape(lead)}'
            + (f"<ul>{reasons}</ul>" if reasons else "") + "</div>")
    def num(x: float, fmt: str) -> str:
        return format(x, fmt) if math.isfinite(x) else "—"

    rows = []
    for m in v["modes"]:
        free = m["method"] == "free response"
        ratios = ", ".join(f"{c:g} s: {num(r, '.2f')}" for c, r in
                           zip(m["checkpoints"], m["amplitude_ratio"], strict=True))
        damping = (f"{num(m['damping'], '.4f')} / {num(m['damping_baseline'], '.4f')}" if free
                   else "not assessed (forced)")
        verdict = "valid" if m["valid"] else "not judged" if not m["judged"] else \
            "<strong>not valid</strong>"
        rows.append(
            f"<tr><td>{m['mode'] + 1}</td><td class=\"num\">{m['freq_model']:.3f}</td>"
            f"<td>{html.escape(m['method'])}</td>"
            f"<td class=\"num\">{num(m['freq'], '.4f')} / {num(m['freq_baseline'], '.4f')} "
            f"({num(100 * m['freq_error'], '+.2f')} %)</td><td class=\"num\">{damping}</td>"
            f"<td class=\"num\">{ratios}</td>"
            f"<td>{'yes' if m['limit_cycle'] else 'no'}</td><td>{verdict}</td></tr>")
    sat = v.get("saturation") or {}
    fraction = sat.get("speed_fraction")
    sat_line = (f'<p class="meta">Motor at its speed limit ({_number(sat["speed_max"])} rad/s): '
                f"{100 * fraction:.1f} % of the run.</p>"
                if isinstance(fraction, float) and math.isfinite(fraction) else "")
    table = ("<table><tr><th>mode</th><th>model [Hz]</th><th>method</th>"
             "<th>frequency [Hz]: run / baseline</th><th>damping ratio: run / baseline</th>"
             "<th>amplitude ratio run/baseline</th><th>limit cycle</th><th>verdict</th></tr>"
             + "".join(rows) + "</table>")
    return [head, "<h2>Validity per mode</h2>", table, sat_line]


def write_report(result: RunResult, out_dir: Path) -> Path:
    """Write the figures of a run and a self-contained ``report.html`` into ``out_dir``.

    Figures (only for signals the mode produced): ``timeseries.png`` (force_ref, force_meas
    low-passed at 10 Hz, force_true; x_P and x_N against the baseline), ``force_error.png``
    (force_ref − low-passed force_meas, its rms), ``psd.png`` (Welch PSD of x_P against the
    baseline, or of the force in fixed-mass modes, baseline peaks marked) and the analysis figures
    ``bode.png``, ``predictor.png``, ``damping.png`` (``rthm.results.analysis``).

    Parameters
    ----------
    result : RunResult
        The run; ``signals`` must hold ``t`` [s] with at least two samples.
    out_dir : pathlib.Path
        Directory to write into; created if missing.

    Returns
    -------
    pathlib.Path
        Path of ``report.html``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sig = result.signals
    t = np.asarray(sig["t"], dtype=float)
    fs = _sample_rate(t)
    force_lp = _lowpassed(np.asarray(sig["force_meas"], float), fs) if "force_meas" in sig else None

    figures: list[tuple[Path, str]] = []
    timeseries = _timeseries_figure(result, force_lp, out / "timeseries.png")
    if timeseries is not None:
        figures.append((timeseries, "Forces and positions; dashed: fully numerical baseline."))
    if force_lp is not None and "force_ref" in sig:
        figures.append(
            (
                _force_error_figure(result, force_lp, out / "force_error.png"),
                "Force error after the 4th-order 10 Hz low-pass of the measured force (12.1).",
            )
        )
    psd = _psd_figure(result, fs, out / "psd.png")
    if psd is not None:
        figures.append((psd, "Welch PSD; markers: spectral peaks of the reference."))
    loop = _loop_figure(result, out / "loop.png")
    if loop is not None:
        figures.append((loop, "The loop: round-trip latency, the age of the force "
                              "reference in use and the predictor's horizons; triangles: "
                              "latency spikes."))

    analysis_html: str
    try:
        summary = analysis_summary(result.config)
        delay = result.kpis.get("actuator_delay") or {}
        measured = float(delay["delay"]) if delay.get("windows") else None
        paths = analysis_figures(result.config, out, measured=measured)
    except ValueError as exc:
        analysis_html = f'<p class="note">Analysis unavailable: {html.escape(str(exc))}</p>'
    else:
        captions = {
            "bode": "Closed-loop force tracking F/F_ref and disturbance F/θ_w of the actuation "
            "model (Fig. 8.3); sampling modelled as a T/2 delay.",
            "predictor": "Gain and phase error of the polynomial predictor (9.6).",
            "damping": "Added damping (12.3) at the equivalent delay minus the horizon; "
            "below −ζ_P the physical mass is unstable.",
        }
        analysis_html = _summary_table(summary) + "".join(
            _figure_html(path, captions.get(key, key)) for key, path in paths.items()
        )

    n = t.size
    duration = float(t[-1] - t[0])
    validity = _validity_html(result.kpis)
    title = f"{result.case} — {result.mode}"
    body = [
        f"<h1>{html.escape(title)}</h1>",
        f'<p class="meta">rthm {html.escape(__version__)} · {n} samples · '
        f"{_number(duration)} s at {_number(fs)} Hz · "
        f"{'with' if result.baseline else 'no'} baseline</p>",
        _what_ran(result, fs, duration),
        *_ended_html(result.kpis),
        *validity[:1],
        *_anomalies_html(anomalies.of_result(result), anomalies.checked(result)),
        *validity[1:],
        "<h2>Key performance indicators</h2>",
        _kpi_table(result.kpis),
        "<h2>Results</h2>",
        *(_figure_html(path, caption) for path, caption in figures),
        "<h2>Closed-form analysis</h2>",
        analysis_html,
        "<h2>Signals</h2>",
        _signals_table(result),
        "<h2>Configuration</h2>",
        "<details><summary>Resolved configuration</summary><pre>",
        html.escape("\n".join(_toml_lines(result.config)), quote=False),
        "</pre></details>",
    ]
    page = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head>"
        "<body>\n" + "\n".join(body) + "\n</body></html>\n"
    )
    report = out / "report.html"
    report.write_text(page, encoding="utf-8")
    return report
