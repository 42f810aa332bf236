"""The virtual rig: the thesis rig's physics behind the same interface as the hardware.

Geometry (Fig. 6.1, 8.2). ``x`` is the physical mass position, growing toward the wheel and
measured from the mass's rest position with a slack wire. The wire runs from the wheel rim to the
mass; ``θ_w`` grows when the wheel winds the wire in, ``θ_M`` is the motor (output-shaft) angle.

    m_P·ẍ   = −k_P·x − b_P·ẋ + T                               (physical substructure)
    J_w·θ̈_w = k_s·(θ_M − θ_w) − T·r − τ_friction                (wheel on the clock spring, 8.1)
    T       = max(0, k_wire·δ + c_wire·δ̇),  δ = r·θ_w − x + ℓ   (wire: it can only pull)

so that at rest k_s(θ_M − θ_w) = T·r (8.1). Friction on the wheel is Coulomb plus viscous,
applied implicitly in the velocity update (the wheel sticks when the other torques cannot
overcome the Coulomb torque). The motor is a position servo: a command sent at ``t`` becomes its
target at ``t + motor_dead_time`` (9.2.1, Fig. 9.6), which it follows through a first-order lag,
limited in speed, and it can never hold more than ``motor_torque_max`` against the spring
(θ_M is held within θ_w ± τ_max/k_s: the drive yields).

Sensors: wheel encoder with 4096·O_wheel/O_encoder counts per revolution (7.1) that loses a
fraction of the motion inside a slip zone (11.3); HC-SR04 ultrasound with Gaussian noise and
outliers from nearby objects (7.2.1); the force ring's bridge voltage through the inverse of its
calibration (7.2.3) with noise, plus narrow-band transmission vibrations (≈ 17.5 Hz wheel/spring
and ≈ 33 Hz wire modes, 10.4) as seen in the force spectra. Every random source is drawn from its
own stream of one seed; the vibration is generated in blocks as the rig runs, so its memory does
not grow with the run's length and its values do not depend on the block size or the duration.
Physics is integrated with a semi-implicit Euler step of ``rig.dt``, independent of the control
period.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from rthm.config import RigConfig
from rthm.rig.interface import SensorFrame, calibration_of, rest_position


@dataclass(frozen=True)
class RigState:
    """Physical state of the virtual rig (a value: copy and compare freely)."""

    t: float
    x: float
    v: float
    theta_w: float
    omega_w: float
    theta_M: float
    theta_e: float
    target: float
    tension: float


US_MIN_RANGE = 0.02  # m: the HC-SR04's shortest distance (7.2.1)


def _ar2_filter(e: np.ndarray, den: list[float], z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``y[k] = e[k] − den[1]·y[k−1] − den[2]·y[k−2]`` from the state ``z``, as
    ``scipy.signal.lfilter([1.0], den, e, zi=z)`` computes it (its transposed direct form II,
    the same operations in the same order less the products with its zero numerator terms,
    which change at most the sign of a zero: the same bits, a test compares them); returns
    ``(y, z)``. Here and not from scipy: importing ``scipy.signal`` costs the rig service
    about 1.5 s of CPU at every start."""
    a1, a2 = den[1], den[2]
    z0, z1 = float(z[0]), float(z[1])
    y = []
    for x in e.tolist():
        out = z0 + x
        z0 = z1 - out * a1
        z1 = -(out * a2)
        y.append(out)
    return np.array(y), np.array([z0, z1])


def _ar2_gain(rho: float, c: float) -> float:
    """Stationary std of y[k] = 2ρc·y[k−1] − ρ²·y[k−2] + e[k] for unit-variance e."""
    a1, a2 = 2.0 * rho * c, -(rho**2)
    var = (1.0 - a2) / ((1.0 + a2) * ((1.0 - a2) ** 2 - a1**2))
    return math.sqrt(var)


