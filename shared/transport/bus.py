"""Zenoh plumbing shared by every service: settings, one session, liveliness, status, loop.

A service is a thin adapter (STYLE 5): Zenoh callbacks decode and store into an
:class:`~rthm.transport.messages.Inbox` (STYLE 8); the service's own loop reads, steps its blocks
and publishes. One session per process, always closed (DESIGN §5); publishers are declared once;
SIGINT/SIGTERM set an event and the service makes its output safe, undeclares and closes within
``stop_timeout``; further signals never cut that short, and a shutdown that overruns ends
in :meth:`Service.last_words` (the actuation's disable) and an exit. A process started by a
launcher ends with it, even when the launcher is killed (:func:`bind_to_launcher`).
"""

from __future__ import annotations

import ctypes
import dataclasses
import gc
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import msgpack
import zenoh

from rthm.config import (
    Config,
    ConfigError,
    from_dict,
    load_toml,
    param,
    reference_table,
    section_from_dict,
)
from rthm.transport import messages
from rthm.transport.roles import SAFETY_ORDER

log = logging.getLogger("rthm.transport.bus")



@dataclass(frozen=True)
class ZenohSettings:
    """How a service process joins the Zenoh network (DESIGN §5): the `[zenoh]` table of its
    service configuration file, which the launcher writes from the deployment."""

    mode: str = param("peer", "-", "peer (the embedded default: peers on explicit endpoints, no "
                      "multicast scouting), client (behind a router) or router",
                      choices=("peer", "client", "router"))
    listen: tuple[str, ...] = param((), "-", "endpoints this session listens on, e.g. "
                                    "`[\"tcp/127.0.0.1:0\"]`")
    connect: tuple[str, ...] = param((), "-", "endpoints this session connects to (the hub)")
    lease: float = param(1.0, "s", "how long a hung peer stays alive to the others", lo=0.01,
                         hi=60.0)
    connect_timeout: float = param(5.0, "s", "how long the session tries to reach `connect` "
                                   "before the service gives up", lo=0.0, lo_open=True,
                                   hi=600.0)
    tls_ca: str = param("", "-", "mutual TLS (rthm.transport.security): the lab CA's "
                        "certificate; the three TLS keys go together; empty: plain TCP")
    tls_cert: str = param("", "-", "this session's certificate (its common name is its role)")
    tls_key: str = param("", "-", "this session's private key")

    def zenoh_config(self, *, access_control: dict[str, Any] | None = None) -> zenoh.Config:
        """The session's configuration; ``access_control`` (a router's policy,
        :func:`rthm.transport.security.access_policy`) is enforced on every message crossing it."""
        c = zenoh.Config()
        if self.tls_cert:
            c.insert_json5("transport/link/tls", json.dumps({
                "root_ca_certificate": self.tls_ca,
                "listen_certificate": self.tls_cert, "listen_private_key": self.tls_key,
                "connect_certificate": self.tls_cert, "connect_private_key": self.tls_key,
                "enable_mtls": True, "verify_name_on_connect": True,
            }))
        if access_control is not None:
            c.insert_json5("access_control", json.dumps(access_control))
        c.insert_json5("mode", json.dumps(self.mode))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        c.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.connect:
            c.insert_json5("connect/timeout_ms", str(round(self.connect_timeout * 1000)))
            c.insert_json5("connect/exit_on_failure", "true")
        c.insert_json5("transport/link/tx/lease", str(round(self.lease * 1000)))
        c.insert_json5("transport/link/tx/keep_alive", "4")
        return c


