"""The actuation's supervisor (DESIGN §7): lifecycle, staleness and the safe sequence, on
explicit time.

Lifecycle: ``configured`` (drive disabled) → ``arm`` → ``armed`` (drive enabled, holding the
initial tension) → ``start`` → ``running`` (following the force reference) → ``stop`` →
``stopped``. An ``estop``, a force reference older than ``staleness`` (by the sample time it
echoes or by its arrival) while running, or no new estimate for ``staleness`` while armed or
running drive it to ``safe``. In ``stopped`` and ``safe`` the safe sequence runs, one step per
loop period: the motor moves at the rate limit towards the minimum tension
(θ_M = θ_w + F_min·r/k_s) while the wheel angle is fresh, and holds where it is when it is not;
``safe_hold`` after the entry the drive is disabled, for good.

The same object runs in the actuation service (on the rig clock) and in the model-in-the-loop
runner (on virtual time), so a MIL run takes the very decisions the service would, at the same
samples. It reads no clock: every call carries the time ``now`` [s] it is made at.

The sample at which each condition acts, for a loop stepped every period T at t_k = k·T
(what :mod:`tests.test_supervisor` checks):

* ``estop`` / ``stop`` received before the step at t_k: that step's command is the first of the
  safe sequence; the drive is disabled at the first t_j with t_j − t_k ≥ ``safe_hold``.
* stale reference: the first t_k with t_k − t_echo > ``staleness`` or t_k − arrival >
  ``staleness`` for the newest reference; the same step starts the safe sequence.
* lost estimates: the first step at t_k with t_k − (arrival of the last estimate) >
  ``staleness``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rthm.cases import initial_tension
from rthm.config import Config
from rthm.runtime.loop import Actuation, Estimate

STALENESS = 0.5  # s: the oldest force reference (and estimate) acted on (rides out the
# scheduling stalls of a loaded 2-core host; the feedforward's wheel angle stays live)
SAFE_HOLD = 0.5  # s: the minimum tension is held this long before the drive is disabled

STATES = ("configured", "armed", "running", "stopped", "safe")


@dataclass(frozen=True)
class MotorCommand:
    """What the supervisor sends for one step: the ``motor_cmd`` stream's fields."""

    t: float  # the sample time it answers [s]
    angle: float  # motor target [rad]
    enabled: bool
    state: str
    force_ref: float  # [N], NaN outside armed/running
    force_ff: float  # [N]


