"""A slip-aware grasp controller: the paper's gentle grasp while nothing slips, a firmer one when the
load comes onto the fingertips or they feel incipient slip. Pure and deterministic (no I/O, no clock).

The paper's controller (gentlegrasp.grasp.control) holds μ = mean Δ at 0.5 with a PI. Δ = 1 − SSIM mixes the
squeeze with the load: when the hand turns and the weight comes onto the tips, Δ rises and the PI
opens, exactly when the object needs a firmer grip (the paper's failures on heavy and large items).
A higher μ setpoint cannot ask for a firmer squeeze either, since the load alone can hold μ above it.
This controller runs that same PI, inside it, and adds what the pins' displacement field tells apart
(gentlegrasp.tactile.shear, TACTILE_SHEAR_<FINGER>), as a floor under the PI's command, in ticks:

* load: how far each finger's shear has moved since the grasp became stable (the largest finger,
  beyond a dead band). The grip follows it, as a person's grip force follows the load force (Johansson
  & Westling 1984): the floor rises `load_ticks_per_pitch` per pitch above the grip the hand had when
  the load began (while nothing raises the floor, its base follows the PI's command).
* incipient slip: each onset of a finger's slip flag adds `slip_ticks` to the floor, for the rest of the
  grasp (a ratchet), unless nothing bears it out: with no load on the pins, no flag for
  `closure_stable_s` and μ over the band (the raise itself squeezing), it was a false alarm and the
  raise eases at `floor_fall_per_s`.
* the PI may close above the floor, never open below it; the floor comes down slowly
  (`floor_fall_per_s`) when the load goes. Nothing slips and no load: no floor, the paper's controller
  bit for bit.
* it acts once the grasp has been stable (the gentle grasp is the no-load reference; while the hand
  closes, the contacts forming are not slips).
* closure limit: on a small object the hand can close fully (or reach the current cap) with μ still
  under the band, and the paper's PI then never reports stable (the handover times out). When the
  command has stayed at the closure limit for `closure_stable_s` with the fingers in contact, the
  pins still (no incipient slip) and μ no longer rising (a skin still creeping may yet bring it into the
  band), the grip is as firm as this controller may make it: the grasp is reported stable (the
  paper's own remedy, "accounting for degree of hand closure", Sec. V).

Its own bounds: no closing while the motor current is at `current_cap_ma` (under the paper's 350 mA
gentle-grasp threshold, whatever asks for it), the floor never more than `max_tighten_ticks` above the
floor's base; shear readings older than `shear_stale_s` from a finger in contact leave it
blind: the floor is dropped and the PI may open again (the paper's behaviour). Every safety rule of the
paper's controller (stale data, current limit, E-stop) stays in force.

Replay: grasp_slip_state_t (GRASP_SLIP_STATE) records each cycle's shear inputs and the outputs here;
with the cycle's grasp_state_t it re-runs exactly (gentlegrasp.grasp.replaycheck.replay_slip).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.fastcodec import FixedCodec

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
    add_dataclass_flags,
    dataclass_from_flags,
    mean_deformation,
    overridden,
)

GUARD_OK, GUARD_STALE_SHEAR, GUARD_CURRENT_CAP, GUARD_TIGHTEN_CAP = 0, 1, 2, 3
GUARD_NAMES = {GUARD_OK: "ok", GUARD_STALE_SHEAR: "stale shear", GUARD_CURRENT_CAP: "current cap",
               GUARD_TIGHTEN_CAP: "tighten cap"}


@dataclass(frozen=True)
class SlipConfig:
    """The slip-aware layer's settings (the inner PI keeps ControllerConfig)."""

    load_ticks_per_pitch: float = 1500.0  # grip floor per pin pitch of load shear (grip follows load)
    load_deadband: float = 0.2  # shear change (pitches) from the stable grasp's that is not yet load: the
    # squeeze alone moves the measured shear by up to ~0.15 pitch while the skin creeps in a steady hold
    slip_ticks: float = 300.0  # floor raise per incipient-slip onset (kept unless it proves a false alarm)
    floor_fall_per_s: float = 500.0  # how fast the load part of the floor comes down once the load goes
    current_cap_ma: float = 330.0  # no closing at or above this current
    max_tighten_ticks: float = 4000.0  # the floor stays within this of its base
    shear_stale_s: float = 0.100  # a finger in contact with older shear data: blind
    closure_stable_s: float = 0.5  # at the closure limit this long, in contact, no slip: stable (0 = never)

    def validate(self) -> SlipConfig:
        for name in ("load_ticks_per_pitch", "load_deadband", "slip_ticks", "floor_fall_per_s", "closure_stable_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be >= 0, got {v!r}")
        for name in ("current_cap_ma", "max_tighten_ticks", "shear_stale_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a positive number, got {v!r}")
        return self

    def with_overrides(self, **kw: Any) -> SlipConfig:
        """A copy with some fields changed (unknown names raise ConfigError), validated."""
        return overridden(self, "slip controller", kw)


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
    base_setpoint: float  # μ setpoint in force (the request's or the configured one; this layer keeps it)
    floor: float  # grip floor under the PI's command, ticks (-1: none)
    load_ticks: float  # its load part above the floor's base
    slip_ticks: float  # its ratchet part (incipient slips)
    load: float  # load indicator, pitches beyond the dead band (largest finger)
    slip: bool  # a fresh finger in contact flags incipient slip this cycle
    no_close: bool  # closing was held (the current cap)
    guard: int  # GUARD_* (the most severe in force)


