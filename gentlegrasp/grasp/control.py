"""The switching grasp controller of Ford et al. (Sec. III-C), pure and deterministic.

No I/O and no clock: every step takes the cycle's complete inputs (including `now_utime`) and
returns the command, so a recorded GRASP_STATE stream can be re-run exactly (gentlegrasp.grasp.replaycheck).

Control law (docs/controller.md has the full derivation and the paper's values beside ours):

* epsilon = 1 when any finger's deformation Delta_n exceeds `contact_threshold` (paper: 0.05).
* epsilon = 0: a proportional controller on the encoder position u towards full closure, in velocity
  form: the command moves at `approach_gain * (close_target - u)` ticks/s. The command is an
  integrated state, so this path can never make it jump; its lead over u is bounded (`max_lead`) so
  the command cannot run far ahead of slow fingers and crush the object at contact.
* epsilon = 1: a PI controller on mu = mean(Delta_n) over all five fingers, setpoint 0.5:
  command = kp * e + I, I' = ki * e, e = setpoint - mu.
* Bumpless transfer: both feedback paths are evaluated every cycle whatever the mode. Whenever the
  PI is not the path in force (approach, HOLD, OPEN, RELEASE, any safety override), its integrator
  tracks the command actually sent (I = command - kp * e), so at the switch to epsilon = 1 the PI
  output equals the command plus kp times the change of e in one cycle. Every path, and the
  switch itself, then passes one rate limit, so the command changes by at most rate * dt per cycle.
* Anti-windup: at the reference limits the integrator is clamped so the PI output does not pass the
  limit (back-calculation); while the rate limit holds the command back, integration is frozen
  (conditional integration) so the unrealised demand does not grow.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import gentlegrasp_msgs as msgs
from gentlegrasp import ConfigError
from gentlegrasp.comms.channels import N_FINGERS
from gentlegrasp.comms.fastcodec import FixedCodec
from gentlegrasp.hand.model import DEFAULT_MODEL, MAX_CLOSURE_TICKS

OPEN = msgs.grasp_request_t.OPEN
GRASP = msgs.grasp_request_t.GRASP
HOLD = msgs.grasp_request_t.HOLD
RELEASE = msgs.grasp_request_t.RELEASE
MODE_NAMES = {OPEN: "open", GRASP: "grasp", HOLD: "hold", RELEASE: "release"}

# grasp_state_t.safety codes
SAFE_OK = 0
SAFE_STALE_TACTILE = 1
SAFE_MISSING_SENSOR = 2
SAFE_ESTOP = 3
SAFE_OVER_CURRENT = 4
SAFE_STALE_HAND = 5
# the codes under which the controller holds (no closing) for want of fresh data
HOLD_FOR_DATA = frozenset({SAFE_MISSING_SENSOR, SAFE_STALE_TACTILE, SAFE_STALE_HAND})
SAFETY_NAMES = {
    SAFE_OK: "ok",
    SAFE_STALE_TACTILE: "stale tactile",
    SAFE_MISSING_SENSOR: "missing sensor",
    SAFE_ESTOP: "estop",
    SAFE_OVER_CURRENT: "over current",
    SAFE_STALE_HAND: "stale hand",
}

REF_MAX_TICKS = MAX_CLOSURE_TICKS  # no supported SoftHand closes further (gentlegrasp.hand.model)
ESTOP_ACTIONS = ("hold", "open")


def overridden(cfg: Any, what: str, kw: dict[str, Any]) -> Any:
    """A frozen config dataclass with some fields changed, validated; an unknown name is a ConfigError
    naming `what` the settings are for."""
    bad = sorted(set(kw) - {f.name for f in fields(cfg)})
    if bad:
        raise ConfigError(f"unknown {what} setting(s): {', '.join(bad)}")
    return replace(cfg, **kw).validate()


@dataclass(frozen=True)
class ControllerConfig:
    """Every gain and threshold of the controller. Paper values are quoted where the paper has one."""

    # -- contact switch and PI on mu ------------------------------------------------------------
    contact_threshold: float = 0.05  # epsilon = 1 when any Delta_n > this. Paper: 0.05 (same)
    setpoint: float = 0.5  # mu setpoint unless a GRASP_REQUEST sets one. Paper: 0.5 (same)
    kp_mu: float = 1500.0  # PI proportional gain, ticks per unit of mu error. Paper: not given
    ki_mu: float = 15000.0  # PI integral gain, ticks/s per unit of mu error. Paper: not given
    # -- approach (epsilon = 0): P on the encoder position u --------------------------------------
    close_target: float = float(DEFAULT_MODEL.max_ticks)  # u setpoint, ticks. Paper: "maximum closure"
    approach_gain: float = 4.0  # command rate per tick of (close_target - u), 1/s. Paper: not given
    max_lead: float = 2500.0  # approach may not push the command more than this ahead of u, ticks
    # -- command limits ---------------------------------------------------------------------------
    ref_min: float = 0.0  # reference lower limit, ticks (0 = fully open)
    ref_max: float = float(DEFAULT_MODEL.max_ticks)  # reference upper limit, ticks: the hand's closure range
    rate_close: float = 12000.0  # max closing rate of the command, ticks/s (~1.6 s full closure)
    rate_open: float = 25000.0  # max opening rate (OPEN mode, PI opening), ticks/s
    release_rate: float = 8000.0  # opening rate in RELEASE mode (a gentle put-down), ticks/s
    # -- stable flag and settle time -----------------------------------------------------------
    band_frac: float = 0.05  # in band when |mu - setpoint| <= band_frac * setpoint. Paper: +-5 %
    stable_hold_s: float = 0.5  # mu must stay in band this long to be stable/settled. Paper: n/a
    # -- safety ---------------------------------------------------------------------------------
    tactile_stale_s: float = 0.100  # a finger frame older than this holds the grasp (no closing)
    hand_stale_s: float = 0.100  # a HAND_STATE older than this holds the grasp (no closing)
    clock_tolerance_s: float = 0.020  # a utime this far in the future is implausible (clock skew)
    estop_action: str = "hold"  # on ESTOP: "hold" (freeze the command) or "open" (at rate_open)
    current_limit_ma: float = 500.0  # hard limit: above it the command backs off (below the firmware's)
    current_warning_ma: float = 350.0  # warning only. Paper: 350 mA "gentle grasp" (Mura 2018)
    backoff_rate: float = 3000.0  # command reduction rate while over the hard limit, ticks/s
    # -- timing ---------------------------------------------------------------------------------
    max_dt_s: float = 0.05  # a longer gap between steps integrates as this (a stalled loop)

    def validate(self) -> ControllerConfig:
        """Raise ConfigError on a setting that would make the controller unsafe or meaningless."""
        pos = (
            "kp_mu", "approach_gain", "rate_close", "rate_open", "release_rate", "backoff_rate",
            "tactile_stale_s", "hand_stale_s", "max_dt_s", "current_limit_ma",
        )
        for name in pos:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a positive number, got {v!r}")
        nonneg = (
            "ki_mu", "max_lead", "band_frac", "stable_hold_s", "clock_tolerance_s", "current_warning_ma",
        )
        for name in nonneg:
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be >= 0, got {v!r}")
        if not 0 < self.contact_threshold < 1:
            raise ConfigError(f"contact_threshold must be in (0, 1), got {self.contact_threshold!r}")
        if not 0 < self.setpoint < 1:
            raise ConfigError(f"setpoint must be in (0, 1), got {self.setpoint!r}")
        if not 0 <= self.ref_min < self.ref_max <= REF_MAX_TICKS:
            raise ConfigError(
                f"need 0 <= ref_min < ref_max <= {REF_MAX_TICKS}, got {self.ref_min}, {self.ref_max}"
            )
        if not self.ref_min <= self.close_target <= self.ref_max:
            raise ConfigError(f"close_target {self.close_target} outside ref_min..ref_max")
        if self.estop_action not in ESTOP_ACTIONS:
            raise ConfigError(f"estop_action must be one of {ESTOP_ACTIONS}, got {self.estop_action!r}")
        if self.current_warning_ma > self.current_limit_ma:
            raise ConfigError("current_warning_ma must not exceed current_limit_ma")
        return self

    def with_overrides(self, **kw: Any) -> ControllerConfig:
        """A copy with some fields changed (unknown names raise ConfigError), validated."""
        return overridden(self, "controller", kw)


@dataclass(frozen=True)
class ControlInputs:
    """Everything one control cycle reads; grasp_state_t records all of it for replay."""

    now_utime: int  # time of this cycle
    deformation: tuple[float, ...] = (0.0,) * N_FINGERS  # newest Delta_n, thumb..little
    tactile_utimes: tuple[int, ...] = (0,) * N_FINGERS  # their capture utimes (0 = never received)
    position: float = 0.0  # encoder position u, ticks
    hand_utime: int = 0  # utime of that HAND_STATE (0 = none yet)
    current_ma: int = 0  # hand motor current, mA
    mode: int = OPEN  # grasp_request_t mode requested
    setpoint: float | None = None  # mu setpoint requested (None: the config's)
    estop: bool = False  # ESTOP engaged
    # Limits a supervising controller may add (gentlegrasp.grasp.slip); the paper's controller never sets
    # them, and GRASP_STATE does not record them: the supervisor's own state message does.
    grip_floor: float = -math.inf  # the PI's demand may not be below this command, ticks (its integrator
    # does not wind up meanwhile); -inf = no floor
    no_close: bool = False  # the PI and the approach may not close the hand


@dataclass(frozen=True)
class ControlOutput:
    initialized: bool  # False until a first plausible HAND_STATE set the command; do not send before
    reference: int  # position reference for HAND_COMMAND, ticks (ref_min..ref_max)
    command: float  # the same, unrounded (the controller's state)
    activate: bool  # motor on
    mode: int
    epsilon: int  # 1 when any finger is in contact
    mu: float  # mean Delta over the five fingers
    setpoint: float  # mu setpoint in force
    error: float  # setpoint - mu
    integral: float  # PI integrator I, ticks (command = kp_mu * error + I when the PI is in force)
    stable: bool  # mu in band for stable_hold_s, data fresh, no safety override
    settle_time_s: float  # first contact to entering the band for good; -1 until settled
    safety: int  # grasp_state_t safety code (the most severe in force)
    safety_flags: frozenset[int]  # every safety condition in force this cycle
    current_warning: bool  # current above current_warning_ma
    tactile_utime: int  # newest tactile capture utime used (0 = none)
    path: str  # which law set the command: approach, pi, open, release, hold, backoff, estop


@dataclass
class _State:
    initialized: bool = False
    command: float = 0.0
    integral: float = 0.0
    last_utime: int | None = None
    last_mode: int = OPEN
    first_contact_utime: int | None = None
    band_enter_utime: int | None = None
    tactile_gap_utime: int | None = None  # when the tactile data went stale or missing (None: fresh)
    settle_time_s: float = -1.0
    flags: set[int] = field(default_factory=set)
    hand_lost: bool = False  # the previous cycle had no fresh hand state


def _fresh(utime: int, now: int, stale_s: float, tol_s: float) -> bool:
    """A utime that exists, is not older than stale_s and not implausibly in the future."""
    if utime <= 0:
        return False
    age = (now - utime) * 1e-6
    return -tol_s <= age <= stale_s


def readings(deformation: Sequence[float]) -> list[float]:
    """The cycle's Delta_n as the PI uses them: a missing (non-finite) reading counts 0."""
    return [d if math.isfinite(d) else 0.0 for d in deformation]


