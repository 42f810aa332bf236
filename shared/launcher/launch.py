"""``rthm launch``: start a deployment's services on this host, run a case, collect outputs.

The deployment is :mod:`rthm.launcher.deployment`'s, the collection of the log into a result
:mod:`rthm.launcher.collect`'s.
The orchestrating launcher waits until every service of the deployment (on any host) has
declared its liveliness token and runs its configuration, then picks the rig clock's epoch
(:data:`PREROLL` ahead) and gives it to its host's services, which only then set up; it arms
once all are set up, starts at rig time 0, stops after the case's duration, and builds the
same outputs as ``rthm run`` from the logger's MCAP file. With ``--console`` it serves the
operator console (:mod:`rthm.launcher.console`) and, unless ``--auto-start``, arms and starts
when the operator says so there: the test's time 0 is the start, wherever it falls on the rig
clock (the ``t`` of the start command, which the substructure and the collection read). A
launcher on another host
(``--host NAME``) starts its services and ends them when the orchestrator stops the test. If
a service dies or never appears, everything is stopped and the launcher exits non-zero
naming it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
import tomllib
from collections import deque
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

from rthm.config import Config, ConfigError, to_toml
from rthm.launcher.collect import collect
from rthm.launcher.deployment import (
    Deployment,
    Host,
    check_ports,
    load_deployment,
    service_settings,
)
from rthm.launcher.processes import Processes
from rthm.rig.hardware import VIRTUAL, calibration_overrides
from rthm.transport import messages
from rthm.transport.bus import (
    LAUNCHER_ENV,
    OVERRUNS_KEPT,
    SHUTDOWN_MARGIN,
    ServiceSettings,
    ZenohSettings,
    take,
    write_epoch,
)
from rthm.transport.roles import SAFETY_ORDER
from rthm.transport.security import access_policy, check_folder

CONFIG_WAIT = 5.0  # s a service may take to answer its configuration query, token seen
PLAIN_EVERY = 10.0  # s between the plain status lines when standard error is not a terminal
WAIT_EVERY = 3.0  # s between the start-up lines while services are still missing
CAUSE_WAIT = 2.0  # s the launcher waits, after the actuation went safe, for a dying service
PREROLL = 3.0
"""s from the epoch's choice (every service up) to rig time 0 on the virtual rig: the services
of the rig host set up in the first 2 s (arm at rig time -1 s), then the loop runs a second
before the start; hardware adds its answer timeouts (:meth:`Launcher.preroll`)."""
ARM_AT = -1.0  # rig time of the arm [s]
ARM_SETTLE = 1.0  # s an operator's arm holds the initial tension before a start is taken
DRAIN_EVERY = 0.01  # s between the reads of the launcher's stream channels
DRAIN_MOST = 64  # messages read of one channel per read
AUTO_LINGER = 60.0  # s an --auto-start console stays up after the run while a page watches
WATCHED = 5.0  # s since a page's last poll for it to count as watching
OPERATOR_WATCHED = 120.0  # the same in operator mode (a background tab polls seldom)
DEAD_MAN = 15.0  # s an armed rig waits for Start with no console page polling before it stops


def service_file(
    out: Path, name: str, dep: Deployment, host: Host, config: Config, epoch: float,
    extra: dict[str, Any], run: str = "", epoch_file: str = "",
) -> Path:
    service = {"rig": dep.rig, "epoch": epoch, "epoch_file": epoch_file, "out": str(out),
               "run": run,
               **extra.get("*", {}), **extra.get(name, {})}
    zen = {
        "mode": dep.mode,
        "connect": [host.connect or dep.hub],
        "listen": [host.listen] if dep.mode == "peer" else [],
        "lease": dep.lease,
        **dep.tls(dep.process_of(name)),
    }
    tables: dict[str, Any] = {"service": service, "zenoh": zen}
    if name == "rig" and dep.hardware != VIRTUAL:
        tables["hardware"] = dataclasses.asdict(dep.hardware)
    text = to_toml(tables, comments=False) + to_toml(config.to_dict())
    path = out / "services" / f"{name}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


class Interrupted(Exception):
    """The launcher was told to stop (SIGINT, SIGTERM): the test ends, the rig made safe."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


LAUNCHER_TOKEN = "launcher"
"""``rthm/<rig>/launcher/<host>``: the liveliness token of each host's launcher (not under
``health/``: a launcher is not one of the deployment's services)."""


def cpu_steal() -> float | None:
    """CPU time the hypervisor has taken from this virtual machine since boot, summed over its
    CPUs [s] (``/proc/stat``'s steal column); None where there is none to read."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


class StealMeter:
    """The CPU time the host took from this machine in each second of a test, on the rig
    clock: in a virtual machine over its CPU quota every CPU stops for tens of milliseconds at a
    time, whatever the priorities inside it, and the loop's latency shows it. Measured beside
    the test so that a report can tell such spikes from the loop's own."""

    PERIOD = 1.0  # s

    def __init__(self, clock: Any) -> None:
        self.clock = clock
        self.seconds: list[tuple[float, float]] = []  # (rig time at the end, stolen [s])
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="steal", daemon=True)

    def start(self) -> None:
        if cpu_steal() is not None:
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2 * self.PERIOD)

    def _run(self) -> None:
        last = cpu_steal()
        while not self._stop.wait(self.PERIOD):
            now = cpu_steal()
            if now is None or last is None:
                return
            self.seconds.append((self.clock(), max(0.0, now - last)))
            last = now

    def kpis(self, latency_t: np.ndarray, latency: np.ndarray,
             duration: float) -> dict[str, Any] | None:
        """Stolen time over the test (rig time 0 to ``duration``) and how many latency spikes
        (beyond five times the median) fell in a second the host stole from, or within
        ``SPIKE_REACH`` of one; None with no measurement."""
        # the seconds that began before the end of the test
        inside = [(t, s) for t, s in self.seconds if 0.0 < t < duration + self.PERIOD]
        if not inside:
            return None
        ends = np.array([t for t, _ in inside])
        stolen = np.array([s for _, s in inside])
        spikes = latency_t[latency > 5.0 * np.median(latency)] if latency.size else latency_t
        hit = 0
        for t in spikes:
            # the seconds (ends - PERIOD, ends] that overlap [t - SPIKE_REACH, t]: a round
            # trip reported at t went through the SPIKE_REACH before it
            overlap = (ends > t - SPIKE_REACH) & (ends - self.PERIOD <= t)
            hit += bool(np.any(stolen[overlap] > STOLEN))
        return {"total": float(stolen.sum()), "seconds": int(np.sum(stolen > STOLEN)),
                "max_per_second": float(stolen.max()), "spikes": int(spikes.size),
                "spikes_in_stolen_seconds": hit}


