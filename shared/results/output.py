"""Writing a run directory: resolved config, time series, KPIs, figures and report.

Layout of ``OUT/``::

    config.toml       fully resolved configuration (``rthm run OUT/config.toml`` reruns it)
    timeseries.csv    every loop signal, one column each, header line of names
    baseline.csv      the fully numerical reference
    signals.json      unit and meaning of every column
    timeseries.mat    the same series for MATLAB (``load('timeseries.mat')``)
    kpis.json         KPIs
    *.png             figures; report.html (self-contained)
"""

from __future__ import annotations

import fnmatch
import json
import math
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
from scipy import io as sio

from rthm.config import ConfigError, to_toml
from rthm.runtime.result import RunResult

MEANING = {
    "t": "sample time on the rig clock",
    "force_ref": "reference force (load case or numerical substructure), not predicted",
    "force_ff": "reference used by the feedforward (predicted when prediction is on)",
    "force_meas": "force ring through its calibration F = aV + b",
    "force_hat": "force observer estimate (10.3)",
    "force_true": "true wire tension (virtual rig)",
    "theta_w": "wheel angle estimate",
    "theta_w_pred": "wheel angle predicted by the horizon",
    "theta_M_cmd": "motor angle command",
    "theta_M": "motor angle read back",
    "x_P": "physical mass position (virtual rig truth)",
    "x_P_hat": "physical mass position estimate",
    "x_us": "ultrasound position",
    "x_N": "numerical mass position (the model's output for this time)",
    "x_N2": "second numerical body's position (two_body)",
    "F_ext": "external force on the numerical mass (the model's input for this time)",
    "horizon": "predictor horizon in use",
    "latency": "round trip of the force reference: its arrival minus the sample time it echoes",
    "age": "effective delay of the reference in use: state time minus the echoed time",
    "horizon_sub": "horizon of the substructure's input (horizon + smoothed age)",
    "F_N": "force of the numerical substructure on the physical mass",
    "force": "force an ideal actuator applies",
}


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {value!r}")


def strict_json(value: Any) -> Any:
    """``value`` with every non-finite float as None, for strict JSON (kpis.json, the
    console's answers)."""
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    if isinstance(value, float | np.floating) and not math.isfinite(float(value)):
        return None
    return value


def write_csv(path: Path, columns: dict[str, np.ndarray]) -> None:
    names = list(columns)
    data = np.column_stack([np.asarray(columns[k], dtype=float) for k in names])
    np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.17g")


def check_out_dir(out: Path) -> None:
    """Fail before a run if ``out`` cannot become its output directory.

    ``out`` must be a directory or not exist yet; its nearest existing ancestor must be a
    writable directory (nothing is created here).

    Raises
    ------
    ConfigError
        With one line naming the path, when ``out`` is a file or lies under one, or the
        directory it would be created in is not writable.
    """
    if out.exists():
        if not out.is_dir():
            raise ConfigError(f"--out {out} is a file, not a directory")
        if not os.access(out, os.W_OK | os.X_OK):
            raise ConfigError(f"--out {out} is not writable")
        return
    parent = out.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise ConfigError(f"--out {out} lies under {parent}, which is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {out} cannot be created: {parent} is not writable")


#: The file rthm writes into every folder it claims for a run (rthm run, sweep, launch)
MARK = ".rthm-run"
#: What rthm writes into a run's folder: what ``--replace`` may remove, and nothing else
OWN = ("config.toml", "timeseries.csv", "baseline.csv", "signals.json", "timeseries.mat",
       "anomalies.json",
       "kpis.json", "report.html", "*.png", "sweep.csv", "sweep.md", "pivot.md", "log", "logs",
       "services", ".launch.lock", MARK)
_LEGACY = "# resolved configuration of case"  # config.toml's first line, before MARK


def vacant(path: Path) -> bool:
    """A folder with nothing in it but empty folders (a mount point made ready for the log,
    say)."""
    return path.is_dir() and not path.is_symlink() and all(vacant(c) for c in path.iterdir())


def is_run(out: Path) -> bool:
    """``out`` is a folder rthm wrote a run into: its mark, or (a run of an older rthm) its
    ``config.toml`` with rthm's first line."""
    if (out / MARK).is_file():
        return True
    try:
        with (out / "config.toml").open(encoding="utf-8") as fh:
            return fh.readline().startswith(_LEGACY)
    except (OSError, UnicodeDecodeError):
        return False


def _own(name: str) -> bool:
    return any(fnmatch.fnmatchcase(name, pattern) for pattern in OWN)


def foreign(out: Path) -> list[str]:
    """The names in ``out`` that rthm does not write (empty folders aside)."""
    return sorted(c.name for c in out.iterdir() if not _own(c.name) and not vacant(c))


def _unsafe(out: Path) -> str | None:
    """Why ``out`` may never be emptied, whatever it holds."""
    here = out.resolve()
    cwd = Path.cwd().resolve()
    if here == cwd or here in cwd.parents:
        return "it is the current folder or one above it"
    if here == Path.home().resolve() or here == Path(here.anchor):
        return "it is a home or root folder"
    if (out / ".git").exists():
        return "it holds a git repository"
    return None


