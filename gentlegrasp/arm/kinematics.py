"""The UR arms' forward and closed-form inverse kinematics, as compiled scalar kernels.

gentlegrasp.arm.ur5 is the interface (arm models, poses, motion); this module is its arithmetic. The
emulated controller solves one inverse and one forward kinematics per control cycle while the arm
moves (125 or 500 Hz): in numpy every 4x4 product and every small array pays microseconds of call
overhead, compiled the whole solve is a few microseconds. numba compiles on first use and caches on
disk; without numba the same functions run as plain Python, slower, with the same results.

Arrays only, no objects: a model is its DH table as rows d, a, cos(alpha), sin(alpha)
(`ArmModel.dh`), so one kernel serves the CB3 and the e-Series.
"""

from __future__ import annotations

import math

import numpy as np

try:
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency; the kernels then run as Python

    def njit(*args, **kwargs):
        return args[0] if args and callable(args[0]) else (lambda f: f)


_JIT = {"cache": True, "nogil": True}
TWO_PI = 2.0 * math.pi


@njit(**_JIT)
def _dh(out, theta, d, a, ca, sa):  # pragma: no cover - compiled
    ct = math.cos(theta)
    st = math.sin(theta)
    out[0, 0] = ct
    out[0, 1] = -st * ca
    out[0, 2] = st * sa
    out[0, 3] = a * ct
    out[1, 0] = st
    out[1, 1] = ct * ca
    out[1, 2] = -ct * sa
    out[1, 3] = a * st
    out[2, 0] = 0.0
    out[2, 1] = sa
    out[2, 2] = ca
    out[2, 3] = d
    out[3, 0] = 0.0
    out[3, 1] = 0.0
    out[3, 2] = 0.0
    out[3, 3] = 1.0


@njit(**_JIT)
def _mul(out, A, B):  # pragma: no cover - compiled
    """out = A @ B for 4x4 transforms (out must not alias A or B)."""
    for i in range(4):
        for j in range(4):
            s = 0.0
            for k in range(4):
                s += A[i, k] * B[k, j]
            out[i, j] = s


@njit(**_JIT)
def _inv(out, T):  # pragma: no cover - compiled
    """out = the inverse of a rigid transform: R^T, -R^T p."""
    for i in range(3):
        for j in range(3):
            out[i, j] = T[j, i]
        out[i, 3] = -(T[0, i] * T[0, 3] + T[1, i] * T[1, 3] + T[2, i] * T[2, 3])
        out[3, i] = 0.0
    out[3, 3] = 1.0


@njit(**_JIT)
def frames(q, dh, out):  # pragma: no cover - compiled
    """out (7, 4, 4): the base-frame transforms of DH frames 0..6 (6 = the tool flange) for joints q."""
    tmp = np.empty((4, 4))
    for i in range(4):
        for j in range(4):
            out[0, i, j] = 1.0 if i == j else 0.0
    for i in range(6):
        _dh(tmp, q[i], dh[0, i], dh[1, i], dh[2, i], dh[3, i])
        _mul(out[i + 1], out[i], tmp)


@njit(**_JIT)
def flange(q, dh, out):  # pragma: no cover - compiled
    """out (4, 4): the tool flange's base-frame transform for joints q."""
    tmp = np.empty((4, 4))
    acc = np.empty((4, 4))
    for i in range(4):
        for j in range(4):
            out[i, j] = 1.0 if i == j else 0.0
    for i in range(6):
        _dh(tmp, q[i], dh[0, i], dh[1, i], dh[2, i], dh[3, i])
        _mul(acc, out, tmp)
        out[:, :] = acc


@njit(**_JIT)
def _acos_checked(x, tol):  # pragma: no cover - compiled
    """acos of x clipped to [-1, 1]; NaN when x is further than tol outside (no solution)."""
    if x > 1.0 + tol or x < -1.0 - tol:
        return math.nan
    return math.acos(max(-1.0, min(1.0, x)))


