"""Several services in one process (rthm.transport.bus.run_group, ``rthm service a+b+c``,
deployments with ``"sensing+estimation+actuation"``) and service settings in deployment files."""

from __future__ import annotations

import itertools
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest

from rthm.cases import resolve
from rthm.config import ConfigError
from rthm.launcher.deployment import load_deployment, service_settings
from rthm.transport import messages
from rthm.transport.bus import LocalBus, Service, ServiceSettings, ZenohSettings, run_group

ROOT = Path(__file__).resolve().parents[1]
STATE = {"theta_e": 0.01, "x_us": 0.2, "force_meas": 3.0, "theta_M": 0.4, "period": 0.02}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


# -- deployment files -------------------------------------------------------------------------
def write(tmp: Path, text: str) -> Path:
    path = tmp / "dep.toml"
    path.write_text(text)
    return path


HEAD = '[deployment]\nrig = "lab"\n[zenoh]\nmode = "peer"\n'


def test_a_plus_joins_services_into_one_process(tmp_path: Path) -> None:
    dep = load_deployment(ROOT / "deploy" / "local-rigside.toml")
    host = dep.hosts["local"]
    assert host.processes == (("rig",), ("sensing", "estimation", "actuation"),
                              ("substructure",), ("logger",))
    assert sorted(dep.all_services()) == sorted(
        ["rig", "sensing", "estimation", "actuation", "substructure", "logger"])
    plain = load_deployment(ROOT / "deploy" / "local.toml").hosts["local"]
    assert all(len(p) == 1 for p in plain.processes)


@pytest.mark.parametrize("services, error", [
    ('["rig", "sensing+estimaton+actuation", "substructure", "logger"]',
     "unknown service 'estimaton'"),
    ('["rig", "sensing+estimation", "estimation+actuation", "substructure", "logger"]',
     "service 'estimation' must run on exactly one host"),
    ('"rig"', "hosts.local.services must be a list of non-empty strings"),
])
def test_bad_groups_are_named(tmp_path: Path, services: str, error: str) -> None:
    path = write(tmp_path, HEAD + f"[hosts.local]\nservices = {services}\n")
    with pytest.raises(ConfigError, match=error):
        load_deployment(path)


def test_settings_tables_reach_the_services_under_the_command_line(tmp_path: Path) -> None:
    """Later wins: deployment "*", deployment NAME, command line "*", command line NAME; the
    service file the launcher writes holds the result."""
    import tomllib

    from rthm.launcher.launch import service_file

    path = write(tmp_path, HEAD + '[hosts.local]\nservices = ["rig", "sensing", "estimation", '
                 '"substructure", "actuation", "logger"]\n'
                 '[settings.actuation]\nstaleness = 0.3\npriority = 40\n'
                 '[settings."*"]\nstop_timeout = 4.0\npriority = 0\nstaleness = 0.5\n')
    dep = load_deployment(path)
    merged = service_settings(dep, {"actuation": {"priority": 10}, "*": {"safe_hold": 0.4},
                                    "sensing": {"staleness": 0.1}})
    assert merged["actuation"] == {"stop_timeout": 4.0, "priority": 10, "staleness": 0.3,
                                   "safe_hold": 0.4}
    assert merged["sensing"] == {"stop_timeout": 4.0, "priority": 0, "staleness": 0.1,
                                 "safe_hold": 0.4}
    assert merged["logger"]["staleness"] == 0.5
    config = resolve("hybrid_case1")[1]
    written = service_file(tmp_path, "actuation", dep, dep.hosts["local"], config, 12.5,
                            merged)
    service = tomllib.loads(written.read_text())["service"]
    assert (service["priority"], service["staleness"], service["epoch"]) == (10, 0.3, 12.5)


@pytest.mark.parametrize("table, error", [
    ("[settings.actuaton]\nstaleness = 0.3\n", r"\[settings.actuaton\]: unknown service"),
    # each key named as the file has it
    ("[settings.actuation]\npriority = 120\n", r"settings\.actuation\.priority must be <= 99"),
    ("[settings.actuation]\nstaleness = \"soon\"\n",
     r"settings\.actuation\.staleness must be a number"),
    ("[settings.sensing]\nprioritty = 5\n",
     r"unknown key settings\.sensing\.prioritty \(did you mean 'settings\.sensing\.priority'"),
    ("[settings.sensing]\nepoch = 5.0\n", "sensing.epoch is set by the launcher"),
])
def test_bad_settings_fail_before_anything_starts(tmp_path: Path, table: str,
                                                  error: str) -> None:
    path = write(tmp_path, HEAD + '[hosts.local]\nservices = ["rig", "sensing", "estimation", '
                 '"substructure", "actuation", "logger"]\n' + table)
    with pytest.raises(ConfigError, match=error):
        service_settings(load_deployment(path), {})