STOLEN = 0.005  # s in a second: a second the host took CPU time from (above the counter's tick)
SPIKE_REACH = 0.1  # s before a spike's sample time that its round trip can have been held up


class Launcher:
    """Runs one host's share of a deployment; orchestrates the test on the orchestrator."""

    def __init__(
        self, dep: Deployment, host: str, config: Config, out: Path, *,
        startup: float = 20.0, service_settings: dict[str, Any] | None = None,
        status_line: bool | None = None, lock_fd: int | None = None,
    ) -> None:
        self.lock_fd = lock_fd
        if host not in dep.hosts:
            raise ConfigError(f"--host {host!r} is not in the deployment "
                              f"(hosts: {', '.join(dep.hosts)})")
        self.dep, self.host, self.config, self.out = dep, dep.hosts[host], config, out
        if dep.certs is not None:  # this host's identities, before anything starts
            check_folder(dep.certs, ["+".join(m) for m in self.host.processes]
                         + ["router" if host == dep.orchestrator else "launcher"])
        self.orchestrating = host == dep.orchestrator
        self.startup = startup
        self.extra = service_settings or {}
        self.children = Processes()
        self.procs = self.children.procs  # name (members joined by +) → process
        self.status_line = sys.stderr.isatty() and not os.environ.get("CI") \
            if status_line is None else status_line
        self.alive: set[str] = set()
        self.lost: list[str] = []
        self._lock = threading.Lock()
        self.stopped = threading.Event()
        self.latest: dict[str, dict[str, Any]] = {}
        self._plain_at = -math.inf  # rig time of the last plain status line
        self.control_seq = 0
        # the run's id: the services of this host refuse an arm or start of another run
        self.run_id = f"{int(time.time())}-{os.getpid()}"
        self.source = f"orchestrator@{host}" if host == dep.orchestrator else f"launcher@{host}"
        self.foreign_stop: str | None = None  # a stop or estop someone else sent
        self.orchestrator_seen = threading.Event()
        self.orchestrator_gone = threading.Event()  # its launcher's token went away
        self.problem: str | None = None  # what ended the test early
        self.ended_at = math.nan  # test time of that end
        # the operator console (rthm.launcher.console), when one is served
        self.console: Any = None
        self.operator = False  # arm and start wait for the operator's word at the console
        self.case = ""
        self.t0 = math.inf  # rig time of the start: test time 0 (inf before it)
        self.armed_at = math.inf
        self.phase = "starting"
        self.events: deque[tuple[float, str]] = deque(maxlen=200)
        self.requests: deque[str] = deque()  # arm / start from the console, in order
        self.console_estop: str | None = None  # "who at when" of an E-STOP at the console
        self.early_stop: str | None = None  # who stopped the test early at the console
        self.report_name = ""
        self.verdict: list[str] = []
        self._control_pub: Any = None
        self._control_lock = threading.Lock()
        self.t_end = math.nan  # test time the test ended at (the stop or e-stop)
        self.overruns: dict[str, dict[str, Any]] = {}  # the loops' overruns in the test
        self.epoch = math.inf  # the rig clock's epoch, once chosen (_orchestrate)

    # -- processes -------------------------------------------------------------------------
    def _spawn(self, members: tuple[str, ...], paths: list[Path]) -> None:
        name = "+".join(members)
        logs = self.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        if len(members) == 1:
            argv = ["-m", f"rthm.services.{name}", "--config", str(paths[0])]
        else:
            argv = ["-m", "rthm.cli", "service", name,
                    *(a for path in paths for a in ("--config", str(path)))]
        # its own session, so that a Ctrl-C at the terminal reaches only this launcher, which
        # stops the services in their safe order; bound to this launcher's life all the same
        # (rthm.transport.bus.bind_to_launcher: a SIGKILLed launcher leaves no service behind)
        self.children.spawn(
            name, argv, logs / f"{name}.log", start_new_session=True,
            env={**os.environ, LAUNCHER_ENV: str(os.getpid())},
            # the --out folder's lock: held until the last service is gone, too
            pass_fds=(self.lock_fd,) if self.lock_fd is not None else (),
        )

    def _process_of(self, service: str) -> str | None:
        """The key in :attr:`procs` of the process running ``service`` on this host."""
        for name in self.procs:
            if service in name.split("+"):
                return name
        return None

    def _grace(self, process: str | None) -> float:
        """s a process may take to shut down before it forces itself out (rthm.transport.bus), plus
        a second: the launcher waits that long before it kills it."""
        if process is None:
            return 0.0
        timeouts = [float(self.extra.get(m, {}).get("stop_timeout", ServiceSettings.stop_timeout))
                    for m in process.split("+")]
        return sum(timeouts) + SHUTDOWN_MARGIN + 1.0

    def _log_tail(self, name: str) -> str:
        """What a service that died said last about why: its last ERROR record (the last line
        of its traceback, if one follows), not a warning logged while it shut down (a late
        answer the driver discarded after the fault); else its log's last line."""
        path = self.out / "logs" / f"{name}.log"
        try:
            lines = path.read_text(errors="replace").strip().splitlines()
        except FileNotFoundError:
            return ""
        return cause_line(lines)

    # -- zenoh -----------------------------------------------------------------------------
    def _session(self) -> Any:
        dep = self.dep
        policy = None
        if self.orchestrating:
            zs = ZenohSettings(mode="router" if dep.router else "peer",
                               listen=(dep.hub,), lease=dep.lease, **dep.tls("router"))
            if dep.certs is not None and dep.acl:
                policy = access_policy(dep.rig, dep.processes(),
                                       [h for h in dep.hosts if h != dep.orchestrator])
        else:
            zs = ZenohSettings(mode=dep.mode, connect=(self.host.connect or dep.hub,),
                               lease=dep.lease,
                               listen=(self.host.listen,) if dep.mode == "peer" else (),
                               **dep.tls("launcher"))
        try:
            return zenoh.open(zs.zenoh_config(access_control=policy))
        except Exception as exc:
            where = self.dep.hub if self.orchestrating else self.host.connect or self.dep.hub
            text = str(exc)
            if "Address already in use" in text:
                raise ConfigError(f"another rthm launch or Zenoh router already listens on "
                                  f"{where}: stop it first, or give this deployment another "
                                  "port ([zenoh] hub)") from None
            # the message without the places in zenoh's Rust source it was raised at
            text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", text)
            raise ConfigError(f"cannot open Zenoh at {where}: {text}") from None

    def _on_liveliness(self, sample: Any) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            elif name in self.alive:
                self.alive.discard(name)
                self.lost.append(name)

    def _on_orchestrator(self, sample: Any) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.orchestrator_seen.set()
        elif self.orchestrator_seen.is_set():
            self.orchestrator_gone.set()

    def _drain(self, subs: dict[str, Any], done: threading.Event) -> None:
        """The launcher's streams, read off their Zenoh channels (:meth:`_on_stream` each)."""
        while not done.wait(DRAIN_EVERY):
            for sub in subs.values():
                samples = take(sub, DRAIN_MOST)  # a flood on one never starves the rest
                if samples is None:
                    return
                for sample in samples:
                    try:
                        self._on_stream(sample)
                    except Exception as exc:  # a bug must not end the watching
                        print(f"rthm launch: a {sample.key_expr} message was not read: {exc}",
                              file=sys.stderr)

    def _on_stream(self, sample: Any) -> None:
        key = str(sample.key_expr)
        try:
            stream = messages.stream_of(key)
            if stream in ("latency", "motor_cmd", "control", "actuator"):
                msg = messages.decode(stream, sample.payload.to_bytes())
                self.latest[stream] = msg
                if stream == "control" and msg["command"] in ("stop", "estop"):
                    self.stopped.set()
                    if msg["source"] != self.source and self.foreign_stop is None:
                        source = re.sub(r"[^\x20-\x7e]", "?", msg["source"])[:80]
                        self.foreign_stop = f"{msg['command']} from {source!r}"
        except messages.DecodeError:
            pass

    def _control(self, publisher: Any, command: str, t: float) -> None:
        with self._control_lock:  # the console's E-STOP comes from its own thread
            publisher.put(messages.encode("control", seq=self.control_seq, t=t,
                                          command=command, source=self.source, run=self.run_id))
            self.control_seq += 1

    def say(self, text: str) -> None:
        """A line for the operator: standard error, and the console's message list."""
        print(f"rthm launch: {text}", file=sys.stderr, flush=True)
        self.events.append((time.time(), text))

    # -- the console's side ----------------------------------------------------------------
    def test_time(self) -> float:
        """s since the start (rig time before it); after the test, the time it ended at."""
        if math.isfinite(self.t_end):
            return self.t_end
        t = self.rig_time()
        return t - self.t0 if self.t0 < math.inf else t

    def console_state(self) -> dict[str, Any]:
        """What the console page shows of the launcher (rthm.launcher.console)."""
        where = {name: h for h, spec in self.dep.hosts.items() for s in spec.services
                 for name in s.split("+")}
        with self._lock:
            alive = sorted(self.alive)
        cmd = self.latest.get("motor_cmd", {})
        t = self.rig_time() if self.epoch < math.inf else None
        started = self.t0 < math.inf
        return {
            "case": self.case, "rig": self.dep.rig, "host": self.host.name,
            "run": self.run_id, "phase": self.phase, "operator": self.operator,
            "t": t, "test_time": self.test_time() if t is not None else None,
            "started": started, "duration": self.config.run.duration,
            "services": [{"name": n, "host": where.get(n, "?"), "alive": n in alive}
                         for n in self.dep.all_services()],
            "actuation": {"state": cmd.get("state"), "enabled": cmd.get("enabled"),
                          "t": cmd.get("t")},
            "latency": self.latest.get("latency", {}).get("latency"),
            "actuator_delay": self.latest.get("actuator", {}).get("delay"),
            "can": self._allowed(),
            "problem": self.problem or self.early_stop,
            "events": [{"time": w, "text": x} for w, x in list(self.events)[-40:]],
            "report": self.report_name, "verdict": self.verdict,
        }

    def _allowed(self) -> list[str]:
        can = ["estop"]
        if self.phase in ("ready", "armed", "running", "waiting for services", "setting up"):
            can.append("stop")
        if self.operator and self.phase == "ready":
            can.append("arm")
        if self.operator and self.phase == "armed" and \
                self.rig_time() - self.armed_at >= ARM_SETTLE:
            can.append("start")
        return can

    def request(self, command: str, who: str) -> str:
        """An operator's command from the console: the answer shown on the page, "refused:
        …" when it cannot be taken now. An E-STOP is sent at once, whatever the phase."""
        if command == "estop":
            t = self.rig_time() if self.epoch < math.inf else -1e6
            with self._control_lock:
                publisher = self._control_pub
            if publisher is None:
                return "refused: no test is running here any more (nothing to stop)"
            try:
                self._control(publisher, "estop", max(t, -1e6))
            except Exception as exc:  # the session closing under the request
                return f"refused: the E-STOP could not be sent ({exc})"
            if self.console_estop is None:
                self.console_estop = f"{who} at t = {self.test_time():.2f} s" \
                    if self.epoch < math.inf else who
            self.say(f"E-STOP from {who}")
            return "E-STOP sent: the actuation ramps to its safe state and disables the drive"
        if command not in self._allowed():
            return f"refused: {command} is not possible while {self.phase}"
        if command == "stop":
            self.early_stop = who
            self.say(f"stop from {who}")
            if self.t0 == math.inf:
                return "stopping before the start: the test will not begin (no report)"
            return "stopping: the actuation makes the rig safe, then the report is written"
        self.requests.append(command)
        self.say(f"{command} from {who}")
        return f"{command}: taken"

    def service_status(self) -> dict[str, dict[str, Any]]:
        """Each service's state and counters, as its status queryable answers."""
        out: dict[str, dict[str, Any]] = {}
        session = getattr(self, "session", None)
        for name in self.dep.all_services():
            if session is None or self._control_pub is None:  # not open, or closing
                out[name] = {"state": "-"}
                continue
            try:
                st = status_of(session, self.dep.rig, name, timeout=0.3)
            except TimeoutError:
                out[name] = {"state": "no answer"}
                continue
            except Exception:  # the session closing under the query
                out[name] = {"state": "-"}
                continue
            inboxes = st.get("inboxes", {}) if isinstance(st.get("inboxes"), dict) else {}
            counters = st.get("counters", {}) if isinstance(st.get("counters"), dict) else {}
            sums = {key: int(sum(v.get(key, 0) for v in inboxes.values()
                                 if isinstance(v, dict))) for key in ("bad", "stale", "future")}
            out[name] = {
                "state": str(st.get("state", "?")), "ready": bool(st.get("ready")),
                "overruns": int(counters.get("overruns", 0)), "malformed": sums["bad"],
                "stale": sums["stale"] + int(counters.get("stale_refs", 0)),
                "future": sums["future"], "safe_entries": counters.get("safe_entries"),
                "reason": st.get("reason"), "pid": st.get("pid"),
            }
        return out

    def _dead(self) -> str | None:
        for name, p in self.procs.items():
            if p.poll() is not None and name not in self.finished_ok:
                return f"service {name} exited with code {p.returncode}: {self._log_tail(name)}"
        local = self.local
        with self._lock:
            remote_lost = [n for n in self.lost if n not in local]
        if remote_lost:
            return f"service {remote_lost[0]} disappeared (liveliness token lost)"
        return None

    def _went_safe(self) -> str | None:
        """The actuation left 'running' on its own (stale reference, dead upstream)."""
        cmd = self.latest.get("motor_cmd")
        if cmd is None or cmd["state"] not in ("safe", "stopped"):
            return None
        reason = "?"
        try:
            reason = str(status_of(self.session, self.dep.rig, "actuation").get("reason", "?"))
        except TimeoutError:
            pass
        return (f"actuation went to its safe state at t = {cmd['t'] - self.t0:.2f} s "
                f"({reason})" if self.t0 < math.inf else
                f"actuation went to its safe state at rig time {cmd['t']:.2f} s ({reason})")

    def _print_status(self, t: float, duration: float) -> None:
        """The status line on a terminal; a plain line every PLAIN_EVERY seconds elsewhere (a
        CI log, ``make demo 2>&1 | cat``)."""
        if not self.status_line:
            if t - self._plain_at < PLAIN_EVERY:
                return
            self._plain_at = t
            lat = self.latest.get("latency", {})
            cmd = self.latest.get("motor_cmd", {})
            act = self.latest.get("actuator", {})
            print(f"rthm launch: t {t:.0f} / {duration:g} s, {cmd.get('state', 'no command yet')}"
                  f", loop latency {_shown(lat.get('latency'), 1e3, 'ms', 1)}, actuator "
                  f"{_shown(act.get('delay'), 1e3, 'ms', 1)}, force reference "
                  f"{_shown(cmd.get('force_ref'), 1.0, 'N', 2)}", file=sys.stderr, flush=True)
            return
        lat = self.latest.get("latency", {})
        cmd = self.latest.get("motor_cmd", {})
        act = self.latest.get("actuator", {})
        line = (f"\r t {t:7.1f}/{duration:.0f} s  state {cmd.get('state', '-'):>9}  "
                f"latency {1e3 * lat.get('latency', math.nan):6.1f} ms  "
                f"in use {1e3 * lat.get('age', math.nan):5.1f} ms  "
                f"actuator {1e3 * act.get('delay', math.nan):5.1f} ms  "
                f"horizon+ {1e3 * lat.get('latency_smoothed', math.nan):5.1f} ms  "
                f"force {cmd.get('force_ref', math.nan):6.2f} N ")
        sys.stderr.write(line)
        sys.stderr.flush()

    # -- the run ---------------------------------------------------------------------------
    def run(self, duration: float) -> int:
        self.finished_ok: set[str] = set()
        session = self._session()
        self.session = session
        with session:
            token_sub = session.liveliness().declare_subscriber(
                f"rthm/{self.dep.rig}/{messages.HEALTH_PREFIX}/*", self._on_liveliness,
                history=True,
            )
            # only the streams the launcher reads, and no Python callback for them: on the
            # orchestrator this session is the router, and a callback holds up the routing of
            # its message while it waits for the GIL (which the console's threads share). The
            # newest of each stream waits in a Zenoh ring (every control command in a queue)
            # for one thread that reads them every DRAIN_EVERY seconds.
            stream_subs = {s: session.declare_subscriber(
                messages.STREAMS[s].key(self.dep.rig),
                zenoh.handlers.FifoChannel(256) if s == "control"
                else zenoh.handlers.RingChannel(1))
                for s in ("latency", "motor_cmd", "control", "actuator")}
            draining = threading.Event()
            drainer = threading.Thread(target=self._drain, args=(stream_subs, draining),
                                       name="launcher-streams", daemon=True)
            drainer.start()
            control = session.declare_publisher(
                messages.STREAMS["control"].key(self.dep.rig),
                congestion_control=zenoh.CongestionControl.BLOCK, express=True,
            )
            self._control_pub = control
            if self.console is not None:
                self.console.attach(session, self.dep.rig)
            # the other hosts' launchers end their services when this one goes
            self._token = session.liveliness().declare_token(
                f"rthm/{self.dep.rig}/{LAUNCHER_TOKEN}/{self.host.name}")
            orchestrator_sub = None
            if not self.orchestrating:
                orchestrator_sub = session.liveliness().declare_subscriber(
                    f"rthm/{self.dep.rig}/{LAUNCHER_TOKEN}/{self.dep.orchestrator}",
                    self._on_orchestrator, history=True)
            # the rig clock's epoch is chosen once every service is up (_orchestrate); until
            # then there is no rig time (-inf: before anything of the test)
            self.spawned = time.monotonic()
            self.epoch = math.inf
            epoch_file = ""
            if self.orchestrating:  # this host's services wait for it before their set-up
                self.epoch_file.unlink(missing_ok=True)
                epoch_file = str(self.epoch_file)
            # elsewhere the services use only the sample times in the messages (epoch 0)
            signals: list[int] = []

            cleaning = threading.Event()

            def on_signal(signum: int, frame: Any) -> None:
                # the first ends the test; later ones, and any once the clean-up has begun,
                # never cut it short (an operator's repeated Ctrl-C must not leave services
                # or an enabled motor)
                signals.append(signum)
                if len(signals) == 1 and not cleaning.is_set():
                    raise Interrupted(signum)
                print(f"\nrthm launch: {signal.Signals(signum).name} again: still making the "
                      "rig safe and stopping the services (a few seconds)", file=sys.stderr)

            previous = {sig: signal.signal(sig, on_signal)
                        for sig in (signal.SIGINT, signal.SIGTERM)}
            code = 1
            self.steal = StealMeter(lambda: self.rig_time() - self.t0)  # test time
            try:
                if self.orchestrating:  # the host the test is judged on: the rig's
                    self.steal.start()
                extra = self.extra
                if self.operator:  # the model waits at rest for the operator's start
                    extra = {**extra, "substructure": {**extra.get("substructure", {}),
                                                       "start_on_command": True}}
                for members in self.host.processes:
                    self._spawn(members, [
                        service_file(self.out, name, self.dep, self.host, self.config, 0.0,
                                     extra, self.run_id if self.orchestrating else "",
                                     epoch_file)
                        for name in members])
                code = self._orchestrate(control, duration) if self.orchestrating \
                    else self._follow()
            except Interrupted as exc:
                if self.orchestrating and self.problem is None and self.t0 < math.inf:
                    # before the start the test has not begun: nothing to report
                    self.problem = f"interrupted by {exc} at the launcher"
                    self.ended_at = self.test_time()
                raise
            finally:
                cleaning.set()
                if self.orchestrating and code != 0:
                    # on every way out but a normal stop, every host's actuation goes safe
                    try:
                        self._control(control, "estop", max(self.rig_time(), -1e6))
                    except Exception:  # the session may be gone; the local SIGTERMs remain
                        pass
                # the actuation first, given its stop time to hold and disable, then the rest
                first = self._process_of("actuation")
                self.children.terminate([first] if first else [],
                                        timeout=max(8.0, self._grace(first)))
                order: list[str] = []
                # the actuation went first; the last rank (the logger) stops after the rest,
                # so that the log holds the end
                for service in SAFETY_ORDER[1:-1]:
                    key = self._process_of(service)
                    if key is not None and key != first and key not in order:
                        order.append(key)
                self.children.terminate(order, timeout=max([5.0, *map(self._grace, order)]))
                rest = [n for n in self.procs if n not in order and n != first]
                self.children.terminate(rest, timeout=max([5.0, *map(self._grace, rest)]))
                self.children.close()
                self.steal.stop()  # after the safe sequence: a measurement never comes first
                failed = [(n, p.returncode) for n, p in self.procs.items()
                          if p.returncode not in (0, None)]
                if self.orchestrating and code == 0 and failed and sys.exc_info()[0] is None:
                    # the test ran to its end, but a service failed on the way out (the
                    # logger: the log may lack its end): not a clean run
                    name, rc = failed[0]
                    self.problem = (f"service {name} exited with code {rc} while stopping: "
                                    f"{self._log_tail(name)}")
                    self.ended_at = duration
                    self.say(self.problem)
                    code = 1
                for sig, handler in previous.items():
                    signal.signal(sig, handler)
                if self.status_line:
                    sys.stderr.write("\n")
                with self._control_lock:
                    self._control_pub = None
                if self.console is not None:
                    self.console.detach()
                if orchestrator_sub is not None:
                    orchestrator_sub.undeclare()
                self._token.undeclare()
                token_sub.undeclare()
                draining.set()
                drainer.join(timeout=1.0)
                for sub in stream_subs.values():
                    sub.undeclare()
                control.undeclare()
        return code

    def _wait_alive(self, deadline: float) -> str | None:
        wanted = set(self.dep.all_services())
        where = {name: h for h, spec in self.dep.hosts.items() for s in spec.services
                 for name in s.split("+")}
        told: tuple[frozenset[str], float] = (frozenset(wanted), time.monotonic())
        self.say(f"started {len(self.procs)} process(es) on host {self.host.name}; "
                 f"waiting for {len(wanted)} services on {', '.join(self.dep.hosts)} (up to "
                 f"{self.startup:g} s)")
        while time.monotonic() < deadline:
            dead = self._dead() or self._console_stop()
            if dead:
                return dead
            with self._lock:
                missing = wanted - self.alive
            if not missing:
                return None
            now = time.monotonic()
            if (now - told[1] >= WAIT_EVERY and frozenset(missing) != told[0]) or \
                    now - told[1] >= 3 * WAIT_EVERY:
                told = (frozenset(missing), now)
                names = ", ".join(f"{m} (host {where.get(m, '?')})" for m in sorted(missing))
                self.say(f"waiting for services: {len(wanted) - len(missing)}/"
                         f"{len(wanted)} alive, missing {names}")
            time.sleep(0.05)
        with self._lock:
            never = sorted(wanted - self.alive)
        return f"service(s) never appeared: {', '.join(never)}"

    @property
    def epoch_file(self) -> Path:
        return self.out / "services" / "epoch.json"

    def rig_time(self) -> float:
        """The rig clock (-inf before the epoch is chosen)."""
        return time.monotonic() - self.epoch

    def preroll(self) -> float:
        """s from the epoch's choice to rig time 0: :data:`PREROLL`, and on hardware the
        longest its set-up may wait for answers (connect, baud change, a retry)."""
        hw = self.dep.hardware
        if hw.backend == "virtual":
            return PREROLL
        return PREROLL + 6 * hw.motor_timeout + 2 * hw.sensor_timeout

    def _wait_ready(self) -> str | None:
        """Every service set up (its status says ``ready``) before the arm, else the first that
        is not, named."""
        waiting = list(self.dep.all_services())
        while waiting:
            dead = self._dead() or self._console_stop()
            if dead:
                return dead
            try:
                status = status_of(self.session, self.dep.rig, waiting[0], timeout=0.5)
            except TimeoutError:
                status = {}
            if status.get("ready") is True:
                theirs = status.get("epoch")
                if waiting[0] in self.local and theirs != self.epoch:
                    # a file someone else wrote into services/ before ours: never run on it
                    return (f"service {waiting[0]} took the epoch {theirs!r}, not this "
                            f"launcher's {self.epoch!r}")
                waiting.pop(0)
                continue
            if self.rig_time() > ARM_AT:
                return (f"service {waiting[0]} had not finished its set-up at rig time "
                        f"{ARM_AT:g} s ({self.preroll() + ARM_AT:g} s after the epoch was "
                        "given)")
            time.sleep(0.02)
        return None

    @property
    def local(self) -> set[str]:
        """The services of this host's processes."""
        return {s for key in self.procs for s in key.split("+")}

    def _orchestrate(self, control: Any, duration: float) -> int:
        clock = self.rig_time
        self.phase = "waiting for services"
        problem = self._wait_alive(self.spawned + self.startup) or self._check_configs()
        if problem:
            self.phase = "failed"
            self.say(problem)
            return 1
        preroll = self.preroll()
        up = time.monotonic() - self.spawned
        self.epoch = time.monotonic() + preroll
        write_epoch(self.epoch_file, self.epoch, self.run_id)
        self.phase = "setting up"
        self.say(f"every service is up after {up:.1f} s; " + (
            "they set up, then the console's Arm and Start begin the test" if self.operator
            else f"the test starts in {preroll:g} s"))
        problem = self._wait_ready()
        if problem is None and self.operator:
            problem = self._operator_start(control)
        elif problem is None:
            while problem is None and clock() < ARM_AT:
                problem = self._dead() or self._console_stop()
                time.sleep(0.01)
            if problem is None:
                self._control(control, "arm", clock())
                self.phase = "armed"
                while clock() < 0.0 and problem is None:
                    problem = self._console_stop()
                    time.sleep(0.001)
                if problem is None:
                    self.t0 = 0.0  # the start's t: test time 0 is rig time 0
                    self._control(control, "start", self.t0)
        if problem:  # before the start: nothing to report
            self.phase = "failed"
            self.say(problem)
            return 1
        self.phase = "running"
        t0 = self.t0
        problem = None
        while clock() - t0 < duration:
            problem = self._dead()
            if problem:
                break
            if self.foreign_stop is not None:
                problem = f"{self.foreign_stop} (not this launcher)"
                break
            if self.console_estop is not None:
                problem = f"E-STOP at the console ({self.console_estop})"
                break
            if self.early_stop is not None:
                break
            problem = self._went_safe()
            if problem:
                # the actuation is often the first to see a fault upstream (its references
                # stop): a service that dies meanwhile is the cause to name
                until = time.monotonic() + CAUSE_WAIT
                while time.monotonic() < until:
                    dead = self._dead()
                    if dead:
                        problem = f"{dead} (then the {problem})"
                        break
                    time.sleep(0.05)
                break
            self._print_status(clock() - t0, duration)
            time.sleep(0.1 if self.console is None else 0.05)
        self._control(control, "estop" if problem else "stop", clock())
        self.t_end = min(clock() - t0, duration)
        self.phase = "stopping"
        self.overruns = self._overruns(t0, self.t_end)
        if problem:
            self.problem, self.ended_at = problem, clock() - t0
            if self.status_line:
                sys.stderr.write("\n")
            self.say(f"{problem}; stopped the test")
        elif self.early_stop is not None:
            self.ended_at = clock() - t0
            self.early_stop = f"stopped by the operator ({self.early_stop}) at t = " \
                f"{self.ended_at:.2f} s"
            if self.status_line:
                sys.stderr.write("\n")
            self.say(f"{self.early_stop}; the report covers the test up to then")
        key = self._process_of("actuation")
        if key == "actuation":  # its own process ends after the disable
            try:
                self.procs[key].wait(5.0)
                self.finished_ok.add(key)
            except subprocess.TimeoutExpired:
                pass
        elif key is not None:  # it shares a process: wait for the disable on motor_cmd
            until = time.monotonic() + 5.0
            while time.monotonic() < until and self.procs[key].poll() is None:
                cmd = self.latest.get("motor_cmd")
                if cmd is not None and not cmd["enabled"]:
                    break
                time.sleep(0.05)
        time.sleep(0.3)
        return 1 if problem else 0

    def _overruns(self, t0: float, end: float) -> dict[str, dict[str, Any]]:
        """The periodic loops' overruns during the test (test time): asked of the rig and
        the sensing after the stop, while they still serve."""
        found: dict[str, dict[str, Any]] = {}
        for name in ("rig", "sensing"):
            try:
                status = status_of(self.session, self.dep.rig, name, timeout=0.5)
            except Exception:  # gone already (the fault that ended the test)
                continue
            kept = status.get("overrun_at")
            if not isinstance(kept, list):
                continue
            inside = [(float(t) - t0, int(n)) for t, n in kept
                      if isinstance(t, int | float) and 0.0 <= float(t) - t0 <= end]
            found[name] = {"count": sum(n for _, n in inside),
                           "times": [round(t, 4) for t, _ in inside],
                           "complete": len(kept) < OVERRUNS_KEPT}
        return found

    def _console_stop(self) -> str | None:
        """An E-STOP or stop from the console before the start (the test never begins)."""
        if self.console_estop is not None:
            return f"E-STOP at the console ({self.console_estop}) before the start"
        if self.early_stop is not None:
            return f"stopped by the operator ({self.early_stop}) before the start"
        if self.foreign_stop is not None:
            return f"{self.foreign_stop} (not this launcher) before the start"
        return None

    def _operator_start(self, control: Any) -> str | None:
        """Operator mode: arm when the console says Arm, start when it says Start (at least
        :data:`ARM_SETTLE` after the arm); sets :attr:`t0`. The problem that ended the wait,
        or None."""
        self.phase = "ready"
        self.say(f"ready: arm the rig at the console ({self.console.url if self.console else ''})"
                 "; nothing moves until then")
        waited = time.monotonic()
        for command in ("arm", "start"):
            while True:
                problem = self._dead() or self._console_stop()
                if problem is None and command == "start":
                    problem = self._went_safe()
                    quiet = time.monotonic() - self.console.last_poll if self.console else 0.0
                    if problem is None and quiet > DEAD_MAN:
                        problem = (f"no console has watched the armed rig for {quiet:.0f} s "
                                   "(the page closed?): disarmed")
                if problem:
                    return problem
                if self.requests and self.requests[0] == command:
                    self.requests.popleft()
                    break
                if self.requests:  # out of turn (the page refuses these): dropped
                    self.requests.popleft()
                if not self.status_line and time.monotonic() - waited >= 3 * PLAIN_EVERY:
                    waited = time.monotonic()
                    self.say(f"waiting for the operator's {command} at the console")
                time.sleep(0.01)
            t = self.rig_time()
            if command == "arm":
                self._control(control, "arm", t)
                self.armed_at = t
                self.phase = "armed"
                self.say(f"armed at rig time {t:.2f} s: the drive holds the initial tension; "
                         f"Start at the console begins the test (after {ARM_SETTLE:g} s)")
            else:
                period = self.config.loop.period
                t = math.floor(t / period + 1e-9) * period  # on the loop's sample grid
                self.t0 = t
                self._control(control, "start", t)
                self.say(f"started by the operator at rig time {t:.2f} s (test time 0)")
        return None

    def _check_configs(self) -> str | None:
        """Every service of the deployment, on any host, runs this launcher's configuration:
        a host whose launcher got another case or ``--set`` would make the test invalid."""
        ours = msgpack.unpackb(msgpack.packb(self.config.to_dict(), use_bin_type=True,
                                             default=str), raw=False)
        for name in self.dep.all_services():
            deadline = time.monotonic() + CONFIG_WAIT
            while True:
                try:
                    theirs = config_of(self.session, self.dep.rig, name, timeout=2.0)["config"]
                    break
                except (TimeoutError, KeyError):
                    # a query that meets no queryable ends at once: the service's may not have
                    # reached this host yet, though its token has
                    if time.monotonic() > deadline:
                        return f"service {name} did not report its configuration"
                    time.sleep(0.1)
            diff = _first_difference(ours, theirs)
            if diff is not None:
                key, mine, other = diff
                return (f"service {name} runs another configuration ({key} = {other!r} there, "
                        f"{mine!r} here): start every host's launcher with the same case and "
                        "--set")
        return None

    def _follow(self) -> int:
        mine = ", ".join(self.host.services)
        print(f"rthm launch: host {self.host.name} runs {mine}; the test is the orchestrator's "
              f"(host {self.dep.orchestrator}): following it until it stops", file=sys.stderr,
              flush=True)
        while not self.stopped.is_set():
            if self.orchestrator_gone.is_set():
                print(f"rthm launch: the orchestrating launcher (host {self.dep.orchestrator}) "
                      "is gone: stopping this host's services", file=sys.stderr)
                return 1
            problem = self._dead()
            if problem:
                print(f"rthm launch: {problem}", file=sys.stderr)
                return 1
            time.sleep(0.1)
        print(f"rthm launch: the orchestrator stopped the test: stopping host {self.host.name}'s "
              "services", file=sys.stderr, flush=True)
        time.sleep(0.5)
        return 0


