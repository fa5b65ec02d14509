"""UR5 kinematics and motion profiles: pure, deterministic, no I/O.

Used by the UR controller emulator (so that joint angles and TCP pose always agree, as on a
robot) and by anything that plans arm motion. Conventions follow the UR controller:

* poses are ``[x, y, z, rx, ry, rz]`` in the robot base frame, metres, with an axis-angle
  (rotation vector) orientation, exactly what ``getActualTCPPose`` returns;
* the base frame is the UR "base" frame of the DH parameters (the frame the controller reports
  poses in, rotated 180 deg about z from ROS ``base_link``);
* a TCP offset (``setTcp``) is a pose of the TCP in the tool-flange frame.

Kinematics: standard DH with UR's published parameters for the UR5 (CB3) and the UR5e (e-Series):
the two differ (d1 0.089159 vs 0.1625 m, ...), so every kinematic function takes the arm model
(``UR5`` by default); an analytic inverse (the 8-solution closed form for UR arms; solutions verified
by forward kinematics before they are returned) and a damped least-squares numeric inverse seeded
from the current joints, used as a fallback. The forward and the closed-form inverse are compiled
kernels (gentlegrasp.arm.kinematics).

Motion: a 1-D piecewise-constant-acceleration profile (trapezoid / triangle, or a deceleration to
rest from any state), a Cartesian straight line (linear position + slerp orientation on one path
parameter) and a synchronised joint move (every joint arrives together; the leading joint obeys
the speed and acceleration limits), each of which can be told to stop with a given deceleration.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

# --- DH parameters (metres, radians) -----------------------------------------------------------
DH_ALPHA = np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0])


@dataclass(frozen=True)
class ArmModel:
    """One UR arm's nominal kinematics (UR's published DH table; a real controller adds its own
    calibration, which is why the executive asks the controller for inverse kinematics)."""

    name: str
    d1: float
    a2: float
    a3: float
    d4: float
    d5: float
    d6: float
    reach: float  # m, nominal reach from the shoulder axis

    @property
    def dh_d(self) -> tuple[float, ...]:
        return (self.d1, 0.0, 0.0, self.d4, self.d5, self.d6)

    @property
    def dh_a(self) -> tuple[float, ...]:
        return (0.0, self.a2, self.a3, 0.0, 0.0, 0.0)

    @functools.cached_property
    def dh(self) -> np.ndarray:
        """(4, 6): rows d, a, cos(alpha), sin(alpha), the DH table as gentlegrasp.arm.kinematics takes it."""
        return np.array([self.dh_d, self.dh_a, [math.cos(x) for x in DH_ALPHA], [math.sin(x) for x in DH_ALPHA]])


UR5 = ArmModel("UR5", 0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823, 0.85)  # CB3
UR5E = ArmModel("UR5e", 0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996, 0.85)  # e-Series
MODELS = {m.name: m for m in (UR5, UR5E)}

D1, A2, A3, D4, D5, D6 = UR5.d1, UR5.a2, UR5.a3, UR5.d4, UR5.d5, UR5.d6  # the UR5 (CB3), the default

JOINT_LIMIT = 2 * math.pi  # every UR5 joint turns +-360 deg
JOINT_SPEED_MAX = math.pi  # rad/s (UR5: 180 deg/s on every joint)
REACH = UR5.reach

# A comfortable start: forearm level, tool pointing down, in front of the robot (TCP about
# (-0.487, -0.109, 0.432) m in the base frame with no TCP offset).
HOME_Q = np.array([0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0])

Array = np.ndarray


# ============================================================================ rotations ======
def skew(v: Sequence[float]) -> Array:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotvec_to_matrix(rv: Sequence[float]) -> Array:
    """Rodrigues: rotation vector (axis * angle, rad) -> 3x3 rotation matrix."""
    rv = np.asarray(rv, dtype=float)
    th = float(np.linalg.norm(rv))
    if th < 1e-12:
        return np.eye(3) + skew(rv)
    k = skew(rv / th)
    return np.eye(3) + math.sin(th) * k + (1.0 - math.cos(th)) * (k @ k)


def matrix_to_rotvec(R: Array) -> Array:
    """3x3 rotation matrix -> rotation vector with angle in [0, pi]; robust near 0 and pi."""
    R = np.asarray(R, dtype=float)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    cos_th = (np.trace(R) - 1.0) / 2.0
    th = math.atan2(float(np.linalg.norm(w)) / 2.0, cos_th)  # accurate at every angle, unlike acos
    if th < 1e-7:
        return w / 2.0
    if math.pi - th > 1e-2:
        return w * (th / (2.0 * math.sin(th)))
    # Near pi the antisymmetric part vanishes: the axis comes from the symmetric part,
    # (R + R^T)/2 = cos(th) I + (1 - cos(th)) k k^T; the sign from the antisymmetric part.
    M = ((R + R.T) / 2.0 - cos_th * np.eye(3)) / (1.0 - cos_th)
    i = int(np.argmax(np.diag(M)))
    k = M[:, i] / math.sqrt(max(M[i, i], 1e-300))
    k /= np.linalg.norm(k)
    if np.dot(k, w) < 0:
        k = -k
    return k * th


def rotation_angle(R: Array) -> float:
    """Angle (rad, 0..pi) of a rotation matrix."""
    return math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0)))


def is_rotation(R: Array, tol: float = 1e-6) -> bool:
    R = np.asarray(R, dtype=float)
    return (
        R.shape == (3, 3)
        and bool(np.all(np.isfinite(R)))
        and np.allclose(R.T @ R, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) < tol
    )


def slerp(R0: Array, R1: Array, s: float) -> Array:
    """Rotation a fraction s of the way from R0 to R1 along the shortest geodesic."""
    return R0 @ rotvec_to_matrix(s * matrix_to_rotvec(R0.T @ R1))


def pose_to_matrix(pose: Sequence[float]) -> Array:
    """UR pose [x, y, z, rx, ry, rz] -> 4x4 homogeneous transform."""
    p = np.asarray(pose, dtype=float)
    if p.shape != (6,):
        raise ValueError(f"a pose has 6 numbers [x, y, z, rx, ry, rz], got shape {p.shape}")
    T = np.eye(4)
    T[:3, :3] = rotvec_to_matrix(p[3:])
    T[:3, 3] = p[:3]
    return T


def matrix_to_pose(T: Array) -> Array:
    """4x4 homogeneous transform -> UR pose [x, y, z, rx, ry, rz]."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[:3, 3], matrix_to_rotvec(T[:3, :3])])


