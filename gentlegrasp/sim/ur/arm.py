"""The emulated arm: joint state, one motion at a time, stepped at the control cycle.

Joint angles and TCP pose always agree (pose = FK(q, TCP) with the model's DH parameters). moveL is a
straight line with slerped orientation under a trapezoidal speed profile; moveJ a synchronised
trapezoidal joint move; speedL/speedJ acceleration-limited velocity modes; stop brakes with the given
deceleration.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gentlegrasp.arm import ur5

GRAVITY = np.array([0.0, 0.0, 9.81])  # m/s^2 in the base frame


@dataclass
class _Motion:
    kind: str  # "movel" | "movej" | "speedl" | "speedj"
    id: int
    t: float = 0.0
    traj: Any = None
    target: np.ndarray | None = None  # speed modes: target velocity (6)
    accel: float = 0.0
    vel: np.ndarray = field(default_factory=lambda: np.zeros(6))
    stopping: bool = False


class Arm:
    """The emulated arm (a UR5 or UR5e by its model): joint state, one motion at a time, stepped at a
    fixed dt."""

    def __init__(
        self,
        q: np.ndarray,
        workspace: ur5.Workspace,
        tcp: np.ndarray | None = None,
        hard_decel: float = 8.0,
        model: ur5.ArmModel = ur5.UR5,
    ) -> None:
        ur5.warm_up()  # here, not at the first move: a first compile takes seconds
        self.model = model
        self.q = np.array(q, dtype=float)
        self.qd = np.zeros(6)
        self.qdd = np.zeros(6)
        self.tcp = np.zeros(6) if tcp is None else np.asarray(tcp, float)
        self.workspace = workspace
        self.hard_decel = hard_decel
        self.motion: _Motion | None = None
        self._ids = 0
        self._derived_of: np.ndarray | None = None  # the T that _derived_vals were computed for
        self._derived_vals: tuple[np.ndarray, list[float], list[float]] = (np.zeros(6), [], [])
        self.T = self.fk(self.q)
        self.tcp_speed = np.zeros(6)
        self.tcp_accel = np.zeros(3)
        self.joint_speed_max = ur5.JOINT_SPEED_MAX
        self.motion_started_at: float | None = None  # monotonic time of the first moving tick

    def _derived(self) -> tuple[np.ndarray, list[float], list[float]]:
        """(TCP pose, gravity in the tool frame, elbow position) of T, computed once per T: T is replaced,
        never changed in place, when the arm moves, and at rest (most cycles) the state stream and
        SIM_ARM read the same values each cycle."""
        if self._derived_of is not self.T:
            T = self.T
            self._derived_vals = (ur5.matrix_to_pose(T), (T[:3, :3].T @ GRAVITY).tolist(),
                                  ur5.fk_frames(self.q, self.model)[2][:3, 3].tolist())
            self._derived_of = T
        return self._derived_vals

    @property
    def pose(self) -> np.ndarray:
        return self._derived()[0]

    @property
    def tool_gravity(self) -> list[float]:
        """Gravity (m/s^2) in the tool frame: what the tool flange's accelerometer reads at rest."""
        return self._derived()[1]

    @property
    def elbow(self) -> list[float]:
        """The elbow's position in the base frame (m)."""
        return self._derived()[2]

    @property
    def moving(self) -> bool:
        return self.motion is not None

    def steady(self) -> bool:
        return self.motion is None and float(np.max(np.abs(self.qd))) < 1e-6

    def fk(self, q: np.ndarray, tcp: np.ndarray | None = None) -> np.ndarray:
        """TCP transform for joints q with this arm's kinematics (the active TCP unless tcp is given)."""
        return ur5.fk(q, self.tcp if tcp is None else tcp, self.model)

    def ik(self, T: np.ndarray, seed: np.ndarray, tcp: np.ndarray | None = None) -> np.ndarray | None:
        """Joints nearest seed that put the TCP (the active one unless tcp is given) at T; None if none."""
        return ur5.ik(T, seed, self.tcp if tcp is None else tcp, model=self.model)

    def set_tcp(self, tcp: np.ndarray) -> None:
        self.tcp = np.asarray(tcp, float)
        self.T = self.fk(self.q)

    def _new(self, kind: str, **kw: Any) -> _Motion:
        self._ids += 1
        self.motion = _Motion(kind, self._ids, **kw)
        self.motion_started_at = None
        return self.motion

    # -- commands: return "" when accepted, else why not (the caller decides stop kind) ------
    def check_target_pose(self, T: np.ndarray) -> str:
        return self.workspace.check(T[:3, 3])

    def move_l(self, T1: np.ndarray, v: float, a: float) -> tuple[str, str]:
        """Start a straight-line move. Returns (kind, reason): kind '' ok, 'ik', 'safety'."""
        if v <= 0 or a <= 0:
            return "ik", f"movel: speed {v} and acceleration {a} must be > 0"
        why = self.check_target_pose(T1)
        if why:
            return "safety", f"movel: {why}"
        traj = ur5.CartesianTrajectory(self.T, T1, v, a)
        # Validate the whole line first, as the controller plans before it moves (every 1 cm /
        # 3 deg, at most 100 points: about 0.3 ms each).
        n = min(100, max(2, int(max(traj.dist / 0.01, traj.angle / 0.05)) + 1))
        q = self.q.copy()
        for s in np.linspace(0.0, 1.0, n)[1:]:
            qn = self.ik(traj.at_s(s), q)
            if qn is None:
                return "ik", f"movel: no inverse kinematics at {100 * s:.0f}% of the line (out of reach)"
            q = qn
        self._new("movel", traj=traj)
        return "", ""

    def move_j(self, q1: np.ndarray, v: float, a: float) -> tuple[str, str]:
        q1 = np.asarray(q1, float)
        if v <= 0 or a <= 0:
            return "ik", f"movej: speed {v} and acceleration {a} must be > 0"
        if not np.all(np.isfinite(q1)) or not ur5.within_joint_limits(q1):
            return "safety", "movej: target outside the joint limits"
        why = self.check_target_pose(self.fk(q1))
        if why:
            return "safety", f"movej: {why}"
        self._new("movej", traj=ur5.JointTrajectory(self.q, q1, v, a))
        return "", ""

    def speed(self, kind: str, target: np.ndarray, accel: float) -> None:
        """speedL (base-frame twist [v; w]) or speedJ (joint velocities); a new target just
        updates a running speed mode of the same kind."""
        target = np.asarray(target, float)
        accel = max(accel, 1e-6)
        m = self.motion
        if m is not None and m.kind == kind and not m.stopping:
            m.target, m.accel = target, accel
            return
        vel = np.zeros(6)
        if m is not None:  # switching mode: carry the current velocity over
            vel = self.tcp_speed.copy() if kind == "speedl" else self.qd.copy()
        self._new(kind, target=target, accel=accel, vel=vel)

    def stop(self, decel: float) -> None:
        """Brake the current motion to rest with decel (m/s^2 Cartesian, rad/s^2 joint)."""
        m = self.motion
        if m is None or m.stopping:
            if m is not None and decel > m.accel:  # a harder stop overrides a softer one
                m.accel = decel
                if m.kind in ("movel", "movej"):
                    self._stop_traj(m, decel)
            return
        m.stopping = True
        m.accel = max(decel, 1e-6)
        if m.kind in ("movel", "movej"):
            self._stop_traj(m, m.accel)
        else:
            m.target = np.zeros(6)

    def _stop_traj(self, m: _Motion, decel: float) -> None:
        if m.kind == "movel":
            m.traj.stop(m.t, decel, decel_rot=decel)
        else:
            m.traj.stop(m.t, decel)

    def halt(self) -> None:
        """Protective / emergency stop: brake at the hard deceleration."""
        self.stop(self.hard_decel)

    def teleport(self, q: np.ndarray) -> None:
        self.motion = None
        self.q = np.array(q, float)
        self.qd[:] = 0.0
        self.qdd[:] = 0.0
        self.T = self.fk(self.q)
        self.tcp_speed[:] = 0.0
        self.tcp_accel[:] = 0.0

    # -- stepping ------------------------------------------------------------------------------
    def step(self, dt: float) -> str:
        """Advance dt; returns '' or a protective-stop reason (joint speed limit, left workspace)."""
        m = self.motion
        q_prev, qd_prev, T_prev, v_prev = self.q, self.qd, self.T, self.tcp_speed[:3]
        fault = ""
        if m is None:
            q_new = self.q
        else:
            m.t += dt
            q_new, done, fault = self._advance(m, dt)
            if done:
                self.motion = None
        if fault:
            q_new = q_prev  # the controller refuses the step and brakes: hold here
        self.q = np.asarray(q_new, float)
        self.qd = (self.q - q_prev) / dt
        self.qdd = (self.qd - qd_prev) / dt
        if q_new is q_prev:  # at rest (most cycles of a handover): the pose stands, nothing moves
            lin = np.zeros(3)
            self.tcp_speed = np.zeros(6)
        else:
            self.T = self.fk(self.q)
            lin = (self.T[:3, 3] - T_prev[:3, 3]) / dt
            ang = T_prev[:3, :3] @ ur5.matrix_to_rotvec(T_prev[:3, :3].T @ self.T[:3, :3]) / dt
            self.tcp_speed = np.concatenate([lin, ang])
        self.tcp_accel = (lin - v_prev) / dt
        if fault:
            self.motion = None
            self.qd[:] = 0.0
            self.tcp_speed[:] = 0.0
        if self.motion_started_at is None and m is not None and np.any(self.q != q_prev):
            self.motion_started_at = time.monotonic()
        return fault

    def _advance(self, m: _Motion, dt: float) -> tuple[np.ndarray, bool, str]:
        if m.kind == "movel":
            T, _ = m.traj.at(m.t)
            q = self.ik(T, self.q)
            if q is None:
                return self.q, True, "movel: lost inverse kinematics on the way (singularity)"
            if float(np.max(np.abs(q - self.q))) > 1.5 * self.joint_speed_max * dt:
                return self.q, True, "movel: joint speed limit exceeded (close to a singularity)"
            return q, m.t >= m.traj.duration, ""
        if m.kind == "movej":
            q, _ = m.traj.at(m.t)
            return q, m.t >= m.traj.duration, ""
        # speed modes: accelerate the velocity toward its target, then integrate
        assert m.target is not None
        step = m.accel * dt
        if m.kind == "speedl":
            m.vel[:3] = ur5.limit_vector_step(m.vel[:3], m.target[:3], step)
            m.vel[3:] = ur5.limit_vector_step(m.vel[3:], m.target[3:], step)
            # Integrate the commanded twist into a pose and solve for it exactly: no drift, and
            # pose and joints agree to the solver's precision.
            T = self.T.copy()
            T[:3, 3] += m.vel[:3] * dt
            T[:3, :3] = ur5.rotvec_to_matrix(m.vel[3:] * dt) @ T[:3, :3]
            q = self.ik(T, self.q)
            if q is None:
                return self.q, True, "speedl: no inverse kinematics (out of reach)"
            if float(np.max(np.abs(q - self.q))) > 1.5 * self.joint_speed_max * dt:
                return self.q, True, "speedl: joint speed limit exceeded (close to a singularity)"
        else:
            m.vel = ur5.limit_vector_step(m.vel, m.target, step)
            q = self.q + m.vel * dt
        if not ur5.within_joint_limits(q):
            return self.q, True, f"{m.kind}: joint limit reached"
        why = self.workspace.check(self.fk(q)[:3, 3])
        if why:
            return self.q, True, f"{m.kind}: {why}"
        done = m.stopping and not np.any(m.vel)
        return q, done, ""