def cmd_launch(args: Any) -> int:
    from rthm.cases import resolve

    hardware: dict[str, Any] = {}
    for text in getattr(args, "set_hardware", []):
        key, sep, raw = text.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set-hardware needs KEY=VALUE (got {text!r})")
        hardware[key] = _toml_or_text(raw)
    dep = load_deployment(Path(args.deployment), hardware)
    # the bench's identified values first, so that --set still has the last word
    sets = [*calibration_overrides(dep.hardware), *args.set]
    if args.duration is not None:
        sets.append(f"run.duration={args.duration}")
    name, config = resolve(args.case, sets)
    host = args.host or dep.orchestrator
    from rthm.results.output import MARK, check_out_dir, claim_out_dir

    target = Path(args.out) if args.out else None
    if target is not None:
        check_out_dir(target)
    extra: dict[str, Any] = {}
    for text in args.service_set:
        key, _, raw = text.partition("=")
        svc, _, k = key.partition(".")
        if not k:
            raise ConfigError(f"--service-set needs SERVICE.key=value (got {text!r})")
        extra.setdefault(svc, {})[k] = _toml_or_text(raw)
    extra = service_settings(dep, extra)  # before anything is written or moved
    if host in dep.hosts and "rig" in dep.hosts[host].services:
        check_ports(dep.hardware)
    if getattr(args, "auto_start", False) and not getattr(args, "console", None):
        raise ConfigError("--auto-start is for a launch with --console (without one the "
                          "launcher always runs on its own timeline)")
    if getattr(args, "console", None) and host != dep.orchestrator:
        raise ConfigError(f"the console is served by the orchestrating launcher (host "
                          f"{dep.orchestrator}), not by --host {host}")
    # the host and its identities are checked here, before any folder is touched
    launcher = Launcher(dep, host, config, target or Path("runs"), startup=args.startup,
                        service_settings=extra)
    replace = getattr(args, "replace", False)
    had_lock = target is not None and (target / LOCK_FILE).exists()
    if target is not None and target.is_dir():
        lock = _claim(target)  # before anything in it is looked at: it may be a running test's
        try:
            claim = claim_out_dir(target, target, replace=replace, keep=(LOCK_FILE,))
        except ConfigError:
            lock.close()
            if not had_lock:
                (target / LOCK_FILE).unlink(missing_ok=True)
            raise
    else:
        claim = claim_out_dir(target, Path("runs") / f"launch_{name}", replace=replace)
        lock = _claim(claim.path)
    out = launcher.out = claim.path
    launcher.lock_fd = lock.fileno()
    launcher.case = name
    console = None
    try:
        if getattr(args, "console", None):
            console = _open_console(launcher, args, out)
        code = launcher.run(config.run.duration)
    except ConfigError:  # before anything ran (no Zenoh session): the folder as it was
        if console is not None:
            console.close()
        lock.close()
        claim.abandon()
        raise
    except Interrupted as exc:
        code = 128 + exc.signum
        print(f"rthm launch: interrupted ({exc}): the rig was made safe and every service of "
              "this host stopped", file=sys.stderr)
    if launcher.orchestrating and code != 0 and launcher.problem is None \
            and claim.aside is not None:
        # the test never began: the run it was to replace comes back, and this launch's
        # service logs (why it never began) go beside it, not into it
        beside, n = out.with_name(f"{out.name}-failed-start"), 1
        while beside.exists():
            n += 1
            beside = out.with_name(f"{out.name}-failed-start-{n}")
        beside.mkdir()
        for child in list(out.iterdir()):
            if child != claim.aside and child.name not in (LOCK_FILE, MARK):
                child.rename(beside / child.name)
        claim.abandon(keep=(LOCK_FILE,))
        lock.close()
        if not had_lock:  # the old run's folder as it was: without this launch's lock
            (out / LOCK_FILE).unlink(missing_ok=True)
        print(f"rthm launch: the test never began: {out} holds the run it was to replace "
              f"again; this launch's logs are in {beside}", file=sys.stderr)
    else:
        claim.commit()  # a failed start's logs stay in the folder it took: why it failed
    if not launcher.orchestrating:
        lock.close()
        return code
    try:
        code = _outputs(launcher, out, config, name, code, args, dep)
    finally:
        if console is not None:
            _linger(launcher, console, code)
    return code