def test_the_cli_refuses_a_bad_group(tmp_path: Path) -> None:
    cfg = tmp_path / "svc.toml"
    cfg.write_text('[service]\nrig = "lab"\n')
    for name, configs, error in (
            ("sensing+sensing", [cfg], "names a service twice"),
            ("sensing+estimation", [cfg, cfg, cfg], "one file for all, or one per service"),
            ("sensing+rigg", [cfg], "unknown service 'rigg'")):
        args = [a for c in configs for a in ("--config", str(c))]
        done = subprocess.run([sys.executable, "-m", "rthm.cli", "service", name, *args],
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 2, done.stderr
        assert error in done.stderr


# -- in-process delivery -------------------------------------------------------------------
def test_the_local_bus_hands_each_message_to_every_registered_inbox_once() -> None:
    bus = LocalBus()
    a, b, other = messages.Inbox("state"), messages.Inbox("state"), messages.Inbox("latency")
    bus.register("state", a)
    bus.register("state", b)
    bus.register("latency", other)
    sent = [messages.message("state", seq=k, t=0.02 * k, **STATE) for k in range(5)]
    for msg in sent:
        bus.deliver("state", msg)
    assert (a.received, b.received, other.received) == (5, 5, 0)
    # the map a member gets is what a remote receiver decodes from the payload
    assert a.latest() == messages.decode("state", messages.pack(sent[-1])) == b.latest()
    assert a.latest() is not None and a.latest()["seq"] == 4 and a.gaps == 0


class _Handle:
    def undeclare(self) -> None:
        pass


class FakeSession:
    """What a Service asks of a Zenoh session, with no network: publications are recorded
    as (clock(), key, decoded message); ``clock`` is time.monotonic unless a test's virtual
    clock is given."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.puts: list[tuple[float, str, dict[str, Any]]] = []
        self.clock = clock

    def declare_subscriber(self, key: str, callback: Any, **_: Any) -> _Handle:
        return _Handle()

    def declare_queryable(self, key: str, callback: Any) -> _Handle:
        return _Handle()

    def declare_publisher(self, key: str, **_: Any) -> Any:
        session = self

        class Publisher(_Handle):
            def put(self, payload: bytes) -> None:
                stream = messages.stream_of(key)
                session.puts.append((session.clock(), key, messages.decode(stream, payload)))

        return Publisher()

    def liveliness(self) -> Any:
        class Liveliness:
            def declare_token(self, key: str) -> _Handle:
                return _Handle()

        return Liveliness()


def serving(services: list[Service], bus: LocalBus | None) -> list[threading.Thread]:
    """The services attached to one FakeSession (a group's LocalBus if given), each serving
    in its own thread, set up."""
    session = FakeSession()
    threads = []
    for svc in services:
        svc.local = bus
        svc.attach(session)
        threads.append(threading.Thread(target=svc.serve, daemon=True))
        threads[-1].start()
    for svc in services:
        assert svc.ready.wait(10.0), f"{svc.name} was not set up"
    return threads


def ended(services: list[Service], threads: list[threading.Thread]) -> None:
    for svc in services:
        svc.stop.set()
    for th in threads:
        # longer than any wait() of the services here (Triggered waits up to 5 s, and a stop
        # does not wake it): with 5 s as well, a loaded host lost the race now and then
        th.join(10.0)
        assert not th.is_alive()


def test_in_a_group_a_state_runs_estimation_and_actuation_in_the_publishers_thread() -> None:
    """Each state published into the group comes back as its motor command before deliver()
    returns, computed in the publishing thread, with the very numbers the blocks give."""
    from rthm.cases import initial_tension
    from rthm.rig.virtual import rest_position
    from rthm.runtime.loop import Actuation, Estimation, Measurement
    from rthm.services.actuation import ActuationService
    from rthm.services.estimation import EstimationService

    _, cfg = resolve("hybrid_case1")
    T, rig = cfg.loop.period, cfg.rig
    tension = initial_tension(cfg)
    values = {"x_us": rest_position(rig, tension, attached=True), "force_meas": tension,
              "theta_M": tension * rig.r / rig.k_s, "period": T}
    # the states come faster than real time: dated up to 4 s ahead of the rig clock
    s = ServiceSettings(rig="chain", epoch=time.monotonic(), future=10.0)
    est, act = EstimationService(s, cfg), ActuationService(s, cfg)
    bus = LocalBus()
    threads = serving([est, act], bus)
    session = est.session
    commands = messages.Inbox("motor_cmd", history=1000)
    stepped_in: list[int] = []

    def record() -> bool:
        stepped_in.append(threading.get_ident())
        return True

    bus.register("motor_cmd", commands, record)
    # the blocks themselves, as the model-in-the-loop runner chains them
    ref_est = Estimation(cfg, x_ref=rest_position(rig, tension, attached=True))
    ref_act = Actuation(cfg)
    expected: list[float] = []
    previous = None
    n, arm_at = 200, 50
    try:
        for k in range(n):
            t = k * T
            theta_e = 0.02 * np.sin(2 * np.pi * 0.5 * t) + 1e-4 * k
            if k == arm_at:
                act.control.put_message(messages.message("control", seq=0, t=t, command="arm",
                        source="test", run=""))
            bus.deliver("state", messages.message("state", seq=k, t=t, theta_e=theta_e,
                                                  **values))
            assert commands.received == k + 1  # answered before deliver() returned
            e = ref_est.step(Measurement(t=t, theta_e=theta_e, x_us=values["x_us"],
                                         force_meas=tension, theta_M=values["theta_M"]))
            if k == arm_at:
                assert previous is not None
                ref_act.enable(previous.theta_M)
            if k >= arm_at:
                expected.append(ref_act.step(e, tension, tension))
            else:
                expected.append(expected[-1] if expected else e.theta_M)
            previous = e
    finally:
        ended([est, act], threads)
    got = [msg for msg, _ in commands.drain()]
    assert [m["t"] for m in got] == [k * T for k in range(n)]
    assert [m["angle"] for m in got] == expected
    assert [m["state"] for m in got] == ["configured"] * arm_at + ["armed"] * (n - arm_at)
    # the actuation's own loop wakes now and then (staleness, control) and may take a message
    # that has just come in; every other step runs in the publisher's thread
    assert stepped_in.count(threading.get_ident()) >= 0.9 * n
    predicted = [m["t"] for _, key, m in session.puts if key.endswith("/predicted")]
    assert predicted == [k * T for k in range(n)]  # each state stepped once, never again


class Triggered(Service):
    """Steps on each ``state`` (and fails from seq 13 on); its setup can take a while after
    subscribing."""

    name = "estimation"
    setup_time = 0.0

    def __init__(self, settings: ServiceSettings, config: Any) -> None:
        super().__init__(settings, config)
        self.subscribed = threading.Event()

    def setup(self) -> None:
        self.states = self.subscribe("state", triggers=True)
        self.version = 0
        self.steps: list[tuple[int, int]] = []  # (seq, thread)
        self.subscribed.set()
        self.stop.wait(self.setup_time)

    def wait(self) -> None:
        self.states.wait(self.version, timeout=5.0)

    def loop_once(self) -> bool:
        self.version, msg = self.states.take(self.version)
        if msg is not None:
            if msg["seq"] >= 13:
                raise RuntimeError("a bug in the step")
            self.steps.append((msg["seq"], threading.get_ident()))
        return True


def test_a_member_that_cannot_step_yet_is_woken_and_steps_in_its_own_thread() -> None:
    _, cfg = resolve("hybrid_case1")
    svc = Triggered(ServiceSettings(rig="wake"), cfg)
    svc.setup_time = 0.3
    bus = LocalBus()
    svc.local = bus
    svc.attach(FakeSession())
    thread = threading.Thread(target=svc.serve, daemon=True)
    thread.start()
    assert svc.subscribed.wait(10.0)
    start = time.monotonic()
    bus.deliver("state", messages.message("state", seq=0, t=0.0, **STATE))  # mid-setup
    while not svc.steps and time.monotonic() < start + 4.0:
        time.sleep(0.001)
    assert svc.steps == [(0, thread.ident)]  # stepped once, by its own loop, well before 5 s
    bus.deliver("state", messages.message("state", seq=1, t=0.02, **STATE))
    assert svc.steps[-1] == (1, threading.get_ident())  # set up now: inline
    ended([svc], [thread])


def test_a_step_that_raises_in_the_publishers_thread_fails_its_own_service() -> None:
    _, cfg = resolve("hybrid_case1")
    s = settings()
    producer, consumer = Producer(s, cfg), Triggered(s, cfg)
    assert in_thread([producer, consumer])["code"] == 1
    assert consumer.crashed and consumer.steps and consumer.steps[-1][0] == 12
    assert 13 < producer.sent < 200  # the producer went on until the group was stopped


@pytest.mark.parametrize("running", [False, True], ids=["armed", "running"])
def test_the_actuation_goes_safe_within_a_period_of_the_limit_when_inputs_stop(
        running: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """Its own loop wakes when the newest estimate (armed) or the newest force reference
    (running) goes stale, not only on new messages: here nothing arrives after the last.
    (With the idle wake-up at 1 s, only the due time can wake it in time.)"""
    from rthm.services import actuation
    from rthm.services.actuation import ActuationService

    monkeypatch.setattr(actuation, "IDLE_WAKE", 1.0)

    _, cfg = resolve("hybrid_case1")
    T = cfg.loop.period
    s = ServiceSettings(rig="stale", epoch=time.monotonic(), staleness=0.2)
    act = ActuationService(s, cfg)
    threads = serving([act], None)
    session = act.session

    def control(command: str) -> None:
        act.control.put(messages.encode("control", seq=0, t=0.0, command=command,
                source="test", run=""))

    try:
        arrived = time.monotonic()
        for k in range(25):
            if k == 5:
                control("arm")
            if k == 10 and running:
                control("start")
            stamp = time.monotonic()
            t = stamp - act.clock.epoch
            act.refs.put(messages.encode("force_ref", seq=k, t=t, force_ref=5.0, x_N=0.0,
                                         F_ext=0.0))
            act.inputs.put(messages.encode(
                "predicted", seq=k, t=t, theta_w=0.0, theta_w_pred=0.0, x_P_hat=0.2,
                x_pred=0.2, force_hat=5.0, force_meas=5.0, theta_M=0.4, horizon=0.04,
                horizon_sub=0.06))  # as a Zenoh callback does: notifies the loop
            arrived = time.monotonic()
            time.sleep(T)
        deadline = arrived + 2.0
        while time.monotonic() < deadline and not any(
                m.get("state") == "safe" for _, _, m in session.puts):
            time.sleep(0.001)
    finally:
        ended([act], threads)
    states = [(at, m["state"]) for at, key, m in session.puts if key.endswith("/motor_cmd")]
    assert any(state == ("running" if running else "armed") for _, state in states)
    safe_at = next(at for at, state in states if state == "safe")
    # stale 0.2 s after the echoed t (running) or the arrival (armed); 30 ms for scheduling
    assert 0.2 <= safe_at - (stamp if running else arrived) and \
        safe_at - arrived <= 0.2 + T + 0.03, safe_at - arrived
    assert act.reason == ("stale force reference" if running else "no estimate")


def test_an_estop_wakes_the_actuation_at_once_with_no_estimate_coming(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from rthm.services import actuation
    from rthm.services.actuation import ActuationService

    monkeypatch.setattr(actuation, "IDLE_WAKE", 1.0)
    _, cfg = resolve("hybrid_case1")
    s = ServiceSettings(rig="estop", epoch=time.monotonic(), staleness=5.0)
    act = ActuationService(s, cfg)
    threads = serving([act], None)

    class Sample:
        def __init__(self, payload: bytes) -> None:
            self.payload = self
            self.data = payload

        def to_bytes(self) -> bytes:
            return self.data

    try:
        act.inputs.put(messages.encode(
            "predicted", seq=0, t=act.clock.now(), theta_w=0.0, theta_w_pred=0.0,
            x_P_hat=0.2, x_pred=0.2, force_hat=5.0, force_meas=5.0, theta_M=0.4,
            horizon=0.04, horizon_sub=0.06))
        time.sleep(0.05)
        for seq, command in enumerate(("arm", "estop")):
            sent = time.monotonic()
            act._on_control_sample(Sample(messages.encode("control", seq=seq, t=0.0,
                                                          command=command, source="test", run="")))
            while time.monotonic() < sent + 2.0 and act.state != ("armed", "safe")[seq]:
                time.sleep(0.0005)
            assert time.monotonic() - sent < 0.05, command  # not the 1 s idle wake-up
    finally:
        ended([act], threads)
    assert act.reason == "estop"


def test_the_safe_sequence_ramps_at_the_rate_limit_however_often_the_loop_wakes() -> None:
    """Estimates every period and the loop's own wake-ups between them: the motor still
    moves towards the minimum tension at controller.rate_max, one step per period."""
    from rthm.services.actuation import ActuationService

    _, cfg = resolve("hybrid_case1")
    T, rate = cfg.loop.period, cfg.controller.rate_max
    s = ServiceSettings(rig="ramp", epoch=time.monotonic(), safe_hold=5.0)
    act = ActuationService(s, cfg)
    threads = serving([act], None)
    session = act.session

    def estimate(k: int, theta_w: float) -> None:
        act.inputs.put(messages.encode(
            "predicted", seq=k, t=act.clock.now(), theta_w=theta_w, theta_w_pred=theta_w,
            x_P_hat=0.2, x_pred=0.2, force_hat=5.0, force_meas=5.0, theta_M=0.4,
            horizon=0.04, horizon_sub=0.06))

    try:
        for k in range(60):
            if k == 5:
                act.control.put(messages.encode("control", seq=0, t=0.0, command="arm",
                        source="test", run=""))
            if k == 20:
                act.control.put(messages.encode("control", seq=1, t=0.0, command="estop",
                        source="test", run=""))
            estimate(k, 0.0 if k < 20 else 3.0)  # the minimum tension now 3 rad away
            time.sleep(T)
    finally:
        ended([act], threads)
    ramp = [(at, m["angle"]) for at, key, m in session.puts
            if key.endswith("/motor_cmd") and m["state"] == "safe" and m["enabled"]]
    moving = [(at, a) for (at, a), (_, b) in itertools.pairwise(ramp) if b != a]
    assert len(moving) >= 10
    # each step at most the rate limit's worth of a period, whatever woke the loop
    steps = np.abs(np.diff([a for _, a in moving]))
    assert steps.max() <= rate * T * (1 + 1e-9), (steps.max(), rate * T)
    # and about one step a period on the wall clock: a step at each wake-up would be several
    # times the rate (the bounds are loose: on a loaded machine two estimates can come
    # together, or the loop miss periods)
    (t0, a0), (t1, a1) = moving[0], moving[-1]
    speed = (a1 - a0) / (t1 - t0)
    assert 0.3 * rate <= speed <= 1.5 * rate, (speed, rate)


class Producer(Service):
    name = "sensing"

    def setup(self) -> None:
        self.publisher("state")
        self.sent = 0

    def loop_once(self) -> bool:
        self.stop.wait(0.005)
        self.publish("state", 0.02 * self.sent, **STATE)
        self.sent += 1
        return self.sent < 200


class Consumer(Service):
    name = "estimation"

    def setup(self) -> None:
        self.states = self.subscribe("state", history=1000)
        self.seen: list[int] = []
        self.idle = 0

    def loop_once(self) -> bool:
        for msg, _ in self.states.drain():
            self.seen.append(msg["seq"])
        self.idle = self.idle + 1 if not self.states.received or len(self.seen) >= 200 else 0
        self.stop.wait(0.01)
        return self.idle < 50


class Failing(Service):
    name = "substructure"

    def setup(self) -> None:
        self.loops = 0

    def loop_once(self) -> bool:
        self.loops += 1
        if self.loops == 20:
            raise RuntimeError("a bug")
        self.stop.wait(0.01)
        return True


def settings() -> ServiceSettings:
    return ServiceSettings(rig=f"group{free_port()}", stop_timeout=2.0, zenoh=ZenohSettings(
        mode="peer", listen=(f"tcp/127.0.0.1:{free_port()}",)))


def in_thread(services: list[Service]) -> dict[str, Any]:
    """run_group off the main thread (no signal handlers in pytest's process)."""
    out: dict[str, Any] = {}
    th = threading.Thread(target=lambda: out.update(code=run_group(services)))
    th.start()
    th.join(60.0)
    assert not th.is_alive(), "run_group did not return"
    return out


def test_members_talk_in_process_once_per_message_and_end_by_themselves() -> None:
    """Every state reaches the consumer exactly once: through the local bus, not also through
    Zenoh's own in-session delivery."""
    _, cfg = resolve("hybrid_case1")
    s = settings()
    producer, consumer = Producer(s, cfg), Consumer(s, cfg)
    assert in_thread([producer, consumer])["code"] == 0
    assert producer.sent == 200
    assert consumer.seen == list(range(200))
    assert consumer.states.received == 200 and consumer.states.gaps == 0


class Patient(Service):
    """Serves until stopped; records the order in which the group shuts its members down."""

    name = "actuation"
    shut: ClassVar[list[str]] = []

    def setup(self) -> None:
        self.loops = 0

    def loop_once(self) -> bool:
        self.loops += 1
        self.stop.wait(0.01)
        return True

    def make_safe(self) -> None:
        Patient.shut.append(self.name)


def test_a_failing_member_ends_the_group_with_code_1_and_the_actuation_goes_first() -> None:
    _, cfg = resolve("hybrid_case1")
    s = settings()

    class Logger(Patient):
        name = "logger"

    Patient.shut = []
    patient, failing, logger = Patient(s, cfg), Failing(s, cfg), Logger(s, cfg)
    assert in_thread([logger, failing, patient])["code"] == 1
    assert failing.loops == 20
    assert patient.loops < 200  # it served until the failure, not forever
    assert Patient.shut == ["actuation", "logger"]  # SAFETY_ORDER, whatever the given order


def test_members_of_one_process_must_share_rig_and_zenoh() -> None:
    _, cfg = resolve("hybrid_case1")
    a = settings()
    b = ServiceSettings(rig=a.rig + "x", zenoh=a.zenoh)
    with pytest.raises(ValueError, match=r"same service\.rig and \[zenoh\]"):
        run_group([Producer(a, cfg), Consumer(b, cfg)])


# -- the whole loop --------------------------------------------------------------------------
@pytest.mark.zenoh
@pytest.mark.xdist_group("quality")  # test_distributed.QUALITY: it judges the loop's quality
def test_case_one_runs_with_the_rig_side_loop_in_one_process(tmp_path: Path) -> None:
    """deploy/local-rigside.toml's layout, 20 s of Case I: the launcher ends 0, the run agrees
    with the baseline as the per-process layout does, and the sample → command delay is
    shorter than one period."""
    from test_distributed import QUALITY_PRIORITY, loop_priority

    port = free_port()
    text = (ROOT / "deploy" / "local-rigside.toml").read_text()
    dep = tmp_path / "rigside.toml"
    dep.write_text(text.replace('rig = "lab"', f'rig = "rigside{port}"')
                   .replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}"))
    out = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "rthm.cli", "launch", str(dep), "--case", "hybrid_case1",
         "--duration", "20", "--startup", "30", "--no-report", "--out", str(out),
         *loop_priority(QUALITY_PRIORITY)],
        capture_output=True, text=True, timeout=150)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (out / "logs" / "sensing+estimation+actuation.log").exists()
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["all_finite"]
    assert kpis["x_P_nrmse"] < 0.05
    assert kpis["command_delay"]["median"] < 0.02
    from rthm.logs.tools import read_log

    streams = read_log(sorted((out / "log").glob("*.mcap")))
    enabled = streams[f"rthm/rigside{port}/motor_cmd"].fields["enabled"]
    assert enabled[-1] == 0 and max(enabled) == 1  # it ran, and its last word was a disable


def test_tight_timers_sets_a_one_nanosecond_timer_slack() -> None:
    """In a process of its own (/proc shows the main thread's slack; pytest's is left)."""
    if not Path("/proc/self/timerslack_ns").exists():
        pytest.skip("no /proc/self/timerslack_ns on this kernel")
    read = "print(open('/proc/self/timerslack_ns').read().strip())"
    slack = [int(subprocess.run([sys.executable, "-c", f"{pre}{read}"], capture_output=True,
                                text=True, timeout=60, check=True).stdout)
             for pre in ("", "from rthm.transport.bus import tight_timers; tight_timers(); ")]
    assert slack[0] != 1 and slack[1] == 1
