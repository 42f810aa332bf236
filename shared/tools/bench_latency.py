"""``rthm bench latency``: latency and loss of the bus on loopback, as figures, not pass/fail.

Every measurement runs its publishers and subscribers as separate OS processes
(``python -m rthm.tools.bench_latency SPEC.json``) in the embedded default of DESIGN §5: peer mode,
multicast scouting off, explicit ``tcp/127.0.0.1`` endpoints (one hub port per measurement,
picked free at its start; the other processes listen on an ephemeral port and connect to the
hub, retrying every 50–200 ms, so a measurement's processes all start at once). Every child
is ended by its PID (SIGTERM, then SIGKILL after a grace period) even when the benchmark fails,
and every Zenoh session is closed with ``with``. Times are on CLOCK_MONOTONIC, which all
processes of one host share, so one-way times need no clock sync.

1. **Hop** (``hop``): one publisher process, one subscriber process. The rthm path stamps
   ``t = now``, ``messages.encode``\\ s a ``state`` message, puts it with the services' publisher
   options (``express=True``, ``CongestionControl.BLOCK``); the subscriber's callback hands the
   payload to an :class:`~rthm.transport.messages.Inbox` (decode + validate) and takes the time
   after it. The raw path puts the same payload bytes, pre-encoded, with only the 8 bytes of ``t``
   patched in place (``struct``), with the same options, and reads ``t`` back with ``struct``:
   Zenoh without the codec. Both paths time their own part alike (a clock read before it and
   after it, inside the measured span: encode / patch on the publisher, Inbox.put / unpack of
   ``t`` on the subscriber). The two paths alternate tick by tick (seeded random order within
   each pair) at ``hop_rate``, so the machine's noise hits both alike; the first ``hop_warmup``
   of each are dropped. Latency = receive time − ``t``.
2. **Loop** (``loop``, at 100 Hz and 1 kHz, in the layouts of ``Plan.loops``): a logger, an
   estimation, an actuation and a sensing process, or a logger and one process running
   sensing, estimation and actuation (``colocated``: :func:`rthm.transport.bus.run_group`, the
   stages handing messages to each other in-process), optionally at a SCHED_FIFO priority (measured
   only where the system grants it). Estimation and actuation are the **real services**
   (:class:`rthm.services.estimation.EstimationService`,
   :class:`rthm.services.actuation.ActuationService`: their Inboxes, the real
   :class:`rthm.runtime.loop.Estimation` and :class:`rthm.runtime.loop.Actuation` blocks, their
   publishers), the logger is the real :class:`rthm.services.logger.LoggerService` (LogWriter on
   ``rthm/<rig>/**``); each is subclassed only to signal readiness and to write its counters
   on close. Sensing is a stand-in for the rig and sensing services: it publishes ``state``
   (a resting rig's values) at the absolute deadlines of :class:`rthm.transport.bus.Deadlines`,
   arms the actuation once its ``motor_cmd`` comes back (armed, the actuation runs the force
   controller on every ``predicted``), lets the chain settle, then measures the layout's window:
   for each sample, its ``motor_cmd`` (which echoes the sample's ``t``) arrival time − the
   sample's deadline. A sample with no ``motor_cmd`` is *unanswered* (a stage conflated two
   samples, or a message was lost); ``seq`` gaps are counted by each stage's Inbox and by the
   logger.
3. **Logger** (``logger``): ``log_streams`` streams (``rthm/<rig>/bench/sNN``, ``state``
   payloads, own ``seq`` each) at ``log_rate`` for ``log_duration`` s from ``log_processes``
   publisher processes into a logger process (the real LoggerService). ``published`` is what
   the sources actually put (a source that overruns skips ticks, as :class:`Deadlines` does;
   ``planned`` is the nominal count). The MCAP is read back with
   :func:`rthm.logs.tools.read_log`; ``lost = published − logged`` per stream.

Outputs in ``--out``: ``latency.json``, ``latency.md`` (the printed table and summary),
``latency.png`` (histograms) and, under ``latency/``, each measurement's working folder (child
specs, logs, results, MCAP files). ``latency.json``, all times in seconds::

    {"quick": bool, "plan": {...}, "host": {"cpus", "python", "zenoh", "loadavg_start",
                                          "loadavg_end"},
     "hop": {"n", "rate", "warmup", "sent": {"rthm", "raw"}, "received": {"rthm", "raw"},
             "publisher_overruns", "inbox": {received, bad, gaps, stale},
             "rthm": P, "raw": P, "ratio": {"p50", "p90", "p99"},
             "codec": {"encode", "inbox_put", "payload_bytes"},
             "codec_in_run": {"encode": P, "inbox_put": P, "raw_patch": P, "raw_parse": P},
             "wall"},
     "loop": [{"rate", "period", "samples", "answered", "unanswered", "latency": P,
               "lateness": P, "overruns", "conflated": {"estimation", "actuation"},
               "gaps": {"estimation/state", "actuation/predicted", "sensing/motor_cmd"},
               "logger": {"gaps": {key: n}, "dropped", "state_published", "state_logged",
                          "window": {"state", "predicted", "motor_cmd"}, "files"},
               "key", "layout", "priority", "wall"},
              ...],
     "logger": {"streams", "rate", "duration", "processes", "planned",
                "published": {key: n}, "logged": {key: n},
                "lost": {key: n}, "duplicates": {key: n}, "published_total", "logged_total",
                "lost_total", "dropped", "gaps", "source_overruns", "files", "wall"},
     "skipped": [reason, ...], "wall": s of the whole run,
     "targets": {"hop_ratio_p50": T, "<loop key>": T, "logger_lost": T}}

where ``P = {"n", "p50", "p90", "p99", "p999", "max", "mean"}`` (null when there is no sample) and
``T = {"value", "target", "met", "summary"}``. ``codec`` is the hot-loop cost of one call in
the parent process; ``codec_in_run`` the same calls timed inside the hop run (cold caches at a
few hundred Hz). ``lateness`` is the sensing loop's wake-up time after each deadline.
``logger.window`` counts the distinct sample times ``t`` of the measured window in the MCAP per
stream; ``conflated`` is where unanswered samples went: a stage that found two new inputs
when it woke acted on the newest only, as the services do (``Inbox.wait``). Targets:
hop ratio ≤ 1.2 at p50; loop p99 ≤ 1.5 ms at 1 kHz (below one period at other rates) with
no message lost (unanswered samples are reported, not judged); logger 0 lost and 0 dropped.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rthm.launcher.processes import Processes
from rthm.transport.bus import Service, ZenohSettings

RIG = "bench"
STARTUP = 60.0  # bound on a child's start: imports, joining the hub, matching [s]
HOP_TARGET = 1.2  # rthm/raw at the median
LOOP_TARGETS = {1000.0: 0.0015}  # p99 [s] by rate; other rates: one period
FIFO_PRIORITY = 30
STATE_VALUES = {"theta_e": 0.0123456789, "x_us": 0.2, "force_meas": 3.0, "theta_M": 0.4287,
                "period": 0.002}
"""Field values of the hop benchmark's ``state`` messages (all floats, as the service sends)."""
_T_MARK = b"\xa1t\xcb"  # msgpack: fixstr "t", then float64: 8 big-endian bytes of t follow