def _open_console(launcher: Launcher, args: Any, out: Path) -> Any:
    from rthm.launcher.console import Console, is_loopback, parse_address

    host, port = parse_address(args.console)
    console = Console(launcher, host=host, port=port, out=out, token=args.console_token)
    launcher.console = console
    launcher.operator = not args.auto_start
    console.start()
    launcher.say(f"operator console at {console.url}" + (
        "" if is_loopback(console.host) else " (plain HTTP: reach it through an SSH tunnel "
        "or a trusted network; the token is its only lock)"))
    return console


def _linger(launcher: Launcher, console: Any, code: int) -> None:
    """After the run, while a page watches the console (one has polled, the last time within
    :data:`WATCHED` s; :data:`OPERATOR_WATCHED` in operator mode, whose tab may be in the
    background), it stays up with the verdict and the report: until its Close button or a
    signal in operator mode, for :data:`AUTO_LINGER` s at most with --auto-start. Not after
    a signal."""
    launcher.phase = "ended"
    watched = OPERATOR_WATCHED if launcher.operator else WATCHED
    try:
        if code < 128 and console.polled and time.monotonic() - console.last_poll < watched:
            what = "its report" if launcher.report_name else "how it ended (no report)"
            launcher.say(f"the run has ended: the console shows {what} " + (
                "until you press Close there (or Ctrl-C here)" if launcher.operator else
                f"for up to {AUTO_LINGER:g} s while a page watches it (Close there ends it)"))
            until = time.monotonic() + (math.inf if launcher.operator else AUTO_LINGER)
            while time.monotonic() < until and not console.closed.wait(0.2) and \
                    time.monotonic() - console.last_poll < watched:
                pass
    except KeyboardInterrupt:
        pass
    finally:
        console.close()


