"""The Pisa/IIT SoftHand as a plant: one motor, five fingers on an adaptive synergy, elastic links.

Pure and deterministic (no I/O, no randomness): the firmware emulator steps it behind the serial pty,
the batch world steps it on a simulated clock, and the controller tests drive it directly.

Model (see docs/physics.md):
- The firmware runs a position loop on the motor: speed = gain x (reference - position), limited to the
  speed that closes the hand in about a second, slowed by load (DC motor torque-speed line), with a
  finite acceleration.
- Motor closure s = position / max_ticks in 0..1. Each finger i is pulled towards s through its own
  elastic link of stiffness k_link (N per unit closure). A free finger follows s; a finger blocked by
  the object stops at closure q_i where the link force k_link (s - q_i) balances the contact force
  F_i(q_i) given by the ContactModel. The motor can keep going while the links stretch.
- Motor current = idle + friction (when moving) + return-elastic load, which grows steeply with finger
  closure (the elastic ligaments extend as the hand closes: the paper's explanation of higher peak
  currents on small objects) + tendon load proportional to the summed link forces. The firmware
  current limit caps it: the motor stalls where the load current reaches the limit (and yields back
  if the load rises above it).
- Tendon friction (off by default, on in the calibrated model, gentlegrasp.sim.model): the tendon slides
  through its routing only when the motor side's tension exceeds the fingers' side by the friction,
  a fixed fraction of the tension (capstan friction). Between the two edges the motor only stretches
  the tendon: a play of tension-dependent width between the motor position and the position that
  drives the fingers, and a motor current between (1 - f) and (1 + f) times the fingers' load.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from gentlegrasp.comms.channels import N_FINGERS
from gentlegrasp.hand.model import DEFAULT_MODEL


@dataclass
class SoftHandParams:
    """SoftHand plant parameters. [ref] = from the reference facts (qb protocol notes, paper);
    [assumed] = not published, chosen to be plausible and to reproduce the paper's observations."""

    # [ref] closure range in encoder ticks, 0 open .. max_ticks closed (gentlegrasp.hand.model).
    max_ticks: int = DEFAULT_MODEL.max_ticks
    # [assumed] time for a full 0 -> max_ticks closure at the speed limit ("about a second").
    closure_time_s: float = 1.0
    # [assumed] firmware position loop, as a proportional speed command (1/s): speed = gain x error.
    # The firmware's PID [0.04, 0, 0.06] acts on PWM; 60/s gives a ~17 ms time constant near the target.
    position_gain_per_s: float = 60.0
    # Firmware position loop as the qbrobotics firmware has it (the calibrated model; 0 = the speed
    # servo above): PWM = this x (reference - position), proportional only (default PID [0.04, 0, 0.06],
    # PWM full scale 100), the motor's speed following the PWM left after holding the load, and the
    # gearbox's static / kinetic friction as PWM shares.
    firmware_pwm_per_tick: float = 0.0
    motor_static_friction_pwm: float = 0.0
    motor_kinetic_friction_pwm: float = 0.0
    # [assumed] motor+gearbox acceleration limit, ticks/s^2 (full speed in ~30 ms).
    max_accel_ticks_s2: float = 6.0e5
    # [ref] firmware current limit, mA (qbrobotics default 750; NMMI builds 1500).
    current_limit_ma: float = 750.0
    # [assumed] current at which the motor would stall at full PWM (torque-speed line): load slows it.
    stall_current_ma: float = 1500.0
    # [assumed] current drawn when active and still, no load (electronics/holding), mA.
    idle_current_ma: float = 6.0
    # [assumed] friction current while moving: coulomb part + viscous part at full speed, mA.
    # No-load closing current stays small (~40-60 mA until the hand is nearly closed).
    coulomb_current_ma: float = 18.0
    viscous_current_ma: float = 22.0
    # [assumed] speed (fraction of the limit) over which the coulomb friction current builds up.
    friction_smoothing: float = 0.02
    # [assumed] return-elastic (ligament) load: current to hold the fingers at closure q with no object
    # is return_current_ma x mean(q)^return_exponent (steep near full closure; "greater extension of the
    # elastic links when the hand is near closed", paper Sec. IV-A).
    return_current_ma: float = 190.0
    return_exponent: float = 4.0
    # [assumed] elastic link stiffness per finger, N of fingertip force per unit of closure difference
    # (motor closure - finger closure). 40 N/unit with ~110 mm fingertip travel = 0.36 N/mm.
    link_stiffness_n: float = 40.0
    # [assumed] tendon load: motor current per newton of summed link (fingertip) force, mA/N.
    # With link_stiffness_n: a gentle grasp (~2 N per finger) adds ~90 mA; a full squeeze on a rigid
    # object runs into the 750 mA limit.
    current_per_newton_ma: float = 9.0
    # [assumed] adaptive synergy: free closure of finger i = min(1, synergy[i] x s). Thumb slightly slower.
    synergy: tuple[float, ...] = (0.92, 1.0, 1.0, 1.0, 1.0)
    # [assumed] encoder 2 reads the motor shaft through a slightly different gearing (+0.2 %), and
    # encoder 3 the mean finger closure after the elastic links (synergy position), both in ticks.
    encoder2_scale: float = 1.002
    # [assumed] time constant of the firmware's current estimate (second current channel), s.
    current_estimate_tau_s: float = 0.02
    # Tendon friction (docs/physics.md, "The calibrated model"); all 0 = a frictionless tendon.
    # Kinetic and static friction of the tendon in its routing, as shares of its tension (capstan
    # friction, proportional to tension): while it slides the motor current is (1 + f) x the fingers'
    # load closing and (1 - f) x opening; to start it sliding again takes the static share.
    tendon_friction: float = 0.0
    tendon_static_friction: float = 0.0
    # the tendon's own compliance: motor travel per 100 mA of load current it takes up before the
    # friction lets the tendon slide, ticks (its stretch); the play is this x friction x load, plus
    # the gearbox and spool backlash.
    tendon_compliance_ticks_per_100ma: float = 0.0
    tendon_backlash_ticks: float = 0.0
    # below this sliding speed the tendon sticks again (the Stribeck rise of friction towards rest):
    # dragged slowly, it moves in stick-slip steps.
    tendon_stick_speed_ticks_s: float = 0.0
    # Integration substep (the firmware loop runs at 5 kHz; 1 ms is stable for the gains above).
    max_substep_s: float = 0.001
    synergy_arr: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.max_ticks <= 0 or self.closure_time_s <= 0:
            raise ValueError("max_ticks and closure_time_s must be positive")
        if self.current_limit_ma <= 0 or self.link_stiffness_n <= 0:
            raise ValueError("current_limit_ma and link_stiffness_n must be positive")
        if not 0.0 <= self.tendon_friction <= max(self.tendon_friction, self.tendon_static_friction) < 1.0:
            raise ValueError("tendon friction must be in [0, 1)")
        if min(self.tendon_backlash_ticks, self.tendon_compliance_ticks_per_100ma) < 0:
            raise ValueError("tendon backlash and compliance must be >= 0")
        if len(self.synergy) != N_FINGERS:
            raise ValueError(f"synergy needs {N_FINGERS} values, got {len(self.synergy)}")
        self.synergy_arr = np.asarray(self.synergy, dtype=float)

    @property
    def max_speed_ticks_s(self) -> float:
        """Speed limit: full closure in closure_time_s."""
        return self.max_ticks / self.closure_time_s


