"""A slip-aware grasp controller: the paper's gentle grasp while nothing slips, a firmer one when the
load comes onto the fingertips or they feel incipient slip. Pure and deterministic (no I/O, no clock).

The paper's controller (gentlegrasp.control) holds μ = mean Δ at 0.5 with a PI. Δ = 1 − SSIM mixes the
squeeze with the load: when the hand turns and the weight comes onto the tips, Δ rises and the PI
opens, exactly when the object needs a firmer grip (the paper's failures on heavy and large items).
This controller runs that same PI, inside it, and adds what the pins' displacement field tells apart
(gentlegrasp.tactile_shear, TACTILE_SHEAR_<FINGER>):

* load: how far each finger's shear has moved since the grasp became stable. The grip follows it,
  as a person's grip force follows the load force (Johansson & Westling 1984): the μ setpoint rises by
  `load_gain` per pitch of load shear, and while a load is on, the PI may tighten but not open.
* incipient slip: a finger's slip flag raises the setpoint by `slip_step` (a ratchet: it stays up for
  the rest of the grasp) and holds the grip against opening for `hold_open_s`.
* nothing slips and no load: the setpoint is the paper's, and the controller is the paper's, bit for bit.

Its own bounds: it never tightens while the motor current is at `current_cap_ma` (under the paper's
350 mA gentle-grasp threshold), nor more than `max_tighten_ticks` past the command at which the grasp
became stable, nor above `max_setpoint`; shear readings older than `shear_stale_s` from a finger in
contact leave it blind: the boost then freezes and the PI may open again (the paper's behaviour).
Every safety rule of the paper's controller (stale data, current limit, E-stop) stays in force.

Replay: grasp_slip_state_t (GRASP_SLIP_STATE) records each cycle's shear inputs and the outputs here;
with the cycle's grasp_state_t it re-runs exactly (gentlegrasp.replaycheck.replay_slip).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

import gentlegrasp_msgs as msgs

from .control import (
    GRASP,
    N_FINGERS,
    OPEN,
    RELEASE,
    ConfigError,
    ControlInputs,
    ControllerConfig,
    ControlOutput,
    GraspController,
)

GUARD_OK, GUARD_STALE_SHEAR, GUARD_CURRENT_CAP, GUARD_TIGHTEN_CAP = 0, 1, 2, 3
GUARD_NAMES = {GUARD_OK: "ok", GUARD_STALE_SHEAR: "stale shear", GUARD_CURRENT_CAP: "current cap",
               GUARD_TIGHTEN_CAP: "tighten cap"}


@dataclass(frozen=True)
class SlipConfig:
    """The slip-aware layer's settings (the inner PI keeps ControllerConfig)."""

    load_gain: float = 0.25  # setpoint raise per pin pitch of load shear (grip follows load)
    load_deadband: float = 0.05  # shear change (pitches) from the stable grasp's that is not yet load
    slip_step: float = 0.05  # setpoint raise per incipient-slip onset (kept for the rest of the grasp)
    max_setpoint: float = 0.75  # the setpoint in force never exceeds this
    boost_rise_per_s: float = 1.0  # how fast the setpoint may rise
    boost_fall_per_s: float = 0.05  # how fast the load part comes down again once the load goes
    hold_open_s: float = 0.5  # after a slip flag, no opening for this long
    current_cap_ma: float = 320.0  # no tightening at or above this current
    max_tighten_ticks: float = 4000.0  # the command may not close more than this past the stable grasp's
    shear_stale_s: float = 0.100  # a finger in contact with older shear data: blind

    def validate(self) -> SlipConfig:
        for name in ("load_gain", "load_deadband", "slip_step", "boost_fall_per_s", "hold_open_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be >= 0, got {v!r}")
        for name in ("boost_rise_per_s", "current_cap_ma", "max_tighten_ticks", "shear_stale_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a positive number, got {v!r}")
        if not 0 < self.max_setpoint < 1:
            raise ConfigError(f"max_setpoint must be in (0, 1), got {self.max_setpoint!r}")
        return self

    def with_overrides(self, **kw: Any) -> SlipConfig:
        names = {f.name for f in fields(self)}
        bad = sorted(set(kw) - names)
        if bad:
            raise ConfigError(f"unknown slip controller setting(s): {', '.join(bad)}")
        return replace(self, **kw).validate()


