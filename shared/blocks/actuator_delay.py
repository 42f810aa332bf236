"""The actuator's equivalent delay, measured online from commanded against read-back motor angle.

The motor's response to its target is, near the physical mode, a delay: the sample-and-hold
of the loop (T/2), the computation and the serial line (the command reaching the controller),
the controller's dead time θ and its lag τ, together

    D_eq(ω) ≈ T/2 + t_cmd + θ + atan(ωτ)/ω   (phase delay at ω; ≈ T/2 + t_cmd + θ + τ for ωτ ≪ 1)

which is what the predictor's horizon h has to make up for (9.6, 12.1.2). The estimator keeps
the commanded targets against the sample time they were computed from and the motor angle read
back against the time it was sampled at, and every ``every`` seconds finds the shift D that
best aligns the two over the last ``window`` seconds: the maximum of the normalised
cross-correlation of the detrended read-back θ_M(t_j) with the command θ_cmd(t_j − D), on a
grid of ``resolution`` refined by a parabola through the peak. For a narrow-band motion (the
decay at the physical mode, a sine load) that is the phase delay at its frequency.

That plain model needs read-backs spread over each target's hold. Read-backs locked to one
point of the hold (a line that carries one ``LA`` + ``M`` + ``POS`` batch and nothing else, as
at 9600 baud, or a loop that reads the motor at its own ticks) see the motor at one point of
its step response every time, which moves the plain estimate by up to ±H/2 for a hold H (up
to 8 ms with 40 ms holds). Given the motor's identified lag τ (``lag``: ``rig.motor_lag``,
from ``rthm identify motor-step``), such windows are read with the hold model instead (when
the read-backs' mean resultant length on the hold's circle is above ``locked``, and until it
falls below ``unlocked``; for holds of ``hold_min`` and longer; a window with τ < H/8 gives
no estimate, as the lagged staircase is then flat between its steps and d cannot be told
from the read-backs, where a plain estimate would be off by up to H/2): the
targets the drive took, each held from the time ``a_k`` it took it, through the lag τ, d
later, fitted to the read-backs by the same search over d. The published delay is the fitted
motor's own phase delay from the targets' sample times t_k: the same search again, on the
model's angle at times spread over the holds, as the plain model reads a motor read back at
every phase (about d + the hold's mean age a_k − t_k + H/2 + τ; measured so, irregular holds
and the lag's phase at the motion's frequency come out as they are). A lag identified off
moves the estimate the other way and by more: at 40 ms holds with τ = 13 ms, a τ of 10 ms
gave +4.9 ms and one of 16 ms −3.8 ms. With the read-backs spread over the hold the plain
model needs no τ and is used. A window
with too little motion (``min_motion``), a poor fit (``min_correlation``) or a gain off one
(``max_gain_error``: a speed-limited or slack motor) gives no estimate;
the published one is ``initial`` (the typed-in horizon) until the first window is accepted,
which replaces it at once; from then on the median of the latest ``median`` window
estimates, rate-limited to ``max_rate`` (DESIGN §4: robust smoothing, bounded rate of
change).

Pure: no clock; every call carries its times.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ActuatorDelayParams:
    """Constants of :class:`ActuatorDelayEstimator` (times in s, angles in rad)."""

    window: float = 4.0  # history one estimate uses (two periods of a 0.5 Hz mode)
    every: float = 0.5  # time between estimates
    max_delay: float = 0.2  # largest delay searched
    resolution: float = 0.0005  # fine grid of the search, refined by a parabola
    coarse: float = 0.002  # coarse grid the fine search starts from
    band: float = 0.02  # after an accepted window, the coarse search spans this either side
    # of its shift (the whole range again if the peak is at the band's edge): a fifth of the
    # coarse grid (0: always the whole range)
    sample_period: float = 0.01  # read-back kept at most this often (bounds the work)
    min_motion: float = 0.002  # RMS of the detrended read-back below which nothing is learnt
    min_correlation: float = 0.999  # a linear position servo fits to 0.99999; a speed-limited
    # or slack one (a limit cycle) does not, and its "delay" would pull the horizon along
    max_gain_error: float = 0.03  # a position servo's angle follows its target one to one:
    # a window whose best-fit gain is further from 1 (speed-limited, slack) is refused
    median: int = 5  # window estimates in the running median
    locked: float = 0.5  # read-backs this locked to the hold (see _phase_locked) are read
    # with the hold model, given the motor's lag …
    unlocked: float = 0.35  # … until they are spread below this (no flipping between models)
    hold_min: float = 0.004  # a shorter hold moves a plain estimate by under 2 ms: plain
    max_rate: float = 0.01  # largest change of the published estimate per second [s/s]

    def __post_init__(self) -> None:
        for name in ("window", "every", "max_delay", "resolution", "coarse", "max_rate"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"actuator delay: {name} must be > 0 (got {value!r})")
        if not self.max_delay < self.window / 2:
            raise ValueError("actuator delay: max_delay must be under half the window")
        if not (math.isfinite(self.band) and self.band >= 0):
            raise ValueError("actuator delay: band must be >= 0")
        if not (math.isfinite(self.max_gain_error) and self.max_gain_error > 0):
            raise ValueError("actuator delay: max_gain_error must be > 0")
        if not 0 <= self.unlocked <= self.locked <= 1:
            raise ValueError("actuator delay: need 0 <= unlocked <= locked <= 1")
        if not (math.isfinite(self.hold_min) and self.hold_min >= 0):
            raise ValueError("actuator delay: hold_min must be >= 0")
        if not 0 < self.min_correlation <= 1:
            raise ValueError("actuator delay: min_correlation must be in (0, 1]")
        if self.median < 1:
            raise ValueError("actuator delay: median must be ≥ 1")


@dataclass
class DelayEstimate:
    """What one call of :meth:`ActuatorDelayEstimator.update` knows."""

    delay: float  # the published (smoothed) equivalent delay [s]
    raw: float  # the latest window's estimate [s] (NaN: none yet / rejected)
    correlation: float  # its normalised cross-correlation (-)
    valid: int  # window estimates accepted so far
    rejected: int  # windows with too little motion or a poor fit


@dataclass(frozen=True)
class _Snapshot:
    """A window's data and the state its search starts from (see ``_snapshot``)."""

    tc: np.ndarray  # targets' sample times
    xc: np.ndarray  # targets
    ta: np.ndarray  # when the drive took them
    tp: np.ndarray  # read-back times
    xp: np.ndarray  # read-backs
    locked: bool
    last_shift: tuple[bool, float] | None
    generation: int