def _outputs(launcher: Launcher, out: Path, config: Config, name: str, code: int, args: Any,
             dep: Deployment) -> int:
    """The report and the summary after a launch: the exit code."""
    launcher.phase = "writing the report"
    if code != 0 or (launcher.early_stop is not None and launcher.t0 < math.inf):
        code = _report_incomplete(launcher, out, config, name, code, report=not args.no_report)
        launcher.phase = "ended"
        return code
    result = collect(out, config, name)
    report = _write_outputs(launcher, result, out, config.run.duration,
                            report=not args.no_report)
    launcher.phase = "ended"
    print(f"case {name} ({config.run.mode}, {config.run.duration:g} s) distributed on "
          f"{', '.join(dep.hosts)} -> {out}")
    for line in launcher.verdict:
        print(line)
    if "latency" in result.kpis:
        lat = result.kpis["latency"]
        print(f"  {'loop latency p50 / p99 / p99.9 / max':<34} {1e3 * lat['median']:.1f} / "
              f"{1e3 * lat['p99']:.1f} / {1e3 * lat['p999']:.1f} / {1e3 * lat['max']:.1f} ms "
              f"(max at t = {lat['t_max']:.1f} s; reference age in use "
              f"{1e3 * lat['age_median']:.0f} ms)")
    stolen = result.kpis.get("host_steal")
    if stolen and stolen["seconds"]:
        print(f"  {'CPU time taken by the host':<34} {stolen['total']:.2f} s in "
              f"{stolen['seconds']} s of the test (a virtual machine over its quota); "
              f"{stolen['spikes_in_stolen_seconds']} of {stolen['spikes']} latency spikes "
              "fell then")
    if "command_delay" in result.kpis:
        cd = result.kpis["command_delay"]
        print(f"  {'sample -> motor command median':<34} {1e3 * cd['median']:.1f} ms")
    if result.kpis.get("physical_state", "").startswith("estimated"):
        print(f"  {'physical state':<34} {result.kpis['physical_state']}: hardware has no "
              "truth stream")
    if report is not None:
        print(f"report: {report}")
    return 0