@dataclass(frozen=True)
class ServiceSettings:
    """The `[service]` table of a service configuration file (with its `[zenoh]` and, for the
    rig, `[hardware]` tables). The launcher sets `rig`, `epoch`, `epoch_file`, `out` and `run`;
    the others come from a deployment's `[settings.SERVICE]` tables and `--service-set`."""

    rig: str = param("lab", "-", "the rig's name, the first level of every key expression "
                     "(`rthm/<rig>/...`); set by the launcher")
    epoch: float = param(0.0, "s", "CLOCK_MONOTONIC of the rig host at rig time 0; 0: this host "
                         "does not share the rig clock (it judges times by the messages); set "
                         "by the launcher", lo=0.0)
    epoch_file: str = param("", "-", "the orchestrating launcher's epoch file (its own host's "
                            "services): the service waits for it after joining Zenoh and "
                            "before its set-up, and takes `epoch` from it; set by the launcher")
    out: str = param("runs/distributed", "-", "the run's folder (the logger writes `log/` "
                     "there); set by the launcher")
    run: str = param("", "-", "the orchestrating launcher's run id: an arm or start of another "
                     "run is refused; empty takes any (a host without the orchestrator); set by "
                     "the launcher")
    stop_timeout: float = param(3.0, "s", "how long the shutdown (safe output, close) may take "
                                "before the process forces itself out", lo=0.0, lo_open=True,
                                hi=60.0)
    staleness: float = param(0.5, "s", "actuation: the oldest force reference (and estimate) "
                             "it acts on; older, it goes safe", lo=0.0, lo_open=True, hi=10.0)
    safe_hold: float = param(0.5, "s", "actuation: how long it holds the minimum tension "
                             "before it disables the drive", lo=0.0, hi=10.0)
    future: float = param(0.02, "s", "a message dated more than this ahead of the receiver's "
                          "rig clock is refused and counted (on the rig host every sender "
                          "shares the clock)", lo=0.0, lo_open=True, hi=10.0)
    stream_period: float = param(0.004, "s", "virtual rig: the raw frame period", lo=0.0,
                                 lo_open=True, hi=1.0)
    start_on_command: bool = param(False, "-", "substructure: the test starts at the start "
                                   "command's t (an operator's Start at the console), and the "
                                   "model waits at rest for it; off: at rig time 0, the "
                                   "launcher's own timeline, whenever the command comes (a "
                                   "start at another t moves it there); set by the launcher")
    priority: int = param(0, "-", "SCHED_FIFO priority of the process (1-99; 0: the normal "
                          "scheduler); its threads, Zenoh's among them, inherit it. Needs root "
                          "or CAP_SYS_NICE (LimitRTPRIO=)", lo=0, hi=99)
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    # the deployment's [hardware] table as given (the rig service validates and opens it:
    # rthm.rig.hardware); empty: the virtual rig
    hardware: dict[str, Any] = field(default_factory=dict)


def _check(cond: bool, message: str) -> None:
    if not cond:
        raise ConfigError(message)


def settings_from_dict(data: dict[str, Any]) -> ServiceSettings:
    """The ``[service]``, ``[zenoh]`` and ``[hardware]`` tables of a service configuration
    file, validated (one :class:`ConfigError` line naming the key)."""
    hardware = data.get("hardware", {})
    _check(isinstance(hardware, dict), f"[hardware] must be a table (got {hardware!r})")
    zs = section_from_dict("zenoh", ZenohSettings, data.get("zenoh", {}))
    for key in ("tls_ca", "tls_cert", "tls_key"):
        value = getattr(zs, key)
        _check(not value or Path(value).is_file(), f"zenoh.{key}: no such file {value}")
    tls = (zs.tls_ca, zs.tls_cert, zs.tls_key)
    _check(all(tls) or not any(tls),
           "zenoh.tls_ca, tls_cert and tls_key go together (mutual TLS)")
    service = data.get("service", {})
    _check(isinstance(service, dict), f"[service] must be a table (got {service!r})")
    for key in ("zenoh", "hardware"):  # tables of their own, not keys of [service]
        _check(key not in service, f"unknown key service.{key} (it is a table: [{key}])")
    s = section_from_dict("service", ServiceSettings, service)
    _check(bool(s.rig) and "/" not in s.rig and "*" not in s.rig,
           f"service.rig must be a plain name (got {s.rig!r})")
    return dataclasses.replace(s, zenoh=zs, hardware=dict(hardware))


def settings_documentation() -> list[str]:
    """The reference of the ``[service]`` and ``[zenoh]`` tables (docs/configuration.md)."""
    return [*reference_table("service", ServiceSettings, "[service] (a service's settings)"),
            *reference_table("zenoh", ZenohSettings, "[zenoh] (a service's Zenoh session)")]


def load_service_file(path: Path) -> tuple[ServiceSettings, Config]:
    """A service configuration file: ``[service]``, ``[zenoh]`` and the case's tables."""
    data = load_toml(path, missing="no such service configuration",
                     kind="service configuration")
    settings = settings_from_dict(data)
    case = {k: v for k, v in data.items() if k not in ("service", "zenoh", "hardware")}
    return settings, from_dict(case)