@dataclass(frozen=True)
class _Outcome:
    """What a window's search found (see ``_take``)."""

    raw: float
    correlation: float
    lock: float
    locked: bool
    shift: tuple[bool, float] | None
    generation: int


@dataclass
class ActuatorDelayEstimator:
    """Online equivalent-delay estimate of the motor (see the module).

    ``initial`` is published until the first window is accepted (the typed-in horizon).
    """

    initial: float
    params: ActuatorDelayParams = field(default_factory=ActuatorDelayParams)
    lag: float | None = None  # the motor's identified first-order lag τ [s]: the hold model
    # where the window's search runs: None, in update() itself (MIL: deterministic); an
    # executor (the rig service's one worker thread), off the caller's loop, its result taken
    # by a later update()
    runner: Executor | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.initial) and 0 <= self.initial <= self.params.max_delay):
            raise ValueError(f"actuator delay: initial must be in [0, {self.params.max_delay}]"
                             f" s (got {self.initial!r})")
        p = self.params
        if self.lag is not None and not (math.isfinite(self.lag) and 0 <= self.lag < 1):
            raise ValueError(f"actuator delay: lag must be in [0, 1) s (got {self.lag!r})")
        self._cmd_t: deque[float] = deque()
        self._cmd: deque[float] = deque()
        self._cmd_a: deque[float] = deque()  # when the drive took each target
        self._pos_t: deque[float] = deque()
        self._pos: deque[float] = deque()
        self._raw: deque[float] = deque(maxlen=p.median)
        self._next = -math.inf
        self.lock = 0.0  # how locked the last window's read-backs were (see _phase_locked)
        self.locked = False  # … above ``locked``, with hysteresis
        self._last_shift: tuple[bool, float] | None = None  # (hold model, shift) accepted
        self._generation = 0  # reset() counts up: a search of older data is not taken
        self._pending: Future[_Outcome] | None = None
        self.stopped = False  # set by the owner at its close(): no more windows
        self._last_t = math.nan
        self._started = False  # a measurement has replaced ``initial``
        self._median_of, self._median = -1, math.nan
        self.state = DelayEstimate(delay=self.initial, raw=math.nan, correlation=math.nan,
                                   valid=0, rejected=0)

    def command(self, t: float, angle: float, applied: float | None = None) -> None:
        """A target the drive was sent, computed from the sample at ``t``, which the drive
        took at ``applied`` (default ``t``; a constant offset of it does not matter, its
        changes from target to target do)."""
        a = t if applied is None else applied
        if math.isfinite(t) and math.isfinite(angle) and math.isfinite(a) and (
                not self._cmd_t or (t > self._cmd_t[-1] and a >= self._cmd_a[-1])):
            self._cmd_t.append(t)
            self._cmd.append(angle)
            self._cmd_a.append(a)

    def position(self, t: float, angle: float) -> None:
        """The motor angle read back, as it was at ``t``."""
        if math.isfinite(t) and math.isfinite(angle) and (
                not self._pos_t or t >= self._pos_t[-1] + self.params.sample_period):
            self._pos_t.append(t)
            self._pos.append(angle)

    def reset(self) -> None:
        """Forget the history (the drive was disabled: its angle no longer follows)."""
        for q in (self._cmd_t, self._cmd, self._cmd_a, self._pos_t, self._pos):
            q.clear()
        self._last_shift = None
        self._generation += 1

    def update(self, now: float) -> DelayEstimate:
        """The estimate at ``now``: a new window estimate every ``every`` seconds."""
        p = self.params
        horizon = now - p.window - p.max_delay
        while self._cmd_t and self._cmd_t[0] < horizon:
            self._cmd_t.popleft()
            self._cmd.popleft()
            self._cmd_a.popleft()
        while self._pos_t and self._pos_t[0] < now - p.window:
            self._pos_t.popleft()
            self._pos.popleft()
        s = self.state
        if self._pending is not None and self._pending.done():
            future, self._pending = self._pending, None
            try:
                self._take(future.result())
            except Exception:  # a search that failed teaches nothing
                s.rejected += 1
        if now >= self._next and self._pending is None and not self.stopped:
            self._next = now + p.every
            snapshot = self._snapshot()
            if self.runner is None:
                self._take(self._window(snapshot))
            else:
                try:
                    self._pending = self.runner.submit(self._window, snapshot)
                except RuntimeError:  # the executor was shut down: no more windows
                    self.stopped = True
        if self._raw and math.isfinite(self._last_t):
            if self._median_of != s.valid:  # the median changes only with a new window
                self._median_of, self._median = s.valid, float(np.median(np.asarray(self._raw)))
            target = self._median
            if s.valid == 1 and len(self._raw) == 1 and not self._started:
                s.delay = target  # the first measurement replaces the typed-in guess at once
            else:
                step = p.max_rate * max(0.0, now - self._last_t)
                s.delay += min(max(target - s.delay, -step), step)
            self._started = True
        self._last_t = now
        return s

    def _snapshot(self) -> _Snapshot:
        """What a window's search needs, copied: it may run in another thread."""
        return _Snapshot(np.asarray(self._cmd_t), np.asarray(self._cmd),
                         np.asarray(self._cmd_a), np.asarray(self._pos_t),
                         np.asarray(self._pos), self.locked, self._last_shift,
                         self._generation)

    def _take(self, out: _Outcome) -> None:
        """A window's outcome into the state (not one of data a reset() forgot)."""
        if out.generation != self._generation:
            return
        s = self.state
        self.lock, self.locked = out.lock, out.locked
        if out.shift is not None:
            self._last_shift = out.shift
        if math.isnan(out.raw):
            s.rejected += 1
        else:
            s.valid += 1
            self._raw.append(out.raw)
        s.raw, s.correlation = out.raw, out.correlation

    def _window(self, w: _Snapshot) -> _Outcome:
        """A window's delay (NaN if it tells nothing), correlation, lock and accepted shift
        (None if none); reads only ``w``, ``params`` and ``lag`` (it may run in a worker)."""
        p = self.params
        lock, locked = 0.0, w.locked

        def nothing(corr: float = math.nan) -> _Outcome:
            return _Outcome(math.nan, corr, lock, locked, None, w.generation)

        if w.tp.size < 20 or w.tc.size < 20:
            return nothing()
        tc, xc, ta, tp, xp = w.tc, w.xc, w.ta, w.tp, w.xp
        # read-back samples whose commands cover every shift searched
        keep = (tp - p.max_delay >= ta[0]) & (tp <= ta[-1])
        tp, xp = tp[keep], xp[keep]
        if tp.size < 20 or tp[-1] - tp[0] < p.window / 2:
            return nothing()
        lock = _phase_locked(ta, tp)
        locked = lock > (p.unlocked if locked else p.locked)  # hysteresis
        holds = np.diff(ta)
        hold = float(np.median(holds)) if holds.size else 0.0
        # the hold model where it is needed and can be told from the read-backs: a hold long
        # enough to move a plain estimate (by up to H/2), a lag long enough to show within it
        held = self.lag is not None and locked and hold >= p.hold_min
        lag = self.lag if held and self.lag is not None else 0.0
        if held and lag < hold / 8:
            # a motor this fast is a staircase read at one point of each step: where in the
            # hold its step came cannot be told (a plain estimate is off by up to H/2)
            return nothing()
        y = _detrend(tp, xp)
        if float(np.sqrt(np.mean(y * y))) < p.min_motion:
            return nothing()
        plain = lambda u: np.interp(u, tc, xc)  # noqa: E731  the command D later
        centre = w.last_shift[1] if w.last_shift is not None \
            and w.last_shift[0] == held else None
        # held: the lagged staircase of the targets, d after the drive took each
        model = _held(ta, xc, lag) if held else plain
        shift, best = self._search(model, tp, y, centre)
        if math.isnan(shift):
            return nothing(best)
        x = _detrend(tp, model(tp - shift))
        gain = float(x @ y) / float(x @ x) if float(x @ x) > 0 else math.nan
        if not abs(gain - 1.0) <= p.max_gain_error:
            return nothing(best)  # it follows, but not one to one: saturated or slack
        accepted = (held, shift)
        if not held:
            return _Outcome(shift, best, lock, locked, accepted, w.generation)
        # the fitted motor's own phase delay from the targets' sample times: the same search,
        # on the model's angle at times spread over the holds (as a plain estimate of a motor
        # read back at every phase would be), near d + the hold's mean age + H/2 + τ
        grid = np.arange(tp[0], tp[-1], max(hold / 2.7, 0.002))
        ym = _detrend(grid, model(grid - shift))
        guess = shift + float(np.mean(ta - tc)) + hold / 2 + lag
        delay, _ = self._search(plain, grid, ym, guess, span=p.band / 2, threshold=0.9)
        if not 0.0 <= delay <= p.max_delay:
            return nothing(best)  # beyond the search (NaN: its peak at the edge)
        return _Outcome(delay, best, lock, locked, accepted, w.generation)

    def _search(self, model: Callable[[np.ndarray], np.ndarray], tp: np.ndarray,
                y: np.ndarray, centre: float | None, span: float | None = None,
                threshold: float | None = None) -> tuple[float, float]:
        """(shift, correlation) of the best alignment of ``model(t − shift)`` with the
        detrended ``y`` at ``tp``: a coarse grid over the whole range, or ``span`` (default
        ``band``) either side of ``centre`` with the whole range again if the peak is at its
        edge, then a fine grid and a parabola through the peak. NaN: the peak at the edge of
        the range, or a correlation below ``threshold`` (default ``min_correlation``)."""
        p = self.params
        yy = math.sqrt(float(y @ y))

        def correlation(shifts: np.ndarray) -> np.ndarray:
            # the model's angle at t_j − D for every D (rows) and read-back time t_j (columns)
            X = model((tp[None, :] - shifts[:, None]).ravel())
            X = _detrend_rows(tp, X.reshape(shifts.size, -1))
            norm = np.sqrt(np.sum(X * X, axis=1)) * yy
            return np.asarray((X @ y) / np.where(norm > 0, norm, np.inf))

        full = np.arange(0.0, p.max_delay + 0.5 * p.coarse, p.coarse)
        coarse = full
        width = p.band if span is None else span
        if centre is not None and width > 0:
            near = np.abs(full - centre) <= width
            if np.count_nonzero(near) >= 3:
                coarse = full[near]
        c = correlation(coarse)
        j = int(np.argmax(c))
        if coarse is not full and (j == 0 or j == coarse.size - 1) \
                and 0.0 < coarse[j] < full[-1]:
            coarse = full  # the peak at the band's edge: the whole range
            c = correlation(coarse)
            j = int(np.argmax(c))
        if j == 0 or j == coarse.size - 1:
            return math.nan, float(c[j])  # the peak at the edge of the search
        fine = np.arange(coarse[j - 1], coarse[j + 1] + 0.5 * p.resolution, p.resolution)
        corr = correlation(fine)
        i = int(np.argmax(corr))
        best = float(corr[i])
        if best < (p.min_correlation if threshold is None else threshold):
            return math.nan, best  # a poor fit: the motor does not follow its command
        shift = float(fine[i])
        if 0 < i < fine.size - 1:  # the parabola through the peak and its neighbours
            c0, c1, c2 = corr[i - 1], corr[i], corr[i + 1]
            denom = c0 - 2 * c1 + c2
            shift += (0.5 * (c0 - c2) / denom if denom < 0 else 0.0) * p.resolution
        return shift, best