def transform(R: Array | None = None, t: Sequence[float] | None = None) -> Array:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def inv_transform(T: Array) -> Array:
    """Inverse of a rigid transform (R^T, -R^T t), exact where np.linalg.inv is not."""
    Ti = np.eye(4)
    R = T[:3, :3]
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ T[:3, 3]
    return Ti


def pose_distance(T0: Array, T1: Array) -> tuple[float, float]:
    """(translation distance m, rotation angle rad) between two transforms."""
    return float(np.linalg.norm(T1[:3, 3] - T0[:3, 3])), rotation_angle(T0[:3, :3].T @ T1[:3, :3])


# ========================================================================== kinematics ======
def _tcp_matrix(tcp: Sequence[float] | Array | None) -> Array | None:
    if tcp is None:
        return None
    t = np.asarray(tcp, dtype=float)
    if t.shape == (4, 4):
        return t
    if not np.any(t):
        return None
    return pose_to_matrix(t)


def _kin():
    """The compiled kernels, imported on first use: most importers of this module (the executive, the
    handover geometry, the batch world) never solve kinematics and need not load numba."""
    from gentlegrasp.arm import kinematics

    return kinematics


def warm_up() -> None:
    """Compile the kernels now (or load them from numba's disk cache), not at their first use: a first
    compile takes seconds, and the emulator's first move must not wait for it. The emulated arm calls
    this when it is made; tools/setup.sh once after installing (python -m gentlegrasp.arm.kinematics)."""
    T = fk(HOME_Q)
    fk_frames(HOME_Q)
    ik(T, HOME_Q)