class Claim:
    """A run's folder, taken before the run starts (:func:`claim_out_dir`): on success
    :meth:`commit` removes the run it replaced; on any failure :meth:`abandon` puts that run
    back and removes a folder it created."""

    def __init__(self, path: Path, *, created: bool, aside: Path | None,
                 parents: tuple[Path, ...] = ()) -> None:
        self.path, self.created, self.aside = path, created, aside
        self.parents = parents  # folders above it that the claim created, nearest first

    def __enter__(self) -> Path:
        return self.path

    def __exit__(self, kind: type[BaseException] | None, *_: object) -> None:
        """Commit when the run was written; abandon on any exception (an interrupt too)."""
        if kind is None:
            self.commit()
        else:
            self.abandon()

    def commit(self) -> None:
        if self.aside is not None and self.aside.exists():
            shutil.rmtree(self.aside)
        self.aside = None

    def abandon(self, keep: tuple[str, ...] = ()) -> None:
        """Undo the claim: the new run's files go (but ``keep``), the replaced run comes back."""
        out = self.path
        if out.is_dir():
            for child in out.iterdir():
                if child == self.aside or child.name in keep or not _own(child.name):
                    continue
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child, ignore_errors=True)
                else:
                    child.unlink(missing_ok=True)
        if self.aside is not None and self.aside.is_dir():
            for child in self.aside.iterdir():
                child.rename(out / child.name)
            self.aside.rmdir()
            self.aside = None
        if self.created and out.is_dir() and all(c.name in keep for c in out.iterdir()):
            shutil.rmtree(out, ignore_errors=True)
            for parent in self.parents:
                try:
                    parent.rmdir()  # only while empty
                except OSError:
                    break


def _missing_parents(path: Path) -> tuple[Path, ...]:
    """The folders above ``path`` that do not exist yet, nearest first."""
    missing = []
    for parent in path.parents:
        if parent.exists():
            break
        missing.append(parent)
    return tuple(missing)


def _mark(out: Path) -> None:
    (out / MARK).write_text("a folder rthm writes its runs into: --replace may clear what rthm "
                            "wrote here, and only that\n")


def claim_out_dir(out: Path | None, default: Path, *, replace: bool = False,
                  keep: tuple[str, ...] = ()) -> Claim:
    """The folder a run is to write into, taken (created and marked) before the run starts.

    - No ``--out`` (``out`` None): ``default``, or the first of ``default-2``, ``-3``, … that
      is free; taken with ``mkdir``, so two runs that start together never share one.
    - ``--out`` missing or empty (empty folders aside): it.
    - ``--out`` that holds another rthm run: refused, unless ``replace``; then that run's
      files are moved aside, and removed only once the new run is written
      (:meth:`Claim.commit`), put back if it fails (:meth:`Claim.abandon`). Refused with
      ``replace`` too when the folder holds files rthm did not write, or is the current
      folder, one above it, a home or root folder, or a git repository.
    - ``--out`` that holds other files, not a run: refused.

    ``keep``: names in the folder that belong to this run already (a launch's lock).

    Raises
    ------
    ConfigError
        One line naming the folder and what to do; nothing is touched.
    """
    if out is None:
        candidate, n = default, 1
        parents = _missing_parents(default)
        while True:
            check_out_dir(candidate)
            candidate.parent.mkdir(parents=True, exist_ok=True)
            try:
                candidate.mkdir()
                claim = Claim(candidate, created=True, aside=None, parents=parents)
                break
            except FileExistsError:
                if vacant(candidate):
                    claim = Claim(candidate, created=False, aside=None)
                    break
            n += 1
            candidate = default.with_name(f"{default.name}-{n}")
        _mark(candidate)
        return claim
    check_out_dir(out)
    if not os.path.lexists(out):
        parents = _missing_parents(out)
        out.mkdir(parents=True)
        _mark(out)
        return Claim(out, created=True, aside=None, parents=parents)
    others = [c for c in out.iterdir() if c.name not in keep and not vacant(c)]
    if not others:
        _mark(out)
        return Claim(out, created=False, aside=None)
    if not is_run(out):
        raise ConfigError(f"--out {out} holds files that are not an rthm run: nothing in it was "
                          "touched; give an empty or new folder")
    if not replace:
        raise ConfigError(f"--out {out} holds another run: give --replace to clear it first, "
                          "or another --out")
    why = _unsafe(out)
    alien = foreign(out)
    if why is None and alien:
        why = (f"it holds files rthm did not write ({', '.join(alien[:5])}"
               f"{', …' if len(alien) > 5 else ''}): move them out first")
    if why is not None:
        raise ConfigError(f"--out {out}: not replaced, {why}; nothing in it was touched")
    aside = out / f".rthm-replaced-{os.getpid()}"
    aside.mkdir()
    for child in others:
        child.rename(aside / child.name)
    _mark(out)
    return Claim(out, created=False, aside=aside)