@dataclass(frozen=True)
class Plan:
    """Sizes of one run. Rates in Hz, durations in seconds."""

    hop_n: int = 5000  # measured messages per path
    hop_warmup: int = 200  # messages per path sent first and not counted
    hop_rate: float = 500.0  # both paths together: each gets half
    # (rate [Hz], measured window [s], layout, SCHED_FIFO priority): "separate" runs sensing,
    # estimation and actuation as three processes, "colocated" as one
    # (sensing+estimation+actuation, rthm.transport.bus.run_group); a priority > 0 is measured only
    # where the system grants it
    loops: tuple[tuple[float, float, str, int], ...] = (
        (100.0, 20.0, "separate", 0), (1000.0, 10.0, "separate", 0),
        (1000.0, 10.0, "colocated", 0), (1000.0, 10.0, "colocated", FIFO_PRIORITY))
    loop_settle: float = 0.5  # after arming, before measuring
    log_streams: int = 10
    log_rate: float = 1000.0
    log_duration: float = 60.0
    log_processes: int = 2
    seed: int = 0


FULL = Plan()
QUICK = Plan(hop_n=300, hop_warmup=50, loops=((100.0, 1.0, "separate", 0),
                                             (1000.0, 1.0, "colocated", 0)), loop_settle=0.3,
             log_duration=1.0)


# --- figures -------------------------------------------------------------------------------


def percentiles(samples: Sequence[float] | np.ndarray) -> dict[str, float]:
    """``n`` and p50, p90, p99, p99.9, max and mean of latency samples [s] (NaN when
    empty)."""
    x = np.asarray(samples, dtype=float)
    if x.size == 0:
        return {"n": 0, "p50": math.nan, "p90": math.nan, "p99": math.nan, "p999": math.nan,
                "max": math.nan, "mean": math.nan}
    p50, p90, p99, p999 = np.percentile(x, [50, 90, 99, 99.9])
    return {"n": int(x.size), "p50": float(p50), "p90": float(p90), "p99": float(p99),
            "p999": float(p999), "max": float(x.max()), "mean": float(x.mean())}


def count_logged(files: Iterable[str | Path], keys: Sequence[str]) -> dict[str, dict[str, int]]:
    """Messages per key in finished MCAP segments: ``{key: {"logged", "distinct"}}``, where
    ``distinct`` counts distinct ``sequence`` values (``logged − distinct`` are duplicates)."""
    from rthm.logs.tools import read_log

    streams = read_log(list(files))
    out: dict[str, dict[str, int]] = {}
    for key in keys:
        s = streams.get(key)
        out[key] = {"logged": 0 if s is None else len(s),
                    "distinct": 0 if s is None else len(set(s.sequence.tolist()))}
    return out


def logger_loss(published: dict[str, int], counts: dict[str, dict[str, int]]) -> dict[str, Any]:
    """Per stream: ``lost = published − logged`` and ``duplicates = logged − distinct``."""
    logged = {k: counts.get(k, {}).get("logged", 0) for k in published}
    lost = {k: published[k] - logged[k] for k in published}
    duplicates = {k: logged[k] - counts.get(k, {}).get("distinct", 0) for k in published}
    return {"published": dict(published), "logged": logged, "lost": lost,
            "duplicates": duplicates, "published_total": sum(published.values()),
            "logged_total": sum(logged.values()), "lost_total": sum(lost.values())}