LOCK_FILE = ".launch.lock"


def _claim(out: Path) -> Any:
    """Hold ``out`` for this launch (an exclusive ``flock`` on a file in it, released when the
    process ends, however it ends); ConfigError if another launch holds it."""
    import fcntl

    handle = (out / LOCK_FILE).open("a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "?"
        handle.close()
        raise ConfigError(f"{out} is in use by another launch (pid {holder}); nothing in it was "
                          "touched: give this one another --out") from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"{os.getpid()}\n")
    handle.flush()
    return handle


def _report_incomplete(launcher: Launcher, out: Path, config: Config, name: str, code: int,
                       *, report: bool) -> int:
    """After a test a fault ended: the report of what was logged, marked incomplete (the
    cause and the rig time it ended at). ``code`` is returned whatever happens here."""
    cause = launcher.problem or (launcher.early_stop if launcher.t0 < math.inf else None)
    if cause is None:
        return code  # it never started: there is nothing to report
    ended = {"cause": cause, "t": launcher.ended_at}
    try:
        short = dataclasses.replace(config.run, duration=max(
            config.loop.period * 8, min(config.run.duration, launcher.ended_at)))
        result = collect(out, dataclasses.replace(config, run=short), name)
    except (ConfigError, ValueError, OSError) as exc:
        launcher.say(f"incomplete run ({cause}, at t = {launcher.ended_at:.2f} s); no report "
                     f"of it, too little was logged to judge ({exc})")
        return code
    result.kpis["ended"] = ended
    try:
        path = _write_outputs(launcher, result, out, short.duration, report=report)
    except (ValueError, OSError) as exc:
        launcher.say(f"incomplete run ({cause}, at t = {launcher.ended_at:.2f} s); its report "
                     f"could not be written ({exc})")
        return code
    launcher.say(f"incomplete run ({cause}, at t = {launcher.ended_at:.2f} s): report of the "
                 f"data up to then: {path or out}")
    return code