@dataclass
class _SlipState:
    episode: bool = False  # a GRASP episode is under way
    base: list[tuple[float, float] | None] = field(default_factory=lambda: [None] * N_FINGERS)
    stable_command: float | None = None  # the floor's base: the command when the load or a slip began
    last_command: float = 0.0
    load_ticks: float = 0.0
    slip_ticks: float = 0.0
    slip_prev: bool = False
    last_utime: int | None = None
    first_contact_utime: int | None = None  # of this grasp episode
    limit_since: int | None = None  # the command has been at the closure limit since (utime)
    limit_mu: float = 0.0  # mu when it got there (a mu still rising is still on its way to the band)
    flag_utime: int = 0  # the last cycle a finger flagged incipient slip
    limit_settle_s: float = -1.0  # first contact -> closure limit, once it made the grasp stable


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
        active = grasping and s.stable_command is not None
        guard = GUARD_OK
        # Which fingers the layer can read: in contact with fresh shear data; a finger in contact whose
        # shear is stale (or never came) blinds it.
        contact = [d > self.cfg.contact_threshold for d in x.deformation]
        fresh = [_fresh(sh.utime, now, c.shear_stale_s) for sh in shear]
        blind = any(ci and not fi for ci, fi in zip(contact, fresh, strict=True))
        if blind and active:
            guard = GUARD_STALE_SHEAR
        slip_now = any(ci and fi and sh.slip for ci, fi, sh in zip(contact, fresh, shear, strict=True))
        load = 0.0
        floor = -math.inf
        if active and not blind:
            for i, sh in enumerate(shear):  # load: shear moved since the stable grasp, the largest finger
                if contact[i] and sh.pressed:
                    b = s.base[i]
                    if b is None:  # a finger that touched after the grasp became stable: its shear now
                        s.base[i] = b = (sh.shear_x, sh.shear_y)
                    load = max(load, math.hypot(sh.shear_x - b[0], sh.shear_y - b[1]) - c.load_deadband)
            load = max(0.0, load)
            if slip_now and not s.slip_prev:
                s.slip_ticks += c.slip_ticks
            if slip_now:
                s.flag_utime = now
            # A slip raise with no load and mu over the band, no flag for a while: a false alarm (the
            # skin, not the object, moved). It eases at the load's rate, so a quiet grip goes back to gentle.
            if (s.slip_ticks > 0.0 and load <= 0.0 and (now - s.flag_utime) * 1e-6 >= c.closure_stable_s
                    and mean_deformation(x.deformation) > base_sp * (1.0 + self.cfg.band_frac)):
                s.slip_ticks = max(0.0, s.slip_ticks - c.floor_fall_per_s * dt)
            target = c.load_ticks_per_pitch * load
            s.load_ticks = target if target > s.load_ticks else max(target, s.load_ticks - c.floor_fall_per_s * dt)
            raise_ = min(s.load_ticks + s.slip_ticks, c.max_tighten_ticks)
            if raise_ > 0.0:
                floor = s.stable_command + raise_
            else:  # nothing raises the floor: its base follows the grasp (the PI eases off as the skin creeps)
                s.stable_command = s.last_command
        s.slip_prev = slip_now
        no_close = grasping and abs(x.current_ma) >= c.current_cap_ma
        if no_close:
            guard = max(guard, GUARD_CURRENT_CAP)
        if active and s.load_ticks + s.slip_ticks > c.max_tighten_ticks:
            guard = max(guard, GUARD_TIGHTEN_CAP)
        if floor != x.grip_floor or no_close != x.no_close:  # copied only when the layer changes them
            x = replace(x, grip_floor=floor, no_close=no_close)
        y = self.inner.step(x)
        s.last_command = y.command
        y = self._closure_limit(y, grasping, now, abs(x.current_ma), blind or slip_now, base_sp)
        if grasping and y.stable and s.stable_command is None:
            # the gentle grasp is reached: its shear is the no-load reference, its command the floor's base
            s.stable_command = y.command
            s.base = [(sh.shear_x, sh.shear_y) if contact[i] and fresh[i] and sh.pressed else None
                      for i, sh in enumerate(shear)]
        self.last = SlipOutput(base_sp, floor if math.isfinite(floor) else -1.0, s.load_ticks if active else 0.0,
                               s.slip_ticks if active else 0.0, load, slip_now, no_close, guard)
        return y

    def _closure_limit(self, y: ControlOutput, grasping: bool, now: int, current_ma: float, unsure: bool,
                       setpoint: float) -> ControlOutput:
        """Report stable a grasp the hand can tighten no further (see the module docstring). At the current
        cap the current wanders a little under it while closing is held (the tendon's friction): within
        5 % of the cap counts as at it."""
        s, hold = self._s, self.slip_cfg.closure_stable_s
        if grasping and y.epsilon and s.first_contact_utime is None:
            s.first_contact_utime = now
        at_limit = (grasping and hold > 0 and y.epsilon == 1 and y.safety == 0 and not unsure
                    and y.path in ("pi", "hold")
                    and (y.command >= self.cfg.ref_max - 0.5 or current_ma >= 0.95 * self.slip_cfg.current_cap_ma)
                    and y.mu < setpoint * (1.0 - self.cfg.band_frac))
        if not at_limit:
            s.limit_since = None
            return y
        if s.limit_since is None or y.mu - s.limit_mu > setpoint * self.cfg.band_frac / 4:
            s.limit_since, s.limit_mu = now, y.mu  # mu still rising (the skin creeping): it may reach the band yet
        if y.stable or (now - s.limit_since) * 1e-6 < hold:
            return y
        if s.limit_settle_s < 0 and s.first_contact_utime is not None:
            s.limit_settle_s = (s.limit_since - s.first_contact_utime) * 1e-6
        settle = y.settle_time_s if y.settle_time_s >= 0 else s.limit_settle_s
        return replace(y, stable=True, settle_time_s=settle)