def warm_up(lag: float | None) -> None:
    """Run a few windows of each model on a made-up motion, so that the first window of a run
    does not pay numpy's first calls and imports (about 12 ms, against the rig loop's 1 ms)."""
    for model_lag, spread in ((None, 0.007), (lag, 0.0)):
        est = ActuatorDelayEstimator(initial=0.0, lag=model_lag)
        for k in range(round(6.0 / 0.02)):
            t = 0.02 * k
            est.command(t, 0.1 * math.sin(3.0 * t), t)
            est.position(t + spread * (k % 3), 0.1 * math.sin(3.0 * (t - 0.03)))
            est.update(t)


def _phase_locked(ta: np.ndarray, tp: np.ndarray) -> float:
    """How locked the read-backs ``tp`` are to the hold of the targets taken at ``ta``: the
    mean resultant length |mean(exp(2πi·s_j))| of each one's place s_j ∈ [0, 1) in its hold
    (1: every read-back at one point of the hold; 0: spread over it)."""
    k = np.searchsorted(ta, tp, side="right") - 1
    ok = (k >= 0) & (k + 1 < ta.size)
    t, k = tp[ok], k[ok]
    hold = ta[k + 1] - ta[k]
    ok = hold > 0
    if not np.any(ok):
        return 0.0
    s = (t[ok] - ta[k[ok]]) / hold[ok]
    return float(abs(np.mean(np.exp(2j * math.pi * s))))