def fk_frames(q: Sequence[float], model: ArmModel = UR5) -> list[Array]:
    """Base-frame transforms of DH frames 0..6 (frame 6 = tool flange)."""
    out = np.empty((7, 4, 4))
    _kin().frames(_joints(q), model.dh, out)
    return list(out)


def _joints(q: Sequence[float]) -> Array:
    """q as the kernels take it (float64, contiguous: another layout would compile another kernel)."""
    q = np.ascontiguousarray(q, dtype=float)
    if q.shape != (6,):
        raise ValueError(f"a UR arm has 6 joints, got q of shape {q.shape}")
    return q


def fk(q: Sequence[float], tcp: Sequence[float] | Array | None = None, model: ArmModel = UR5) -> Array:
    """4x4 base-frame transform of the TCP (the flange when tcp is None or all zero)."""
    T = np.empty((4, 4))
    _kin().flange(_joints(q), model.dh, T)
    Tt = _tcp_matrix(tcp)
    return T if Tt is None else T @ Tt


def fk_pose(q: Sequence[float], tcp: Sequence[float] | Array | None = None, model: ArmModel = UR5) -> Array:
    """TCP pose [x, y, z, rx, ry, rz] for joints q (what getActualTCPPose reports)."""
    return matrix_to_pose(fk(q, tcp, model))


def jacobian(q: Sequence[float], tcp: Sequence[float] | Array | None = None, model: ArmModel = UR5) -> Array:
    """6x6 geometric Jacobian of the TCP point: [v; w] (base frame) = J qd."""
    frames = fk_frames(q, model)
    Tt = _tcp_matrix(tcp)
    p_tcp = (frames[6] if Tt is None else frames[6] @ Tt)[:3, 3]
    F = np.stack(frames[:6])  # joint i turns about z of frame i (the base frame for i = 0)
    z, r = F[:, :3, 2], p_tcp - F[:, :3, 3]
    J = np.empty((6, 6))
    # z x r, written out: np.cross costs ~50 us a call on 3-vectors
    J[0] = z[:, 1] * r[:, 2] - z[:, 2] * r[:, 1]
    J[1] = z[:, 2] * r[:, 0] - z[:, 0] * r[:, 2]
    J[2] = z[:, 0] * r[:, 1] - z[:, 1] * r[:, 0]
    J[3:] = z.T
    return J


def _ik_candidates(T06: Array, q6_default: float, model: ArmModel = UR5) -> list[Array]:
    """The closed-form UR inverse (up to 8 branches) for a flange transform, unverified."""
    out = np.empty((8, 6))
    n = _kin().branches(np.ascontiguousarray(T06, dtype=float), float(q6_default), model.dh, out)
    return list(out[:n])


def _flange_target(T_tcp: Array, tcp: Sequence[float] | Array | None) -> Array:
    T = np.asarray(T_tcp, dtype=float)
    Tt = _tcp_matrix(tcp)
    return T if Tt is None else T @ inv_transform(Tt)


def _reaches(q: Array, T06: Array, model: ArmModel = UR5, atol: float = 1e-7) -> bool:
    return _kin().flange_error(_joints(q), model.dh, np.ascontiguousarray(T06, dtype=float)) <= atol


def ik_all(T_tcp: Array, tcp: Sequence[float] | Array | None = None, q6_default: float = 0.0,
           model: ArmModel = UR5) -> list[Array]:
    """All analytic inverse solutions (up to 8) for a TCP transform, each verified by FK.

    Angles come out in (-pi, pi]; callers wrap them near a seed. At a wrist singularity
    (sin q5 = 0) q6 is free and is set to q6_default.
    """
    T06 = _flange_target(T_tcp, tcp)
    return [q for q in _ik_candidates(T06, q6_default, model) if _reaches(q, T06, model)]


def within_joint_limits(q: Sequence[float], limit: float = JOINT_LIMIT) -> bool:
    return bool(np.all(np.abs(np.asarray(q)) <= limit + 1e-9))