def write_run(result: RunResult, out: Path, *, report: bool = True) -> Path | None:
    """Write every output of a run into ``out``; returns the report path (or None)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(
        f"# resolved configuration of case {result.case!r}; rerun: rthm run {out / 'config.toml'}\n"
        + to_toml(result.config)
    )
    write_csv(out / "timeseries.csv", result.signals)
    if result.baseline:
        write_csv(out / "baseline.csv", result.baseline)
    units = {
        "timeseries": {k: {"unit": result.units.get(k, "-"), "meaning": MEANING.get(k, "")}
                       for k in result.signals},
        "baseline": {k: {"unit": result.units.get(k, "-"), "meaning": MEANING.get(k, "")}
                     for k in result.baseline},
    }
    (out / "signals.json").write_text(json.dumps(units, indent=2) + "\n")
    mat = {k: np.asarray(v, dtype=float) for k, v in result.signals.items()}
    mat.update({f"baseline_{k}": np.asarray(v, dtype=float) for k, v in result.baseline.items()})
    sio.savemat(out / "timeseries.mat", mat, do_compression=True)
    (out / "kpis.json").write_text(
        json.dumps(strict_json(result.kpis), indent=2, default=_json_default,
                   allow_nan=False) + "\n"
    )
    from rthm.results import anomalies

    (out / "anomalies.json").write_text(json.dumps(
        strict_json(anomalies.of_result(result)), indent=2, default=_json_default,
        allow_nan=False) + "\n")
    if not report:
        return None
    from rthm.results.report import write_report

    return write_report(result, out)


def summary_lines(kpis: dict[str, Any],
                  anomalies: list[dict[str, Any]] | None = None) -> list[str]:
    """The KPI lines a run prints at its end (``rthm run``, ``rthm launch``): the verdict and
    the ``anomalies`` (:mod:`rthm.results.anomalies`) first."""
    lines = []

    def add(label: str, value: Any, fmt: str = "{:.4g}", unit: str = "") -> None:
        if isinstance(value, int | float) and not isinstance(value, bool):
            lines.append(f"  {label:<34} {fmt.format(value)} {unit}".rstrip())

    verdict = kpis.get("validity")
    if isinstance(verdict, dict):
        lines.append(f"  {'verdict':<34} {verdict['verdict'].upper()}")
        lines += [f"    {reason}" for reason in verdict["reasons"]]
        for m in (m for m in verdict["modes"] if m["judged"]):
            # at each checkpoint; "-" where the envelope could not be formed there
            ratios = ", ".join(
                f"{r:.2f} at {c:g} s" if isinstance(r, int | float) and math.isfinite(r)
                else f"- at {c:g} s" for r, c in zip(m["amplitude_ratio"], m["checkpoints"],
                                                    strict=True))
            label = f"mode {m['mode'] + 1} ({m['method']})"
            if not math.isfinite(m["freq"]):
                lines.append(f"  {label:<34} died out (baseline {m['freq_baseline']:.3f} Hz), "
                             f"amplitude ratio {ratios}")
                continue
            damping = f", damping {m['damping']:.4f} (baseline {m['damping_baseline']:.4f})" \
                if m["method"] == "free response" else ""
            lines.append(f"  {label:<34} {m['freq']:.3f} Hz (baseline "
                         f"{m['freq_baseline']:.3f} Hz){damping}, amplitude ratio {ratios}"
                         f"{', LIMIT CYCLE' if m['limit_cycle'] else ''}")
    for found in anomalies or []:
        lines.append(f"  {'anomaly':<34} {found['text']}")
    add("force MSE (12.1)", kpis.get("force_mse"), unit="N^2")
    add("force NRMSE", kpis.get("force_nrmse"))
    rths = kpis.get("rths") or {}
    add("force delay J1 (cross-correlation)", rths.get("J1"), unit="s")
    add("x_P NRMSE vs baseline", kpis.get("x_P_nrmse"))
    add("x_N NRMSE vs baseline", kpis.get("x_N_nrmse"))
    for ratio in kpis.get("psd_peak_ratios") or []:
        # each spectrum at its own peak near the mode: both frequencies named
        add(f"x_P PSD peak ratio near {ratio['freq']:.3f} Hz", ratio.get("ratio"),
            unit=f"(peaks at {ratio['freq_test']:.3f} Hz and baseline "
                 f"{ratio['freq_baseline']:.3f} Hz)")
    decay = kpis.get("decay") or {}
    if decay:
        if decay.get("overdamped"):
            lines.append(f"  {'decay':<34} over-damped ({decay.get('n_peaks')} peaks)")
        add("decay damping ratio (A.2)", decay.get("zeta"))
        add("decay natural frequency", decay.get("f0"), unit="Hz")
    delay = kpis.get("actuator_delay") or {}
    if delay.get("windows"):
        add(f"actuator delay (measured, horizon {delay.get('source')})",
            1e3 * delay["delay"], fmt="{:.1f}", unit="ms")
    add("wire tension min", kpis.get("wire_tension_min"), unit="N")
    add("wire tension max", kpis.get("wire_tension_max"), unit="N")
    timing = kpis.get("timing") or {}
    add("real-time factor", timing.get("real_time_factor"), fmt="{:.0f}", unit="x")
    return lines