def write_epoch(path: Path, epoch: float, run: str) -> None:
    """Give the rig clock's epoch to the services of this host that wait for it (atomic)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"epoch": epoch, "run": run}))
    os.replace(tmp, path)


def _epoch_entries(path: Path) -> tuple[float, str] | None:
    """(epoch, run) of an epoch file, typed; None if it is missing or malformed."""
    try:
        data = json.loads(path.read_text())
        epoch, run = data["epoch"], data["run"]
    except (OSError, ValueError, TypeError, KeyError):
        return None
    return (epoch, run) if isinstance(epoch, float) and isinstance(run, str) else None


def read_epoch(path: Path, run: str) -> float | None:
    """The epoch in ``path`` if it is there, of run ``run`` ("" takes any), and a positive
    finite CLOCK_MONOTONIC time; else None."""
    entries = _epoch_entries(path)
    if entries is None or (run and entries[1] != run):
        return None
    epoch = entries[0]
    return epoch if math.isfinite(epoch) and epoch > 0.0 else None


def epoch_run(path: Path) -> str:
    """The run id an epoch file names ("" if it is missing or malformed)."""
    entries = _epoch_entries(path)
    return entries[1] if entries is not None else ""


class RigClock:
    """Rig time: CLOCK_MONOTONIC minus the epoch the launcher chose (one clock per host)."""

    def __init__(self, epoch: float, source: Callable[[], float] = time.monotonic) -> None:
        self.epoch = epoch
        self.source = source  # CLOCK_MONOTONIC; a test's virtual clock

    def now(self) -> float:
        return self.source() - self.epoch

    def sleep_until(self, t: float) -> None:
        delay = t - self.now()
        if delay > 0:
            time.sleep(delay)


class LocalBus:
    """In-process delivery between the services of one group (:func:`run_group`).

    A publisher hands its message map to the other members' Inboxes in its own thread, and a
    member that subscribed with ``triggers=True`` (the estimation to ``state``, the
    actuation to ``predicted``) runs its step right there, in the publisher's thread, before
    the publisher packs the message for its Zenoh put. Sensing → estimation → actuation →
    motor command is one call chain, as in a single-tasking real-time controller, with no
    thread switch, no pack and no Zenoh hop between the stages. A member that does not take
    the step (stopping, not set up yet) is woken instead.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._inboxes: dict[str, tuple[tuple[messages.Inbox, Callable[[], bool] | None], ...]]
        self._inboxes = {}

    def register(self, stream: str, inbox: messages.Inbox,
                 react: Callable[[], bool] | None = None) -> None:
        """Deliver ``stream`` to ``inbox``; then call ``react`` (True: the step was taken)."""
        with self._lock:
            self._inboxes[stream] = (*self._inboxes.get(stream, ()), (inbox, react))

    def deliver(self, stream: str, msg: dict[str, Any],
                send: Callable[[], None] | None = None) -> None:
        """Hand ``msg`` (validated by :func:`rthm.transport.messages.message`, shared read-only) to
        every registered Inbox of ``stream``, run the members' steps, then call ``send``
        (the Zenoh put).

        The motor command is the chain's critical output, so the steps come first: a Zenoh put
        before them would add its cost to the sample → motor command delay of every stage
        below (``rthm bench latency`` measures the co-located chain). A remote subscriber of an
        intermediate stream (the substructure's ``predicted``) gets it after the steps below
        it instead, a fraction of a millisecond later, and that time is inside the loop
        latency the actuation measures and the horizon compensates."""
        targets = self._inboxes.get(stream, ())
        for inbox, react in targets:
            inbox.put_message(msg, notify=react is None)
        for inbox, react in targets:
            if react is not None and not react():
                inbox.notify()
        if send is not None:
            send()