def mean_deformation(deformation: Sequence[float]) -> float:
    """mu, the PI's feedback: the mean of readings() over all five fingers."""
    return sum(readings(deformation)) / N_FINGERS


class GraspController:
    """One grasp controller. step() once per cycle; the same inputs always give the same outputs."""

    def __init__(self, cfg: ControllerConfig | None = None) -> None:
        self.cfg = (cfg or ControllerConfig()).validate()
        self._s = _State()

    def reset(self) -> None:
        self._s = _State()

    @property
    def command(self) -> float:
        """The command (ticks) the last step ended with."""
        return self._s.command

    def can_resume_from(self, msg: Any) -> bool:
        """True when a recorded grasp_state_t fixes this controller's whole state, so that replay can
        start (or re-start after a gap) right after it: an OPEN or RELEASE cycle (no grasp episode in
        progress) whose hand state was fresh (so the command had been initialised)."""
        x = inputs_from_state(msg)
        fresh = _fresh(x.hand_utime, x.now_utime, self.cfg.hand_stale_s, self.cfg.clock_tolerance_s)
        return x.mode in (OPEN, RELEASE) and fresh

    def resume_from(self, msg: Any) -> None:
        """Take the state a recorded cycle ended in (see can_resume_from); the next step continues it."""
        if not self.can_resume_from(msg):
            raise ValueError("can only resume from an OPEN/RELEASE cycle with a fresh hand state")
        self._s = _State(
            initialized=True, command=float(msg.command), integral=float(msg.integral),
            last_utime=int(msg.utime), last_mode=int(msg.mode), settle_time_s=float(msg.settle_time_s),
        )

    # -- helpers ------------------------------------------------------------------------------
    def _safety(self, x: ControlInputs) -> set[int]:
        c = self.cfg
        flags: set[int] = set()
        if x.estop:
            flags.add(SAFE_ESTOP)
        if abs(x.current_ma) > c.current_limit_ma:
            flags.add(SAFE_OVER_CURRENT)
        if any(u <= 0 for u in x.tactile_utimes):
            flags.add(SAFE_MISSING_SENSOR)
        if any(u > 0 and not _fresh(u, x.now_utime, c.tactile_stale_s, c.clock_tolerance_s)
               for u in x.tactile_utimes):
            flags.add(SAFE_STALE_TACTILE)
        if not _fresh(x.hand_utime, x.now_utime, c.hand_stale_s, c.clock_tolerance_s):
            flags.add(SAFE_STALE_HAND)
        return flags

    @staticmethod
    def _code(flags: set[int]) -> int:
        for code in (SAFE_ESTOP, SAFE_OVER_CURRENT, SAFE_MISSING_SENSOR, SAFE_STALE_TACTILE, SAFE_STALE_HAND):
            if code in flags:
                return code
        return SAFE_OK

    # -- the control step -----------------------------------------------------------------------
    def step(self, x: ControlInputs) -> ControlOutput:
        c, s = self.cfg, self._s
        if len(x.deformation) != N_FINGERS or len(x.tactile_utimes) != N_FINGERS:
            raise ValueError(f"need {N_FINGERS} deformations and tactile utimes")
        now = x.now_utime
        dt = 0.0 if s.last_utime is None else min(max((now - s.last_utime) * 1e-6, 0.0), c.max_dt_s)
        s.last_utime = now

        defs = readings(x.deformation)
        mu = sum(defs) / N_FINGERS
        eps = 1 if any(d > c.contact_threshold for d in defs) else 0
        sp = c.setpoint if x.setpoint is None else x.setpoint
        e = sp - mu
        u = float(x.position)
        flags = self._safety(x)
        code = self._code(flags)
        hand_ok = SAFE_STALE_HAND not in flags
        tactile_ok = not flags & {SAFE_STALE_TACTILE, SAFE_MISSING_SENSOR}

        # A new grasp episode starts when GRASP is entered from OPEN or RELEASE (HOLD keeps it).
        if x.mode == GRASP and s.last_mode in (OPEN, RELEASE):
            s.first_contact_utime = s.band_enter_utime = None
            s.settle_time_s = -1.0
        if x.mode in (OPEN, RELEASE):
            s.first_contact_utime = s.band_enter_utime = None
        s.last_mode = x.mode

        if not s.initialized:
            if hand_ok:  # start from where the hand is, so the first command does not jump
                s.initialized = True
                s.command = min(max(u, c.ref_min), c.ref_max)
                s.integral = s.command - c.kp_mu * e
        elif hand_ok and s.hand_lost:
            # The hand state is back after a stale spell (a driver restart, a lost serial link): the hand
            # may have been reset or moved meanwhile (a power-cycled SoftHand is open), so start again from
            # where it is, as at start-up. The position loop keeps the motor on its reference, so in a
            # steady grasp this is bumpless; after a reset it stops a held command slamming the hand shut.
            s.command = min(max(u, c.ref_min), c.ref_max)
            s.integral = s.command - c.kp_mu * e
        s.hand_lost = s.initialized and not hand_ok
        cmd = s.command

        # Both paths every cycle: the approach demand and the PI demand (with integration).
        lead_cap = max(cmd, u + c.max_lead)
        approach = min(cmd + dt * c.approach_gain * (c.close_target - u), lead_cap)
        i_next = s.integral + c.ki_mu * e * dt
        pi_demand = c.kp_mu * e + i_next

        # Mode and safety choose the demand and the allowed rates.
        up, down = c.rate_close, c.rate_open
        pi_in_force = False
        if x.mode == OPEN:
            demand, path = c.ref_min, "open"
        elif x.mode == RELEASE:
            demand, path, down = c.ref_min, "release", c.release_rate
        elif x.mode == HOLD:
            demand, path = cmd, "hold"
        elif x.mode == GRASP:
            if eps:
                demand, path, pi_in_force = pi_demand, "pi", True
            else:
                demand, path = approach, "approach"
        else:
            demand, path = cmd, "hold"  # an unknown mode holds (the shell rejects them first)
        wanted = demand  # what the PI asked for, before a supervisor's limit (for its integrator)
        if x.mode == GRASP and pi_in_force and demand < x.grip_floor:
            demand = x.grip_floor  # a supervisor holds the grip: the PI may not open below its floor
        if x.mode == GRASP and x.no_close and demand > cmd:
            demand = cmd
        if not (tactile_ok and hand_ok) and demand > cmd:
            demand, path, pi_in_force = cmd, "hold", False  # stale or missing data: no closing
        if SAFE_ESTOP in flags:
            pi_in_force = False
            if c.estop_action == "open":
                demand, path, down = c.ref_min, "estop", c.rate_open  # open fast: free a trapped hand
            else:
                demand, path = cmd, "estop"  # hold: the command freezes (over-current may still back off)
        if SAFE_OVER_CURRENT in flags:  # back off at a rate until the current is below the limit
            demand, path, pi_in_force = min(demand, cmd - c.backoff_rate * dt), "backoff", False
            down = max(down, c.backoff_rate)
        if not s.initialized:
            demand, pi_in_force = cmd, False

        # One rate limit and the reference limits for every path: the command is continuous.
        new = min(max(demand, cmd - down * dt), cmd + up * dt)
        new = min(max(new, c.ref_min), c.ref_max)

        # Integrator: integrate when the PI is in force and unconstrained; otherwise track.
        if pi_in_force:
            held_back = (wanted - new) * e > 0 and abs(wanted - new) > 1e-9
            integral = s.integral if held_back else i_next
            # back-calculation at the reference limits: the PI output may not pass them
            integral = min(max(integral, c.ref_min - c.kp_mu * e), c.ref_max - c.kp_mu * e)
        else:
            integral = new - c.kp_mu * e
        s.command, s.integral = new, integral

        # Stable flag and settle time (from first contact until mu stays within the band).
        stable = False
        if x.mode in (GRASP, HOLD):
            if eps and s.first_contact_utime is None and x.mode == GRASP and tactile_ok:
                s.first_contact_utime = now
            if s.first_contact_utime is not None:
                if tactile_ok:  # fresh frames: mu in band starts or keeps the band timer, out of band resets it
                    s.tactile_gap_utime = None
                    if abs(mu - sp) <= c.band_frac * sp:
                        if s.band_enter_utime is None:
                            s.band_enter_utime = now
                    else:
                        s.band_enter_utime = None
                else:  # stale or missing frames bring no evidence either way: a late frame keeps the timer
                    if s.tactile_gap_utime is None:
                        s.tactile_gap_utime = now
                    if (now - s.tactile_gap_utime) * 1e-6 > c.tactile_stale_s:  # a real gap: start again
                        s.band_enter_utime = None
                held = s.band_enter_utime is not None and (now - s.band_enter_utime) * 1e-6 >= c.stable_hold_s
                if held and s.settle_time_s < 0:
                    s.settle_time_s = (s.band_enter_utime - s.first_contact_utime) * 1e-6
                stable = held and code == SAFE_OK
        s.flags = flags

        return ControlOutput(
            initialized=s.initialized,
            reference=int(round(new)),
            command=new,
            activate=s.initialized,
            mode=x.mode,
            epsilon=eps,
            mu=mu,
            setpoint=sp,
            error=e,
            integral=integral,
            stable=stable,
            settle_time_s=s.settle_time_s,
            safety=code,
            safety_flags=frozenset(flags),
            current_warning=abs(x.current_ma) > c.current_warning_ma,
            tactile_utime=max(x.tactile_utimes),
            path=path,
        )