def codec_costs(n: int = 20000) -> dict[str, float]:
    """In-process cost of ``messages.encode`` and ``Inbox.put`` of one ``state`` message [s]
    (the fastest of 10 blocks of ``n/10`` calls, per call)."""
    from rthm.transport import messages

    block = max(n // 10, 1)
    payload = messages.encode("state", seq=1, t=1.0, **STATE_VALUES)
    inbox = messages.Inbox("state")
    enc, put = [], []
    for _ in range(10):
        w0 = time.perf_counter()
        for k in range(block):
            messages.encode("state", seq=k, t=1.0, **STATE_VALUES)
        enc.append((time.perf_counter() - w0) / block)
        w0 = time.perf_counter()
        for _ in range(block):
            inbox.put(payload)
        put.append((time.perf_counter() - w0) / block)
    return {"encode": min(enc), "inbox_put": min(put), "payload_bytes": len(payload)}


# --- child processes -----------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _write_json(path: str | Path, obj: Any) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(_jsonable(obj), allow_nan=False))
    tmp.replace(path)  # the parent never reads half a file


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    return obj


class Children:
    """The child processes of one measurement, each ``python -m rthm.tools.bench_latency SPEC``.

    A child touches its ``ready`` file once it is subscribed and writes its ``result`` file
    before it exits. Leaving the ``with`` block ends every child still running by its PID:
    SIGTERM (children close their session and write their result), SIGKILL after ``grace``
    (:class:`rthm.launcher.processes.Processes`, the launcher's supervisor).
    """

    def __init__(self, work: Path, *, grace: float = 5.0) -> None:
        self.work = work
        self.grace = grace
        self.children = Processes()
        self.procs = self.children.procs
        self.hosts: dict[str, str] = {}  # member name → the child process that runs it

    def __enter__(self) -> Children:
        self.work.mkdir(parents=True, exist_ok=True)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _path(self, name: str, suffix: str) -> Path:
        return self.work / f"{name}.{suffix}"

    def spawn(self, name: str, role: str, **spec: Any) -> None:
        full = {"role": role, "name": name, "ready": str(self._path(name, "ready")),
                "result": str(self._path(name, "result.json")), **spec}
        spec_path = self._path(name, "spec.json")
        spec_path.write_text(json.dumps(full, indent=1))
        self.children.spawn(name, ["-m", "rthm.tools.bench_latency", str(spec_path)],
                            self._path(name, "log"), env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            stdin=subprocess.DEVNULL)

    def tail(self, name: str, size: int = 3000) -> str:
        path = self._path(name, "log")
        text = path.read_text(errors="replace") if path.exists() else ""
        return text[-size:]

    def wait_ready(self, *names: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        for name in names:
            while not self._path(name, "ready").exists():
                rc = self.procs[self.hosts.get(name, name)].poll()
                if rc is not None:
                    raise RuntimeError(f"bench child {name} exited ({rc}) before it was ready:"
                                       f"\n{self.tail(self.hosts.get(name, name))}")
                if time.monotonic() > deadline:
                    raise RuntimeError(f"bench child {name} not ready within {timeout:g} s:"
                                       f"\n{self.tail(self.hosts.get(name, name))}")
                time.sleep(0.02)

    def wait_exit(self, name: str, timeout: float) -> None:
        """Wait for a child that ends by itself; RuntimeError if it fails or takes too long."""
        try:
            rc = self.procs[name].wait(timeout)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"bench child {name} still running after {timeout:g} s:\n"
                               f"{self.tail(name)}") from None
        if rc != 0:
            raise RuntimeError(f"bench child {name} exited with {rc}:\n{self.tail(name)}")

    def stop(self, *names: str, wait: float = 0.0) -> None:
        """Give the children ``wait`` s to end by themselves, then SIGTERM (the child closes
        its session and reports), then SIGKILL after ``grace``."""
        self.children.terminate(names, self.grace, patience=wait)

    def result(self, name: str) -> dict[str, Any]:
        path = self._path(name, "result.json")
        if not path.exists():
            proc = self.hosts.get(name, name)
            raise RuntimeError(f"bench child {name} wrote no result (exit "
                               f"{self.procs[proc].poll()}):\n{self.tail(proc)}")
        data: dict[str, Any] = json.loads(path.read_text())
        if data.get("error"):
            raise RuntimeError(f"bench child {name}: {data['error']}\n"
                               f"{self.tail(self.hosts.get(name, name))}")
        return data

    def close(self) -> None:
        self.stop(*self.procs)
        self.children.close()


# --- child roles ---------------------------------------------------------------------------


@dataclass(frozen=True)
class _ChildZenoh(ZenohSettings):
    """The embedded default, retrying the hub every 50–200 ms while it starts, so that a
    measurement's processes can all start at once."""

    def zenoh_config(self) -> Any:
        c = super().zenoh_config()
        if self.connect:
            c.insert_json5("connect/retry", json.dumps(
                {"period_init_ms": 50, "period_max_ms": 200, "period_increase_factor": 1.5}))
        return c


def _zenoh_settings(spec: dict[str, Any]) -> _ChildZenoh:
    return _ChildZenoh(listen=tuple(spec["listen"]), connect=tuple(spec["connect"]),
                       connect_timeout=STARTUP)


def _touch(path: str | Path) -> None:
    Path(path).write_text("ready\n")


def _hop_subscriber(spec: dict[str, Any]) -> int:
    """Subscribes the rthm and the raw key; records receive time − t for each message."""
    import zenoh

    from rthm.transport import messages
    from rthm.transport.bus import RigClock, install_signal_handlers

    stop = threading.Event()
    install_signal_handlers(stop)
    clock = RigClock(spec["epoch"])
    expected = int(spec["expected"])
    inbox = messages.Inbox("state")
    rthm_lat: list[float] = []
    raw_lat: list[float] = []
    put_time: list[float] = []  # duration of Inbox.put in the callback [s]
    parse_time: list[float] = []  # the raw path's find + unpack of t, timed alike [s]
    done = threading.Event()

    def on_rthm(sample: Any) -> None:
        before = inbox.received
        payload = sample.payload.to_bytes()
        start = clock.now()
        inbox.put(payload)  # decode + validate + store, as a service's callback does
        now = clock.now()
        msg = inbox.latest()
        if inbox.received > before and msg is not None:
            rthm_lat.append(now - msg["t"])
            put_time.append(now - start)
            if len(rthm_lat) >= expected and len(raw_lat) >= expected:
                done.set()

    def on_raw(sample: Any) -> None:
        data = sample.payload.to_bytes()
        start = clock.now()
        i = data.find(_T_MARK)
        t = struct.unpack_from(">d", data, i + 3)[0]
        now = clock.now()
        raw_lat.append(now - t)
        parse_time.append(now - start)
        if len(rthm_lat) >= expected and len(raw_lat) >= expected:
            done.set()

    with zenoh.open(_zenoh_settings(spec).zenoh_config()) as session:
        subs = [session.declare_subscriber(spec["key_rthm"], on_rthm),
                session.declare_subscriber(spec["key_raw"], on_raw)]
        _touch(spec["ready"])
        deadline = time.monotonic() + float(spec["timeout"])
        while not stop.is_set() and not done.is_set() and time.monotonic() < deadline:
            done.wait(0.05)
        for sub in subs:
            sub.undeclare()
    _write_json(spec["result"], {"rthm": rthm_lat, "raw": raw_lat, "put_time": put_time,
                                 "parse_time": parse_time, "inbox": inbox.counters()})
    return 0


def _wait_matching(publishers: Sequence[Any], stop: threading.Event, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not all(p.matching_status.matching for p in publishers):
        if stop.is_set() or time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def _hop_publisher(spec: dict[str, Any]) -> int:
    """Alternates the rthm path (encode + put) and the raw path (patched bytes + put)."""
    import zenoh

    from rthm.transport import messages
    from rthm.transport.bus import Deadlines, RigClock, install_signal_handlers

    stop = threading.Event()
    install_signal_handlers(stop)
    clock = RigClock(spec["epoch"])
    total = int(spec["total"])
    # the raw path's payloads: the very bytes the rthm path sends, encoded before the run
    raw = [bytearray(messages.encode("state", seq=k, t=0.5, **STATE_VALUES))
           for k in range(total)]
    offsets = [p.find(_T_MARK) + 3 for p in raw]
    rthm_first = np.random.default_rng(spec["seed"]).random(total) < 0.5
    sent = {"rthm": 0, "raw": 0}
    # from the stamp t to the put [s]; both paths time their part alike, so that the timing
    # itself (a clock read and an append in the measured span) does not tilt the ratio
    encode_time: list[float] = []
    patch_time: list[float] = []
    error = ""
    with zenoh.open(_zenoh_settings(spec).zenoh_config()) as session:
        options: dict[str, Any] = {"congestion_control": zenoh.CongestionControl.BLOCK,
                                   "express": True}  # as Service.publisher for a reliable stream
        pub_rthm = session.declare_publisher(spec["key_rthm"], **options)
        pub_raw = session.declare_publisher(spec["key_raw"], **options)
        ticks = Deadlines(clock, 1.0 / float(spec["rate"]))
        if not _wait_matching([pub_rthm, pub_raw], stop, timeout=STARTUP):
            error = "the subscriber never matched"
        else:
            ticks.next = clock.now()
            for k in range(total):
                for path in ("rthm", "raw") if rthm_first[k] else ("raw", "rthm"):
                    ticks.wait(stop)
                    if stop.is_set():
                        break
                    if path == "rthm":
                        t = clock.now()
                        payload = messages.encode("state", seq=k, t=t, **STATE_VALUES)
                        encode_time.append(clock.now() - t)
                        pub_rthm.put(payload)
                    else:
                        t = clock.now()
                        buf = raw[k]
                        struct.pack_into(">d", buf, offsets[k], t)
                        data = bytes(buf)
                        patch_time.append(clock.now() - t)
                        pub_raw.put(data)
                    sent[path] += 1
                if stop.is_set():
                    break
            stop.wait(0.3)  # let the last messages leave before the session closes
        pub_rthm.undeclare()
        pub_raw.undeclare()
    _write_json(spec["result"], {"sent": sent, "overruns": ticks.overruns,
                                 "encode_time": encode_time, "patch_time": patch_time,
                                 "error": error})
    return 0


def _loop_config(rate: float) -> Any:
    from rthm.cases import resolve

    period = 1.0 / rate
    return resolve("fixed_sine", [f"loop.period={period!r}",
                                  f"loop.computation_delay={period / 2!r}"])[1]


def _service_args(spec: dict[str, Any]) -> tuple[Any, Any]:
    from rthm.transport.bus import ServiceSettings

    settings = ServiceSettings(rig=spec["rig"], epoch=float(spec["epoch"]),
                               out=spec.get("out", "."), zenoh=_zenoh_settings(spec),
                               priority=int(spec.get("priority", 0)))
    return settings, _loop_config(float(spec["rate"]))


def _report(service: Any) -> dict[str, Any]:
    return {"counters": dict(service.counters), "state": service.state,
            "inboxes": {k: v.counters() for k, v in service.inboxes.items()}}


def _instrumented(base: type[Service], spec: dict[str, Any]) -> Service:
    """A real service that signals readiness and writes its counters when it closes."""

    class Instrumented(base):
        def setup(self) -> None:
            super().setup()
            _touch(spec["ready"])

        def close(self) -> None:
            super().close()
            _write_json(spec["result"], _report(self))

    return Instrumented(*_service_args(spec))


def _loop_estimation(spec: dict[str, Any]) -> Service:
    from rthm.services.estimation import EstimationService

    return _instrumented(EstimationService, spec)


def _loop_actuation(spec: dict[str, Any]) -> Service:
    from rthm.services.actuation import ActuationService

    return _instrumented(ActuationService, spec)


def _loop_logger(spec: dict[str, Any]) -> Service:
    from rthm.services.logger import LoggerService

    class Logger(LoggerService):
        def setup(self) -> None:
            super().setup()
            _touch(spec["ready"])

        def close(self) -> None:
            error = ""
            try:
                super().close()
            except Exception as exc:  # reported to the parent, which fails the benchmark
                error = repr(exc)
            writer = getattr(self, "writer", None)
            _write_json(spec["result"], {"stats": writer.stats() if writer else {},
                                         "error": error or ("" if writer else "no writer")})

    return Logger(*_service_args(spec))


def _loop_sensing(spec: dict[str, Any]) -> Service:
    from rthm.cases import initial_tension
    from rthm.rig.interface import rest_position
    from rthm.transport.bus import Deadlines, Service

    class Sensing(Service):
        """Stand-in for the rig and sensing services (see the module docstring)."""

        name = "sensing"

        def setup(self) -> None:
            c = self.config
            self.publisher("state")
            self.publisher("control")
            self.commands = self.subscribe("motor_cmd", history=4096)
            self.period = c.loop.period
            tension = initial_tension(c)
            self.values = {"x_us": rest_position(c.rig, tension, attached=True),
                           "force_meas": tension, "theta_M": tension * c.rig.r / c.rig.k_s,
                           "period": self.period}
            self.phase = "warmup"
            self.warmup_until = self.clock.now() + float(spec["warmup_timeout"])
            self.armed_at: float | None = None
            self.go_at: float | None = None  # when the parent said everyone is subscribed
            self.last_arm = -math.inf
            self.samples: list[float] = []  # deadline t of every measured sample
            self.arrivals: dict[float, float] = {}  # t → rig time its motor_cmd arrived
            self.n = int(spec["samples"])
            self.drain_until = math.inf
            self.start_overruns = self.start_lateness = 0
            self.end_overruns = self.end_lateness = 0
            self.error = ""
            self.ticks = Deadlines(self.clock, self.period)
            self.state = "running"
            _touch(spec["ready"])

        def loop_once(self) -> bool:
            t = self.ticks.wait(self.stop)
            if self.stop.is_set():
                return False
            if self.phase != "drain":
                theta_e = 1e-3 * math.sin(math.pi * t)  # a slow wheel motion
                self.publish("state", t, theta_e=theta_e, **self.values)
                if self.phase == "measure":
                    self.samples.append(t)
                    if len(self.samples) >= self.n:
                        self.phase = "drain"
                        self.end_overruns = self.ticks.overruns
                        self.end_lateness = len(self.ticks.lateness)
                        self.drain_until = self.clock.now() + 0.3 + 50 * self.period
            for msg, arrived in self.commands.drain():
                self.arrivals[msg["t"]] = arrived - self.clock.epoch
                if self.armed_at is None and msg["state"] == "armed":
                    self.armed_at = t
            if self.phase == "warmup":
                if self.go_at is None and Path(spec["go"]).exists():
                    self.go_at = t
                if self.armed_at is None:
                    if self.commands.received and t - self.last_arm >= 0.2:
                        self.publish("control", t, command="arm", source="bench", run="")
                        self.last_arm = t
                elif self.go_at is not None and \
                        t - max(self.armed_at, self.go_at) >= float(spec["settle"]):
                    self.phase = "measure"
                    self.start_overruns = self.ticks.overruns
                    self.start_lateness = len(self.ticks.lateness)
                if self.phase == "warmup" and t > self.warmup_until:
                    self.error = (f"not armed and started within {spec['warmup_timeout']} s "
                                  f"(armed: {self.armed_at is not None}, "
                                  f"go: {self.go_at is not None})")
                    return False
            elif self.phase == "drain" and self.clock.now() >= self.drain_until:
                return False
            self.counters["overruns"] = self.ticks.overruns
            return True

        def serve(self) -> int:
            code = super().serve()
            if spec.get("ends_process"):  # in a group: the measurement is over for all
                os.kill(os.getpid(), signal.SIGTERM)
            return code

        def close(self) -> None:
            if not hasattr(self, "ticks"):
                _write_json(spec["result"], {"error": "setup failed"})
                return
            samples = self.samples
            if not self.error and len(samples) < self.n:
                self.error = "stopped before the measurement ended"
            latency = [self.arrivals[t] - t for t in samples if t in self.arrivals]
            _write_json(spec["result"], {
                **_report(self), "error": self.error, "samples": len(samples),
                "window": [samples[0], samples[-1]] if samples else [],
                "latency": latency,
                "lateness": self.ticks.lateness[self.start_lateness:self.end_lateness],
                "overruns": self.end_overruns - self.start_overruns,
                "overruns_total": self.ticks.overruns,
            })

    return Sensing(*_service_args(spec))


def _loop_rigside(spec: dict[str, Any]) -> int:
    """Sensing stand-in, estimation and actuation in one process
    (:func:`rthm.transport.bus.run_group`); the stand-in ends the group when its measurement is
    done."""
    from rthm.transport.bus import run_group

    members = [_SERVICES[m["role"]](m) for m in spec["members"]]
    return run_group(members)


def _log_source(spec: dict[str, Any]) -> int:
    """Publishes ``state`` messages on several keys at one rate, one ``seq`` per key."""
    import zenoh

    from rthm.transport import messages
    from rthm.transport.bus import Deadlines, RigClock, install_signal_handlers

    stop = threading.Event()
    install_signal_handlers(stop)
    clock = RigClock(spec["epoch"])
    keys: list[str] = list(spec["keys"])
    seq = dict.fromkeys(keys, 0)
    error = ""
    with zenoh.open(_zenoh_settings(spec).zenoh_config()) as session:
        pubs = [session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK,
                                          express=True) for k in keys]
        ticks = Deadlines(clock, 1.0 / float(spec["rate"]))
        _touch(spec["ready"])
        if not _wait_matching(pubs, stop, timeout=STARTUP):
            error = "the logger never matched"
        else:
            ticks.next = clock.now()
            end = clock.now() + float(spec["duration"])
            while not stop.is_set():
                t = ticks.wait(stop)
                if stop.is_set() or t >= end:
                    break
                for key, pub in zip(keys, pubs, strict=True):
                    pub.put(messages.encode("state", seq=seq[key], t=t, **STATE_VALUES))
                    seq[key] += 1
            stop.wait(0.3)  # let the last messages leave before the session closes
        for pub in pubs:
            pub.undeclare()
    _write_json(spec["result"], {"published": seq, "overruns": ticks.overruns, "error": error})
    return 0


def _runner(make: Callable[[dict[str, Any]], Service]) -> Callable[[dict[str, Any]], int]:
    """The child role that builds one service and runs it in its own process."""
    return lambda spec: int(make(spec).run())


_SERVICES = {
    "loop_estimation": _loop_estimation,
    "loop_actuation": _loop_actuation,
    "loop_logger": _loop_logger,
    "loop_sensing": _loop_sensing,
}
_ROLES: dict[str, Callable[[dict[str, Any]], int]] = {
    "hop_subscriber": _hop_subscriber,
    "hop_publisher": _hop_publisher,
    "log_source": _log_source,
    "loop_rigside": _loop_rigside,
    **{role: _runner(make) for role, make in _SERVICES.items()},
}


def child_main(argv: Sequence[str]) -> int:
    """``python -m rthm.tools.bench_latency SPEC.json``: run one child role."""
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    spec = json.loads(Path(argv[0]).read_text())
    role = _ROLES.get(spec.get("role", ""))
    if role is None:
        print(f"rthm bench latency: unknown child role {spec.get('role')!r}", file=sys.stderr)
        return 2
    return role(spec)


# --- measurements (parent side) ------------------------------------------------------------


def _fresh(folder: Path) -> Path:
    if folder.exists():
        shutil.rmtree(folder)  # only this measurement's own working folder
    folder.mkdir(parents=True)
    return folder


def _hub() -> tuple[str, list[str]]:
    return f"tcp/127.0.0.1:{_free_port()}", ["tcp/127.0.0.1:0"]


def measure_hop(plan: Plan, work: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Per-hop one-way latency, rthm codec + bus vs raw Zenoh (see the module docstring)."""
    hub, own = _hub()
    total = plan.hop_warmup + plan.hop_n
    common = {"rig": RIG, "epoch": time.monotonic(), "key_rthm": f"rthm/{RIG}/state",
              "key_raw": f"rthm/{RIG}/raw_state"}
    duration = 2 * total / plan.hop_rate
    with Children(_fresh(work)) as kids:
        kids.spawn("subscriber", "hop_subscriber", listen=[hub], connect=[], expected=total,
                   timeout=duration + 2 * STARTUP, **common)
        kids.spawn("publisher", "hop_publisher", listen=own, connect=[hub], total=total,
                   rate=plan.hop_rate, seed=plan.seed, **common)  # waits for the match
        kids.wait_exit("publisher", timeout=duration + 2 * STARTUP)
        kids.stop("subscriber", wait=2.0)
        pub, sub = kids.result("publisher"), kids.result("subscriber")
    samples = {p: np.asarray(sub[p][plan.hop_warmup:], dtype=float) for p in ("rthm", "raw")}
    stats = {p: percentiles(samples[p]) for p in samples}
    ratio = {q: stats["rthm"][q] / stats["raw"][q] if stats["raw"][q] > 0 else math.nan
             for q in ("p50", "p90", "p99")}
    figures = {
        "n": plan.hop_n, "rate": plan.hop_rate, "warmup": plan.hop_warmup,
        "sent": pub["sent"], "received": {p: len(sub[p]) for p in ("rthm", "raw")},
        "publisher_overruns": pub["overruns"], "inbox": sub["inbox"],
        "rthm": stats["rthm"], "raw": stats["raw"], "ratio": ratio, "codec": codec_costs(),
        "codec_in_run": {"encode": percentiles(pub["encode_time"][plan.hop_warmup:]),
                         "inbox_put": percentiles(sub["put_time"][plan.hop_warmup:]),
                         "raw_patch": percentiles(pub["patch_time"][plan.hop_warmup:]),
                         "raw_parse": percentiles(sub["parse_time"][plan.hop_warmup:])},
    }
    return figures, samples


def measure_loop(plan: Plan, rate: float, duration: float, work: Path, *,
                 colocated: bool = False, priority: int = 0) -> tuple[dict[str, Any], np.ndarray]:
    """Sample deadline → motor_cmd arrival through estimation and actuation, logger running;
    ``colocated``: the three in one process (``sensing+estimation+actuation``); ``priority``:
    their SCHED_FIFO priority (the logger keeps the normal scheduler)."""
    hub, own = _hub()
    samples = max(round(duration * rate), 1)
    common = {"rig": RIG, "epoch": time.monotonic(), "rate": rate}
    loop_common = {**common, "priority": priority}
    with Children(_fresh(work)) as kids:
        go = work / "go"  # sensing measures only once the others are subscribed
        kids.spawn("logger", "loop_logger", listen=[hub], connect=[], out=str(work), **common)
        sensing_spec = {"samples": samples, "settle": plan.loop_settle,
                        "warmup_timeout": 2 * STARTUP, "go": str(go)}
        names = ("sensing", "estimation", "actuation")
        if colocated:
            members = [{"role": f"loop_{n}", "name": n, "ready": str(kids._path(n, "ready")),
                        "result": str(kids._path(n, "result.json")), "listen": own,
                        "connect": [hub], **loop_common,
                        **(sensing_spec | {"ends_process": True} if n == "sensing" else {})}
                       for n in names]
            kids.spawn("rigside", "loop_rigside", members=members)
            kids.hosts.update({n: "rigside" for n in names})
            kids.wait_ready("logger", "estimation", "actuation", timeout=STARTUP)
            _touch(go)
            kids.wait_exit("rigside", timeout=duration + 3 * STARTUP)
        else:
            for name in ("estimation", "actuation"):
                kids.spawn(name, f"loop_{name}", listen=own, connect=[hub], **loop_common)
            kids.spawn("sensing", "loop_sensing", listen=own, connect=[hub], **sensing_spec,
                       **loop_common)
            kids.wait_ready("logger", "estimation", "actuation", timeout=STARTUP)
            _touch(go)
            kids.wait_exit("sensing", timeout=duration + 3 * STARTUP)
            kids.stop("actuation", "estimation")
        kids.stop("logger", wait=0.0)
        sensing, estimation, actuation = (kids.result(n) for n in names)
        logger = kids.result("logger")["stats"]
    latency = np.asarray(sensing["latency"], dtype=float)
    t0, t1 = sensing["window"]
    from rthm.logs.tools import read_log

    streams = read_log(logger["files"])
    in_window: dict[str, int] = {}  # distinct sample times t of the measured window
    for name in ("state", "predicted", "motor_cmd"):
        logged = streams.get(f"rthm/{RIG}/{name}")
        t = np.zeros(0) if logged is None else np.asarray(logged.fields["t"], dtype=float)
        in_window[name] = int(np.unique(t[(t >= t0) & (t <= t1)]).size)
    figures = {
        "rate": rate, "period": 1.0 / rate, "samples": sensing["samples"],
        "answered": int(latency.size), "unanswered": sensing["samples"] - int(latency.size),
        "latency": percentiles(latency), "lateness": percentiles(sensing["lateness"]),
        "overruns": sensing["overruns"],
        "conflated": {"estimation": in_window["state"] - in_window["predicted"],
                      "actuation": in_window["predicted"] - in_window["motor_cmd"]},
        "gaps": {"estimation/state": estimation["inboxes"]["state"]["gaps"],
                 "actuation/predicted": actuation["inboxes"]["predicted"]["gaps"],
                 "sensing/motor_cmd": sensing["inboxes"]["motor_cmd"]["gaps"]},
        "logger": {"gaps": logger["gaps"], "dropped": logger["dropped"],
                   "state_published": sensing["samples"], "state_logged": in_window["state"],
                   "window": in_window,
                   "files": logger["files"]},
    }
    return figures, latency


def measure_logger(plan: Plan, work: Path) -> dict[str, Any]:
    """``log_streams`` × ``log_rate`` for ``log_duration`` s into a logger process."""
    hub, own = _hub()
    keys = [f"rthm/{RIG}/bench/s{i:02d}" for i in range(plan.log_streams)]
    common = {"rig": RIG, "epoch": time.monotonic(), "rate": plan.log_rate}
    groups = [keys[j::plan.log_processes] for j in range(plan.log_processes)]
    names = [f"source{j}" for j in range(plan.log_processes)]
    with Children(_fresh(work)) as kids:
        kids.spawn("logger", "loop_logger", listen=[hub], connect=[], out=str(work), **common)
        for name, group in zip(names, groups, strict=True):
            kids.spawn(name, "log_source", listen=own, connect=[hub], keys=group,
                       duration=plan.log_duration, **common)
        for name in names:
            kids.wait_exit(name, timeout=plan.log_duration + 2 * STARTUP)
        time.sleep(0.5)  # the last samples reach the logger's queue before it is stopped
        kids.stop("logger")
        sources = [kids.result(n) for n in names]
        stats = kids.result("logger")["stats"]
    published = {k: n for s in sources for k, n in s["published"].items()}
    figures = logger_loss(published, count_logged(stats["files"], keys))
    figures.update({
        "streams": plan.log_streams, "rate": plan.log_rate, "duration": plan.log_duration,
        "processes": plan.log_processes, "dropped": stats["dropped"],
        "planned": plan.log_streams * round(plan.log_rate * plan.log_duration),
        "gaps": sum(stats["gaps"].get(k, 0) for k in keys),
        "source_overruns": [s["overruns"] for s in sources], "files": stats["files"],
    })
    return figures


# --- report --------------------------------------------------------------------------------


def loop_key(rate: float, layout: str, priority: int) -> str:
    return (f"loop_{rate:g}hz" + ("_colocated" if layout == "colocated" else "")
            + (f"_fifo{priority}" if priority > 0 else ""))


def loop_title(lp: dict[str, Any]) -> str:
    where = ("sensing+estimation+actuation in one process" if lp["layout"] == "colocated"
             else "one process per stage")
    fifo = f", SCHED_FIFO {lp['priority']}" if lp["priority"] > 0 else ""
    return f"loop {lp['rate']:g} Hz ({where}{fifo})"


def fifo_allowed(priority: int) -> bool:
    """Whether this process may use SCHED_FIFO (tried on a throwaway thread)."""
    ok: list[bool] = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            ok.append(True)
        except (OSError, AttributeError):
            ok.append(False)

    th = threading.Thread(target=attempt)
    th.start()
    th.join()
    return bool(ok and ok[0])


def _ms(x: float | None) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x * 1e3:.3f}"


def _us(x: float | None) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{x * 1e6:.1f}"


def _row(name: str, p: dict[str, Any], notes: str) -> str:
    return (f"| {name} | {p['n']} | {_ms(p['p50'])} | {_ms(p['p90'])} | {_ms(p['p99'])} | "
            f"{_ms(p.get('p999'))} | {_ms(p['max'])} | {notes} |")


def targets(figures: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The summary line and met/not met of each target."""
    out: dict[str, dict[str, Any]] = {}
    hop = figures["hop"]
    ratio = hop["ratio"]["p50"]
    met = bool(math.isfinite(ratio) and ratio <= HOP_TARGET)
    out["hop_ratio_p50"] = {
        "value": ratio, "target": HOP_TARGET, "met": met,
        "summary": f"hop: rthm/raw at p50 = {ratio:.2f} ({_ms(hop['rthm']['p50'])} ms vs "
                   f"{_ms(hop['raw']['p50'])} ms, of which encode + Inbox.put "
                   f"{_us(hop['codec_in_run']['encode']['p50'])} + "
                   f"{_us(hop['codec_in_run']['inbox_put']['p50'])} µs; target <= "
                   f"{HOP_TARGET}): {'met' if met else 'NOT met'}",
    }
    for lp in figures["loop"]:
        lost = (sum(lp["gaps"].values()) + sum(lp["logger"]["gaps"].values())
                + lp["logger"]["dropped"] + lp["logger"]["state_published"]
                - lp["logger"]["state_logged"])
        p99 = lp["latency"]["p99"]
        limit = LOOP_TARGETS.get(lp["rate"], lp["period"])
        met = bool(math.isfinite(p99) and p99 <= limit and lost == 0)
        out[lp["key"]] = {
            "value": p99, "target": limit, "met": met,
            "summary": f"{loop_title(lp)}: sample -> motor_cmd p50 "
                       f"{_ms(lp['latency']['p50'])} ms, p99 {_ms(p99)} ms, {lp['overruns']} "
                       f"overruns, {lost} messages lost, {lp['unanswered']} of "
                       f"{lp['samples']} samples conflated (target: p99 <= {_ms(limit)} ms, "
                       f"none lost): {'met' if met else 'NOT met'}",
        }
    lg = figures["logger"]
    met = lg["lost_total"] == 0 and lg["dropped"] == 0
    out["logger_lost"] = {
        "value": lg["lost_total"], "target": 0, "met": met,
        "summary": f"logger {lg['streams']} x {lg['rate']:g} Hz x {lg['duration']:g} s: "
                   f"{lg['lost_total']} lost of {lg['published_total']}, writer dropped "
                   f"{lg['dropped']} (target 0): {'met' if met else 'NOT met'}",
    }
    return out


def markdown(figures: dict[str, Any]) -> list[str]:
    hop = figures["hop"]
    codec = hop["codec"]
    lines = [
        f"rthm bench latency{' (quick)' if figures['quick'] else ''}: loopback, peer mode, "
        f"{figures['host']['cpus']} CPUs, load {figures['host']['loadavg_start']:.2f}",
        "",
        "| measurement | n | p50 [ms] | p90 [ms] | p99 [ms] | p99.9 [ms] | max [ms] | notes |",
        "|---|---|---|---|---|---|---|---|",
        _row("hop rthm: encode → put → Inbox.put", hop["rthm"],
             f"received {hop['received']['rthm']}/{hop['sent']['rthm']} incl. warm-up, "
             f"inbox gaps {hop['inbox']['gaps']}; encode + Inbox.put p50 "
             f"{_us(hop['codec_in_run']['encode']['p50'])} + "
             f"{_us(hop['codec_in_run']['inbox_put']['p50'])} µs in the run, "
             f"{_us(codec['encode'])} + {_us(codec['inbox_put'])} µs in a hot loop; "
             f"{codec['payload_bytes']} B"),
        _row("hop raw Zenoh, same bytes", hop["raw"],
             f"received {hop['received']['raw']}/{hop['sent']['raw']} incl. warm-up; "
             f"patch + unpack of t p50 {_us(hop['codec_in_run']['raw_patch']['p50'])} + "
             f"{_us(hop['codec_in_run']['raw_parse']['p50'])} µs; rthm/raw p50 "
             f"{hop['ratio']['p50']:.2f}, p90 {hop['ratio']['p90']:.2f}, "
             f"p99 {hop['ratio']['p99']:.2f}"),
    ]
    for lp in figures["loop"]:
        g = lp["gaps"]
        lg = lp["logger"]
        lines.append(_row(
            f"{loop_title(lp)}: deadline → motor_cmd", lp["latency"],
            f"{lp['unanswered']} of {lp['samples']} unanswered (conflated by estimation "
            f"{lp['conflated']['estimation']}, actuation {lp['conflated']['actuation']}), "
            f"{lp['overruns']} overruns "
            f"(wake-up p99 {_ms(lp['lateness']['p99'])} ms), seq gaps estimation "
            f"{g['estimation/state']} / actuation {g['actuation/predicted']} / sensing "
            f"{g['sensing/motor_cmd']}, logger gaps {sum(lg['gaps'].values())} dropped "
            f"{lg['dropped']} state {lg['state_logged']}/{lg['state_published']}"))
    lg = figures["logger"]
    lines += [
        "",
        "| logger load | published | logged | lost | duplicates | writer dropped | seq gaps "
        "| source overruns |",
        "|---|---|---|---|---|---|---|---|",
        f"| {lg['streams']} streams x {lg['rate']:g} Hz x {lg['duration']:g} s "
        f"({lg['processes']} processes) | {lg['published_total']} of {lg['planned']} | "
        f"{lg['logged_total']} | "
        f"{lg['lost_total']} | {sum(lg['duplicates'].values())} | {lg['dropped']} | "
        f"{lg['gaps']} | {', '.join(str(o) for o in lg['source_overruns'])} |",
        "",
        *(t["summary"] for t in figures["targets"].values()),
        *(f"not measured: {why}" for why in figures.get("skipped", [])),
    ]
    return lines


def histogram(path: Path, hop: dict[str, np.ndarray],
              loops: list[tuple[str, float, np.ndarray]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, NullFormatter

    fig, axes = plt.subplots(1, 1 + len(loops), figsize=(5 * (1 + len(loops)), 4))
    panels = [("one hop: rthm vs raw Zenoh", [("rthm", hop["rthm"]), ("raw", hop["raw"])],
               math.nan)]
    panels += [(title.replace(" (", "\n("), [("deadline → motor_cmd", x)], period)
               for title, period, x in loops]
    for ax, (title, series, period) in zip(np.atleast_1d(axes), panels, strict=True):
        if math.isfinite(period):
            ax.axvline(period * 1e3, color="grey", linestyle="--", label="one period")
        finite = [x[np.isfinite(x) & (x > 0)] for _, x in series]
        values = np.concatenate(finite) if finite else np.zeros(0)
        if values.size:
            bins = np.geomspace(values.min(), values.max() * 1.001 + 1e-9, 60) * 1e3
            for (label, _), x in zip(series, finite, strict=True):
                ax.hist(x * 1e3, bins=bins, histtype="step", label=f"{label} (n={x.size})")
            ax.set_xscale("log")
        ax.set_yscale("log")
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
            axis.set_minor_formatter(NullFormatter())
        ax.set_title(title)
        ax.set_xlabel("latency [ms]")
        ax.set_ylabel("messages")
        ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    """``rthm bench latency [--out DIR] [--quick]``."""
    from importlib import metadata

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plan = QUICK if args.quick else FULL
    work = out / "latency"
    figures: dict[str, Any] = {
        "quick": bool(args.quick), "plan": asdict(plan),
        "host": {"cpus": os.cpu_count(), "python": platform.python_version(),
                 "zenoh": metadata.version("eclipse-zenoh"),
                 "loadavg_start": os.getloadavg()[0]},
    }
    w0 = time.monotonic()
    try:
        m0 = time.monotonic()
        figures["hop"], hop_samples = measure_hop(plan, work / "hop")
        figures["hop"]["wall"] = time.monotonic() - m0
        figures["loop"] = []
        loop_samples = []
        figures["skipped"] = []
        for rate, duration, layout, priority in plan.loops:
            key = loop_key(rate, layout, priority)
            if priority > 0 and not fifo_allowed(priority):
                figures["skipped"].append(f"{key}: SCHED_FIFO not permitted here (needs root "
                                          "or CAP_SYS_NICE)")
                continue
            m0 = time.monotonic()
            lp, x = measure_loop(plan, rate, duration, work / key,
                                 colocated=layout == "colocated", priority=priority)
            lp.update(key=key, layout=layout, priority=priority, wall=time.monotonic() - m0)
            figures["loop"].append(lp)
            loop_samples.append((loop_title(lp), 1.0 / rate, x))
        m0 = time.monotonic()
        figures["logger"] = measure_logger(plan, work / "logger")
        figures["logger"]["wall"] = time.monotonic() - m0
    except RuntimeError as exc:
        print(f"rthm bench latency: error: {exc}", file=sys.stderr)
        return 1
    figures["host"]["loadavg_end"] = os.getloadavg()[0]
    figures["wall"] = time.monotonic() - w0
    figures["targets"] = targets(figures)
    lines = markdown(figures)
    (out / "latency.json").write_text(
        json.dumps(_jsonable(figures), indent=2, allow_nan=False) + "\n")
    (out / "latency.md").write_text("\n".join(lines) + "\n")
    histogram(out / "latency.png", hop_samples, loop_samples)
    print("\n".join(lines))
    print(f"\nwrote {out / 'latency.json'}, {out / 'latency.md'}, {out / 'latency.png'} "
          f"({figures['wall']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(child_main(sys.argv[1:]))