class Supervisor:
    """Lifecycle, staleness and safe sequence around the force controller (8.2 + 8.3).

    Parameters
    ----------
    config : Config
        The case; its controller limits shape the commands and the safe ramp.
    staleness : float
        Oldest force reference or estimate acted on [s], > 0.
    safe_hold : float
        How long the safe sequence holds before the drive is disabled [s], ≥ 0.
    """

    def __init__(self, config: Config, *, staleness: float = STALENESS,
                 safe_hold: float = SAFE_HOLD) -> None:
        if not (math.isfinite(staleness) and staleness > 0):
            raise ValueError(f"staleness must be > 0 s (got {staleness!r})")
        if not (math.isfinite(safe_hold) and safe_hold >= 0):
            raise ValueError(f"safe_hold must be ≥ 0 s (got {safe_hold!r})")
        self.config = config
        self.period = config.loop.period
        self.staleness = staleness
        self.safe_hold = safe_hold
        self.actuation = Actuation(config)
        self.hold_force = initial_tension(config)
        self.state = "configured"
        self.reason = ""
        self.enabled = False
        self.final = False  # after finish(): the drive stays disabled whatever comes
        self.command = math.nan
        self.est: Estimate | None = None
        self.est_at = -math.inf  # when the newest estimate arrived [s]
        self.safe_since: float | None = None
        self.safe_step_at = -math.inf  # when the last step of the safe sequence ran [s]
        self.counters = {"safe_entries": 0, "stale_refs": 0, "stale_inputs": 0}

    # -- inputs ----------------------------------------------------------------------------
    def estimate(self, est: Estimate, now: float) -> None:
        """A new estimate, arrived at ``now``."""
        self.est = est
        self.est_at = now

    def control(self, command: str, now: float) -> bool:
        """A lifecycle command at ``now``; True if it changed the state. ``arm`` needs an
        estimate (the hold starts where the motor is); ``stop`` and ``estop`` are always
        honoured, and a repeated one does not postpone the disable."""
        if command == "arm" and self.state == "configured" and self.est is not None \
                and not self.final:
            self.actuation.enable(self.est.theta_M)  # buffers cleared: the PID starts at 0
            self.command = self.est.theta_M
            self.enabled = True
            self.state = "armed"
        elif command == "start" and self.state == "armed":
            self.state = "running"
        elif command == "stop" and self.state in ("armed", "running"):
            self._enter_safe("stopped", "stop", now)
        elif command == "estop":
            return self._enter_safe("safe", "estop", now)
        else:
            return False
        return True

    def enter_safe(self, reason: str, now: float, *, state: str = "safe") -> bool:
        """Start the safe sequence for ``reason`` (a fault the caller saw, a shutdown)."""
        return self._enter_safe(state, reason, now)

    def _enter_safe(self, state: str, reason: str, now: float) -> bool:
        if self.state in ("safe", "stopped"):
            return False  # already holding: a repeated stop/estop must not postpone it
        self.counters["safe_entries"] += 1
        self.state = state
        self.reason = reason
        self.safe_since = now
        return True

    def watch(self, now: float, newest: tuple[float, float] | None) -> None:
        """The staleness checks at ``now``. ``newest`` is the newest force reference's
        (echoed sample time, arrival) on the same clock, None when none has come."""
        limit = self.staleness
        if self.state == "running":
            # stale by its echoed sample time or by its arrival: either way, not fresh
            if newest is None or now - newest[0] > limit or now - newest[1] > limit:
                self.counters["stale_refs"] += 1
                self._enter_safe("safe", "stale force reference", now)
        if self.state in ("running", "armed") and now - self.est_at > limit:
            self.counters["stale_inputs"] += 1
            self._enter_safe("safe", "no estimate", now)

    def due(self, now: float, newest: tuple[float, float] | None) -> float:
        """The time from ``now`` until a staleness check can next trip [s] (inf: none can);
        a loop that sleeps waiting for inputs wakes no later than this."""
        if self.state in ("safe", "stopped"):
            return self.period / 2 if self.enabled else math.inf
        due = self.est_at if self.state in ("armed", "running") else math.inf
        if self.state == "running" and newest is not None:
            due = min(due, newest[0], newest[1])
        return max(due + self.staleness - now, 0.0)

    # -- output ----------------------------------------------------------------------------
    def step(self, now: float, *, fresh: bool, force_ref: float = math.nan,
             force_ff: float | None = None) -> MotorCommand | None:
        """The motor command at ``now``, or None when there is nothing to send (no estimate
        yet; no new one outside the safe sequence; a wake-up within a period of the last
        safe step).

        ``fresh``: a new estimate came since the last step. ``force_ref`` is the reference
        for the newest estimate's sample (used while running); ``force_ff`` the one its
        feedforward takes (default: the reference through the stage's reference predictor).
        """
        est = self.est
        if est is None:
            return None
        if not fresh and self.state not in ("safe", "stopped"):
            return None
        ref = ff = math.nan
        if self.state == "armed":
            ref = ff = self.hold_force
            self.command = self.actuation.step(est, ref, ff)
        elif self.state == "running":
            ref = force_ref
            ff = self.actuation.feedforward_reference(ref) if force_ff is None else force_ff
            self.command = self.actuation.step(est, ref, ff)
        elif self.state in ("safe", "stopped"):
            assert self.safe_since is not None
            if not fresh and now - self.safe_step_at < self.period * (1 - 1e-6):
                return None  # one step of the rate-limited sequence per period (k·T − (k−1)·T
                # may fall an ulp short of T on virtual time); after it, one "disabled" a period
            self.safe_step_at = now
            if self.enabled:
                measured = est if now - self.est_at <= self.staleness else None
                base = self.command if math.isfinite(self.command) else est.theta_M
                self.command = self.actuation.safe_command(measured, base)
                if now - self.safe_since >= self.safe_hold - 1e-9:
                    self.enabled = False
        elif not math.isfinite(self.command):
            self.command = est.theta_M
        return self._out(est.t, ref, ff)

    def finish(self) -> MotorCommand | None:
        """The last word: disabled, now and for good (a shutdown, a second signal)."""
        self.final = True
        self.enabled = False
        if self.est is None:
            return None
        if not (math.isfinite(self.command) and abs(self.command) < 1e6):
            self.command = self.est.theta_M
        return self._out(self.est.t, math.nan, math.nan)

    def _out(self, t: float, force_ref: float, force_ff: float) -> MotorCommand:
        if self.final:
            self.enabled = False
        return MotorCommand(t=t, angle=self.command, enabled=self.enabled, state=self.state,
                            force_ref=force_ref, force_ff=force_ff)

    @property
    def done(self) -> bool:
        """The safe sequence of a stop or an e-stop has ended: the drive is disabled."""
        return self.state in ("safe", "stopped") and not self.enabled \
            and self.reason in ("stop", "estop")