# -- command-line flags (shared by the process shell and the replay tool) --------------------------
def add_dataclass_flags(ap: Any, cls: type, title: str, flag_prefix: str, dest_prefix: str) -> None:
    """One argparse flag per field of the settings dataclass cls (--<flag_prefix><field>), default None = the
    dataclass's own value; dataclass_from_flags reads them back."""
    g = ap.add_argument_group(title)
    defaults = cls()
    for f in fields(cls):
        d = getattr(defaults, f.name)
        g.add_argument("--" + flag_prefix + f.name.replace("_", "-"), dest=f"{dest_prefix}{f.name}", type=type(d),
                       default=None, metavar=type(d).__name__.upper(), help=f"default {d}")


def dataclass_from_flags(args: Any, cls: type, dest_prefix: str) -> Any:
    """The settings the flags of add_dataclass_flags ask for, through cls().with_overrides (validated)."""
    kw = {f.name: getattr(args, f"{dest_prefix}{f.name}", None) for f in fields(cls)}
    return cls().with_overrides(**{k: v for k, v in kw.items() if v is not None})


def add_config_flags(ap: Any) -> None:
    """One argparse flag per ControllerConfig field (--kp-mu ...), default None = the config's value."""
    add_dataclass_flags(ap, ControllerConfig, "controller settings (gentlegrasp.grasp.control.ControllerConfig)",
                        "", "cfg_")