def ik_numeric(
    T_tcp: Array,
    q_seed: Sequence[float],
    tcp: Sequence[float] | Array | None = None,
    iters: int = 100,
    tol: float = 1e-10,
    damping: float = 1e-3,
    model: ArmModel = UR5,
) -> Array | None:
    """Damped least-squares inverse from q_seed; None if it does not converge to tol."""
    q = np.array(q_seed, dtype=float)
    T_goal = np.asarray(T_tcp, dtype=float)
    for _ in range(iters):
        T = fk(q, tcp, model)
        e_rot = T[:3, :3] @ matrix_to_rotvec(T[:3, :3].T @ T_goal[:3, :3])
        e = np.concatenate([T_goal[:3, 3] - T[:3, 3], e_rot])
        if float(e @ e) < tol * tol:
            return q
        J = jacobian(q, tcp, model)
        dq = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), e)
        step = float(np.max(np.abs(dq)))
        if step > 0.5:  # keep each step small so the seed's branch is kept
            dq *= 0.5 / step
        q += dq
    return None


def ik(
    T_tcp: Array,
    q_seed: Sequence[float],
    tcp: Sequence[float] | Array | None = None,
    limit: float = JOINT_LIMIT,
    model: ArmModel = UR5,
) -> Array | None:
    """The inverse solution nearest q_seed (each joint wrapped next to the seed, within +-limit).

    Analytic first (only the chosen branch is verified by FK, so a call costs about one FK plus
    the closed form); the numeric inverse from the seed when no closed-form branch is valid
    (e.g. exactly at a singularity). None if the pose is out of reach.
    """
    seed = _joints(q_seed)
    T06 = np.ascontiguousarray(_flange_target(T_tcp, tcp), dtype=float)
    q = np.empty(6)
    if _kin().nearest(T06, seed, float(limit), model.dh, 1e-7, q):
        return q
    best = ik_numeric(T06, seed, model=model)
    if best is not None and not within_joint_limits(best, limit):
        best = None
    return best


def ik_pose(
    pose: Sequence[float], q_seed: Sequence[float], tcp: Sequence[float] | None = None, model: ArmModel = UR5
) -> Array | None:
    return ik(pose_to_matrix(pose), q_seed, tcp, model=model)


# =========================================================================== workspace ======
@dataclass(frozen=True)
class Workspace:
    """Where the TCP may go: an axis-aligned box in the base frame and a reach shell about the
    shoulder (the emulated safety limits). A target outside is refused before any motion."""

    lo: tuple[float, float, float] = (-0.95, -0.95, -0.10)
    hi: tuple[float, float, float] = (0.95, 0.95, 1.00)
    min_radius: float = 0.15  # m from the shoulder axis point (0, 0, shoulder_z)
    max_radius: float = REACH + D6  # m
    shoulder_z: float = D1  # m, the model's d1

    @classmethod
    def for_model(cls, model: ArmModel, lo: tuple[float, float, float] = (-0.95, -0.95, -0.10),
                  hi: tuple[float, float, float] = (0.95, 0.95, 1.00)) -> Workspace:
        return cls(lo, hi, max_radius=model.reach + model.d6, shoulder_z=model.d1)

    def check(self, p: Sequence[float]) -> str:
        """'' if the point is allowed, else why not."""
        p = np.asarray(p, dtype=float)[:3]
        if not np.all(np.isfinite(p)):
            return "target is not finite"
        for i, ax in enumerate("xyz"):
            if p[i] < self.lo[i] or p[i] > self.hi[i]:
                return f"target {ax}={p[i]:.3f} m outside the workspace [{self.lo[i]:.3f}, {self.hi[i]:.3f}]"
        r = float(np.linalg.norm(p - np.array([0.0, 0.0, self.shoulder_z])))
        if r > self.max_radius:
            return f"target {r:.3f} m from the shoulder, beyond the reach {self.max_radius:.3f} m"
        if r < self.min_radius:
            return f"target {r:.3f} m from the shoulder, inside the {self.min_radius:.3f} m keep-out"
        return ""

    def contains(self, p: Sequence[float]) -> bool:
        return self.check(p) == ""


