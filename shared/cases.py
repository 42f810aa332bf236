"""Built-in test cases of the thesis, and resolution of a case name or TOML file to a Config."""

from __future__ import annotations

import difflib
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rthm.blocks import loads
from rthm.blocks.scaling import FroudeScale
from rthm.config import Config, ConfigError, from_dict, load_toml, merge, parse_override


@dataclass(frozen=True)
class Case:
    name: str
    summary: str
    overrides: Mapping[str, Any]


def _case(name: str, summary: str, **overrides: Any) -> Case:
    """A built-in case. One that names its horizon types it in: the built-in cases reproduce
    the thesis' figures, made with its hand-tuned h (12.3.1). (On the virtual rig the measured
    actuator delay is the thesis' 46 ms; 0.75 ms more puts the physical mode at the edge of
    stability: docs/hardware.md, "The actuator's delay".)
    A case of your own measures it (``predictor.horizon_source``, default ``measured``)."""
    if "predictor__horizon" in overrides:
        overrides.setdefault("predictor__horizon_source", "typed")
    return Case(name, summary, {k.replace("__", "."): v for k, v in overrides.items()})


CASES: dict[str, Case] = {
    c.name: c
    for c in (
        _case(
            "free_decay", "free decay of the physical mass, wire detached (A.1, Fig. 12.6a)",
            run__mode="free_decay", run__duration=120.0, rig__x0=0.05,
        ),
        _case(
            "decay_following",
            "decay in following mode: hold 2 N pretension, release the mass 5 cm off "
            "(12.1.2, Fig. 12.6b)",
            run__mode="decay", run__duration=40.0, rig__x0=0.05, load__kind="constant",
            load__offset=2.0, predictor__horizon=0.0,
        ),
        _case(
            "fixed_sine",
            "force tracking on a fixed mass: 3 N + 1.5 N sine (Table 12.1)",
            run__mode="force_tracking", run__duration=60.0, rig__mass_fixed=True,
            load__kind="sine", load__offset=3.0, load__amplitude=1.5, load__frequency=0.5,
            predictor__horizon=0.05,
        ),
        _case(
            "fixed_chirp",
            "force tracking on a fixed mass: chirp 0.1 -> 3 Hz over 300 s, h = 0.035 s "
            "(Fig. 12.3)",
            run__mode="force_tracking", run__duration=300.0, rig__mass_fixed=True,
            load__kind="chirp", load__offset=3.0, load__amplitude=1.5, load__f_start=0.1,
            load__f_end=3.0, predictor__horizon=0.035,
        ),
        _case(
            "moving_sine",
            "force tracking on the moving mass: 3 N + 1.5 N sine at 0.2 Hz (Table 12.2)",
            run__mode="force_tracking", run__duration=100.0, load__kind="sine",
            load__offset=3.0, load__amplitude=1.5, load__frequency=0.2,
            predictor__horizon=0.046,
        ),
        _case(
            "moving_chirp",
            "force tracking on the moving mass: chirp 0.01 -> 3 Hz over 300 s, h = 0.046 s "
            "(Fig. 12.9)",
            run__mode="force_tracking", run__duration=300.0, load__kind="chirp",
            load__offset=3.0, load__amplitude=1.5, load__f_start=0.01, load__f_end=3.0,
            predictor__horizon=0.046,
        ),
        _case(
            "hybrid_case1",
            "Ch. 13 hybrid test, Case I: 3 N step on the numerical mass, f0_N = 0.1 Hz "
            "(Table 13.1)",
            run__mode="hybrid", run__duration=200.0, load__kind="step", load__amplitude=3.0,
            substructure__f0_N=0.1, predictor__horizon=0.046,
        ),
        _case(
            "hybrid_case2",
            "Ch. 13 hybrid test, Case II: 3 N step on the numerical mass, f0_N = 0.2 Hz "
            "(Table 13.2)",
            run__mode="hybrid", run__duration=200.0, load__kind="step", load__amplitude=3.0,
            substructure__f0_N=0.2, predictor__horizon=0.046,
        ),
        _case(
            "hybrid_two_body",
            "hybrid test of a two-body numerical substructure: a 2 N step on the first body "
            "(0.5 kg, 0.1 Hz), a second body of 0.1 kg hung from it (0.3 Hz); three coupled "
            "modes",
            run__mode="hybrid", run__duration=200.0, load__kind="step", load__amplitude=2.0,
            substructure__kind="two_body", substructure__f0_N=0.1, substructure__m_2=0.1,
            substructure__f0_2=0.3, predictor__horizon=0.046,
        ),
        _case(
            "hybrid_sea_state",
            "hybrid test under irregular JONSWAP forcing on the numerical mass "
            "(Hs 2 N, Tp 8 s)",
            run__mode="hybrid", run__duration=300.0, load__kind="jonswap", load__hs=2.0,
            load__tp=8.0, substructure__f0_N=0.1, predictor__horizon=0.046,
        ),
    )
}