@runtime_checkable
class ContactModel(Protocol):
    """How finger closure meets an object.

    finger_forces(closure) gives the normal contact force (N) at each fingertip when the five fingers
    are at `closure` ((5,) array, 0 open .. 1 closed; thumb, index, middle, ring, little). It must be
    zero for a finger not touching and non-decreasing in that finger's own closure (the plant solves
    the link equilibrium per finger by a bracketed search that relies on this). It may depend on the
    model's own state (object pose, external load), which its owner updates between plant steps.
    """

    def finger_forces(self, closure: np.ndarray) -> np.ndarray: ...


class NoObject:
    """Empty hand: no finger ever touches anything."""

    def finger_forces(self, closure: np.ndarray) -> np.ndarray:
        return np.zeros(N_FINGERS)


# [assumed] fingertip travel along its arc per unit of finger closure, mm (SoftHand finger ~100 mm long,
# flexing ~90 degrees over the closure range).
FINGERTIP_TRAVEL_MM = 110.0


class ScriptedObject:
    """A test object: finger i touches at closure contact_closure[i] (None = never touches) and then
    pushes back linearly, F = stiffness x (q - contact) x travel_mm (a lumped skin+object spring)."""

    def __init__(
        self,
        contact_closure: Sequence[float | None],
        stiffness_n_per_mm: float = 2.0,
        travel_mm: float = FINGERTIP_TRAVEL_MM,
    ) -> None:
        if len(contact_closure) != N_FINGERS:
            raise ValueError(f"contact_closure needs {N_FINGERS} entries, got {len(contact_closure)}")
        if stiffness_n_per_mm <= 0:
            raise ValueError("stiffness_n_per_mm must be positive")
        self.touches = np.array([c is not None for c in contact_closure])
        self.contact_closure = np.array([np.inf if c is None else float(c) for c in contact_closure])
        self.stiffness_n_per_mm = float(stiffness_n_per_mm)
        self.travel_mm = float(travel_mm)

    def penetration_mm(self, closure: np.ndarray) -> np.ndarray:
        return np.where(self.touches, np.maximum(0.0, closure - self.contact_closure), 0.0) * self.travel_mm

    def finger_forces(self, closure: np.ndarray) -> np.ndarray:
        return self.stiffness_n_per_mm * self.penetration_mm(np.asarray(closure, dtype=float))

    def finger_forces_and_stiffness(self, closure: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forces and dF/dq (the plant's solver uses it for Newton steps)."""
        q = np.asarray(closure, dtype=float)
        touching = self.touches & (q >= self.contact_closure)
        return self.finger_forces(q), np.where(touching, self.stiffness_n_per_mm * self.travel_mm, 0.0)


def _illinois(g, lo: np.ndarray, hi: np.ndarray, g_lo: np.ndarray, g_hi: np.ndarray, tol: float,
              iters: int = 60) -> np.ndarray:
    """Vectorised Illinois (modified regula falsi) root finder for a function decreasing in x with
    g(lo) >= 0 >= g(hi). Converges superlinearly on the smooth contact laws, and never leaves the
    bracket, so kinks (the moment of touching) cannot throw it off."""
    lo, hi, g_lo, g_hi = lo.copy(), hi.copy(), g_lo.copy(), g_hi.copy()
    side = np.zeros(lo.shape, dtype=int)
    x = 0.5 * (lo + hi)
    for _ in range(iters):
        denom = g_lo - g_hi
        x = np.where(denom > 0.0, lo + g_lo * (hi - lo) / np.where(denom > 0.0, denom, 1.0), 0.5 * (lo + hi))
        gx = g(x)
        if np.all((np.abs(gx) < tol) | (hi - lo < 1e-13)):
            break
        pos = gx > 0.0
        lo = np.where(pos, x, lo)
        g_lo = np.where(pos, gx, np.where(side == -1, 0.5 * g_lo, g_lo))
        hi = np.where(pos, hi, x)
        g_hi = np.where(pos, np.where(side == 1, 0.5 * g_hi, g_hi), gx)
        side = np.where(pos, 1, -1)
    return x


def solve_link_equilibrium(
    free_closure: np.ndarray,
    link_stiffness_n: float,
    contact: ContactModel,
    guess: np.ndarray | None = None,
    tol_n: float = 1e-9,
) -> tuple[np.ndarray, np.ndarray]:
    """Finger closures q in [0, free] with k (free - q) = F(q) for every finger, and the forces F(q).

    g(q) = k (free - q) - F(q) is decreasing in q, so each finger has one root. Safeguarded Newton,
    warm-started from `guess` (the last solution: one or two iterations per step); a step that leaves
    the bracket is replaced by bisection, so kinks (the moment of touching) cannot throw it off. The
    contact model may offer finger_forces_and_stiffness(q) -> (F, dF/dq); otherwise dF/dq is taken by a
    finite difference. Fingers that do not touch at their free closure are settled by a single
    contact evaluation (an empty hand costs one call).
    """
    free = np.asarray(free_closure, dtype=float)
    fast = getattr(contact, "solve_links", None)  # a model's own scalar form of this solve (same numbers)
    if fast is not None:
        return fast(free, link_stiffness_n, guess, tol_n)
    f_free = np.asarray(contact.finger_forces(free), dtype=float)
    if not np.any(f_free > 0.0):
        return free.copy(), np.zeros(N_FINGERS)
    blocked = f_free > 0.0
    fs = getattr(contact, "finger_forces_and_stiffness", None)

    def eval_g(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if fs is not None:
            f, df = fs(q)
            f, df = np.asarray(f, dtype=float), np.asarray(df, dtype=float)
        else:
            f = np.asarray(contact.finger_forces(q), dtype=float)
            h = 1e-7
            df = (np.asarray(contact.finger_forces(q + h), dtype=float) - f) / h
        return link_stiffness_n * (free - q) - f, -link_stiffness_n - np.maximum(df, 0.0), f

    lo = np.zeros(N_FINGERS)
    hi = free.copy()
    q = free.copy() if guess is None else np.minimum(np.maximum(np.asarray(guess, dtype=float), 0.0), free)
    f = f_free
    converged = False
    for _ in range(60):
        g, dg, f = eval_g(q)
        done = (np.abs(g) <= tol_n) | ~blocked | (hi - lo <= 1e-13)
        if np.all(done):
            converged = True
            break
        pos = g > 0.0
        lo = np.where(pos, q, lo)
        hi = np.where(pos, hi, q)
        newton = q - g / dg
        inside = (newton > lo) & (newton < hi)
        q = np.where(done, q, np.where(inside, newton, 0.5 * (lo + hi)))
    q = np.where(blocked, q, free)
    if not converged:
        f = np.asarray(contact.finger_forces(q), dtype=float)
    f = np.where(blocked, f, f_free)
    return q, f


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else (hi if x > hi else float(x))


class SoftHandPlant:
    """SoftHand motor + synergy + elastic links + contact, stepped in simulated time."""

    def __init__(self, params: SoftHandParams | None = None, contact: ContactModel | None = None) -> None:
        self.params = params or SoftHandParams()
        self.contact: ContactModel = contact if contact is not None else NoObject()
        self.active = False
        self.reference = 0.0
        self.motor_position = 0.0
        self.motor_velocity = 0.0  # ticks/s
        self.tendon_position = 0.0  # ticks: the position that drives the fingers (= motor without tendon play)
        self.finger_closure = np.zeros(N_FINGERS)
        self.finger_force = np.zeros(N_FINGERS)
        self.current_ma = 0.0
        self.current_estimate_ma = 0.0
        self._half_width = 0.0  # tendon play at the last load, kinetic and static (0 without tendon friction)
        self._half_width_static = 0.0
        self._tendon_sliding = False
        self.stalled = False  # the current limit stopped the motor on the last substep
        self.time_s = 0.0

    # -- commands ---------------------------------------------------------------------------------
    def activate(self, on: bool) -> None:
        """Motor on/off. Like the firmware, switching on sets the reference to the current position."""
        if on and not self.active:
            self.reference = self.motor_position
        self.active = bool(on)
        if not self.active:
            self.motor_velocity = 0.0

    def set_reference(self, ticks: float) -> None:
        """Position reference, clipped to the hand's range (as the firmware does)."""
        self.reference = _clamp(float(ticks), 0.0, float(self.params.max_ticks))  # np.clip's value, cheaper

    def set_contact(self, contact: ContactModel | None) -> None:
        """Swap the object model (e.g. the object was taken out of the hand)."""
        self.contact = contact if contact is not None else NoObject()
        self._update_fingers()

    # -- physics ----------------------------------------------------------------------------------
    def _play(self, load_ma: float, friction: float) -> float:
        """Half-width of the play between motor and tendon (ticks) at this load current and friction share."""
        p = self.params
        return p.tendon_backlash_ticks + p.tendon_compliance_ticks_per_100ma * friction * max(0.0, load_ma) * 0.01

    def _tendon_for(self, motor_ticks: float) -> float:
        """Where the fingers' drive is when the motor is at motor_ticks. A stuck tendon moves only once the
        motor has stretched it past the static friction, and then slips back to the kinetic edge of the
        play (stick-slip); a sliding one follows at the kinetic edge."""
        hw = self._half_width
        if hw <= 0.0:
            return motor_ticks
        st = self.tendon_position
        lag = motor_ticks - st
        edge = hw if self._tendon_sliding else self._half_width_static
        if lag > edge:
            return motor_ticks - hw
        if lag < -edge:
            return motor_ticks + hw
        return st

    def _motor_side(self, load_ma: float, motor_ticks: float, tendon_ticks: float) -> float:
        """Motor current for the fingers' load current: the tendon's stretch takes (1 + f x lag / play)
        times the fingers' load (f kinetic; up to the static share while it sticks)."""
        f, hw = self.params.tendon_friction, self._half_width
        if f == 0.0 or hw <= 0.0:
            return load_ma
        fs = max(f, self.params.tendon_static_friction)
        return load_ma * (1.0 + _clamp(f * (motor_ticks - tendon_ticks) / hw, -fs, fs))

    def _fingers_at(self, motor_ticks: float) -> tuple[np.ndarray, np.ndarray]:
        p = self.params
        s = self._tendon_for(motor_ticks) / p.max_ticks
        free = np.minimum(1.0, p.synergy_arr * s)
        return solve_link_equilibrium(free, p.link_stiffness_n, self.contact, guess=self.finger_closure)

    def _load_current(self, q: np.ndarray, force: np.ndarray) -> float:
        """Current needed to hold the motor still against the ligaments and the link forces."""
        p = self.params
        # sum(list) adds in np.sum's order for five elements (and / 5 is np.mean): the same numbers, cheaper
        ret = p.return_current_ma * (sum(q.tolist()) / len(q)) ** p.return_exponent
        return ret + p.current_per_newton_ma * sum(force.tolist())

    def load_current_at(self, motor_ticks: float) -> float:
        """Static load current (mA, idle included) if the motor were at motor_ticks, object as now."""
        q, f = self._fingers_at(motor_ticks)
        load = self._motor_side(self._load_current(q, f), motor_ticks, self._tendon_for(motor_ticks))
        return self.params.idle_current_ma + load

    def _update_fingers(self) -> None:
        self.finger_closure, self.finger_force = self._fingers_at(self.motor_position)

    def step(self, dt: float) -> None:
        """Advance dt seconds: firmware position loop, motor limits, link equilibrium, current."""
        if dt < 0:
            raise ValueError("dt must be >= 0")
        n = max(1, int(np.ceil(dt / self.params.max_substep_s - 1e-9)))
        h = dt / n
        for _ in range(n):
            self._substep(h)
        self.time_s += dt

    def _substep(self, h: float) -> None:
        p = self.params
        m0 = self.motor_position
        q0, f0 = self.finger_closure, self.finger_force
        fingers0 = self._load_current(q0, f0)
        if p.tendon_friction > 0.0 or p.tendon_backlash_ticks > 0.0:
            self._half_width = self._play(fingers0, p.tendon_friction)
            self._half_width_static = self._play(fingers0, max(p.tendon_friction, p.tendon_static_friction))
        load0 = p.idle_current_ma + self._motor_side(fingers0, m0, self.tendon_position)
        self.stalled = False
        if not self.active or h == 0.0:
            # Motor off: the high-ratio gearbox holds the position; the fingers still respond to the object.
            self.motor_velocity = 0.0
            self._update_fingers()
            self.current_ma = 0.0
            self._filter_estimate(h)
            return
        vmax = p.max_speed_ticks_s
        if p.firmware_pwm_per_tick > 0.0:
            v_cmd = self._pwm_speed(load0, vmax)
        else:
            v_cmd = _clamp(p.position_gain_per_s * (self.reference - m0), -vmax, vmax)
            if v_cmd > 0.0:  # closing works against the load: torque-speed line
                v_cmd *= max(0.0, 1.0 - load0 / p.stall_current_ma)
        dv = _clamp(v_cmd - self.motor_velocity, -p.max_accel_ticks_s2 * h, p.max_accel_ticks_s2 * h)
        v = self.motor_velocity + dv
        m1 = _clamp(m0 + v * h, 0.0, float(p.max_ticks))
        q1, f1 = self._fingers_at(m1)
        load1 = p.idle_current_ma + self._motor_side(self._load_current(q1, f1), m1, self._tendon_for(m1))
        if load1 > p.current_limit_ma and m1 >= m0:
            # Current limit: the motor cannot hold more load; it stops (or is back-driven) where the load
            # current equals the limit, at most at the speed limit.
            m_lo = max(0.0, m0 - vmax * h) if load0 > p.current_limit_ma else m0
            lim = p.current_limit_ma
            h_lo = self.load_current_at(m_lo) - lim
            if h_lo > 0.0:
                m1 = m_lo
            else:

                def over(m: np.ndarray) -> np.ndarray:
                    return np.array([lim - self.load_current_at(float(m[0]))])

                m1 = float(_illinois(over, np.array([m_lo]), np.array([m1]), np.array([-h_lo]),
                                     np.array([lim - load1]), tol=1e-3, iters=40)[0])
            q1, f1 = self._fingers_at(m1)
            load1 = p.idle_current_ma + self._motor_side(self._load_current(q1, f1), m1, self._tendon_for(m1))
            self.stalled = True
        v = (m1 - m0) / h
        st1 = self._tendon_for(m1)
        if self._half_width > 0.0:
            # it keeps sliding while the motor drags it fast enough; it sticks when the motor stops, turns
            # back, or drags it slower than the stick speed
            speed = abs(st1 - self.tendon_position) / h
            self._tendon_sliding = speed > 0.0 and speed >= p.tendon_stick_speed_ticks_s
        self.tendon_position = st1
        self.motor_position = m1
        self.motor_velocity = v
        self.finger_closure, self.finger_force = q1, f1
        speed = abs(v) / vmax
        # Coulomb friction, smoothed over small speeds (fine corrections draw little extra current).
        fric = p.coulomb_current_ma * math.tanh(speed / p.friction_smoothing) + p.viscous_current_ma * speed
        if v >= 0.0:
            cur = load1 + fric
        else:  # opening: the ligaments and links help, friction opposes
            cur = max(p.idle_current_ma, load1 - fric)
        self.current_ma = min(cur, p.current_limit_ma)
        self._filter_estimate(h)

    def _pwm_speed(self, load_ma: float, vmax: float) -> float:
        """The firmware's proportional position loop on PWM (no integral): the motor's speed follows the
        PWM left over from holding the load (the torque-speed line of the DC motor), so it settles short of
        a loaded reference by load / gain; a PWM that cannot overcome the gearbox's static friction does
        not turn it at all."""
        p = self.params
        pwm = _clamp(p.firmware_pwm_per_tick * (self.reference - self.motor_position), -1.0, 1.0)
        drive = pwm - load_ma / p.stall_current_ma  # the load resists closing and helps opening
        if abs(self.motor_velocity) < 1e-6 and abs(drive) <= p.motor_static_friction_pwm:
            return 0.0  # stuck
        drive -= math.copysign(min(abs(drive), p.motor_kinetic_friction_pwm), drive)
        return _clamp(vmax * drive, -vmax, vmax)

    def _filter_estimate(self, h: float) -> None:
        # a float, not numpy's scalar: the estimate is read (rounded) for every serial request
        a = float(1.0 - np.exp(-h / self.params.current_estimate_tau_s)) if h > 0 else 0.0
        self.current_estimate_ma += a * (self.current_ma - self.current_estimate_ma)

    # -- measurements ---------------------------------------------------------------------------
    def encoders(self) -> tuple[int, int, int]:
        """Three encoder readings, ticks: motor, motor through a second gearing, synergy (mean finger)."""
        p = self.params
        m = self.motor_position
        e2 = min(m * p.encoder2_scale, float(p.max_ticks))
        e3 = sum(self.finger_closure.tolist()) / N_FINGERS * p.max_ticks  # = np.mean, cheaper
        return int(round(m)), int(round(e2)), int(round(e3))

    def currents_ma(self) -> tuple[int, int]:
        """Motor current and the firmware's (lagged) estimate, mA."""
        return int(round(self.current_ma)), int(round(self.current_estimate_ma))

    @property
    def motor_closure(self) -> float:
        """Motor closure s, 0..1."""
        return self.motor_position / self.params.max_ticks
