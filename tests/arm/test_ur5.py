"""UR5 kinematics and motion profiles (gentlegrasp.arm.ur5)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gentlegrasp.arm import ur5


def _wrapped(d: np.ndarray) -> np.ndarray:
    return (d + math.pi) % (2 * math.pi) - math.pi


def test_fk_zero_configuration_matches_dh_by_hand():
    # All joints at zero: the arm lies along -x; by hand from the DH table the flange sits at
    # x = a2 + a3, y = -(d4 + d6), z = d1 - d5, with its z axis along -y.
    T = ur5.fk(np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [ur5.A2 + ur5.A3, -(ur5.D4 + ur5.D6), ur5.D1 - ur5.D5], atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], [0, -1, 0], atol=1e-12)


def test_fk_home_points_tool_down():
    T = ur5.fk(ur5.HOME_Q)
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [-0.4869, -0.10915, 0.431859], atol=1e-6)


def test_rotvec_round_trip_including_near_pi():
    rng = np.random.default_rng(0)
    for _ in range(500):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        for angle in (rng.uniform(0, math.pi), math.pi - 1e-9, math.pi - 1e-5, 1e-9, 0.0):
            rv = axis * angle
            R = ur5.rotvec_to_matrix(rv)
            assert ur5.is_rotation(R)
            R2 = ur5.rotvec_to_matrix(ur5.matrix_to_rotvec(R))
            np.testing.assert_allclose(R2, R, atol=1e-8)


def test_pose_matrix_round_trip():
    pose = np.array([0.1, -0.2, 0.3, 0.5, -1.0, 2.0])
    np.testing.assert_allclose(ur5.matrix_to_pose(ur5.pose_to_matrix(pose)), pose, atol=1e-12)
    with pytest.raises(ValueError):
        ur5.pose_to_matrix([1, 2, 3])


def test_ik_all_contains_the_original_joints():
    rng = np.random.default_rng(1)
    for _ in range(300):
        q = rng.uniform(-math.pi, math.pi, 6)
        sols = ur5.ik_all(ur5.fk(q))
        assert sols, q
        for s in sols:  # every returned solution reaches the pose
            np.testing.assert_allclose(ur5.fk(s), ur5.fk(q), atol=1e-7)
        assert min(np.max(np.abs(_wrapped(s - q))) for s in sols) < 1e-6


def test_ik_seeded_returns_the_nearest_branch_and_round_trips_with_tcp():
    rng = np.random.default_rng(2)
    tcp = [0.01, -0.02, 0.15, 0.0, 0.0, 0.3]
    for _ in range(200):
        q = rng.uniform(-1.5 * math.pi, 1.5 * math.pi, 6)
        if abs(math.sin(q[2])) < 0.3 or abs(math.sin(q[4])) < 0.3:
            continue  # near the elbow or wrist singularity two branches are equally near the seed
        seed = q + rng.normal(scale=0.05, size=6)
        qs = ur5.ik(ur5.fk(q, tcp), seed, tcp)
        assert qs is not None
        np.testing.assert_allclose(qs, q, atol=1e-6)  # same turn of every joint, not just same pose
        np.testing.assert_allclose(ur5.fk_pose(qs, tcp), ur5.fk_pose(q, tcp), atol=1e-8)


@pytest.mark.parametrize("model", [ur5.UR5, ur5.UR5E])
def test_ik_keeps_each_joint_on_the_seeds_turn_within_the_limits(model):
    """Each joint comes back on the seed's turn, unless that turn is past +-2 pi: then the other one."""
    q = np.array([0.4, -1.2, 1.3, 1.7, 1.1, 0.5])
    T = ur5.fk(q, None, model)
    seed = q + np.array([0.0, 0.0, 0.0, -2 * math.pi, 0.0, 0.0]) + 0.01
    seed[0] = 2 * math.pi + 0.02  # q1's turn next to this seed would be 2 pi + 0.4: past the limit
    qs = ur5.ik(T, seed, model=model)
    np.testing.assert_allclose(qs, [q[0], q[1], q[2], q[3] - 2 * math.pi, q[4], q[5]], atol=1e-9)
    np.testing.assert_allclose(ur5.fk(qs, None, model), T, atol=1e-12)
    other = ur5.UR5E if model is ur5.UR5 else ur5.UR5
    assert np.linalg.norm(ur5.fk(qs, None, other)[:3, 3] - T[:3, 3]) > 0.01  # each model its own table


def test_ik_out_of_reach_is_none():
    T = ur5.pose_to_matrix([1.5, 0.0, 0.3, 0.0, math.pi, 0.0])
    assert ur5.ik_all(T) == []
    assert ur5.ik(T, ur5.HOME_Q) is None


def test_numeric_ik_from_nearby_seed():
    q = ur5.HOME_Q + np.array([0.2, -0.1, 0.15, 0.1, -0.2, 0.3])
    qs = ur5.ik_numeric(ur5.fk(q), ur5.HOME_Q)
    assert qs is not None
    np.testing.assert_allclose(ur5.fk(qs), ur5.fk(q), atol=1e-8)