def _held(ta: np.ndarray, xc: np.ndarray, lag: float) -> Callable[[np.ndarray], np.ndarray]:
    """The angle of a first-order lag τ driven by the staircase of targets ``xc`` taken at
    ``ta``, as a function of time (exact between the steps; at rest on the first target before
    it): y(a_k + s) = c_k + (y(a_k) − c_k)·exp(−s/τ), 0 ≤ s < a_{k+1} − a_k."""
    at = np.empty_like(xc)  # y(a_k)
    at[0] = xc[0]
    if lag > 0:
        decay = np.exp(-np.diff(ta) / lag)
        for k in range(xc.size - 1):
            at[k + 1] = xc[k] + (at[k] - xc[k]) * decay[k]
    else:
        at[1:] = xc[:-1]

    def angle(u: np.ndarray) -> np.ndarray:
        k = np.clip(np.searchsorted(ta, u, side="right") - 1, 0, xc.size - 1)
        if lag <= 0:
            return np.asarray(xc[k])
        s = np.maximum(u - ta[k], 0.0)
        return np.asarray(xc[k] + (at[k] - xc[k]) * np.exp(-s / lag))

    return angle


def _detrend(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``x`` minus its least-squares line in ``t``."""
    tc = t - t.mean()
    tt = float(tc @ tc)
    return np.asarray(x - x.mean() - (float(x @ tc) / tt if tt > 0 else 0.0) * tc)


def _detrend_rows(t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Each row of ``X`` (sampled at ``t``) minus its least-squares line."""
    tc = t - t.mean()
    mean = X.mean(axis=1, keepdims=True)
    slope = (X @ tc)[:, None] / float(tc @ tc)
    return X - mean - slope * tc[None, :]