@njit(**_JIT)
def branches(T06, q6_default, dh, out):  # pragma: no cover - compiled
    """The closed-form UR inverse for a flange transform: up to 8 joint vectors into out (8, 6),
    each angle in [-pi, pi); returns how many. Unverified (the caller checks by forward kinematics).
    At a wrist singularity (sin q5 = 0) q6 is free and set to q6_default."""
    d1 = dh[0, 0]
    a2 = dh[1, 1]
    a3 = dh[1, 2]
    d4 = dh[0, 3]
    d5 = dh[0, 4]
    d6 = dh[0, 5]
    px = T06[0, 3] - d6 * T06[0, 2]  # the wrist centre p05
    py = T06[1, 3] - d6 * T06[1, 2]
    r = math.hypot(px, py)
    n = 0
    if r < 1e-9:
        return n  # wrist centre on the base axis: shoulder singularity, no unique q1
    c = _acos_checked(d4 / r, 1e-9)
    if math.isnan(c):
        return n  # wrist centre inside the d4 cylinder
    phi = math.atan2(py, px)
    T10 = np.empty((4, 4))
    T01 = np.empty((4, 4))
    T5 = np.empty((4, 4))
    T6 = np.empty((4, 4))
    T46 = np.empty((4, 4))
    T64 = np.empty((4, 4))
    T16 = np.empty((4, 4))
    T14 = np.empty((4, 4))
    for s1 in (1.0, -1.0):
        q1 = phi + s1 * c + math.pi / 2
        sn1 = math.sin(q1)
        cs1 = math.cos(q1)
        c5 = _acos_checked((T06[0, 3] * sn1 - T06[1, 3] * cs1 - d4) / d6, 1e-9)
        if math.isnan(c5):
            continue
        _dh(T01, q1, d1, 0.0, dh[2, 0], dh[3, 0])
        _inv(T10, T01)
        _mul(T16, T10, T06)
        for s5 in (1.0, -1.0):
            q5 = s5 * c5
            sn5 = math.sin(q5)
            if abs(sn5) < 1e-10:
                q6 = q6_default
            else:
                q6 = math.atan2((-T06[0, 1] * sn1 + T06[1, 1] * cs1) / sn5,
                                (T06[0, 0] * sn1 - T06[1, 0] * cs1) / sn5)
            _dh(T5, q5, d5, 0.0, dh[2, 4], dh[3, 4])
            _dh(T6, q6, d6, 0.0, dh[2, 5], dh[3, 5])
            _mul(T46, T5, T6)
            _inv(T64, T46)
            _mul(T14, T16, T64)
            p0 = T14[0, 3] - d4 * T14[0, 1]  # p13
            p1 = T14[1, 3] - d4 * T14[1, 1]
            p2 = T14[2, 3] - d4 * T14[2, 1]
            n13 = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
            if n13 < 1e-12:
                continue
            c3 = _acos_checked((n13 * n13 - a2 * a2 - a3 * a3) / (2 * a2 * a3), 1e-9)
            if math.isnan(c3):
                continue
            for s3 in (1.0, -1.0):
                q3 = s3 * c3
                arg = a3 * math.sin(q3) / n13
                if abs(arg) > 1.0:
                    continue
                q2 = -math.atan2(p1, -p0) + math.asin(arg)
                # q4 from the x axis of frame 4 seen in frame 3: T34 = (T12 T23)^-1 T14, and the
                # rotation of T12 T23 about z is q2 + q3.
                q23 = q2 + q3
                c23 = math.cos(q23)
                s23 = math.sin(q23)
                q4 = math.atan2(-s23 * T14[0, 0] + c23 * T14[1, 0], c23 * T14[0, 0] + s23 * T14[1, 0])
                out[n, 0] = q1
                out[n, 1] = q2
                out[n, 2] = q3
                out[n, 3] = q4
                out[n, 4] = q5
                out[n, 5] = q6
                for j in range(6):  # into [-pi, pi), as (x + pi) % 2 pi - pi
                    out[n, j] = (out[n, j] + math.pi) % TWO_PI - math.pi
                n += 1
    return n


@njit(**_JIT)
def flange_error(q, dh, T06):  # pragma: no cover - compiled
    """The largest element of |fk(q) - T06|: 0 when q puts the flange exactly at T06."""
    T = np.empty((4, 4))
    flange(q, dh, T)
    e = 0.0
    for i in range(4):
        for j in range(4):
            e = max(e, abs(T[i, j] - T06[i, j]))
    return e


@njit(**_JIT)
def nearest(T06, seed, limit, dh, atol, out):  # pragma: no cover - compiled
    """The closed-form solution nearest seed into out (6,); False if no branch reaches T06.

    Each joint is wrapped next to the seed (the other turn where that would cross +-limit); branches
    outside +-limit are dropped; the rest are tried by cost (sum of the joints' moves plus half the
    largest), cheapest first and in branch order on a tie, and the first that forward kinematics
    puts within atol of T06 is the answer."""
    sols = np.empty((8, 6))
    n = branches(T06, seed[5], dh, sols)
    cost = np.empty(8)
    for i in range(n):
        ok = True
        total = 0.0
        worst = 0.0
        for j in range(6):
            x = sols[i, j]
            x += TWO_PI * np.rint((seed[j] - x) / TWO_PI)
            if abs(x) > limit:
                x -= math.copysign(TWO_PI, x)
            if abs(x) > limit + 1e-9:
                ok = False
            sols[i, j] = x
            dj = abs(x - seed[j])
            total += dj
            worst = max(worst, dj)
        cost[i] = total + 0.5 * worst if ok else math.inf
    for _ in range(n):
        best = -1
        for i in range(n):
            if cost[i] < math.inf and (best < 0 or cost[i] < cost[best]):
                best = i
        if best < 0:
            return False
        cost[best] = math.inf
        if flange_error(sols[best], dh, T06) <= atol:
            out[:] = sols[best]
            return True
    return False


if __name__ == "__main__":  # tools/setup.sh: compile every kernel into numba's disk cache once
    from gentlegrasp.arm import ur5

    ur5.warm_up()