def test_jacobian_matches_finite_differences():
    q = ur5.HOME_Q + np.array([0.3, 0.2, -0.4, 0.1, 0.5, -0.2])
    tcp = [0.0, 0.0, 0.12, 0, 0, 0]
    J = ur5.jacobian(q, tcp)
    h = 1e-7
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        T0, T1 = ur5.fk(q, tcp), ur5.fk(q + dq, tcp)
        v = (T1[:3, 3] - T0[:3, 3]) / h
        w = T0[:3, :3] @ ur5.matrix_to_rotvec(T0[:3, :3].T @ T1[:3, :3]) / h
        np.testing.assert_allclose(J[:, i], np.concatenate([v, w]), atol=1e-5)


def test_trapezoid_respects_limits_and_arrives():
    p = ur5.Profile.trapezoid(0.5, 0.25, 1.0)
    ts = np.linspace(0, p.duration + 0.1, 2001)
    s, v, a = np.array([p.sample(t) for t in ts]).T
    assert v.max() <= 0.25 + 1e-12 and np.abs(a).max() <= 1.0 + 1e-12
    assert s[-1] == pytest.approx(0.5)
    assert p.duration == pytest.approx(0.5 / 0.25 + 0.25 / 1.0)  # d/v + v/a
    tri = ur5.Profile.trapezoid(0.01, 1.0, 1.0)  # too short to reach v: a triangle
    assert max(tri.sample(t)[1] for t in np.linspace(0, tri.duration, 500)) == pytest.approx(0.1, rel=1e-2)
    assert tri.sample(tri.duration)[0] == pytest.approx(0.01)


def test_cartesian_trajectory_is_straight_and_speed_limited():
    T0 = ur5.fk(ur5.HOME_Q)
    T1 = T0.copy()
    T1[:3, 3] += [0.1, 0.2, -0.05]
    T1[:3, :3] = T0[:3, :3] @ ur5.rotvec_to_matrix([0, 0, 0.5])
    traj = ur5.CartesianTrajectory(T0, T1, v=0.2, a=0.5)
    d = np.linalg.norm(T1[:3, 3] - T0[:3, 3])
    dt = 0.002
    prev = T0[:3, 3]
    for t in np.arange(0, traj.duration + dt, dt):
        T, _ = traj.at(t)
        p = T[:3, 3]
        # on the line from T0 to T1
        u = (p - T0[:3, 3]) @ (T1[:3, 3] - T0[:3, 3]) / d**2
        np.testing.assert_allclose(p, T0[:3, 3] + u * (T1[:3, 3] - T0[:3, 3]), atol=1e-12)
        assert np.linalg.norm(p - prev) / dt <= 0.2 + 1e-9
        prev = p
    np.testing.assert_allclose(traj.at(traj.duration)[0], T1, atol=1e-12)


def test_cartesian_stop_decelerates_on_the_line():
    T0 = ur5.fk(ur5.HOME_Q)
    T1 = T0.copy()
    T1[:3, 3] += [0.0, 0.5, 0.0]
    traj = ur5.CartesianTrajectory(T0, T1, v=0.25, a=1.2)
    traj.stop(1.0, decel=2.0)  # cruising at 0.25 m/s: stops in 0.125 s, 15.6 mm later
    p_stop = traj.at(1.0)[0][:3, 3]
    p_end = traj.at(5.0)[0][:3, 3]
    assert traj.duration == pytest.approx(1.0 + 0.25 / 2.0)
    assert np.linalg.norm(p_end - p_stop) == pytest.approx(0.25**2 / (2 * 2.0), rel=1e-6)
    assert p_end[1] < T1[1, 3]


def test_joint_trajectory_synchronised_and_limited():
    q0 = ur5.HOME_Q
    q1 = q0 + np.array([1.0, -0.5, 0.25, 0.0, 0.1, -2.0])
    traj = ur5.JointTrajectory(q0, q1, v=1.0, a=2.0)
    qs = np.array([traj.at(t)[0] for t in np.arange(0, traj.duration, 0.002)])
    qd = np.diff(qs, axis=0) / 0.002
    assert np.abs(qd).max() <= 1.0 + 1e-9  # the leading joint (joint 6, 2 rad) obeys v
    np.testing.assert_allclose(traj.at(traj.duration)[0], q1)
    # synchronised: every joint has covered the same fraction of its travel at all times
    frac = (qs[10] - q0) / (q1 - q0 + (q1 == q0))
    np.testing.assert_allclose(frac[[0, 1, 2, 4, 5]], frac[0], atol=1e-12)


def test_workspace_check():
    ws = ur5.Workspace()
    assert ws.contains([-0.49, -0.11, 0.43])
    assert "reach" in ws.check([0.0, -0.9, 0.6])
    assert "outside the workspace" in ws.check([0.0, 0.0, 1.5])
    assert "keep-out" in ws.check([0.0, 0.0, 0.1])
    assert ws.check([math.nan, 0, 0]) == "target is not finite"


def test_limit_vector_step():
    out = ur5.limit_vector_step(np.zeros(3), np.array([3.0, 4.0, 0.0]), 1.0)
    np.testing.assert_allclose(out, [0.6, 0.8, 0.0])