class VibrationSource:
    """Sum of narrow-band resonators at the vibration frequencies, one sample per ``dt`` [N].

    Each resonator is an AR(2) filter ``y[k] = 2ρc·y[k−1] − ρ²·y[k−2] + σ·e[k]`` with
    ``ρ = e^(−ζωdt)``, ``c = cos(ω dt √(1 − ζ²))``, white ``e`` from its own random stream and
    ``σ`` scaled so that ``y`` has the configured rms; the first ``warmup`` samples (the filter's
    start transient) are discarded. Samples are generated ``block`` at a time with the filter
    state carried over, so the series is the same for any block size and any run length, and
    only one block is held in memory; the default block (1024 samples, 1 s at 1 kHz) takes
    about 0.3 ms a resonator to generate, a short pause for a real-time rig service.

    Parameters
    ----------
    params : rig parameters (``vib_freqs``, ``vib_amplitudes``, ``vib_damping``, ``dt``)
    seed_sequence : source of the resonators' random streams
    block : samples generated at a time, >= 1
    warmup : samples discarded at the start of each resonator, >= 0
    """

    def __init__(
        self,
        params: RigConfig,
        seed_sequence: np.random.SeedSequence,
        *,
        block: int = 1024,
        warmup: int = 2000,
    ) -> None:
        if block < 1:
            raise ValueError(f"block must be >= 1 sample (got {block})")
        if warmup < 0:
            raise ValueError(f"warmup must be >= 0 samples (got {warmup})")
        p = params
        self.block = block
        self._resonators: list[tuple[np.random.Generator, float, list[float], np.ndarray]] = []
        live = [(f, a) for f, a in zip(p.vib_freqs, p.vib_amplitudes, strict=True) if a != 0.0]
        for (f, amp), ss in zip(live, seed_sequence.spawn(len(live)), strict=True):
            w = 2.0 * math.pi * f
            rho = math.exp(-p.vib_damping * w * p.dt)
            c = math.cos(w * p.dt * math.sqrt(max(1.0 - p.vib_damping**2, 0.0)))
            den = [1.0, -2.0 * rho * c, rho**2]  # y[k] = 2ρc·y[k−1] − ρ²·y[k−2] + σ·e[k]
            rng = np.random.default_rng(ss)
            sigma = amp / _ar2_gain(rho, c)
            zi = np.zeros(2)
            if warmup:
                _, zi = _ar2_filter(rng.standard_normal(warmup) * sigma, den, zi)
            self._resonators.append((rng, sigma, den, zi))
        self._start = 0  # index of the first sample of the block held
        self._values = np.zeros(0)

    def _next_block(self) -> None:
        self._start += self._values.size
        total = np.zeros(self.block)
        for i, (rng, sigma, den, zi) in enumerate(self._resonators):
            y, zi = _ar2_filter(rng.standard_normal(self.block) * sigma, den, zi)
            self._resonators[i] = (rng, sigma, den, zi)
            total += y
        self._values = total

    def at(self, k: int) -> float:
        """The vibration force of sample ``k`` [N]; ``k`` never moves backwards by a block."""
        if k < self._start:
            raise ValueError(f"vibration sample {k} is before the block held (from {self._start})")
        while k >= self._start + self._values.size:
            self._next_block()
        return float(self._values[k - self._start])


