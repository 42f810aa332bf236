"""The ``rthm`` command line."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from rthm import __version__
from rthm.config import ConfigError, documentation, to_toml


def _interactive() -> bool:
    return sys.stderr.isatty() and not os.environ.get("CI")


@contextlib.contextmanager
def progress_bar(desc: str, *, enabled: bool | None = None,
                 every: float = 5.0) -> Iterator[Callable[[float], None]]:
    """A progress bar on a terminal; elsewhere (a CI log, a pipe) a plain line every
    ``every`` seconds of wall time; nothing with ``enabled = False``."""
    if enabled is False:
        yield lambda fraction: None
        return
    if enabled is None and not _interactive():
        start = time.monotonic()
        said = [start]

        def line(fraction: float) -> None:
            now = time.monotonic()
            if now - said[0] >= every and fraction < 1.0:
                said[0] = now
                print(f"{desc}: {100 * fraction:.0f} % ({now - start:.0f} s)", file=sys.stderr,
                      flush=True)

        yield line
        return
    from tqdm import tqdm

    bar = tqdm(total=1000, desc=desc, unit="‰", leave=False, file=sys.stderr,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}")

    def update(fraction: float) -> None:
        target = int(fraction * 1000)
        if target > bar.n:
            bar.update(target - bar.n)

    try:
        yield update
    finally:
        bar.close()


def _run_name(case: str, name: str) -> str:
    """The default output folder's name: the case's, or for a run's own ``config.toml`` (a
    rerun) the run folder's name and ``-rerun``."""
    path = Path(case)
    if path.name == "config.toml" and path.parent.name:
        return f"{path.parent.name}-rerun"
    return name