def resolve(case: str, overrides: Iterable[str] = ()) -> tuple[str, Config]:
    """A built-in case name or a TOML file, plus ``key=value`` overrides → (name, Config)."""
    if case in CASES:
        name, base = case, dict(CASES[case].overrides)
        data: dict[str, Any] = merge({}, base)
    else:
        path = Path(case)
        if not path.suffix and not path.exists():
            known = ", ".join(CASES)
            close = difflib.get_close_matches(case, list(CASES), n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise ConfigError(f"unknown case {case!r} ({hint}built-in cases: {known}; or a "
                              ".toml file)")
        data = load_toml(path)
        name = path.stem
    overridden = set()
    for text in overrides:
        key, value = parse_override(text)
        overridden.add(key)
        data = merge(data, {key: value})
    try:
        return name, from_dict(data)
    except ConfigError as exc:
        if case in CASES:
            raise
        # a key of the file (not one --set gave): named with its line
        raise ConfigError(_located(Path(case), str(exc), overridden)) from None


_KEY_ERROR = re.compile(r"^(?:unknown key )?([A-Za-z_]\w*)\.([A-Za-z_]\w*)\b")
_SECTION_ERROR = re.compile(r"^unknown section \[([^\]]+)\]")


def _located(path: Path, message: str, overridden: set[str]) -> str:
    """``FILE:LINE: message`` when the key (or section) the message names is on a line of the
    file; the message alone when --set gave that key; ``FILE: message`` otherwise."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError):
        return f"{path}: {message}"
    section = key = None
    if m := _SECTION_ERROR.match(message):
        section = m.group(1)
        if any(k.split(".", 1)[0] == section for k in overridden):
            return message  # the command line's section
    elif m := _KEY_ERROR.match(message):
        section, key = m.groups()
        if f"{section}.{key}" in overridden:
            return message
    current = ""
    for number, raw in enumerate(lines, start=1):
        line = raw.split("#", 1)[0].strip()
        header = re.fullmatch(r"\[\s*([^\]]+?)\s*\]", line)
        if header:
            current = header.group(1)
            if key is None and section is not None and current == section:
                return f"{path}:{number}: {message}"
            continue
        if key is not None and current == section and re.match(rf"{re.escape(key)}\s*=", line):
            return f"{path}:{number}: {message}"
    return f"{path}: {message}"


def describe() -> str:
    width = max(len(n) for n in CASES)
    return "\n".join(f"{n:<{width}}  {c.summary}" for n, c in CASES.items())


__all__ = ["CASES", "Case", "ConfigError", "describe", "resolve"]


# -- what a configuration implies ---------------------------------------------------------

def load_signal(config: Config, t: np.ndarray) -> np.ndarray:
    """The configured load case sampled at ``t`` [N]."""
    ld = config.load
    if ld.kind == "constant":
        return np.full_like(t, ld.offset, dtype=float)
    if ld.kind == "step":
        return loads.step(t, amplitude=ld.amplitude, t0=ld.t0, offset=ld.offset)
    if ld.kind == "sine":
        return loads.sine(t, amplitude=ld.amplitude, frequency=ld.frequency, offset=ld.offset)
    if ld.kind == "chirp":
        return loads.chirp(
            t, amplitude=ld.amplitude, f_start=ld.f_start, f_end=ld.f_end,
            duration=config.run.duration, method=ld.chirp_method, offset=ld.offset,
        )
    if ld.kind == "jonswap":
        return ld.offset + loads.jonswap_series(
            t, hs=ld.hs, tp=ld.tp, gamma=ld.gamma, seed=config.run.seed + 7919
        )
    raise ValueError(f"load.kind {ld.kind!r} is not known")


def initial_tension(config: Config) -> float:
    """Wire tension at rest before the test starts [N]."""
    mode = config.run.mode
    if mode == "hybrid":
        s = config.substructure
        scale = FroudeScale(s.scale)
        # at rest with F_ext = offset: F_N = (hanging mass)·g + F_ext (full scale) holds the
        # physical mass
        return float(scale.force_to_model(s.hanging_mass * s.g + scale.force(config.load.offset)))
    if mode in ("force_tracking", "decay"):
        return float(load_signal(config, np.zeros(1))[0])
    return 0.0