# -- command-line flags (the process shell and the replay tool) ------------------------------------
def add_slip_flags(ap: Any) -> None:
    """One argparse flag per SlipConfig field (--slip-load-gain ...), default None = the config's value."""
    add_dataclass_flags(ap, SlipConfig, "slip-aware controller settings (gentlegrasp.grasp.slip.SlipConfig)",
                        "slip-", "slip_")


def slip_config_from_args(args: Any) -> SlipConfig:
    return dataclass_from_flags(args, SlipConfig, "slip_")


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
    m.floor = float(y.floor)
    m.load_ticks = float(y.load_ticks)
    m.slip_ticks = float(y.slip_ticks)
    m.load = float(y.load)
    m.slip_flag = bool(y.slip)
    m.no_close = bool(y.no_close)
    m.guard = int(y.guard)
    return m


_SLIP_STATE = FixedCodec(msgs.grasp_slip_state_t)


def slip_state_bytes(x: ControlInputs, shear: tuple[ShearInput, ...], y: SlipOutput, seq: int) -> bytes:
    """slip_state_message(x, shear, y, seq).encode() in one struct call, for the 1 kHz loop."""
    return _SLIP_STATE.pack(
        int(x.now_utime), int(seq), *(int(sh.utime) for sh in shear), *(float(sh.shear_x) for sh in shear),
        *(float(sh.shear_y) for sh in shear), *(int(sh.pressed) for sh in shear), *(bool(sh.slip) for sh in shear),
        float(y.base_setpoint), float(y.floor), float(y.load_ticks), float(y.slip_ticks), float(y.load),
        bool(y.slip), bool(y.no_close), int(y.guard),
    )


def shear_input(msg: Any) -> ShearInput:
    """A tactile_shear_t as the controller keeps it."""
    return ShearInput(int(msg.utime), float(msg.shear_x), float(msg.shear_y), int(msg.pressed), bool(msg.slip))