@dataclass(frozen=True)
class ShearInput:
    """A finger's newest shear reading as the controller has it (tactile_shear_t)."""

    utime: int = 0  # capture utime (0 = never received)
    shear_x: float = 0.0  # pitches
    shear_y: float = 0.0
    pressed: int = 0  # pins in the contact (0 = the finger reads no contact)
    slip: bool = False


NO_SHEAR_INPUTS: tuple[ShearInput, ...] = (ShearInput(),) * N_FINGERS


@dataclass(frozen=True)
class SlipOutput:
    base_setpoint: float  # μ setpoint asked for
    setpoint: float  # μ setpoint in force (base + boost)
    boost: float  # setpoint raise in force
    slip_boost: float  # its ratchet part (incipient slips)
    load: float  # load indicator, pitches beyond the dead band (largest finger)
    slip: bool  # a fresh finger in contact flags incipient slip this cycle
    no_open: bool  # the PI was not allowed to open
    no_close: bool  # the PI was not allowed to close
    guard: int  # GUARD_* (the most severe in force)


@dataclass
class _SlipState:
    episode: bool = False  # a GRASP episode is under way
    base: list[tuple[float, float] | None] = field(default_factory=lambda: [None] * N_FINGERS)
    stable_command: float | None = None
    boost: float = 0.0
    slip_boost: float = 0.0
    slip_prev: bool = False
    slip_hold_until: int = 0
    last_utime: int | None = None
    was_stable: bool = False


def _fresh(u: int, now: int, stale_s: float) -> bool:
    return u > 0 and -0.02 <= (now - u) * 1e-6 <= stale_s


class SlipController:
    """The paper's PI (GraspController) under a slip- and load-aware supervisor; step() once per cycle."""

    def __init__(self, cfg: ControllerConfig | None = None, slip: SlipConfig | None = None) -> None:
        self.inner = GraspController(cfg)
        self.cfg = self.inner.cfg
        self.slip_cfg = (slip or SlipConfig()).validate()
        self._s = _SlipState()
        self.last: SlipOutput | None = None

    def reset(self) -> None:
        self.inner.reset()
        self._s = _SlipState()

    def can_resume_from(self, msg: Any) -> bool:
        """A recorded GRASP_STATE cycle that fixes the whole state (GraspController.can_resume_from: an
        OPEN or RELEASE cycle, where this layer has no state but the cycle's time)."""
        return self.inner.can_resume_from(msg)

    def resume_from(self, msg: Any) -> None:
        self.inner.resume_from(msg)
        self._s = _SlipState(last_utime=int(msg.utime))

    def step(self, x: ControlInputs, shear: tuple[ShearInput, ...] = NO_SHEAR_INPUTS) -> ControlOutput:
        c, s = self.slip_cfg, self._s
        if len(shear) != N_FINGERS:
            raise ValueError(f"need {N_FINGERS} shear inputs")
        now = x.now_utime
        dt = 0.0 if s.last_utime is None else min(max((now - s.last_utime) * 1e-6, 0.0), self.cfg.max_dt_s)
        s.last_utime = now
        base_sp = self.cfg.setpoint if x.setpoint is None else x.setpoint
        if x.mode in (OPEN, RELEASE):  # no grasp under way: nothing to supervise; a new grasp starts afresh
            self._s = s = _SlipState(last_utime=now)
        elif x.mode == GRASP and not s.episode:
            s.episode = True
        grasping = x.mode == GRASP and s.episode
        guard = GUARD_OK
        # Which fingers the layer can read: in contact with fresh shear data; a finger in contact whose
        # shear is stale (or never came) blinds it.
        contact = [d > self.cfg.contact_threshold for d in x.deformation]
        fresh = [_fresh(sh.utime, now, c.shear_stale_s) for sh in shear]
        blind = any(ci and not fi for ci, fi in zip(contact, fresh, strict=True))
        if blind:
            guard = GUARD_STALE_SHEAR
        slip_now = any(ci and fi and sh.slip for ci, fi, sh in zip(contact, fresh, shear, strict=True))
        # load: shear moved since the stable grasp (per finger, the largest)
        load = 0.0
        if grasping and s.stable_command is not None:
            for i, sh in enumerate(shear):
                b = s.base[i]
                if contact[i] and fresh[i] and sh.pressed:
                    if b is None:  # a finger that touched after the grasp became stable: its shear now
                        s.base[i] = b = (sh.shear_x, sh.shear_y)
                    load = max(load, math.hypot(sh.shear_x - b[0], sh.shear_y - b[1]) - c.load_deadband)
        load = max(0.0, load)
        if grasping and not blind:
            if slip_now and not s.slip_prev:
                s.slip_boost = min(c.max_setpoint - base_sp, s.slip_boost + c.slip_step)
            if slip_now:
                s.slip_hold_until = now + int(c.hold_open_s * 1e6)
            target = min(max(0.0, c.max_setpoint - base_sp), s.slip_boost + c.load_gain * load)
            if target > s.boost:
                s.boost = min(target, s.boost + c.boost_rise_per_s * dt)
            else:
                s.boost = max(target, s.boost - c.boost_fall_per_s * dt)
        s.slip_prev = slip_now
        sp = base_sp + s.boost if grasping else base_sp
        no_open = grasping and not blind and (load > 0.0 or now < s.slip_hold_until)
        no_close = False
        if grasping and s.boost > 0.0:
            if abs(x.current_ma) >= c.current_cap_ma:
                no_close, guard = True, max(guard, GUARD_CURRENT_CAP)
            elif s.stable_command is not None and self.inner.command >= s.stable_command + c.max_tighten_ticks:
                no_close, guard = True, max(guard, GUARD_TIGHTEN_CAP)
        inner_x = replace(x, setpoint=sp if grasping else x.setpoint, no_open=no_open, no_close=no_close)
        y = self.inner.step(inner_x)
        if grasping and y.stable and not s.was_stable and s.stable_command is None:
            # the gentle grasp is reached: its shear is the no-load baseline, its command the tightening base
            s.stable_command = y.command
            s.base = [(sh.shear_x, sh.shear_y) if contact[i] and fresh[i] and sh.pressed else None
                      for i, sh in enumerate(shear)]
        s.was_stable = y.stable
        self.last = SlipOutput(base_sp, sp, s.boost if grasping else 0.0, s.slip_boost if grasping else 0.0, load,
                               slip_now, no_open, no_close, guard)
        return y


