"""The handover task as a pure state machine (no I/O): inputs in, motion and grasp actions out.

Phases (the paper's handover): move to the operator (translation only, palm up, two stages so the
last stretch near the person is slow), wait for the object (tactile contact), grasp until stable,
carry to the bin while turning palm-down with the controller still running, release, return home.
Safety: every target is checked against workspace bounds, no motion on a stale or implausible
handover target, stop on ESTOP, a protective stop, a stopped control program or stale arm state.
Every phase ends within a bound: a move must start within move_start_timeout_s and end within a
bound from its length, waiting for a target, an object or a stable grasp has its own timeout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

import gentlegrasp_msgs as msgs

S = msgs.handover_status_t
PHASE_NAMES = {
    S.IDLE: "idle", S.APPROACH: "approach", S.WAIT_OBJECT: "wait_object", S.GRASP: "grasp",
    S.CARRY: "carry", S.RELEASE: "release", S.RETURN: "return", S.DONE: "done", S.ABORTED: "aborted",
}
PALM_UP = (0.0, 0.0, 0.0)  # tool z (the palm normal) along base +z
# Palm down: turned 180 degrees about a horizontal axis 45 degrees between base x and y. About base x
# itself, the carry's straight line from most handover poses passes the wrist singularity (on a UR a
# protective stop; tests/handover/test_executive.py scans the handover region): from 30 degrees on, none does.
PALM_DOWN = (np.pi * np.sqrt(0.5), np.pi * np.sqrt(0.5), 0.0)


def at_pose(pose: np.ndarray, target: tuple[float, ...], tol_m: float = 0.01, tol_rad: float = 0.05) -> bool:
    """Within tol of a TCP pose (position, and orientation by the angle between the two rotations)."""
    from gentlegrasp.arm.ur5 import rotation_angle, rotvec_to_matrix

    if np.linalg.norm(np.asarray(pose[:3]) - np.asarray(target[:3])) > tol_m:
        return False
    r = rotvec_to_matrix(np.asarray(pose[3:6])).T @ rotvec_to_matrix(np.asarray(target[3:6]))
    return rotation_angle(r) <= tol_rad


@dataclass
class ExecutiveConfig:
    home: tuple[float, ...] = (0.40, -0.25, 0.35, *PALM_UP)  # TCP pose, base frame (m, axis-angle)
    bin: tuple[float, ...] = (0.25, -0.50, 0.30, *PALM_DOWN)  # above the bin, palm down
    approach_offset: tuple[float, float, float] = (0.0, 0.0, -0.08)  # hand stops below the operator's palm D
    workspace_min: tuple[float, float, float] = (-0.15, -0.75, 0.05)  # base-frame box every target must be in
    workspace_max: tuple[float, float, float] = (0.80, 0.45, 0.80)
    max_approach_m: float = 0.80  # longer than this is implausible for one handover
    target_stale_s: float = 0.30  # HANDOVER_TARGET older than this is not moved on
    target_min_quality: float = 0.3
    arm_stale_s: float = 0.10  # arm state older than this: stop
    grasp_stale_s: float = 0.50  # GRASP_STATE older than this during grasp or carry: abort (the controller
    # itself holds on stale tactile data within 100 ms; this only catches a controller that is gone)
    fast_speed: float = 0.25  # m/s away from the operator
    near_speed: float = 0.06  # m/s for the last stretch near the operator
    near_distance_m: float = 0.15  # the last stretch starts this far from the goal
    accel: float = 0.5  # m/s^2
    joint_speed: float = 0.8  # rad/s, joint moves home
    joint_accel: float = 1.2  # rad/s^2
    wait_object_timeout_s: float = 15.0
    target_timeout_s: float = 15.0  # no usable handover target for this long in the approach: abort
    move_start_timeout_s: float = 2.0  # an accepted move not seen started by then: abort
    move_time_factor: float = 2.0  # a move still running after factor x its profile time + margin: abort
    move_time_margin_s: float = 3.0
    joint_travel_bound_rad: float = math.pi  # the longest joint travel a joint move is timed for
    grasp_after_s: float = 2.0  # close anyway this long after arriving (0 = only on tactile contact)
    grasp_timeout_s: float = 8.0
    release_time_s: float = 1.5
    release_open_ticks: float = 1500.0  # hand considered open below this
    contact_lost_s: float = 0.30  # no contact this long during carry = object lost
    start_delay_s: float = 0.5


@dataclass
class Inputs:
    now: int  # utime
    tcp_pose: np.ndarray | None = None  # (6,)
    q: np.ndarray | None = None  # (6,) joint angles, for joint moves
    arm_utime: int = 0
    arm_fault: str = ""  # protective stop, emergency stop, disconnected ("" = fine)
    program_running: bool = True  # the control program on the UR controller (isProgramRunning)
    motion_started: bool = True  # the last move has been seen running (or has ended)
    motion_done: bool = True  # ... and has ended (only meaningful once started)
    target_bd: np.ndarray | None = None  # BD in the base frame (3,)
    target_valid: bool = False
    target_quality: float = 0.0
    target_utime: int = 0
    contact: bool = False  # GRASP_STATE.epsilon
    stable: bool = False
    settle_time_s: float = -1.0
    grasp_utime: int = 0
    hand_position: float = 0.0
    current_ma: int = 0
    estop: bool = False
    grasp_mode: int = -1  # GRASP_STATE.mode: the mode the controller is in (-1 = unknown)
    grasp_held: bool = False  # GRASP_STATE.safety: the controller holds on stale or missing data


@dataclass
class Move:
    pose: tuple[float, ...]
    speed: float
    accel: float


@dataclass
class MoveJ:
    """A joint-space move to a TCP pose, its joints solved by the controller's own inverse kinematics
    with its active TCP (nearest the present joints): used for home, where a straight line could pass
    near a singularity."""

    pose: tuple[float, ...]  # the TCP pose it reaches (checked against the workspace)
    speed: float  # rad/s
    accel: float  # rad/s^2


@dataclass
class Stop:
    reason: str


@dataclass
class Grasp:
    mode: int  # grasp_request_t mode


@dataclass
class Executive:
    cfg: ExecutiveConfig = field(default_factory=ExecutiveConfig)
    trial: int = 1
    phase: int = S.IDLE
    outcome: int = S.OUTCOME_NONE
    detail: str = ""
    phase_since: int = 0
    started: int = 0
    goal: tuple[float, ...] | None = None
    stage: int = 0
    peak_current_ma: int = 0
    settle_time_s: float = -1.0
    target_utime_used: int = 0
    _no_contact_since: int = 0
    _lost: bool = False
    _held_s: float = 0.0  # time in this grasp phase the controller held on stale data (a busy machine)
    _last_now: int = 0
    _homing: bool = False
    _move_what: str = ""  # the move being supervised ("" = none)
    _move_since: int = 0  # utime of the call
    _move_started: int = 0  # utime it was first seen started (0 = not yet)
    _move_bound_s: float = 0.0  # how long it may run once started

    def _enter(self, phase: int, now: int, detail: str = "") -> None:
        self.phase, self.phase_since, self.detail = phase, now, detail or self.detail
        self._held_s = 0.0

    def _elapsed(self, now: int) -> float:
        return (now - self.phase_since) * 1e-6

    def check_target(self, pose: tuple[float, ...]) -> str:
        """'' if a TCP target is inside the workspace box, else why not."""
        p = np.asarray(pose[:3])
        if np.any(~np.isfinite(np.asarray(pose))):
            return "target not finite"
        if np.any(p < self.cfg.workspace_min) or np.any(p > self.cfg.workspace_max):
            return f"target {np.round(p, 3).tolist()} outside workspace"
        return ""

    def _abort(self, now: int, why: str) -> list:
        self.outcome = S.OUTCOME_FAILURE
        self._enter(S.ABORTED, now, why)
        return [Stop(why), Grasp(msgs.grasp_request_t.HOLD)]

    def _supervise(self, what: str, now: int, profile_s: float) -> None:
        cfg = self.cfg
        self._move_what, self._move_since, self._move_started = what, now, 0
        self._move_bound_s = cfg.move_time_factor * profile_s + cfg.move_time_margin_s

    def _move(self, now: int, pose: tuple[float, ...], speed: float, what: str = "", x: Inputs | None = None) -> list:
        why = self.check_target(pose)
        if why:
            return self._abort(now, why)
        self.goal = pose
        cfg = self.cfg
        dist = float(np.linalg.norm(np.asarray(pose[:3]) - np.asarray(x.tcp_pose[:3]))) if x is not None else 1.0
        self._supervise(what or PHASE_NAMES[self.phase], now, dist / speed + speed / cfg.accel)
        return [Move(pose, speed, cfg.accel)]

    def _home(self, now: int, x: Inputs) -> list:
        """A joint move home (the controller solves the joints): a straight line could pass near a
        singularity."""
        cfg = self.cfg
        why = self.check_target(cfg.home)
        if why:
            return self._abort(now, why)
        self.goal = cfg.home
        self._supervise("home", now, cfg.joint_travel_bound_rad / cfg.joint_speed + cfg.joint_speed / cfg.joint_accel)
        return [MoveJ(cfg.home, cfg.joint_speed, cfg.joint_accel)]

    def _arrived(self, x: Inputs) -> bool:
        """The supervised move has been seen started and then ended."""
        return x.motion_started and x.motion_done

    def _check_motion(self, x: Inputs) -> list | None:
        """Abort a move that does not start in time or runs far longer than its profile."""
        if not self._move_what:
            return None
        now, cfg = x.now, self.cfg
        if not x.motion_started:
            waited = (now - self._move_since) * 1e-6
            if waited > cfg.move_start_timeout_s:
                return self._abort(now, f"arm: the {self._move_what} move did not start within "
                                        f"{cfg.move_start_timeout_s:.1f} s of the call")
            return None
        if x.motion_done:
            self._move_what = ""
            return None
        self._move_started = self._move_started or now
        ran = (now - self._move_started) * 1e-6
        if ran > self._move_bound_s:
            return self._abort(now, f"arm: the {self._move_what} move still running after {ran:.1f} s "
                                    f"(bound {self._move_bound_s:.1f} s)")
        return None

    def step(self, x: Inputs) -> list:
        """Advance the task by one tick; returns the actions to carry out now."""
        cfg, now = self.cfg, x.now
        tick_s = (now - self._last_now) * 1e-6 if self._last_now else 0.0
        self._last_now = now
        if self.started == 0:
            self.started = now
            self.phase_since = now
        if self.phase in (S.DONE, S.ABORTED):
            return []
        if x.estop:
            return self._abort(now, "ESTOP engaged")
        if x.arm_fault:
            return self._abort(now, f"arm: {x.arm_fault}")
        if x.tcp_pose is None or (now - x.arm_utime) * 1e-6 > cfg.arm_stale_s:
            if self.phase == S.IDLE:
                return []  # not started yet: wait for the arm
            return self._abort(now, "arm state stale")
        if not x.program_running and (self.phase != S.IDLE or (now - self.started) * 1e-6 >= cfg.start_delay_s):
            return self._abort(now, "arm: the UR control program stopped (a runtime error on the controller, "
                                    "the RTDE watchdog, or a stop from the pendant: see the controller's log)")
        stuck = self._check_motion(x)
        if stuck is not None:
            return stuck
        if self.phase in (S.GRASP, S.CARRY):
            self.peak_current_ma = max(self.peak_current_ma, x.current_ma)
            if (now - x.grasp_utime) * 1e-6 > cfg.grasp_stale_s:
                return self._abort(now, "grasp controller silent")

        if self.phase == S.IDLE:
            if (now - self.started) * 1e-6 < cfg.start_delay_s:
                return []
            fresh_grasp = (now - x.grasp_utime) * 1e-6 <= cfg.grasp_stale_s
            if not self._homing and fresh_grasp and x.contact and x.grasp_mode in (
                    msgs.grasp_request_t.GRASP, msgs.grasp_request_t.HOLD):
                # The hand already holds an object (this executive was restarted mid-handover): take it to
                # the bin first, rather than carrying it home and back to the operator.
                self._enter(S.CARRY, now, "object already in the hand: carrying it to the bin")
                self._no_contact_since = 0
                return [Grasp(x.grasp_mode), *self._move(now, cfg.bin, cfg.fast_speed, "carry", x)]
            if self._homing:
                if not self._arrived(x):
                    return []
                self._homing = False
                if not at_pose(x.tcp_pose, cfg.home):
                    off = float(np.linalg.norm(np.asarray(x.tcp_pose[:3]) - np.asarray(cfg.home[:3])))
                    return self._abort(now, f"arm: the home move ended {off:.3f} m from home")
            elif not at_pose(x.tcp_pose, cfg.home):
                self._homing = True
                self.detail = "moving home first"
                return self._home(now, x)
            self._enter(S.APPROACH, now, "moving to the operator")
            self.stage = 0
            return self._approach_stage(x)
        if self.phase == S.APPROACH:
            if self.stage < 2 and (self.stage == 0 or self._arrived(x)):
                return self._approach_stage(x)  # 0: no move yet; 1: fast stage done, plan the slow one
            if not self._arrived(x):
                return []
            self._enter(S.WAIT_OBJECT, now, "waiting for the object")
            return []
        if self.phase == S.WAIT_OBJECT:
            if x.contact:
                self._enter(S.GRASP, now, "grasping (object felt)")
                return [Grasp(msgs.grasp_request_t.GRASP)]
            if cfg.grasp_after_s > 0 and self._elapsed(now) > cfg.grasp_after_s:
                # An object laid on the palm of the open hand touches no fingertip: close on it; the
                # controller's approach phase finds it (or the grasp times out on an empty hand).
                self._enter(S.GRASP, now, "grasping (object laid on the palm)")
                return [Grasp(msgs.grasp_request_t.GRASP)]
            if self._elapsed(now) > cfg.wait_object_timeout_s:
                self.outcome = S.OUTCOME_FAILURE
                self._enter(S.RETURN, now, "no object offered")
                return self._home(now, x)
            return []
        if self.phase == S.GRASP:
            if x.stable:
                self.settle_time_s = x.settle_time_s
                self._enter(S.CARRY, now, "carrying to the bin")
                self._no_contact_since = 0
                return self._move(now, cfg.bin, cfg.fast_speed, "carry", x)
            # A busy machine delivers frames late and the controller holds (no closing) until they are fresh:
            # the status says so while it happens, and a timeout says how much of the grasp it took.
            if x.grasp_held:
                self._held_s += min(max(tick_s, 0.0), 0.5)
                self.detail = f"grasping; held {self._held_s:.1f} s on stale frames (machine busy)"
            if self._elapsed(now) > cfg.grasp_timeout_s:
                self.outcome = S.OUTCOME_FAILURE
                held = (f" ({self._held_s:.1f} s of it held on stale frames: machine busy)"
                        if self._held_s >= 0.5 else "")
                self._enter(S.RELEASE, now, f"grasp did not stabilise{held}")
                return [Grasp(msgs.grasp_request_t.RELEASE)]
            return []
        if self.phase == S.CARRY:
            if x.contact:
                self._no_contact_since = 0
            elif self._no_contact_since == 0:
                self._no_contact_since = now
            elif (now - self._no_contact_since) * 1e-6 > cfg.contact_lost_s and not self._lost:
                self._lost = True
                self.detail = "contact lost while carrying"
            if not self._arrived(x):
                return []
            self.outcome = S.OUTCOME_FAILURE if self._lost else S.OUTCOME_SUCCESS
            self._enter(S.RELEASE, now, "releasing into the bin")
            return [Grasp(msgs.grasp_request_t.RELEASE)]
        if self.phase == S.RELEASE:
            if x.hand_position < cfg.release_open_ticks or self._elapsed(now) > cfg.release_time_s:
                self._enter(S.RETURN, now, "returning home")
                return self._home(now, x)
            return []
        if self.phase == S.RETURN:
            if self._arrived(x):
                self._enter(S.DONE, now, self.detail if self.outcome != S.OUTCOME_SUCCESS else "object deposited")
                return [Grasp(msgs.grasp_request_t.OPEN)]
            return []
        return []

    def _approach_stage(self, x: Inputs) -> list:
        """Plan the next approach stage from a fresh, plausible target only."""
        cfg, now = self.cfg, x.now
        why = ""
        if not x.target_valid or x.target_bd is None:
            why = "waiting for a valid handover target"
        else:
            age = (now - x.target_utime) * 1e-6
            if age > cfg.target_stale_s or age < -cfg.target_stale_s:
                why = f"handover target stale ({age:.2f} s)"
            elif x.target_quality < cfg.target_min_quality:
                why = f"handover target quality {x.target_quality:.2f} too low"
        if why:
            if self._elapsed(now) > cfg.target_timeout_s:
                return self._abort(now, f"no usable handover target for {cfg.target_timeout_s:.0f} s ({why})")
            self.detail = why
            return []
        bd = np.asarray(x.target_bd, dtype=float)
        if np.linalg.norm(bd) > cfg.max_approach_m:
            return self._abort(now, f"handover target implausible: |BD| = {np.linalg.norm(bd):.2f} m")
        b = np.asarray(x.tcp_pose[:3])
        goal = b + bd + np.asarray(cfg.approach_offset)
        self.target_utime_used = x.target_utime
        delta = goal - b
        dist = float(np.linalg.norm(delta))
        pose_goal = (*goal.tolist(), *PALM_UP)
        if self.stage == 0 and dist > cfg.near_distance_m:
            self.stage = 1
            pre = b + delta * (1 - cfg.near_distance_m / dist)
            return self._move(now, (*pre.tolist(), *PALM_UP), cfg.fast_speed, "approach", x)
        self.stage = 2
        return self._move(now, pose_goal, cfg.near_speed, "approach (near)", x)

    def status(self, now: int) -> msgs.handover_status_t:
        m = msgs.handover_status_t()
        m.utime = now
        m.trial = self.trial
        m.phase = self.phase
        m.phase_name = PHASE_NAMES[self.phase]
        m.outcome = self.outcome
        m.detail = self.detail
        m.settle_time_s = self.settle_time_s
        m.peak_current_ma = self.peak_current_ma
        m.target_utime = self.target_utime_used
        return m