def cmd_run(args: argparse.Namespace) -> int:
    from rthm.cases import resolve
    from rthm.results import anomalies
    from rthm.results.output import claim_out_dir, summary_lines, write_run
    from rthm.runtime import mil

    name, config = resolve(args.case, args.set)
    for event in args.event:
        if event.kind == "link-down" and config.run.mode != "hybrid":
            raise ConfigError(f"--event link-down: a {config.run.mode} run has no network "
                              f"link (only hybrid runs have one)")
        if event.t < 1.0:
            raise ConfigError(f"--event {event.kind}@{event.t:g}: from 1 s on (a run that "
                              f"ends sooner has too little to report)")
        if event.t >= config.run.duration:
            raise ConfigError(f"--event {event.kind}@{event.t:g}: after the end of the run "
                              f"(run.duration = {config.run.duration:g} s)")
    claim = claim_out_dir(Path(args.out) if args.out else None,
                          Path("runs") / _run_name(args.case, name),
                          replace=getattr(args, "replace", False))
    with claim as out:  # on any failure the run it was to replace comes back
        with progress_bar(f"run {name}") as update:
            result = mil.run(config, case=name, progress=update, events=args.event)
        report = write_run(result, out, report=not args.no_report)
    print(f"case {name} ({config.run.mode}, {config.run.duration:g} s) -> {out}")
    ended = result.kpis.get("ended")
    if ended:
        print(f"  ended early: {ended['cause']} (safe sequence from {ended['safe_at']:.3f} s, "
              f"drive disabled at {ended['t']:.3f} s)")
    for line in summary_lines(result.kpis, anomalies.of_result(result)):
        print(line)
    if report is not None:
        print(f"report: {report}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from rthm.cases import resolve
    from rthm.results.output import claim_out_dir
    from rthm.tools import sweep

    name, config = resolve(args.case, args.set)
    grid = sweep.parse_grids(args.grid)
    metric = args.metric or sweep.DEFAULT_METRIC[config.run.mode]
    metrics = list(dict.fromkeys([metric, *args.also]))
    claim = claim_out_dir(Path(args.out) if args.out else None,
                          Path("runs") / f"sweep_{_run_name(args.case, name)}",
                          replace=getattr(args, "replace", False))
    n = 1
    for _, values in grid:
        n *= len(values)
    with claim as out:  # on any failure the sweep it was to replace comes back
        with progress_bar(f"sweep {name} ({n} runs)") as update:
            rows = sweep.run_grid(config, grid, case=name, jobs=args.jobs, metrics=metrics,
                                  progress=update)
        csv_path, md_path = sweep.write_tables(rows, metrics, out)
        pivot = sweep.pivot_markdown(rows, metric)
        if pivot:
            (out / "pivot.md").write_text(pivot)
        heat = sweep.write_heatmap(rows, metric, out)
    print(md_path.read_text(), end="")
    if pivot:
        print()
        print(pivot, end="")
    print(f"table: {csv_path} {md_path}" + (f"\nheat map: {heat}" if heat else ""))
    return 0


def _emit(text: str, write: str | None) -> int:
    """Print generated documentation, or write it to a file."""
    if write:
        Path(write).write_text(text)
        print(f"wrote {write}")
    else:
        print(text, end="")
    return 0


def configuration_reference() -> str:
    """docs/configuration.md: every table rthm reads, from its one schema (rthm.config.param
    fields): the case's, then a deployment file's, a service's and the hardware's."""
    from rthm.launcher.deployment import deployment_documentation
    from rthm.rig.hardware import hardware_documentation
    from rthm.transport.bus import settings_documentation

    return "\n".join([
        documentation(), "# Deployment and service tables", "",
        "A deployment file (`rthm launch DEPLOYMENT`, docs/deploy.md) has `[deployment]`, "
        "`[zenoh]`, one `[hosts.NAME]` per host, optional `[settings.SERVICE]` tables "
        "(`[settings.\"*\"]` for every service; the keys of `[service]` below, which "
        "`--service-set SERVICE.key=value` overrides), an optional `[hardware]` table and an "
        "optional `[security]` table. The launcher writes each service's configuration file "
        "from it: `[service]`, `[zenoh]`, `[hardware]` for the rig, then the case's tables.",
        "", *deployment_documentation(), *settings_documentation(),
        *hardware_documentation()])


def cmd_config(args: argparse.Namespace) -> int:
    if args.action == "docs":
        return _emit(configuration_reference() + "\n", args.write)
    from rthm.cases import resolve

    if not args.case:
        raise ConfigError("rthm config show needs a CASE")
    name, config = resolve(args.case, args.set)
    print(f"# resolved configuration of {name}")
    print(to_toml(config.to_dict()), end="")
    return 0


def cmd_cases(args: argparse.Namespace) -> int:
    from rthm.cases import describe

    print(describe())
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from rthm.cases import resolve
    from rthm.results.analysis import SUMMARY_FIELDS, analysis_figures, analysis_summary

    _, config = resolve(args.case, args.set)
    summary = analysis_summary(config.to_dict())
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for key, value in summary.items():
            unit, meaning = SUMMARY_FIELDS.get(key, ("", ""))
            if isinstance(value, float):
                text = f"{value:.4g}"
            elif isinstance(value, list):
                text = ", ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in value)
            else:
                text = str(value)
            unit = "" if unit in ("-", "–") else unit
            print(f"{key:<28} {text} {unit}".rstrip() + f"   # {meaning}")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "analysis.json").write_text(json.dumps(summary, indent=2) + "\n")
        figs = analysis_figures(config.to_dict(), out)
        for path in figs.values():
            print(f"figure: {path}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "latency":
        from rthm.tools import bench_latency

        return bench_latency.main(args)
    from rthm.tools import bench

    return bench.main(args)


def cmd_service(args: argparse.Namespace) -> int:
    import importlib

    from rthm.transport.bus import Service, load_service_file, run_group
    from rthm.transport.roles import SERVICE_NAMES

    members = args.name.split("+")
    for name in members:
        if name not in SERVICE_NAMES:
            raise ConfigError(f"unknown service {name!r} (known: {', '.join(SERVICE_NAMES)}; "
                              "join several into one process with +)")
    if len(set(members)) != len(members):
        raise ConfigError(f"service {args.name!r} names a service twice")
    configs = args.config
    if len(configs) == 1:
        configs = configs * len(members)
    if len(configs) != len(members):
        raise ConfigError(f"--config: one file for all, or one per service ({len(members)}); "
                          f"got {len(configs)}")
    if len(members) == 1:
        module = importlib.import_module(f"rthm.services.{members[0]}")
        return int(module.main(["--config", configs[0]]))
    import logging

    logging.basicConfig(level=logging.WARNING,
                        format=f"%(asctime)s {args.name} %(levelname)s %(message)s")
    services: list[Service] = []
    for name, path in zip(members, configs, strict=True):
        module = importlib.import_module(f"rthm.services.{name}")
        cls = next(v for v in vars(module).values() if isinstance(v, type)
                   and issubclass(v, Service) and v is not Service
                   and getattr(v, "name", None) == name)
        services.append(cls(*load_service_file(Path(path))))
    try:
        return run_group(services)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def cmd_launch(args: argparse.Namespace) -> int:
    from rthm.launcher.launch import cmd_launch as launch

    return launch(args)


def cmd_messages(args: argparse.Namespace) -> int:
    from rthm.transport.messages import documentation as message_docs

    return _emit(message_docs() + "\n", args.write)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rthm", description="Force-based real-time hybrid model testing."
    )
    p.add_argument("--version", action="version", version=f"rthm {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    def with_case(sp: argparse.ArgumentParser, *, required: bool = True) -> None:
        sp.add_argument("case", nargs=None if required else "?",
                        help="built-in case (see `rthm cases`) or a TOML case file")
        sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a configuration key, e.g. --set predictor.horizon=0.04")

    sp = sub.add_parser("run", help="run one case in model-in-the-loop")
    with_case(sp)
    sp.add_argument("--event", action="append", default=[], type=_event, metavar="KIND@S",
                    help="rehearse what the supervisor does: stop, estop, link-down or "
                         "estimates-lost at S seconds (repeatable)")
    sp.add_argument("--out", help="output directory (default runs/CASE, or a fresh runs/CASE-N "
                    "when that holds a run; a rerun of DIR/config.toml: runs/DIR-rerun)")
    sp.add_argument("--replace", action="store_true",
                    help="clear the --out folder of the run it holds first (without it, a folder "
                    "that holds a run is refused)")
    sp.add_argument("--no-report", action="store_true", help="skip figures and the HTML report")
    sp.set_defaults(func=cmd_run)

    sp = sub.add_parser("sweep", help="run a parameter grid over both cores")
    with_case(sp)
    sp.add_argument("--grid", action="append", required=True, metavar="KEY=V1,V2,...")
    sp.add_argument("--metric", help="KPI for the heat map (dotted, e.g. decay.zeta)")
    sp.add_argument("--also", action="append", default=[], metavar="KPI",
                    help="further KPI columns in the table")
    sp.add_argument("--jobs", type=int, default=None, help="worker processes (default: cores)")
    sp.add_argument("--out", help="output directory (default runs/sweep_CASE, or a fresh "
                    "runs/sweep_CASE-N when that holds one)")
    sp.add_argument("--replace", action="store_true",
                    help="clear the --out folder of the sweep or run it holds first")
    sp.set_defaults(func=cmd_sweep)

    sp = sub.add_parser("config", help="show a resolved configuration or the key reference")
    sp.add_argument("action", choices=("show", "docs"))
    with_case(sp, required=False)
    sp.add_argument("--write", help="with docs: write the reference to this file")
    sp.set_defaults(func=cmd_config)

    sp = sub.add_parser("cases", help="list the built-in cases")
    sp.set_defaults(func=cmd_cases)

    sp = sub.add_parser("analyze", help="closed forms for a configuration (12.3, Fig. 8.3, 9.6)")
    with_case(sp)
    sp.add_argument("--out", help="also write analysis.json and figures here")
    sp.add_argument("--json", action="store_true", help="print JSON instead of a table")
    sp.set_defaults(func=cmd_analyze)

    sp = sub.add_parser("service", help="run one service (a process of a deployment)")
    sp.add_argument("name", help="rig, sensing, estimation, substructure, actuation or logger")
    sp.add_argument("--config", required=True, action="append",
                    help="service configuration file (TOML); one per service of a group "
                         "such as sensing+estimation+actuation, or one for all")
    sp.set_defaults(func=cmd_service)

    sp = sub.add_parser("launch", help="run a case distributed over Zenoh (one or more hosts)")
    sp.add_argument("deployment", help="deployment file, e.g. deploy/local.toml")
    sp.add_argument("--host", help="this host's name in the deployment (default: orchestrator)")
    sp.add_argument("--case", default="hybrid_case1", help="case name or TOML file")
    sp.add_argument("--duration", type=float, help="override run.duration [s]")
    sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    sp.add_argument("--service-set", action="append", default=[], metavar="SERVICE.KEY=VALUE",
                    help="service setting, e.g. actuation.staleness=0.3 or *.stop_timeout=5")
    sp.add_argument("--set-hardware", action="append", default=[], metavar="KEY=VALUE",
                    help="override a key of the deployment's [hardware] table, e.g. "
                         "motor_port=/tmp/rthm-motor (docs/hardware.md)")
    sp.add_argument("--startup", type=float, default=20.0,
                    help="the longest wait for every service of the deployment to come up "
                         "[s]; the test starts 3 s after the last one is up")
    sp.add_argument("--out", help="output directory (default runs/launch_CASE, or a fresh "
                    "runs/launch_CASE-N when that holds a run)")
    sp.add_argument("--replace", action="store_true",
                    help="clear the --out folder of the finished run it holds first (a running "
                    "launch's folder is never touched)")
    sp.add_argument("--no-report", action="store_true")
    sp.add_argument("--console", nargs="?", const="127.0.0.1:8470", metavar="[HOST:]PORT",
                    help="serve the operator console (default 127.0.0.1:8470; port 0 picks a "
                    "free one): live plots, service health, arm / start / stop and E-STOP; the "
                    "launcher then arms and starts when the operator says so there "
                    "(docs/operations.md)")
    sp.add_argument("--auto-start", action="store_true",
                    help="with --console: arm and start on the launcher's own timeline, as "
                    "without a console (the page watches and can stop or E-STOP; after the "
                    "run it stays up while a page watches it, 60 s at most)")
    sp.add_argument("--console-token", metavar="TOKEN",
                    help="the console's access token, 16 characters or more (default: a "
                    "fresh random one, printed with its address)")
    sp.set_defaults(func=cmd_launch)

    sp = sub.add_parser("messages", help="the stream reference (docs/messages.md)")
    sp.add_argument("action", choices=("docs",))
    sp.add_argument("--write", help="write the reference to this file")
    sp.set_defaults(func=cmd_messages)

    from rthm.launcher import certs
    from rthm.logs.tools import add_parser as add_log_parsers
    from rthm.rig import emulated, faulhaber_emulator, frontend_emulator
    from rthm.tools import delayproxy, replay, rigcheck
    from rthm.tools.identify_cli import add_parser as add_identify_parser

    add_identify_parser(sub)
    replay.add_parser(sub)
    delayproxy.add_parser(sub)
    rigcheck.add_parser(sub)
    add_log_parsers(sub)
    faulhaber_emulator.add_parser(sub)
    frontend_emulator.add_parser(sub)
    emulated.add_parser(sub)
    certs.add_parser(sub)

    sp = sub.add_parser("bench", help="benchmarks that print figures")
    sp.add_argument("what", choices=("mil", "latency"))
    sp.add_argument("--out", default="runs/bench", help="where to write bench.json / bench.md")
    sp.add_argument("--quick", action="store_true", help="shorter runs (smoke test)")
    sp.set_defaults(func=cmd_bench)
    return p


def _event(text: str) -> Any:
    from rthm.runtime.mil import parse_event

    try:
        return parse_event(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _os_error_line(exc: OSError) -> str:
    """``No such file or directory: nodir/x.md`` rather than ``[Errno 2] ...``."""
    if exc.strerror and exc.filename is not None:
        return f"{exc.strerror}: {exc.filename}"
    return " ".join(str(exc).split())


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except ConfigError as exc:
        print(f"rthm: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file that cannot be read or written: one line, no traceback
        print(f"rthm: error: {_os_error_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rthm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