class Service:
    """Base of every service: session, liveliness token, status queryable, control stream.

    Subclasses implement :meth:`setup` (declare publishers and inboxes), :meth:`loop_once`
    (one step; return False to stop) and optionally :meth:`make_safe` and :meth:`status`.
    """

    name = "service"

    def __init__(self, settings: ServiceSettings, config: Config, *,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self.config = config
        # the clock of every decision: CLOCK_MONOTONIC, or a test's virtual time (the
        # supervisor's tests step a service to the sample with it, no sleeps)
        self.monotonic = monotonic
        self.clock = RigClock(settings.epoch, monotonic)
        self.stop = threading.Event()
        self.inboxes: dict[str, messages.Inbox] = {}
        self.publishers: dict[str, Any] = {}
        self.seq: dict[str, int] = {}
        self.counters: dict[str, int] = {"loops": 0, "overruns": 0, "published": 0}
        self.state: str = "configured"
        self.session: Any = None
        self.local: LocalBus | None = None  # set when the service runs in a group
        # every command in the order it came, whatever its t: an estop followed by a start
        # within one step, or after a message dated far ahead, must not be lost (DESIGN §4:
        # stop and e-stop are always honoured)
        self.control = messages.Inbox("control", history=64, keep_older=True)
        self.started_at = time.monotonic()
        # one step at a time: the service's own loop, or a step a group member's publication
        # runs in its thread (subscribe(..., triggers=True))
        self.step_lock = threading.Lock()
        self.ready = threading.Event()  # setup() done: steps may run
        self.began = False  # setup() was entered: make_safe() and close() have work
        self._finished = False  # loop_once said stop
        self.crashed = False  # a step run by another member's thread raised
        self.control_wakes: messages.Inbox | None = None  # whose waiters a command wakes
        self.stopped_by = ""  # the source of the stop or estop this service took
        # the rig time the test began at: the t of the first start it took (None before); a
        # launcher's operator starts the test when the console says so, not at t = 0
        self.start_t: float | None = None

    # -- wiring ----------------------------------------------------------------------------
    def key(self, stream: str) -> str:
        return messages.STREAMS[stream].key(self.settings.rig)

    def subscribe(self, stream: str, *, history: int = 0, triggers: bool = False,
                  keep_older: bool = False) -> messages.Inbox:
        """An Inbox fed with ``stream``. ``triggers``: the service's step is driven by this
        stream; in a group, a member's message on it runs :meth:`loop_once` at once in the
        publisher's thread (see :class:`LocalBus`), and :meth:`wait` only has to wake for
        other sources and for timeouts."""
        # a host that shares the rig clock (the launcher gave it the epoch) judges t against
        # it; any other against what it has seen of the sender's clock
        inbox = messages.Inbox(stream, history=history, clock=self.monotonic,
                               keep_older=keep_older, future=self.settings.future,
                               now=self.clock.now if self.settings.epoch > 0 else None)
        self.inboxes[stream] = inbox
        origin = None
        if self.local is not None:
            # in a group: the members' messages come straight from the publishing thread,
            # everyone else's through Zenoh
            self.local.register(stream, inbox, self._react if triggers else None)
            origin = zenoh.Locality.REMOTE
        self._subs.append(
            self.session.declare_subscriber(
                self.key(stream), lambda sample: inbox.put(sample.payload.to_bytes()),
                allowed_origin=origin,
            )
        )
        return inbox

    def publisher(self, stream: str) -> None:
        reliable = messages.STREAMS[stream].reliable
        cc = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
        self.publishers[stream] = self.session.declare_publisher(
            self.key(stream), congestion_control=cc, express=True
        )
        self.seq[stream] = 0

    def publish(self, stream: str, t: float, **values: Any) -> None:
        msg = messages.message(stream, seq=self.seq[stream], t=t, **values)
        self.seq[stream] += 1
        publisher = self.publishers[stream]
        if self.local is None:
            publisher.put(messages.pack(msg))
        else:  # the group's members get the map itself; the put follows their steps
            self.local.deliver(stream, msg, lambda: publisher.put(messages.pack(msg)))
        self.counters["published"] += 1

    # -- hooks -----------------------------------------------------------------------------
    def setup(self) -> None:
        """Declare publishers and subscriptions."""

    def wait(self) -> None:
        """Block until :meth:`loop_once` may have work (a new input, a timeout). Called
        without the step lock, so that a group member can run a step meanwhile; services
        that block inside :meth:`loop_once` (on their own deadlines) leave this empty."""

    def loop_once(self) -> bool:
        """One iteration of the service's loop, under :attr:`step_lock`; False stops the
        service."""
        raise NotImplementedError

    def make_safe(self) -> None:
        """Bring the service's output to a safe state (called first on shutdown)."""

    def last_words(self) -> None:
        """On a second signal, just before the process is forced out: the least that must
        still be said (the actuation's disable). Called from the signal handler."""

    def status(self) -> dict[str, Any]:
        return {}

    def on_control(self, command: str) -> None:
        """Lifecycle commands. Most services keep serving after ``stop`` (the actuation still
        needs estimates for its safe sequence); their launcher ends them with SIGTERM."""
        if command in ("stop", "estop"):
            self.state = "stopped"

    # -- running ---------------------------------------------------------------------------
    def _status_payload(self) -> bytes:
        body: dict[str, Any] = {
            "service": self.name, "state": self.state, "ready": self.ready.is_set(),
            "epoch": self.settings.epoch, "pid": os.getpid(),
            "uptime": time.monotonic() - self.started_at, "counters": dict(self.counters),
            "inboxes": {k: v.counters() for k, v in self.inboxes.items()},
            "control": self.control.counters(), "stopped_by": self.stopped_by,
        }
        body.update(self.status())
        return msgpack.packb(body, use_bin_type=True, default=str)

    def _config_payload(self) -> bytes:
        body = {"service": self.name, "settings": dataclasses.asdict(self.settings),
                "config": self.config.to_dict()}
        return msgpack.packb(body, use_bin_type=True, default=str)

    def _replier(self, key: str, payload: Callable[[], bytes]) -> Callable[[Any], None]:
        """A queryable's callback answering with ``payload()`` on ``key``."""
        def on_query(query: Any) -> None:
            try:
                # reply on our own key: replies to a wildcard query are consolidated per key
                query.reply(key, payload())
            except Exception as exc:  # a failed reply must never kill the service
                log.warning("reply on %s failed: %s", key, exc)
        return on_query

    def _on_control_sample(self, sample: Any) -> None:
        self.control.put(sample.payload.to_bytes())
        if self.control_wakes is not None:
            self.control_wakes.notify()  # a loop asleep in wait() sees the command at once

    def poll_control(self) -> None:
        """Every command since the last step, in order. An arm or start must be of this run
        (a late launcher's, a foreign client's is refused and counted); a stop or an estop
        counts whoever sent it, and its source is logged."""
        for msg, _ in self.control.drain():
            command, source = msg["command"], msg["source"]
            run = self.settings.run
            if command in ("arm", "start") and run and msg["run"] != run:
                self.counters["control_refused"] = self.counters.get("control_refused", 0) + 1
                log.warning("%s: refused %s from %s for run %r (this is run %r)", self.name,
                            command, source, msg["run"], self.settings.run)
                continue
            if command == "start" and self.start_t is None and source.startswith(
                    "orchestrator@"):
                self.start_t = float(msg["t"])
                log.info("%s: start at rig time %.3f s, taken at %.3f s", self.name,
                         self.start_t, self.clock.now())
            if command in ("stop", "estop"):
                self.stopped_by = source
                if command == "estop":
                    log.warning("%s: e-stop from %s", self.name, source)
            self.on_control(command)

    def run(self) -> int:
        """Open the session, serve until stopped, shut down safely. Returns the exit code."""
        begin = install_signal_handlers(self.stop, self.last_words,
                                        grace=self.settings.stop_timeout + SHUTDOWN_MARGIN)
        bind_to_launcher(begin)
        tight_timers()
        if not set_priority(self.name, self.settings.priority):
            return 2
        session = open_session(self.name, self.settings.zenoh)
        if session is None:
            return 3
        with session:
            self.attach(session)
            code = self.serve()
            return self.detach(code)

    def attach(self, session: Any) -> None:
        """Join ``session``: status and configuration queryables, control subscription, then
        the liveliness token."""
        self._subs: list[Any] = []
        self.session = session
        self._status_key = f"rthm/{self.settings.rig}/{messages.STATUS_PREFIX}/{self.name}"
        self._queryable = session.declare_queryable(
            self._status_key, self._replier(self._status_key, self._status_payload))
        config_key = f"rthm/{self.settings.rig}/{messages.CONFIG_PREFIX}/{self.name}"
        self._config_queryable = session.declare_queryable(
            config_key, self._replier(config_key, self._config_payload))
        self._subs.append(
            session.declare_subscriber(self.key("control"), self._on_control_sample)
        )
        # the token last: whoever sees it alive can query the status and the configuration
        self._token = session.liveliness().declare_token(
            f"rthm/{self.settings.rig}/{messages.HEALTH_PREFIX}/{self.name}"
        )

    def await_epoch(self) -> bool:
        """With ``service.epoch_file``: wait until the launcher writes the epoch there (once
        every service of the deployment is up) and take it. False if stopped first."""
        path = Path(self.settings.epoch_file)
        while not self.stop.is_set():
            epoch = read_epoch(path, self.settings.run)
            if epoch is not None:
                self.settings = dataclasses.replace(self.settings, epoch=epoch)
                self.clock.epoch = epoch
                return True
            self.stop.wait(0.01)
        return False

    def serve(self) -> int:
        """Take the epoch if it is to come, set up, then loop until stopped or
        :meth:`loop_once` says so. 0, or 1 on an error."""
        if self.settings.epoch_file and not self.await_epoch():
            return 0  # stopped before the test was set up: nothing to make safe
        self.began = True
        try:
            self.setup()
            quiet_collector()
            self.ready.set()
            while not self.stop.is_set() and not self._finished:
                self.wait()
                with self.step_lock:
                    if self.stop.is_set() or self._finished:
                        break
                    self._step()
        except Exception:
            log.exception("%s failed", self.name)
            self._finished = True  # no more steps from other members' threads either
            return 1
        return 1 if self.crashed else 0

    def _step(self) -> None:
        self.poll_control()
        if self.loop_once():
            self.counters["loops"] += 1
        else:
            self._finished = True

    def _react(self) -> bool:
        """A triggering message from a group member: one step in the publisher's thread.
        False if the step was not taken (not set up yet, stopping), so the member's own loop
        is woken instead. A step that raises fails this service, not the publisher's."""
        if not self.ready.is_set() or self.stop.is_set() or self._finished:
            return False
        try:
            with self.step_lock:
                if self.stop.is_set() or self._finished:
                    return False
                self._step()
        except Exception:
            log.exception("%s failed", self.name)
            self.crashed = True
            self.stop.set()  # its own loop ends and reports the failure to the group
            return False
        return True

    def detach(self, code: int) -> int:
        """Make safe, close, leave the session; ``code`` or 1 if that failed."""
        deadline = time.monotonic() + self.settings.stop_timeout
        # a step another member's thread began before the stop may still be running
        locked = self.step_lock.acquire(timeout=self.settings.stop_timeout / 2)
        try:
            if self.began:
                self.make_safe()
        except Exception:
            log.exception("%s: make_safe failed", self.name)
            code = code or 1
        finally:
            if locked:
                self.step_lock.release()
        if self.began:
            self.close()
        for sub in self._subs:
            sub.undeclare()
        self._queryable.undeclare()
        self._config_queryable.undeclare()
        self._token.undeclare()
        if time.monotonic() > deadline:
            log.warning("%s: shutdown took longer than %.1f s", self.name,
                        self.settings.stop_timeout)
        return code

    def close(self) -> None:
        """Release the service's own resources (files, hardware) after make_safe."""


def quiet_collector() -> None:
    """After set-up: collect once, then freeze what exists (``gc.freeze``), so that the
    collector's later passes do not walk the long-lived objects (modules, blocks, buffers)
    while the loop runs; the loop's own short-lived garbage is still collected. (Measured per
    process over a Case I run: one full collection of 45-72 ms each, at start-up.)"""
    gc.collect()
    gc.freeze()


PR_SET_TIMERSLACK = 29  # prctl(2)


def tight_timers() -> None:
    """Timer slack of 1 ns for this thread and the threads it starts (prctl
    PR_SET_TIMERSLACK): a sleep to a loop deadline then ends when asked, not up to the 50 µs
    later that Linux allows normal threads by default. Where prctl is missing, nothing."""
    try:
        ulong = ctypes.c_ulong  # prctl(2) is variadic over unsigned longs
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_TIMERSLACK, ulong(1), ulong(0),
                                                ulong(0), ulong(0))
    except (OSError, AttributeError):
        pass