def _write_outputs(launcher: Launcher, result: Any, out: Path, duration: float, *,
                   report: bool) -> Path | None:
    """A launch's run folder: the host's stolen CPU time and the loops' overruns into the
    KPIs, then every output (the report's path, or None); the console's report link and
    verdict lines set (the summary, printed once from them)."""
    from rthm.results import anomalies
    from rthm.results.output import summary_lines, write_run

    _add_host_steal(launcher, result, duration)
    if launcher.overruns:
        result.kpis["overruns"] = launcher.overruns
    path = write_run(result, out, report=report)
    launcher.report_name = path.name if path is not None else ""
    launcher.verdict = summary_lines(result.kpis, anomalies.of_result(result))
    return path


def _add_host_steal(launcher: Launcher, result: Any, duration: float) -> None:
    """``host_steal`` in the KPIs: what the orchestrator's host lost to its hypervisor."""
    meter = getattr(launcher, "steal", None)
    lat = result.signals.get("latency")
    if meter is None or lat is None:
        return
    ok = np.isfinite(lat)
    stolen = meter.kpis(result.signals["t"][ok], lat[ok], duration)
    if stolen is not None:
        result.kpis["host_steal"] = stolen


_RECORD = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} \S+ ([A-Z]+) ")


def _shown(value: Any, scale: float, unit: str, digits: int) -> str:
    """``value·scale`` with its unit for a status line; "-" for none or a non-finite one."""
    v = float(value) if isinstance(value, int | float) else math.nan
    return f"{scale * v:.{digits}f} {unit}" if math.isfinite(v) else "-"


