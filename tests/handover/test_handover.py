"""Handover geometry: the paper's equations (1)-(3), validation, marker pose, plausibility filter."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from gentlegrasp.arm import ur5
from gentlegrasp.handover import geometry as ho


def _T(R: np.ndarray, t) -> np.ndarray:
    return ur5.transform(R, t)


RX90 = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # rotation +90 deg about x
RZ90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # rotation +90 deg about z


def test_bd_matches_hand_computation():
    # A rotated +90 deg about x: its y axis is the camera's z, its z axis the camera's -y.
    T_OA = _T(RX90, [0.1, 0.2, 1.0])
    T_OC = _T(RZ90, [-0.2, 0.1, 0.9])
    # B = OA + R_A (0, 0.05, 0.02) = (0.1, 0.2, 1.0) + (0, -0.02, 0.05) = (0.1, 0.18, 1.05)
    # D = OC + R_C (0, 0, -0.03) = (-0.2, 0.1, 0.87)
    np.testing.assert_allclose(ho.wrist_point(T_OA, 0.05, 0.02), [0.1, 0.18, 1.05], atol=1e-15)
    np.testing.assert_allclose(ho.palm_point(T_OC, -0.03), [-0.2, 0.1, 0.87], atol=1e-15)
    np.testing.assert_allclose(ho.bd_vector(T_OA, T_OC, 0.05, 0.02, -0.03), [-0.3, -0.08, -0.18], atol=1e-15)


def test_offsets_are_in_the_marker_frames_not_the_camera_frame():
    # The same marker positions, different marker orientations: BD changes by exactly the
    # rotated offsets (equations (1)-(2) post-multiply T_OA, T_OC by the translations).
    pA, pC = np.array([0.0, 0.0, 1.0]), np.array([0.3, 0.1, 0.8])
    eye = ho.bd_vector(_T(np.eye(3), pA), _T(np.eye(3), pC), 0.1, 0.0, 0.05)
    np.testing.assert_allclose(eye, pC + [0, 0, 0.05] - (pA + [0, 0.1, 0]), atol=1e-15)
    rot = ho.bd_vector(_T(RZ90, pA), _T(RX90, pC), 0.1, 0.0, 0.05)
    # Rz90 maps y to -x; Rx90 maps z to -y
    np.testing.assert_allclose(rot, pC + [0, -0.05, 0] - (pA + [-0.1, 0, 0]), atol=1e-15)


def test_bd_is_independent_of_where_the_camera_is():
    # Moving both markers (the whole scene) in the camera frame leaves BD unchanged when it is a
    # translation, and rotates BD when it is a rotation.
    rng = np.random.default_rng(3)
    T_OA = ur5.pose_to_matrix([0.1, -0.1, 0.9, 0.3, -0.2, 2.9])
    T_OC = ur5.pose_to_matrix([-0.2, 0.05, 0.8, 2.0, 0.4, -0.3])
    bd = ho.bd_vector(T_OA, T_OC, -0.08, -0.02, -0.04)
    for _ in range(10):
        M = ur5.pose_to_matrix(rng.normal(scale=0.5, size=6))
        bd2 = ho.bd_vector(M @ T_OA, M @ T_OC, -0.08, -0.02, -0.04)
        np.testing.assert_allclose(bd2, M[:3, :3] @ bd, atol=1e-12)


def test_validation_errors_are_clear():
    good = np.eye(4)
    with pytest.raises(ValueError, match="4x4"):
        ho.bd_vector(np.eye(3), good, 0, 0, 0)
    scaled = np.eye(4)
    scaled[:3, :3] *= 1.1
    with pytest.raises(ValueError, match="T_OA rotation is not a proper rotation"):
        ho.bd_vector(scaled, good, 0, 0, 0)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="det -1"):
        ho.bd_vector(good, mirror, 0, 0, 0)
    nan = np.eye(4)
    nan[0, 3] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        ho.bd_vector(nan, good, 0, 0, 0)
    bottom = np.eye(4)
    bottom[3, 0] = 1.0
    with pytest.raises(ValueError, match="bottom row"):
        ho.bd_vector(good, bottom, 0, 0, 0)
    with pytest.raises(ValueError, match="dz_CD must be finite"):
        ho.bd_vector(good, good, 0, 0, math.inf)
    with pytest.raises(ValueError, match="not a numeric array"):
        ho.validate_transform("abc")
    # row-major 16 numbers are accepted (the LCM messages carry them that way)
    np.testing.assert_allclose(ho.validate_transform(np.eye(4).ravel().tolist()), np.eye(4))


def test_bd_to_base_uses_only_the_rotation():
    T_bc = ho.look_at((1.0, -2.0, 0.5), (0.0, 0.0, 0.0))
    bd = np.array([0.1, -0.2, 0.3])
    np.testing.assert_allclose(ho.bd_to_base(bd, T_bc), T_bc[:3, :3] @ bd, atol=1e-15)
    T2 = T_bc.copy()
    T2[:3, 3] += [5, 5, 5]
    np.testing.assert_allclose(ho.bd_to_base(bd, T2), ho.bd_to_base(bd, T_bc), atol=1e-15)
    with pytest.raises(ValueError):
        ho.bd_to_base([1, 2], T_bc)


def test_look_at_is_an_opencv_camera():
    T = ho.DEFAULT_T_BASE_CAMERA
    assert ur5.is_rotation(T[:3, :3])
    z = T[:3, 2]
    to_target = np.subtract(ho.CAMERA_TARGET, ho.CAMERA_EYE)
    np.testing.assert_allclose(z, to_target / np.linalg.norm(to_target), atol=1e-12)
    assert T[:3, 1] @ [0, 0, 1] < 0  # image y points down
    assert abs(T[:3, 0] @ [0, 0, 1]) < 1e-12  # image x horizontal
    assert 0.9 < np.linalg.norm(to_target) < 1.2  # about 1 m from the handover zone


def test_marker_for_point_inverts_the_equations():
    T_base_tcp = ur5.fk(ur5.HOME_Q)
    T_a = ho.marker_for_point(T_base_tcp, (0.0, ho.DY_AB, ho.DZ_AB))
    np.testing.assert_allclose(ho.wrist_point(T_a, ho.DY_AB, ho.DZ_AB), T_base_tcp[:3, 3], atol=1e-15)
    T_palm = ur5.pose_to_matrix([-0.4, -0.3, 0.35, 0.2, 1.0, -0.5])
    T_c = ho.marker_for_point(T_palm, (0.0, 0.0, ho.DZ_CD))
    np.testing.assert_allclose(ho.palm_point(T_c, ho.DZ_CD), T_palm[:3, 3], atol=1e-15)


def test_marker_pose_exact_on_ideal_corners():
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    T = ur5.transform(ur5.rotvec_to_matrix([2.8, 0.3, -0.2]), [0.05, -0.03, 0.6])
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    obj = ho.marker_object_points(0.05)
    uv, _ = cv2.projectPoints(obj, rvec, T[:3, 3], K, np.zeros(5))
    T_est, err = ho.marker_pose(uv.reshape(4, 2), 0.05, K, None)
    np.testing.assert_allclose(T_est, T, atol=1e-6)
    assert err < 1e-6
    np.testing.assert_allclose(obj[0], [-0.025, 0.025, 0.0])  # ArUco corner order
    with pytest.raises(ValueError, match="4 finite"):
        ho.marker_pose(np.zeros((3, 2)), 0.05, K, None)
    with pytest.raises(ValueError, match="marker length"):
        ho.marker_pose(uv, -1.0, K, None)
    with pytest.raises(ValueError, match="3x3"):
        ho.marker_pose(uv, 0.05, np.eye(4), None)


def _pose_at(p) -> tuple[np.ndarray, float]:
    return ur5.transform(np.eye(3), p), 0.2


ONE = ho.PlausibilityConfig(acquire_frames=1)  # tests of other rules: a track from its first frame


def test_filter_accepts_steady_tracking_and_quality_grows():
    f = ho.PlausibilityFilter(ONE)
    u = 1_000_000
    qs = []
    for k in range(5):
        v = f.update(u + k * 33_333, u + k * 33_333 + 20_000,
                     {"A": _pose_at([0.0, 0.0, 0.8 + 0.01 * k]), "C": _pose_at([0.2, 0.0, 0.9])})
        assert v.valid, v.reason
        qs.append(v.quality)
    assert qs[0] < qs[-1] and qs[-1] == pytest.approx(1.0 - 0.2 / 2.0)


def test_filter_rejects_jumps_then_reanchors():
    cfg = ho.PlausibilityConfig(max_speed_mps=1.5, confirm_frames=3, acquire_frames=1)
    f = ho.PlausibilityFilter(cfg)
    u, dt = 1_000_000, 33_333
    steady = {"A": _pose_at([0, 0, 0.8]), "C": _pose_at([0.2, 0, 0.9])}
    assert f.update(u, u + 1000, steady).valid
    jumped = {"A": _pose_at([0, 0, 0.8]), "C": _pose_at([0.5, 0, 0.9])}  # 30 cm in 33 ms = 9 m/s
    v = f.update(u + dt, u + dt + 1000, jumped)
    assert not v.valid and "marker C jumped 30.0 cm" in v.reason
    assert not f.update(u + 2 * dt, u + 2 * dt + 1000, jumped).valid
    # the third consistent frame at the new place re-anchors the track
    assert f.update(u + 3 * dt, u + 3 * dt + 1000, jumped).valid
    # and a single outlier after that is rejected again
    v = f.update(u + 4 * dt, u + 4 * dt + 1000, steady)
    assert not v.valid and "jumped" in v.reason


def test_filter_a_slow_looking_jump_after_a_gap_is_still_a_jump():
    # Frames with a spurious marker C were rejected for 0.4 s; a speed gate alone would then pass a
    # detection 30 cm away (0.75 m/s). Spurious positions scattered 25-60 cm
    # around never confirm each other either; a hand that really moved is re-anchored by 3 frames.
    f = ho.PlausibilityFilter(ho.PlausibilityConfig())  # the tracker's defaults (3 frames to acquire)
    dt = 66_667
    a = _pose_at([0, 0, 0.8])
    for k in range(3):
        v = f.update(1_000_000 + (k - 2) * dt, 1_000_000 + (k - 2) * dt + 1000, {"A": a, "C": _pose_at([0.2, 0, 0.9])})
    assert v.valid, v.reason
    u = 1_000_000
    v = f.update(u + 400_000, u + 401_000, {"A": a, "C": _pose_at([0.5, 0, 0.9])})
    assert not v.valid and "marker C jumped 30.0 cm" in v.reason
    rng = np.random.default_rng(3)
    t = u + 400_000
    for _ in range(30):  # spurious detections near each other in time, scattered in space
        t += dt // 2
        d = rng.normal(size=3)
        d *= rng.uniform(0.25, 0.6) / np.linalg.norm(d)
        p = np.array([0.2, 0, 0.9]) + d
        assert 0.15 <= np.linalg.norm(p) <= 2.0, "premise: inside the tracker's range (the range gate is not the test)"
        v = f.update(t, t + 1000, {"A": a, "C": _pose_at(p)})
        assert not v.valid and ("jumped" in v.reason or "acquiring: 1 of 3" in v.reason), v.reason
    for k in range(1, 3):  # the hand really is at a new place: the third consistent frame re-anchors
        t += dt
        assert not f.update(t, t + 1000, {"A": a, "C": _pose_at([0.5, 0, 0.9 + 0.005 * k])}).valid
    t += dt
    assert f.update(t, t + 1000, {"A": a, "C": _pose_at([0.5, 0, 0.915])}).valid


def test_filter_acquires_only_on_consistent_frames_never_on_one_spurious_detection():
    """After an occlusion (no pose for reacquire_s) the first detection is not trusted outright: one
    spurious glove marker 25 cm away, seen first, must not come through as a valid target."""
    f = ho.PlausibilityFilter()  # acquire_frames=3
    u, dt = 1_000_000, 33_333
    real = {"A": _pose_at([0, 0, 0.8]), "C": _pose_at([0.2, 0, 0.9])}
    spurious = {"A": real["A"], "C": _pose_at([0.45, 0, 0.9])}
    for k in range(3):
        v = f.update(u + k * dt, u + k * dt + 1000, real)
        assert v.valid == (k == 2), v.reason
    u += 2_000_000  # hidden for 2 s
    for k in range(12):  # then real and spurious frames alternate: never 3 consistent C in a row
        v = f.update(u + k * dt, u + k * dt + 1000, spurious if k % 2 == 0 else real)
        assert not v.valid, (k, v.reason)
    assert "acquiring" in v.reason
    for k in range(12, 15):  # the spurious one gone: 3 consistent frames reacquire at the real place
        v = f.update(u + k * dt, u + k * dt + 1000, real)
    assert v.valid and np.allclose(v.positions["C"], [0.2, 0, 0.9])


def test_filter_rejects_stale_missing_far_and_badly_fitted():
    f = ho.PlausibilityFilter(ho.PlausibilityConfig(max_age_s=0.2, acquire_frames=1))
    u = 5_000_000
    ok = {"A": _pose_at([0, 0, 0.8]), "C": _pose_at([0.2, 0, 0.9])}
    v = f.update(u, u + 300_000, ok)
    assert not v.valid and v.reason.startswith("stale frame: 300 ms old")
    assert f.update(u + 1, u + 10_000, ok).valid
    v = f.update(u + 1, u + 20_000, ok)  # the same capture time again: an old frame
    assert not v.valid and "not after" in v.reason
    v = f.update(u + 40_000, u + 50_000, {"A": ok["A"], "C": None})
    assert not v.valid and v.reason == "marker C not visible"
    v = f.update(u + 80_000, u + 90_000, {"A": _pose_at([0, 0, 3.0]), "C": ok["C"]})
    assert not v.valid and "marker A at 3.00 m" in v.reason
    v = f.update(u + 120_000, u + 130_000, {"A": ok["A"], "C": (ok["C"][0], 5.0)})
    assert not v.valid and "reprojection 5.00 px" in v.reason
    assert v.quality == 0.0