def set_priority(name: str, priority: int) -> bool:
    """SCHED_FIFO at ``priority`` for this thread and the threads it starts (0: leave the
    scheduler alone). False after one line on stderr when the system refuses."""
    if priority <= 0:
        return True
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        print(f"rthm {name}: cannot run at SCHED_FIFO priority {priority}: {exc} (needs root "
              "or CAP_SYS_NICE, e.g. LimitRTPRIO= in the unit; or service.priority = 0)",
              file=sys.stderr)
        return False
    return True


def open_session(name: str, zs: ZenohSettings) -> Any:
    """A Zenoh session for service ``name``, or None after one line on stderr."""
    try:
        return zenoh.open(zs.zenoh_config())
    except Exception as exc:
        endpoints = ", ".join(zs.connect) or "(none)"
        print(f"rthm {name}: cannot join Zenoh at {endpoints}: {exc}", file=sys.stderr)
        return None


SHUTDOWN_MARGIN = 2.0
"""s a shutdown may take beyond the services' ``stop_timeout`` before the process is forced
out (after its last words)."""

def _safety_rank(svc: Service) -> int:
    return SAFETY_ORDER.index(svc.name) if svc.name in SAFETY_ORDER else len(SAFETY_ORDER)


def run_group(services: Sequence[Service]) -> int:
    """Several services in one process (``rthm service sensing+estimation+actuation``).

    One Zenoh session (messages between them are delivered inside the process, with no
    network hop), one thread per service loop. A signal, or any member that fails, ends the
    group; a member whose loop ends normally (the actuation after its disable) leaves the
    others serving, as separate processes would. Members are stopped and shut down one at a
    time in :data:`SAFETY_ORDER`, so the actuation makes the motor safe while the estimation
    still delivers wheel angles. Returns 1 if any member failed, else 0. The members must
    share their rig name and Zenoh settings (ValueError otherwise).
    """
    if not services:
        raise ValueError("run_group needs at least one service")
    first = services[0]
    for svc in services[1:]:
        if (svc.settings.rig, svc.settings.zenoh) != (first.settings.rig, first.settings.zenoh):
            raise ValueError(f"services {first.name} and {svc.name} of one process need the "
                             "same service.rig and [zenoh] settings")
    signalled = threading.Event()  # a signal: set only by the handler
    failed = threading.Event()  # a member's loop raised

    def last_words() -> None:
        for svc in sorted(services, key=_safety_rank):
            svc.last_words()

    begin = install_signal_handlers(
        signalled, last_words,
        grace=sum(svc.settings.stop_timeout for svc in services) + SHUTDOWN_MARGIN)
    bind_to_launcher(begin)
    name = "+".join(svc.name for svc in services)
    tight_timers()
    if not set_priority(name, max(svc.settings.priority for svc in services)):
        return 2
    session = open_session(name, first.settings.zenoh)
    if session is None:
        return 3
    codes: dict[str, int] = {}

    def serve(svc: Service) -> None:
        codes[svc.name] = svc.serve()
        if codes[svc.name] != 0:
            failed.set()

    local = LocalBus()
    with session:
        for svc in services:
            svc.local = local
            svc.attach(session)
        threads = {svc.name: threading.Thread(target=serve, args=(svc,), name=svc.name,
                                              daemon=True) for svc in services}
        for th in threads.values():
            th.start()
        while not (signalled.is_set() or failed.is_set()) and any(
                th.is_alive() for th in threads.values()):
            signalled.wait(0.05)
        code = 0
        for svc in sorted(services, key=_safety_rank):
            svc.stop.set()
            thread = threads[svc.name]
            thread.join(svc.settings.stop_timeout)
            if thread.is_alive():
                log.warning("%s: its loop did not end within %.1f s; shutting it down anyway",
                            svc.name, svc.settings.stop_timeout)
            try:
                code = max(code, svc.detach(codes.get(svc.name, 1)))
            except Exception:  # the next members must still be shut down
                log.exception("%s: shutdown failed", svc.name)
                code = 1
    return code