def cause_line(lines: list[str]) -> str:
    """The line of a service log (``TIME SERVICE LEVEL message`` records, tracebacks under
    them) that names why it failed: the last ERROR or CRITICAL record, or the last line of
    the traceback under it; the last line when there is none."""
    if not lines:
        return ""
    levels = {i: m.group(1) for i, line in enumerate(lines) if (m := _RECORD.match(line))}
    starts = sorted(levels)
    errors = [i for i in starts if levels[i] in ("ERROR", "CRITICAL")]
    if not errors:
        return lines[-1]
    first = errors[-1]
    end = next((i for i in starts if i > first), len(lines))
    return lines[end - 1]


def _toml_or_text(raw: str) -> Any:
    """A command-line value: as TOML (numbers, booleans, quoted strings), else the text."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def _first_difference(a: Any, b: Any, key: str = "") -> tuple[str, Any, Any] | None:
    """(dotted key, a's value, b's value) of the first place two nested maps differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            sub = f"{key}.{k}" if key else str(k)
            if k not in a or k not in b:
                return sub, a.get(k), b.get(k)
            found = _first_difference(a[k], b[k], sub)
            if found is not None:
                return found
        return None
    return None if a == b else (key, a, b)


def _query(session: Any, key: str, what: str, timeout: float,
           service: str | None = None) -> dict[str, Any]:
    """The first reply on ``key`` that is a map from ``service`` (a foreign or garbled reply
    counts as none); TimeoutError without one."""
    for reply in session.get(key, timeout=timeout):
        if reply.ok is None:
            continue
        try:
            body = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
        except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
            continue
        if isinstance(body, dict) and (service is None or body.get("service") == service):
            return body
    raise TimeoutError(f"no {what}")


def config_of(session: Any, rig: str, service: str, timeout: float = 1.0) -> dict[str, Any]:
    """Query one service's configuration: {"service", "settings", "config"}."""
    return _query(session, f"rthm/{rig}/{messages.CONFIG_PREFIX}/{service}",
                  f"configuration from {service}", timeout, service)


def status_of(session: Any, rig: str, service: str, timeout: float = 1.0) -> dict[str, Any]:
    """Query one service's status (a msgpack map)."""
    return _query(session, f"rthm/{rig}/{messages.STATUS_PREFIX}/{service}",
                  f"status from {service}", timeout, service)


__all__ = ["Launcher", "cmd_launch", "config_of", "status_of"]