# ========================================================================= 1-D profiles ======
@dataclass
class Profile:
    """Piecewise-constant-acceleration motion of a scalar s(t), t from 0.

    segments: (t_start, s_start, v_start, accel, duration). After the last segment s stays put
    (the final velocity is zero by construction).
    """

    segments: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    s_end: float = 0.0

    @property
    def duration(self) -> float:
        if not self.segments:
            return 0.0
        t0, _, _, _, dt = self.segments[-1]
        return t0 + dt

    def sample(self, t: float) -> tuple[float, float, float]:
        """(s, ds/dt, d2s/dt2) at time t."""
        for t0, s0, v0, a, dt in self.segments:
            if t < t0 + dt:
                tau = max(0.0, t - t0)
                return s0 + v0 * tau + 0.5 * a * tau * tau, v0 + a * tau, a
        return self.s_end, 0.0, 0.0

    @classmethod
    def trapezoid(cls, distance: float, v_max: float, a_max: float) -> Profile:
        """Rest-to-rest over distance >= 0: accelerate at a_max, cruise at v_max, decelerate."""
        if distance <= 0.0:
            return cls([], 0.0)
        if v_max <= 0 or a_max <= 0:
            raise ValueError("speed and acceleration must be > 0")
        t_acc = v_max / a_max
        d_acc = 0.5 * a_max * t_acc * t_acc
        if 2 * d_acc >= distance:  # triangle: never reaches v_max
            t_acc = math.sqrt(distance / a_max)
            v_peak = a_max * t_acc
            segs = [(0.0, 0.0, 0.0, a_max, t_acc), (t_acc, distance / 2, v_peak, -a_max, t_acc)]
            return cls(segs, distance)
        t_cruise = (distance - 2 * d_acc) / v_max
        return cls(
            [
                (0.0, 0.0, 0.0, a_max, t_acc),
                (t_acc, d_acc, v_max, 0.0, t_cruise),
                (t_acc + t_cruise, distance - d_acc, v_max, -a_max, t_acc),
            ],
            distance,
        )

    @classmethod
    def decelerate(cls, s0: float, v0: float, decel: float) -> Profile:
        """From s0 moving at v0, brake at decel to rest (s keeps its direction of travel)."""
        if decel <= 0:
            raise ValueError("deceleration must be > 0")
        if v0 == 0.0:
            return cls([], s0)
        a = -math.copysign(decel, v0)
        dt = abs(v0) / decel
        return cls([(0.0, s0, v0, a, dt)], s0 + v0 * dt / 2)