def install_signal_handlers(stop: threading.Event,
                            last_words: Callable[[], None] | None = None, *,
                            grace: float | None = None) -> Callable[[str], None]:
    """SIGINT/SIGTERM set ``stop``: the service makes its output safe and shuts down.

    A second or third signal never cuts that short (it is logged and the shutdown goes on):
    an operator's repeated Ctrl-C, or a SIGTERM after a SIGINT, must not leave the motor
    enabled or a process behind. The shutdown is bounded instead: ``grace`` [s] after it
    began, if the process is still here, ``last_words`` (the actuation's disable) and exit.
    Returns ``begin(reason)``, which starts the same shutdown from another cause (the
    launcher gone, :func:`bind_to_launcher`).
    """
    begun = threading.Event()

    def give_up(code: int) -> None:
        log.error("the shutdown took longer than %.1f s: forced out", grace)
        # last words that hang (a blocked put, a serial write) must not keep the process
        hard = threading.Timer(LAST_WORDS_LIMIT, os._exit, args=(code,))
        hard.daemon = True
        hard.start()
        if last_words is not None:
            try:
                last_words()
            except Exception:  # leaving regardless: nothing may keep the process here
                pass
        os._exit(code)

    def begin(reason: str, code: int = 1) -> None:
        if begun.is_set():
            log.warning("%s while stopping: the shutdown goes on", reason)
            return
        begun.set()
        stop.set()
        if grace is not None:
            timer = threading.Timer(grace, give_up, args=(code,))
            timer.daemon = True
            timer.start()

    def handler(signum: int, frame: FrameType | None) -> None:
        begin(signal.Signals(signum).name, 128 + signum)

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
    return begin