# -- command-line flags (the process shell and the replay tool) ------------------------------------
def add_slip_flags(ap: Any) -> None:
    """One argparse flag per SlipConfig field (--slip-load-gain ...), default None = the config's value."""
    g = ap.add_argument_group("slip-aware controller settings (gentlegrasp.slipcontrol.SlipConfig)")
    defaults = SlipConfig()
    for f in fields(SlipConfig):
        d = getattr(defaults, f.name)
        g.add_argument("--slip-" + f.name.replace("_", "-"), dest=f"slip_{f.name}", type=type(d), default=None,
                       metavar=type(d).__name__.upper(), help=f"default {d}")


def slip_config_from_args(args: Any) -> SlipConfig:
    kw = {f.name: getattr(args, f"slip_{f.name}", None) for f in fields(SlipConfig)}
    return SlipConfig().with_overrides(**{k: v for k, v in kw.items() if v is not None})


# -- grasp_slip_state_t <-> inputs/outputs ----------------------------------------------------------
def shear_inputs_from_state(msg: Any) -> tuple[ShearInput, ...]:
    """The shear inputs a recorded GRASP_SLIP_STATE cycle saw."""
    return tuple(ShearInput(int(msg.shear_utimes[i]), float(msg.shear_x[i]), float(msg.shear_y[i]),
                            int(msg.pressed[i]), bool(msg.slip[i])) for i in range(N_FINGERS))


def slip_state_message(x: ControlInputs, shear: tuple[ShearInput, ...], y: SlipOutput, seq: int) -> Any:
    """The grasp_slip_state_t of one cycle (its GRASP_STATE has the same utime and seq)."""
    m = msgs.grasp_slip_state_t()
    m.utime = int(x.now_utime)
    m.seq = int(seq)
    m.shear_utimes = [int(sh.utime) for sh in shear]
    m.shear_x = [float(sh.shear_x) for sh in shear]
    m.shear_y = [float(sh.shear_y) for sh in shear]
    m.pressed = [int(sh.pressed) for sh in shear]
    m.slip = [bool(sh.slip) for sh in shear]
    m.base_setpoint = float(y.base_setpoint)
    m.setpoint = float(y.setpoint)
    m.boost = float(y.boost)
    m.slip_boost = float(y.slip_boost)
    m.load = float(y.load)
    m.slip_flag = bool(y.slip)
    m.no_open = bool(y.no_open)
    m.no_close = bool(y.no_close)
    m.guard = int(y.guard)
    return m


def shear_input(msg: Any) -> ShearInput:
    """A tactile_shear_t as the controller keeps it."""
    return ShearInput(int(msg.utime), float(msg.shear_x), float(msg.shear_y), int(msg.pressed), bool(msg.slip))