# ========================================================================= trajectories ======
class CartesianTrajectory:
    """moveL: straight line in position, slerp in orientation, both on one path parameter.

    The translation obeys (v, a) in m/s, m/s^2; the rotation obeys (w, alpha) in rad/s, rad/s^2
    (for a pure rotation these default to v and a read as rad/s, rad/s^2, the URScript reading).
    The slower of the two sets the time, so both finish together.
    """

    def __init__(
        self,
        T0: Array,
        T1: Array,
        v: float,
        a: float,
        w: float | None = None,
        alpha: float | None = None,
    ) -> None:
        if v <= 0 or a <= 0:
            raise ValueError("moveL speed and acceleration must be > 0")
        self.T0, self.T1 = np.asarray(T0, float), np.asarray(T1, float)
        self.dp = self.T1[:3, 3] - self.T0[:3, 3]
        self.rv = matrix_to_rotvec(self.T0[:3, :3].T @ self.T1[:3, :3])
        self.dist = float(np.linalg.norm(self.dp))
        self.angle = float(np.linalg.norm(self.rv))
        w = w if w is not None else (v if self.dist < 1e-9 else JOINT_SPEED_MAX)
        alpha = alpha if alpha is not None else (a if self.dist < 1e-9 else 4 * JOINT_SPEED_MAX)
        inf, d, th = math.inf, self.dist, self.angle
        vs = min(v / d if d > 1e-12 else inf, w / th if th > 1e-12 else inf)
        as_ = min(a / d if d > 1e-12 else inf, alpha / th if th > 1e-12 else inf)
        self.profile = Profile.trapezoid(1.0, vs, as_) if math.isfinite(vs) else Profile([], 1.0)
        self.profile.s_end = 1.0

    @property
    def duration(self) -> float:
        return self.profile.duration

    def at_s(self, s: float) -> Array:
        T = np.eye(4)
        T[:3, 3] = self.T0[:3, 3] + s * self.dp
        T[:3, :3] = self.T0[:3, :3] @ rotvec_to_matrix(s * self.rv)
        return T

    def at(self, t: float) -> tuple[Array, float]:
        """(TCP transform, path speed ds/dt) at time t."""
        s, sd, _ = self.profile.sample(t)
        return self.at_s(s), sd

    def tcp_speed(self, t: float) -> Array:
        """[v; w] in the base frame at time t."""
        _, sd, _ = self.profile.sample(t)
        return np.concatenate([sd * self.dp, sd * (self.T0[:3, :3] @ self.rv)])

    def stop(self, t: float, decel: float, decel_rot: float | None = None) -> None:
        """From time t on, brake to rest along the same line at decel (m/s^2)."""
        s, sd, _ = self.profile.sample(t)
        if sd <= 0.0:
            self.profile = Profile([], s)
            self._shift(t)
            return
        limits = []
        if self.dist > 1e-12:
            limits.append(decel / self.dist)
        if self.angle > 1e-12:
            limits.append((decel_rot if decel_rot is not None else decel) / self.angle)
        ds = min(limits) if limits else 1.0
        self.profile = Profile.decelerate(s, sd, ds)
        self._shift(t)

    def _shift(self, t: float) -> None:
        self.profile.segments = [(t0 + t, s0, v0, a, dt) for (t0, s0, v0, a, dt) in self.profile.segments]
        if not self.profile.segments:
            self.profile.segments = [(t, self.profile.s_end, 0.0, 0.0, 0.0)]


class JointTrajectory:
    """moveJ: all joints move on one trapezoidal path parameter, so they start and arrive
    together; the joint with the largest travel obeys (v rad/s, a rad/s^2)."""

    def __init__(self, q0: Sequence[float], q1: Sequence[float], v: float, a: float) -> None:
        if v <= 0 or a <= 0:
            raise ValueError("moveJ speed and acceleration must be > 0")
        self.q0, self.q1 = np.asarray(q0, float), np.asarray(q1, float)
        self.dq = self.q1 - self.q0
        self.lead = float(np.max(np.abs(self.dq)))
        self.profile = (
            Profile.trapezoid(1.0, v / self.lead, a / self.lead) if self.lead > 1e-12 else Profile([], 1.0)
        )
        self.profile.s_end = 1.0

    @property
    def duration(self) -> float:
        return self.profile.duration

    def at(self, t: float) -> tuple[Array, Array]:
        """(q, qd) at time t."""
        s, sd, _ = self.profile.sample(t)
        return self.q0 + s * self.dq, sd * self.dq

    def stop(self, t: float, decel: float) -> None:
        """From time t on, brake to rest along the same path at decel (leading joint, rad/s^2)."""
        s, sd, _ = self.profile.sample(t)
        if sd <= 0.0 or self.lead <= 1e-12:
            self.profile = Profile([(t, s, 0.0, 0.0, 0.0)], s)
            return
        p = Profile.decelerate(s, sd, decel / self.lead)
        p.segments = [(t0 + t, s0, v0, a, dt) for (t0, s0, v0, a, dt) in p.segments]
        self.profile = p


def limit_vector_step(current: Array, target: Array, max_step: float) -> Array:
    """Move current toward target by at most max_step (Euclidean): an acceleration limit."""
    d = target - current
    n = float(np.linalg.norm(d))
    if n <= max_step or n == 0.0:
        return target.copy()
    return current + d * (max_step / n)