LAST_WORDS_LIMIT = 1.0  # s the last words may take before the process goes regardless

PR_SET_PDEATHSIG = 1  # prctl(2)
LAUNCHER_ENV = "RTHM_LAUNCHER_PID"
"""The environment variable a launcher sets to its PID in every service process it starts."""


def bind_to_launcher(begin: Callable[[str], None], *, period: float = 0.2) -> int | None:
    """End this process, safely, when the launcher that started it dies (even by SIGKILL).

    Two mechanisms, as a process supervisor would: the kernel's parent-death signal
    (``prctl(PR_SET_PDEATHSIG, SIGTERM)``: the same shutdown as a SIGTERM), and a thread that
    checks every ``period`` that the parent is still the launcher (where prctl is missing,
    and for a launcher that died before the prctl). Returns the launcher's PID, or None when
    the process was not started by a launcher (:data:`LAUNCHER_ENV` unset)."""
    text = os.environ.get(LAUNCHER_ENV, "")
    try:
        launcher = int(text)
    except ValueError:
        return None
    try:
        ulong = ctypes.c_ulong
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, ulong(signal.SIGTERM),
                                                ulong(0), ulong(0), ulong(0))
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while os.getppid() == launcher:
            time.sleep(period)
        log.error("the launcher (pid %d) is gone: stopping, the rig made safe first", launcher)
        begin("launcher gone")

    threading.Thread(target=watch, name="launcher-watch", daemon=True).start()
    return launcher