def config_from_args(args: Any) -> ControllerConfig:
    """The ControllerConfig the flags of add_config_flags ask for (validated; ConfigError if not)."""
    return dataclass_from_flags(args, ControllerConfig, "cfg_")


# -- grasp_state_t <-> inputs/outputs (for the process shell and replay) --------------------------
def inputs_from_state(msg: Any) -> ControlInputs:
    """The inputs a recorded GRASP_STATE cycle saw, to re-run the controller on them."""
    return ControlInputs(
        now_utime=int(msg.utime),
        deformation=tuple(float(d) for d in msg.deformation),
        tactile_utimes=tuple(int(t) for t in msg.tactile_utimes),
        position=float(msg.position),
        hand_utime=int(msg.hand_utime),
        current_ma=int(msg.current_ma),
        mode=int(msg.mode),
        setpoint=float(msg.setpoint),
        estop=bool(msg.estop),
    )


def state_message(x: ControlInputs, y: ControlOutput, seq: int = 0, loop_period_us: float = 0.0) -> Any:
    """The grasp_state_t of one cycle: its complete inputs and what the controller made of them."""
    m = msgs.grasp_state_t()
    m.utime = int(x.now_utime)
    m.seq = int(seq)
    m.tactile_utime = int(y.tactile_utime)
    m.mode = int(x.mode)
    m.epsilon = int(y.epsilon)
    m.mu = float(y.mu)
    m.setpoint = float(y.setpoint)
    m.error = float(y.error)
    m.integral = float(y.integral)
    m.deformation = [float(d) for d in x.deformation]
    m.command = float(y.command)
    m.position = float(x.position)
    m.stable = bool(y.stable)
    m.settle_time_s = float(y.settle_time_s)
    m.loop_period_us = float(loop_period_us)
    m.safety = int(y.safety)
    m.current_ma = int(x.current_ma)
    m.tactile_utimes = [int(t) for t in x.tactile_utimes]
    m.hand_utime = int(x.hand_utime)
    m.estop = bool(x.estop)
    return m


_GRASP_STATE = FixedCodec(msgs.grasp_state_t)


def state_bytes(x: ControlInputs, y: ControlOutput, seq: int = 0, loop_period_us: float = 0.0) -> bytes:
    """state_message(x, y, seq, loop_period_us).encode() in one struct call, for the 1 kHz loop."""
    return _GRASP_STATE.pack(
        int(x.now_utime), int(seq), int(y.tactile_utime), int(x.mode), int(y.epsilon), float(y.mu),
        float(y.setpoint), float(y.error), float(y.integral), *(float(d) for d in x.deformation),
        float(y.command), float(x.position), bool(y.stable), float(y.settle_time_s), float(loop_period_us),
        int(y.safety), int(x.current_ma), *(int(t) for t in x.tactile_utimes), int(x.hand_utime), bool(x.estop),
    )


def command_message(y: ControlOutput, now_utime: int) -> Any:
    """The hand_command_t of one cycle."""
    m = msgs.hand_command_t()
    m.utime = int(now_utime)
    m.reference = int(y.reference)
    m.activate = bool(y.activate)
    m.tactile_utime = int(y.tactile_utime)
    return m