class VirtualRig:
    """Sensor and motor backend simulating the rig (see the module docstring).

    Parameters
    ----------
    params : rig parameters (defaults: the thesis rig)
    seed : seed of the rig's random sources
    duration : length of the run [s]; not needed (the vibration is generated as the rig runs,
        for as long as it runs), accepted so that callers may state it
    tension : initial wire tension [N] (0 with the wire detached)
    attached : whether the wire is attached to the mass (False: free decay)
    vibration_block : samples of vibration generated at a time (memory only: the values do not
        depend on it)
    """

    def __init__(
        self,
        params: RigConfig,
        *,
        seed: int,
        duration: float | None = None,
        tension: float = 2.0,
        attached: bool = True,
        vibration_block: int = 1024,
    ) -> None:
        del duration  # the vibration is generated block by block, as far as the rig runs
        p = params
        self.params = p
        self.calibration = calibration_of(p)
        self.attached = attached
        self.enabled = False
        self.k_P = p.k_P
        self.b_P = 2.0 * p.zeta_P * math.sqrt(self.k_P * p.m_P)
        tension = tension if attached else 0.0
        x = rest_position(p, tension, attached=attached)
        self._ell = tension / p.k_wire + x  # δ = r·θ_w − x + ℓ gives T0 at θ_w = 0
        theta_M = tension * p.r / p.k_s
        self.state = RigState(
            t=0.0, x=x, v=0.0, theta_w=0.0, omega_w=0.0, theta_M=theta_M, theta_e=0.0,
            target=theta_M, tension=tension,
        )
        self.initial_position = x
        self._commands: deque[tuple[float, float]] = deque()
        self._counter = 0
        streams = np.random.SeedSequence(seed).spawn(4)
        self._rngs = [np.random.default_rng(s) for s in streams]
        self._vib = VibrationSource(p, streams[0], block=vibration_block)
        self.max_tension = tension
        self.min_tension = tension

    # -- motor backend ---------------------------------------------------------------------
    def enable(self) -> None:
        self.enabled = True

    def disable(self) -> None:
        self.enabled = False
        self._commands.clear()

    def command(self, angle: float, t: float) -> None:
        """Queue an absolute target that the motor starts to follow after its dead time."""
        if not math.isfinite(angle):
            raise ValueError(f"motor command must be finite (got {angle!r})")
        if self.enabled:
            self._commands.append((t + self.params.motor_dead_time, angle))

    # -- sensor backend --------------------------------------------------------------------
    def read(self, t: float) -> SensorFrame:
        """Sample every sensor at the current physics state (``t`` must be the rig's time)."""
        s, p, cal = self.state, self.params, self.calibration
        if abs(t - s.t) > 0.5 * p.dt:
            raise ValueError(f"read at t={t} but the rig is at t={s.t}; advance it first")
        rng_us, rng_force = self._rngs[1], self._rngs[2]
        count = math.floor(s.theta_e * cal.counts_per_rev / (2.0 * math.pi))
        distance = p.us_distance - s.x + p.us_noise * rng_us.standard_normal()
        if rng_us.random() < p.us_outlier_prob:
            distance = 0.02 + rng_us.random() * max(distance - 0.02, 0.0)
        distance = max(distance, US_MIN_RANGE)  # a mass closer than that reads as that
        force = s.tension + self._vib.at(round(s.t / p.dt)) if self.attached else 0.0
        voltage = cal.voltage(force) + p.bridge_noise * rng_force.standard_normal()
        res = p.motor_resolution
        motor = round(s.theta_M / res) * res if res > 0.0 else s.theta_M
        frame = SensorFrame(
            t=t, counter=self._counter, encoder_count=count,
            us_echo=cal.echo(p.us_distance - distance), bridge_voltage=voltage,
            motor_position=motor,
        )
        self._counter += 1
        return frame

    # -- physics ---------------------------------------------------------------------------
    def advance(self, t_end: float) -> None:
        """Integrate the physics from the current time to ``t_end`` in steps of ``rig.dt``."""
        p = self.params
        s = self.state
        n = round((t_end - s.t) / p.dt)
        if n < 0:
            raise ValueError(f"cannot advance backwards (from {s.t} to {t_end})")
        dt = p.dt
        m, kP, bP = p.m_P, self.k_P, self.b_P
        ks, r, J = p.k_s, p.r, p.J_w
        kw, cw, ell = p.k_wire, p.c_wire, self._ell
        tc, bv = p.friction_coulomb, p.friction_viscous
        fixed, attached = p.mass_fixed, self.attached
        lag = p.motor_lag
        alpha = 1.0 - math.exp(-dt / lag) if lag > 0.0 else 1.0
        dmax = p.motor_speed_max * dt
        hold = p.motor_torque_max / ks
        slip = p.encoder_slip
        z0, z1 = p.encoder_slip_zone
        slip_dir = p.encoder_slip_direction
        x, v, th, om = s.x, s.v, s.theta_w, s.omega_w
        thM, the, target = s.theta_M, s.theta_e, s.target
        T = s.tension
        t0 = s.t
        commands = self._commands
        tmin, tmax = self.min_tension, self.max_tension
        for i in range(1, n + 1):
            t = t0 + i * dt
            # a target takes effect in the first step that starts at or after its time
            while commands and commands[0][0] <= t - dt + 1e-12:
                target = commands.popleft()[1]
            # motor: first-order lag toward the target, speed-limited, torque-limited
            if self.enabled:
                step = alpha * (target - thM)
                if step > dmax:
                    step = dmax
                elif step < -dmax:
                    step = -dmax
                thM += step
            if thM > th + hold:
                thM = th + hold
            elif thM < th - hold:
                thM = th - hold
            # wire tension (only pulls)
            if attached:
                delta = r * th - x + ell
                T = kw * delta + cw * (r * om - v) if delta > 0.0 else 0.0
                if T < 0.0:
                    T = 0.0
            else:
                T = 0.0
            if T > tmax:
                tmax = T
            if T < tmin:
                tmin = T
            # wheel: semi-implicit Euler with implicit Coulomb friction (stick when it can)
            tau = ks * (thM - th) - T * r
            om_free = (om * J + dt * tau) / (J + dt * bv)
            impulse = dt * tc / (J + dt * bv)
            if om_free > impulse:
                om = om_free - impulse
            elif om_free < -impulse:
                om = om_free + impulse
            else:
                om = 0.0
            dth = om * dt
            if (slip > 0.0 and z0 <= th % (2.0 * math.pi) <= z1
                    and (slip_dir == 0 or slip_dir * dth > 0.0)):
                the += dth * (1.0 - slip)
            else:
                the += dth
            th += dth
            # physical mass
            if not fixed:
                v += dt * (-kP * x - bP * v + T) / m
                x += v * dt
        self.min_tension, self.max_tension = tmin, tmax
        self.state = RigState(
            t=t0 + n * dt, x=x, v=v, theta_w=th, omega_w=om, theta_M=thM, theta_e=the,
            target=target, tension=T,
        )