def take(channel: Any, most: int) -> list[Any] | None:
    """Up to ``most`` samples waiting in a Zenoh channel subscriber (a ring or FIFO handler),
    oldest first, without blocking; None once its session has closed. For a reader off the
    routing path: a Python callback there holds up the routing of its message while it waits
    for the GIL."""
    samples: list[Any] = []
    for _ in range(most):
        try:
            sample = channel.try_recv()
        except Exception:  # the session closed under the reader
            return None
        if sample is None:
            break
        samples.append(sample)
    return samples


OVERRUNS_KEPT = 200  # overruns whose times a loop keeps for the report


class Deadlines:
    """Absolute deadlines of a periodic loop: ``next += period``; overruns are counted."""

    def __init__(self, clock: RigClock, period: float, start: float | None = None) -> None:
        self.clock = clock
        self.period = period
        self.next = clock.now() if start is None else start
        self.overruns = 0
        self.overrun_at: list[tuple[float, int]] = []  # (first deadline missed, how many)
        self.lateness: list[float] = []

    def wait(self, stop: threading.Event | None = None) -> float:
        """Sleep until the next deadline; return its time. Skips missed ticks, counting them."""
        self.next += self.period
        now = self.clock.now()
        if now > self.next:
            missed = math.floor((now - self.next) / self.period)
            if missed > 0:
                self.overruns += missed
                if len(self.overrun_at) < OVERRUNS_KEPT:
                    self.overrun_at.append((self.next, missed))
                self.next += missed * self.period
        delay = self.next - self.clock.now()
        if delay > 0:
            if stop is not None:
                stop.wait(delay)
            else:
                time.sleep(delay)
        late = self.clock.now() - self.next
        if len(self.lateness) < 100000:
            self.lateness.append(late)
        return self.next


def main_for(cls: type[Service], argv: list[str] | None = None) -> int:
    """``python -m rthm.services.NAME --config FILE``."""
    import argparse

    p = argparse.ArgumentParser(prog=f"rthm service {cls.name}")
    p.add_argument("--config", required=True, help="service configuration file (TOML)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING,
                        format=f"%(asctime)s {cls.name} %(levelname)s %(message)s")
    try:
        settings, config = load_service_file(Path(args.config))
    except ConfigError as exc:
        print(f"rthm {cls.name}: error: {exc}", file=sys.stderr)
        return 2
    return cls(settings, config).run()


Callback = Callable[[Any], None]
