"""The supervisor (DESIGN §7) on virtual time, to the sample: the block itself, the MIL runner
that wires it, and the actuation service stepped on a virtual clock. No sleeps.

Each scenario runs the loop at t_k = k·T with T = 20 ms, ``staleness`` 0.31 s (not a whole
number of periods, so that no decision rests on a float equality) and ``safe_hold`` 0.2 s. The
sample each condition must act at is worked out here from the design's rules, in whole
periods, independently of the code under test:

* stop / e-stop received before step k_s: the safe sequence starts at k_s;
* dead link from t_d = k_d·T with a one-way delay d: the newest reference that arrived echoes
  k_e = k_d − 1 − ceil(2d/T) (its answer needs the first tick at or after k_e·T + 2d to be
  before k_d), and the reference is stale at k_e + floor(staleness/T) + 1;
* estimates lost from k_l: the last one came at k_l − 1, stale at k_l − 1 + floor(staleness/T)
  + 1;

and the drive is disabled safe_hold/T = 10 steps after the safe sequence began.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import pytest
from test_groups import FakeSession

from rthm.cases import resolve
from rthm.config import Config
from rthm.runtime import mil
from rthm.runtime.loop import Estimate
from rthm.runtime.supervisor import Supervisor
from rthm.transport import messages
from rthm.transport.bus import ServiceSettings

STALE = 0.31
HOLD = 0.2
T = 0.02
STALE_STEPS = math.floor(STALE / T) + 1  # 16: first k with (k − k_last)·T > STALE
HOLD_STEPS = round(HOLD / T)  # 10
DELAY = 0.025  # one way [s]: a reference comes back 2.5 periods after its sample


def case(duration: float = 4.0, delay: float = DELAY) -> Config:
    _, cfg = resolve("hybrid_case1")
    assert cfg.loop.period == T
    return dataclasses.replace(
        cfg, run=dataclasses.replace(cfg.run, duration=duration),
        network=dataclasses.replace(cfg.network, delay=delay, jitter=0.0, loss=0.0))


def estimate(t: float, theta_w: float = 0.0, theta_M: float = 0.4) -> Estimate:
    return Estimate(t=t, theta_w=theta_w, theta_w_pred=theta_w, x_P_hat=0.2, x_pred=0.2,
                    force_hat=5.0, force_meas=5.0, theta_M=theta_M, horizon=0.04,
                    horizon_sub=0.06)


def expected(kind: str, at: int) -> int:
    """The step at which the safe sequence starts for an event at step ``at``."""
    if kind in ("stop", "estop"):
        return at
    if kind == "link-down":
        k_echo = at - 1 - math.ceil(2 * DELAY / T)
        return k_echo + STALE_STEPS
    assert kind == "estimates-lost"
    return at - 1 + STALE_STEPS


KINDS = ["stop", "estop", "link-down", "estimates-lost"]
REASONS = {"stop": "stop", "estop": "estop", "link-down": "stale force reference",
           "estimates-lost": "no estimate"}


# -- the block -----------------------------------------------------------------------------
def test_arm_needs_an_estimate_and_starts_holding_where_the_motor_is() -> None:
    sup = Supervisor(case(), staleness=STALE, safe_hold=HOLD)
    assert not sup.control("arm", 0.0) and sup.state == "configured"
    assert not sup.control("start", 0.0)  # not armed: refused
    assert sup.step(0.0, fresh=True) is None  # nothing to command from
    sup.estimate(estimate(0.0, theta_M=0.37), 0.0)
    cmd = sup.step(0.0, fresh=True)
    assert cmd is not None and not cmd.enabled and cmd.angle == 0.37 and \
        cmd.state == "configured"
    assert sup.control("arm", 0.0) and sup.state == "armed" and sup.enabled
    cmd = sup.step(0.0, fresh=True)
    assert cmd is not None and cmd.enabled and cmd.force_ref == sup.hold_force
    assert sup.control("start", 0.0) and sup.state == "running"


@pytest.mark.parametrize("state", ["configured", "armed", "running"])
def test_an_estop_is_honoured_in_every_state_and_a_repeat_does_not_postpone_the_disable(
        state: str) -> None:
    sup = Supervisor(case(), staleness=STALE, safe_hold=HOLD)
    sup.estimate(estimate(0.0), 0.0)
    for command in {"configured": (), "armed": ("arm",), "running": ("arm", "start")}[state]:
        sup.control(command, 0.0)
    k_s = 7
    for k in range(k_s + HOLD_STEPS + 3):
        now = k * T
        sup.estimate(estimate(now), now)
        if k >= k_s:  # an e-stop every sample from k_s on
            sup.control("estop", now)
        sup.watch(now, (now, now))
        cmd = sup.step(now, fresh=True, force_ref=5.0)
        assert cmd is not None
        if k < k_s:
            assert cmd.state == state
        else:
            assert cmd.state == "safe"
            assert cmd.enabled == (state != "configured" and k < k_s + HOLD_STEPS), k
    assert sup.reason == "estop" and sup.counters["safe_entries"] == 1
    assert not sup.control("arm", 1.0) and not sup.enabled  # no way back from safe


def test_the_safe_sequence_ramps_at_the_rate_limit_to_the_minimum_tension() -> None:
    cfg = case()
    c = cfg.controller
    step = c.rate_max * T
    sup = Supervisor(cfg, staleness=STALE, safe_hold=10.0)
    sup.estimate(estimate(0.0, theta_M=0.4), 0.0)
    sup.control("arm", 0.0)
    sup.control("estop", 0.0)
    theta_w = 0.1
    target = theta_w + c.force_min * cfg.rig.r / cfg.rig.k_s  # θ_w + F_min·r/k_s
    angles = []
    for k in range(400):
        now = k * T
        sup.estimate(estimate(now, theta_w=theta_w), now)
        cmd = sup.step(now, fresh=True)
        assert cmd is not None and cmd.enabled
        angles.append(cmd.angle)
    want, a = [], 0.4
    for _ in angles:
        a += min(max(target - a, -step), step)
        want.append(a)
    assert angles == pytest.approx(want, abs=1e-12)
    assert angles[-1] == pytest.approx(target) and angles[0] == pytest.approx(0.4 - step)


def test_with_no_fresh_wheel_angle_the_safe_sequence_holds_the_motor_where_it_is() -> None:
    sup = Supervisor(case(), staleness=STALE, safe_hold=HOLD)
    sup.estimate(estimate(0.0, theta_M=0.4), 0.0)
    sup.control("arm", 0.0)
    first = sup.step(0.0, fresh=True)
    assert first is not None
    k_safe = STALE_STEPS  # the last estimate came at step 0
    commands = []
    for k in range(1, k_safe + HOLD_STEPS + 5):
        now = k * T
        sup.watch(now, None)
        # wake-ups between the periods must not add steps to the sequence
        for wake in (now, now + T / 3):
            cmd = sup.step(wake, fresh=False)
            if cmd is not None:
                commands.append((k, wake, cmd))
    # one command a period from the entry on; disabled HOLD_STEPS later, and from then on
    assert [k for k, _, _ in commands] == list(range(k_safe, k_safe + HOLD_STEPS + 5))
    assert all(cmd.angle == first.angle for _, _, cmd in commands)
    assert [cmd.enabled for _, _, cmd in commands] == [True] * HOLD_STEPS + [False] * 5
    assert sup.reason == "no estimate"


def test_a_reference_stale_by_its_arrival_trips_even_when_it_echoes_the_future() -> None:
    """A substructure host whose clock runs ahead echoes times after now; its arrival still
    ages."""
    sup = Supervisor(case(), staleness=STALE, safe_hold=HOLD)
    sup.estimate(estimate(0.0), 0.0)
    sup.control("arm", 0.0)
    sup.control("start", 0.0)
    newest = (10.0, 0.0)  # echoes t = 10 s, arrived at 0
    assert sup.due(0.0, newest) == pytest.approx(STALE)  # the wake-up the service needs
    for k in range(1, 40):
        now = k * T
        sup.estimate(estimate(now), now)
        sup.watch(now, newest)
        if sup.state == "safe":
            break
    assert k == STALE_STEPS and sup.reason == "stale force reference"
    assert sup.due(k * T, newest) == T / 2  # the safe sequence: twice a period


def test_finish_is_final() -> None:
    sup = Supervisor(case(), staleness=STALE, safe_hold=HOLD)
    sup.estimate(estimate(0.0), 0.0)
    sup.control("arm", 0.0)
    sup.control("start", 0.0)
    last = sup.finish()
    assert last is not None and not last.enabled
    sup.estimate(estimate(T), T)
    cmd = sup.step(T, fresh=True, force_ref=5.0)
    assert cmd is not None and not cmd.enabled


@pytest.mark.parametrize("bad", [{"staleness": 0.0}, {"staleness": math.nan},
                                 {"safe_hold": -1.0}])
def test_bad_limits_are_refused(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        Supervisor(case(), **bad)


# -- the MIL runner --------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_mil_reaches_the_safe_state_at_the_designed_sample(kind: str) -> None:
    at = 100  # t = 2 s: the test is running by then
    result = mil.run(case(), events=[mil.Event(kind, at * T)], staleness=STALE,
                     safe_hold=HOLD)
    k_safe = expected(kind, at)
    sup = result.kpis["supervisor"]
    assert sup["reason"] == REASONS[kind]
    assert sup["safe_at"] == pytest.approx(k_safe * T, abs=1e-9)
    ended = result.kpis["ended"]
    assert ended["cause"] == REASONS[kind]
    # the run ends at the step that disabled the drive
    assert ended["t"] == pytest.approx((k_safe + HOLD_STEPS) * T, abs=1e-9)
    assert result.signals["t"].size == k_safe + HOLD_STEPS + 1
    cmd = result.signals["theta_M_cmd"]
    assert math.isnan(cmd[-1])  # no command with the drive disabled
    assert result.kpis["wire_tension_min"] >= 0.8 * resolve("hybrid_case1")[1].controller.force_min


@pytest.mark.parametrize(("text", "reason", "safe_at"), [
    ("stop@0", "stop", 0.0),  # after the arm at 0: the test stops there
    ("estop@0.01", "estop", T),  # between two ticks: at the next
    ("estimates-lost@0", "no estimate", STALE_STEPS * T),  # the arm's estimate was the last
    ("link-down@0", "stale force reference", 0.32),  # started at the limit, stale at once
])
def test_mil_events_at_the_start_end_the_run_with_a_report(text: str, reason: str,
                                                           safe_at: float) -> None:
    result = mil.run(case(), events=[mil.parse_event(text)], staleness=STALE,
                     safe_hold=HOLD)
    assert result.kpis["supervisor"]["reason"] == reason
    assert result.kpis["supervisor"]["safe_at"] == pytest.approx(safe_at, abs=1e-9)
    assert result.kpis["ended"]["cause"] == reason
    assert result.kpis["wire_tension_min"] > 0  # the KPIs are there, on what was recorded


def test_mil_without_events_runs_to_the_end_with_the_same_decisions() -> None:
    result = mil.run(case(duration=2.0), staleness=STALE, safe_hold=HOLD)
    assert result.signals["t"].size == 100 and "ended" not in result.kpis
    assert result.kpis["supervisor"]["state"] == "running"
    assert result.kpis["supervisor"]["safe_entries"] == 0


def test_a_malformed_event_is_refused_with_its_reason() -> None:
    for text, match in [("estop", "KIND@SECONDS"), ("warp@3", "not known"),
                        ("estop@soon", "not a time"), ("estop@-1", "≥ 0")]:
        with pytest.raises(ValueError, match=match):
            mil.parse_event(text)


# -- the actuation service on a virtual clock -------------------------------------------------
class VirtualClock:
    def __init__(self, start: float) -> None:
        self.now = start

    def __call__(self) -> float:
        return self.now


EPOCH = 1000.0  # CLOCK_MONOTONIC at rig time 0, on the virtual clock


def service(cfg: Config) -> tuple[Any, VirtualClock, FakeSession]:
    from rthm.services.actuation import ActuationService

    clock = VirtualClock(EPOCH)
    settings = ServiceSettings(rig="virtual", epoch=EPOCH, staleness=STALE, safe_hold=HOLD)
    act = ActuationService(settings, cfg, monotonic=clock)
    session = FakeSession(clock)
    act.attach(session)
    act.setup()
    return act, clock, session


def run_service(kind: str, at: int, steps: int) -> dict[int, tuple[str, bool]]:
    """The actuation service stepped at each t_k: estimates every period, references a
    round trip of 2·DELAY later (at the first tick after), armed at step 1, started when the
    first reference is in, the event at step ``at``; returns the (state, enabled) of the
    first motor command it sent at each step."""
    act, clock, session = service(case())
    back = math.ceil(2 * DELAY / T)  # periods until a reference is back
    controls = {1: "arm", back: "start"}
    if kind in ("stop", "estop"):
        controls[at] = kind
    for k in range(steps):
        t = k * T
        clock.now = EPOCH + t
        if k in controls:
            act.control.put_message(messages.message("control", seq=k, t=t,
                                                     command=controls[k], source="test", run=""))
        if k >= back and not (kind == "link-down" and k >= at):
            act.refs.put_message(messages.message(
                "force_ref", seq=k - back, t=(k - back) * T, force_ref=7.0, x_N=0.0,
                F_ext=0.0))
        if not (kind == "estimates-lost" and k >= at):
            act.inputs.put_message(messages.message(
                "predicted", seq=k, t=t, theta_w=0.0, theta_w_pred=0.0, x_P_hat=0.2,
                x_pred=0.2, force_hat=7.0, force_meas=7.0, theta_M=0.4, horizon=0.04,
                horizon_sub=0.06))
        act._step()
    sent: dict[int, tuple[str, bool]] = {}
    for when, key, m in session.puts:
        if key.endswith("/motor_cmd"):
            sent.setdefault(round((when - EPOCH) / T), (m["state"], m["enabled"]))
    return sent


@pytest.mark.parametrize("kind", KINDS)
def test_the_service_reaches_the_safe_state_at_the_designed_sample(kind: str) -> None:
    at = 100
    k_safe = expected(kind, at)
    sent = run_service(kind, at, k_safe + HOLD_STEPS + 5)
    first_safe = min(k for k, (state, _) in sent.items() if state in ("safe", "stopped"))
    assert first_safe == k_safe
    assert sent[k_safe][0] == ("stopped" if kind == "stop" else "safe")
    disabled = min(k for k, (_, on) in sent.items() if k > 1 and not on)
    assert disabled == k_safe + HOLD_STEPS
    # enabled from the arm to the disable, with a command every step but while the
    # estimates are lost and the limit has not tripped yet
    assert all(on for k, (_, on) in sent.items() if 1 <= k < disabled)
    silent = set(range(at, k_safe)) if kind == "estimates-lost" else set()
    assert set(range(k_safe + HOLD_STEPS + 1)) - set(sent) == silent


def test_an_estop_is_never_lost_to_a_later_command_or_a_message_from_the_future() -> None:
    """Two commands within one step, and a foreign one dated far ahead before them: each is
    taken in the order it came (the control Inbox keeps them all)."""
    act, clock, _ = service(case())
    act.inputs.put_message(messages.message(
        "predicted", seq=0, t=0.0, theta_w=0.0, theta_w_pred=0.0, x_P_hat=0.2, x_pred=0.2,
        force_hat=7.0, force_meas=7.0, theta_M=0.4, horizon=0.04, horizon_sub=0.06))
    act._step()
    for seq, (t, command) in enumerate([(0.0, "arm"), (1e9, "start"), (0.02, "estop"),
                                        (0.02, "start")]):
        act.control.put_message(messages.message("control", seq=seq, t=t, command=command,
                source="test", run=""))
    clock.now = EPOCH + T
    act._step()
    assert act.state == "safe" and act.reason == "estop"


def test_the_rig_service_refuses_commands_beyond_its_limits_or_times() -> None:
    """The lowest layer checks what reaches it, whoever sent it. Dated 5 s or 1e9 s ahead
    (before, a 1e9 crashed the virtual rig's process): refused and counted at the inbox, the
    next good command applied. A target beyond the soft limits while the drive is on: the
    drive would freeze at its last target while the loop runs on, so the rig disables it and
    ends the test, naming the cause (exit 1). Before the arm, refused and counted only."""
    from rthm.services.rig import RigService, _Stop

    clock = VirtualClock(EPOCH)
    settings = ServiceSettings(rig="limits", epoch=EPOCH)
    rig = RigService(settings, case(), monotonic=clock)
    rig.attach(FakeSession(clock))
    rig.setup()
    theta0 = rig.backend.rig.state.theta_M  # type: ignore[attr-defined]

    def command(seq: int, t: float, angle: float, state: str = "running") -> None:
        rig.commands.put_message(messages.message(
            "motor_cmd", seq=seq, t=t, angle=angle, enabled=True, state=state, force_ref=2.0,
            force_ff=2.0))
        rig._apply_command()

    clock.now = EPOCH + 0.005
    command(0, 0.0, 50.0, state="armed")  # beyond angle_max = 4π, drive off: refused
    assert not rig.enabled and rig.counters["refused_beyond_limits"] == 1
    clock.now = EPOCH + 0.01
    command(1, 0.008, theta0, state="armed")
    assert rig.enabled
    clock.now = EPOCH + 0.05
    command(2, 5.0, theta0 + 0.1)  # dated ahead of the rig clock
    command(3, 1e9, theta0 + 0.1)
    queued = list(rig.backend.rig._commands)  # type: ignore[attr-defined]
    assert [angle for _, angle in queued] == [theta0]
    assert rig.commands.counters()["future"] == 2
    clock.now = EPOCH + 0.07
    command(4, 0.06, theta0 + 0.01)  # a good one: applied
    assert rig.backend.rig._commands[-1][1] == theta0 + 0.01  # type: ignore[attr-defined]
    assert rig.enabled and math.isfinite(rig.cmd_delay) and abs(rig.cmd_delay) < 0.1
    clock.now = EPOCH + 0.09
    with pytest.raises(_Stop, match="beyond the soft limits"):
        command(5, 0.08, 50.0)
    assert rig._stopped("refused") is False
    assert not rig.enabled and not rig.backend.rig.enabled  # type: ignore[attr-defined]
    assert rig.crashed and rig.latched
    # the first command a rig sees, dated long ago (a replay): refused, never enables
    late = RigService(settings, case(), monotonic=clock)
    late.attach(FakeSession(clock))
    late.setup()
    clock.now = EPOCH + 20.0
    late.commands.put_message(messages.message(
        "motor_cmd", seq=0, t=1.0, angle=theta0, enabled=True, state="armed", force_ref=2.0,
        force_ff=2.0))
    late._apply_command()
    assert not late.enabled and late.counters["refused_too_old"] == 1


def test_an_arm_of_another_run_is_refused_and_an_estop_counts_whoever_sent_it() -> None:
    """Control commands carry the orchestrator's identity and run id: an arm or start of
    another run (a late launcher's, a foreign client's) is refused and counted; a stop or
    estop is honoured from anyone (the safe direction), and who sent it is kept."""
    from rthm.services.actuation import ActuationService

    clock = VirtualClock(EPOCH)
    settings = ServiceSettings(rig="runs", epoch=EPOCH, run="r1")
    act = ActuationService(settings, case(), monotonic=clock)
    act.attach(FakeSession(clock))
    act.setup()

    def control(seq: int, command: str, run: str, source: str) -> None:
        t = 0.02 * seq
        clock.now = EPOCH + t
        act.inputs.put_message(messages.message(
            "predicted", seq=seq, t=t, theta_w=0.0, theta_w_pred=0.0, x_P_hat=0.2, x_pred=0.2,
            force_hat=7.0, force_meas=7.0, theta_M=0.4, horizon=0.04, horizon_sub=0.06))
        act.control.put_message(messages.message("control", seq=seq, t=t, command=command,
                                                 source=source, run=run))
        act._step()

    control(0, "arm", "r0", "orchestrator@old")
    assert act.state != "armed" and act.counters["control_refused"] == 1
    control(1, "arm", "r1", "orchestrator@rig")
    assert act.state == "armed"
    control(2, "estop", "", "console@10.0.0.9")
    assert act.state == "safe" and act.stopped_by == "console@10.0.0.9"


def test_the_rig_enables_the_drive_once_per_run() -> None:
    """DESIGN §7: after a disable, a later 'armed' command (a late or foreign one) does not
    enable the drive again."""
    from rthm.services.rig import RigService

    clock = VirtualClock(EPOCH)
    rig = RigService(ServiceSettings(rig="once", epoch=EPOCH), case(), monotonic=clock)
    rig.attach(FakeSession(clock))
    rig.setup()
    theta0 = rig.backend.rig.state.theta_M  # type: ignore[attr-defined]
    for seq, (enabled, state) in enumerate([(True, "armed"), (False, "stopped"),
                                            (True, "armed")]):
        clock.now = EPOCH + 0.01 * (seq + 1)
        rig.commands.put_message(messages.message(
            "motor_cmd", seq=seq, t=0.01 * seq + 0.005, angle=theta0, enabled=enabled,
            state=state, force_ref=2.0, force_ff=2.0))
        rig._apply_command()
        assert rig.enabled == (seq == 0)
    assert rig.counters["enable_refused"] == 1
