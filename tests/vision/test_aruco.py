"""ArUco renderer + tracker: pose accuracy on rendered frames, BD end to end, jump rejection, and
the tracker process (simulated source over LCM; missing camera -> FAULT, not a crash)."""

from __future__ import annotations

import importlib.util
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp import ConfigError
from gentlegrasp.arm import ur5
from gentlegrasp.comms.bus import Bus, now_utime
from gentlegrasp.comms.channels import ARM_STATE, ARUCO_MARKERS, HANDOVER_TARGET, HEARTBEAT, SIM_MARKERS
from gentlegrasp.handover import geometry as ho
from gentlegrasp.handover.tracker import Tracker
from gentlegrasp.sim.aruco_render import MarkerRenderer
from gentlegrasp.vision.aruco import OPENCV_THRESHOLD_WINDOWS, CameraModel, make_detector, parse_threshold_windows
from gentlegrasp.vision.calibration import load_calibration

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ("-m", "procs.aruco_tracker")




def _facing_pose(rng: np.random.Generator, z: float, tilt_deg: float) -> np.ndarray:
    """A marker at depth z, its face turned toward the camera, tilted by tilt_deg, random spin."""
    t = np.array([rng.uniform(-0.25, 0.25) * z, rng.uniform(-0.2, 0.2) * z, z])
    axis = rng.normal(size=3)
    axis[2] = 0.0
    axis /= np.linalg.norm(axis)
    R = (ur5.rotvec_to_matrix(axis * math.radians(tilt_deg)) @ ur5.rotvec_to_matrix([math.pi, 0, 0])
         @ ur5.rotvec_to_matrix([0, 0, rng.uniform(-math.pi, math.pi)]))
    return ur5.transform(R, t)


@pytest.mark.parametrize("windows", [OPENCV_THRESHOLD_WINDOWS, parse_threshold_windows("7")])
def test_pose_accuracy_on_rendered_frames(windows: tuple[int, int, int]):
    """30 random poses, 0.3-0.7 m, tilted 15-45 deg, camera noise: within 1 cm and 2 deg, with OpenCV's three
    threshold windows and with the one the simulated profile uses."""
    r = MarkerRenderer(CameraModel(), supersample=3, noise_sigma=2.0, seed=1)
    det = make_detector(threshold_windows=windows)
    rng = np.random.default_rng(11)
    t_err, r_err = [], []
    for _ in range(30):
        T = _facing_pose(rng, rng.uniform(0.3, 0.7), rng.uniform(15, 45))
        img = r.render([(1, T, 0.05)])
        corners, ids, _ = det.detectMarkers(img)
        assert ids is not None and list(np.ravel(ids)) == [1]
        T_est, reproj = ho.marker_pose(corners[0], 0.05, r.cam.K, r.cam.dist)
        assert reproj < 1.0
        t_err.append(np.linalg.norm(T_est[:3, 3] - T[:3, 3]))
        r_err.append(ho.rotation_error_deg(T_est[:3, :3], T[:3, :3]))
    assert max(t_err) < 0.01, max(t_err)
    assert max(r_err) < 2.0, max(r_err)
    assert np.median(t_err) < 0.004


def test_threshold_windows_parse_and_reach_the_detector():
    assert parse_threshold_windows("7") == (7, 7, 10)
    assert parse_threshold_windows("3,23,10") == OPENCV_THRESHOLD_WINDOWS
    for bad in ("6", "3,4,1", "x", "9,7,2", "1"):
        with pytest.raises(ValueError, match="threshold windows"):
            parse_threshold_windows(bad)
    p = make_detector(threshold_windows=(5, 15, 5)).getDetectorParameters()
    assert (p.adaptiveThreshWinSizeMin, p.adaptiveThreshWinSizeMax, p.adaptiveThreshWinSizeStep) == (5, 15, 5)


def test_renderer_skips_markers_facing_away_or_behind():
    r = MarkerRenderer(noise_sigma=0.0)
    det = make_detector()
    away = ur5.transform(np.eye(3), [0, 0, 0.5])  # marker z along the optical axis: back to the camera
    behind = ur5.transform(ur5.rotvec_to_matrix([math.pi, 0, 0]), [0, 0, -0.5])
    img = r.render([(1, away, 0.05), (2, behind, 0.05)])
    ids = det.detectMarkers(img)[1]
    assert ids is None or len(ids) == 0
    np.testing.assert_array_equal(img, r.render([]))  # nothing drawn at all


def _scene(rng: np.random.Generator, p_B: np.ndarray, p_D: np.ndarray):
    """Camera-frame marker poses for wrist point B and palm point D (default offsets)."""
    R_a = _facing_pose(rng, 0.6, 25)[:3, :3]
    R_c = _facing_pose(rng, 0.6, 25)[:3, :3]
    T_a = ho.marker_for_point(ur5.transform(R_a, p_B), (0.0, ho.DY_AB, ho.DZ_AB))
    T_c = ho.marker_for_point(ur5.transform(R_c, p_D), (0.0, 0.0, ho.DZ_CD))
    return T_a, T_c


def test_tracker_bd_end_to_end():
    r = MarkerRenderer(CameraModel(), supersample=3, noise_sigma=2.0, seed=2)
    L = 0.05  # this scene (markers 0.5-0.7 m away) was laid out for 5 cm markers
    tr = Tracker(r.cam.K, r.cam.dist, marker_length_m=L)
    rng = np.random.default_rng(4)
    u0 = now_utime()
    for k in range(10):
        p_B = np.array([-0.1, 0.05, 0.55]) + rng.normal(scale=0.03, size=3)
        p_D = np.array([0.12, -0.03, 0.65]) + rng.normal(scale=0.03, size=3)
        T_a, T_c = _scene(rng, p_B, p_D)
        img = r.render([(ho.MARKER_A_ID, T_a, L), (ho.MARKER_C_ID, T_c, L)])
        tr.filter.reset()  # independent scenes: no jump check between them
        for j in range(3):  # a new track is valid once 3 consistent frames confirm it
            u = u0 + (3 * k + j) * 33_333
            am, ht = tr.process(img, u, now=u + 15_000)
            assert ht.valid == (j == 2), ht.reason
        assert "acquiring" not in ht.reason
        assert am.utime == u and ht.utime == u
        assert sorted(m.id for m in am.markers) == [ho.MARKER_A_ID, ho.MARKER_C_ID]
        assert ht.valid, ht.reason
        np.testing.assert_allclose(ht.bd, p_D - p_B, atol=0.015)
        np.testing.assert_allclose(ht.bd_base, ho.DEFAULT_T_BASE_CAMERA[:3, :3] @ np.asarray(ht.bd), atol=1e-12)
        assert 0.0 < ht.quality <= 1.0
        for m in am.markers:  # the published pose is the detected one, row-major
            T = np.asarray(m.T_camera_marker).reshape(4, 4)
            truth = T_a if m.id == ho.MARKER_A_ID else T_c
            assert np.linalg.norm(T[:3, 3] - truth[:3, 3]) < 0.01


def test_tracker_rejects_a_jump_and_a_missing_marker():
    r = MarkerRenderer(CameraModel(), supersample=3, noise_sigma=2.0, seed=3)
    tr = Tracker(r.cam.K, r.cam.dist, filter_config=ho.PlausibilityConfig(acquire_frames=1))
    rng = np.random.default_rng(8)
    p_B = np.array([-0.1, 0.05, 0.55])
    T_a, _ = _scene(rng, p_B, p_B)
    R_c = _facing_pose(rng, 0.6, 20)[:3, :3]
    u = now_utime()
    L = ho.MARKER_LENGTH_M

    def frame(p_D, k, with_c=True):
        T_c = ho.marker_for_point(ur5.transform(R_c, p_D), (0.0, 0.0, ho.DZ_CD))
        markers = [(ho.MARKER_A_ID, T_a, L)] + ([(ho.MARKER_C_ID, T_c, L)] if with_c else [])
        return tr.process(r.render(markers), u + k * 33_333, now=u + k * 33_333 + 10_000)[1]

    for k in range(4):  # the operator's hand moves 1 cm a frame (0.3 m/s): fine
        ht = frame(np.array([0.1 + 0.01 * k, 0.0, 0.6]), k)
        assert ht.valid, ht.reason
    ht = frame(np.array([-0.15, 0.0, 0.6]), 4)  # 28 cm in one frame
    assert not ht.valid and "marker C jumped" in ht.reason and ht.quality == 0.0
    ht = frame(np.array([0.14, 0.0, 0.6]), 5)  # back where it was: fine again
    assert ht.valid, ht.reason
    ht = frame(np.array([0.15, 0.0, 0.6]), 6, with_c=False)
    assert not ht.valid and ht.reason == "marker C not visible"


def test_arm_witness_interpolates_and_refuses_without_the_arm():
    w = ho.ArmWitness(tolerance_m=0.05, max_gap_s=0.1)
    assert "no arm state" in w.check(1_000_000, (0, 0, 0))
    w.add(1_000_000, (0.0, 0.0, 0.0))
    w.add(1_020_000, (0.2, 0.0, 0.0))  # 10 m/s between the two, only to make the interpolation visible
    np.testing.assert_allclose(w.tcp_at(1_010_000), (0.1, 0.0, 0.0))
    assert w.check(1_010_000, (0.12, 0.0, 0.0)) == ""
    assert "8 cm from where the arm is" in w.check(1_010_000, (0.18, 0.0, 0.0))
    assert w.check(1_090_000, (0.2, 0.0, 0.01)) == ""  # just after the last state: the nearest one
    assert "no arm state" in w.check(1_300_000, (0.2, 0.0, 0.0))  # the arm not heard for 0.28 s
    w.add(1_010_000, (5.0, 5.0, 5.0))  # out of order: dropped
    np.testing.assert_allclose(w.tcp_at(1_020_000), (0.2, 0.0, 0.0))


def test_tracker_rejects_a_frame_whose_wrist_marker_disagrees_with_the_arm():
    """A frozen or replayed frame with a fresh timestamp gives a BD that looks fine but points where the
    hand used to be: the arm's own state says the wrist is elsewhere, and the target is not valid."""
    r = MarkerRenderer(CameraModel(), supersample=3, noise_sigma=2.0, seed=5)
    arm = ho.ArmWitness(0.05)
    tr = Tracker(r.cam.K, r.cam.dist, filter_config=ho.PlausibilityConfig(acquire_frames=1), arm=arm)
    rng = np.random.default_rng(9)
    p_B, p_D = np.array([-0.1, 0.05, 0.55]), np.array([0.12, -0.03, 0.65])
    T_a, T_c = _scene(rng, p_B, p_D)
    img = r.render([(ho.MARKER_A_ID, T_a, ho.MARKER_LENGTH_M), (ho.MARKER_C_ID, T_c, ho.MARKER_LENGTH_M)])
    b_base = (ho.DEFAULT_T_BASE_CAMERA @ np.append(p_B, 1.0))[:3]
    u = now_utime()
    for k in range(3):  # the arm is where marker A says: valid
        arm.add(u + k * 33_333 - 5_000, b_base + [0.001 * k, 0, 0])
        ht = tr.process(img, u + k * 33_333, now=u + k * 33_333 + 10_000)[1]
        assert ht.valid, ht.reason
    for k in range(3, 6):  # the arm has moved 20 cm on, the camera still shows the old frame
        arm.add(u + k * 33_333 - 5_000, b_base + [0.0, 0.2, 0.0])
        ht = tr.process(img, u + k * 33_333, now=u + k * 33_333 + 10_000)[1]
        assert not ht.valid and ht.quality == 0.0 and "from where the arm is" in ht.reason, ht.reason
    assert tr.counters["arm_disagrees"] == 3


def test_calibration_files(tmp_path: Path):
    K = [[610.0, 0, 320.0], [0, 612.0, 241.0], [0, 0, 1]]
    j = tmp_path / "cam.json"
    j.write_text(json.dumps({"K": K, "dist": [0.1, -0.2, 0, 0, 0.05], "image_width": 640, "image_height": 480}))
    K1, d1, size = load_calibration(j)
    np.testing.assert_allclose(K1, K)
    np.testing.assert_allclose(d1, [0.1, -0.2, 0, 0, 0.05])
    assert size == (640, 480)
    y = tmp_path / "cam.yaml"
    y.write_text(
        "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n"
        "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
        "   data: [ 610., 0., 320., 0., 612., 241., 0., 0., 1. ]\n"
        "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n"
        "   data: [ 0.1, -0.2, 0., 0., 0.05 ]\n"
    )
    K2, d2, size2 = load_calibration(y)
    np.testing.assert_allclose(K2, K)
    np.testing.assert_allclose(d2, d1)
    assert size2 == (640, 480)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"dist": [0, 0, 0, 0]}))
    with pytest.raises(ConfigError, match="no 'K'"):
        load_calibration(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_calibration(tmp_path / "missing.yaml")


def _heartbeats(bus: Bus, name: str, seconds: float, until=None) -> list:
    got: list = []
    sub = bus.subscribe(HEARTBEAT, msgs.heartbeat_t, lambda m, ch, t: got.append(m) if m.name == name else None)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        bus.handle(0.05)
        if until and got and until(got[-1]):
            break
    bus.unsubscribe(sub)
    return got


def test_tracker_process_sim_source(procs, lcm_url):
    bus = Bus(lcm_url)
    targets: list = []
    markers: list = []
    bus.subscribe(HANDOVER_TARGET, msgs.handover_target_t, lambda m, ch, t: targets.append(m))
    bus.subscribe(ARUCO_MARKERS, msgs.aruco_markers_t, lambda m, ch, t: markers.append(m))
    p = procs.start(*SCRIPT, "--source", "sim", "--name", "tracker_test")
    rng = np.random.default_rng(6)
    p_B, p_D = np.array([-0.15, 0.02, 0.6]), np.array([0.15, -0.02, 0.7])
    T_a, T_c = _scene(rng, p_B, p_D)
    sent: list[int] = []
    deadline = time.monotonic() + 8
    arm = msgs.arm_state_t()  # the arm where marker A says the wrist is (the tracker checks)
    arm.tcp_pose = [*(ho.DEFAULT_T_BASE_CAMERA @ np.append(p_B, 1.0))[:3], 0.0, 0.0, 0.0]
    while time.monotonic() < deadline and len(targets) < 5:
        arm.utime = now_utime()
        bus.publish(ARM_STATE, arm)
        m = msgs.sim_markers_t()
        m.utime = now_utime()
        m.T_camera_a, m.T_camera_c = T_a.ravel().tolist(), T_c.ravel().tolist()
        m.a_visible = m.c_visible = True
        bus.publish(SIM_MARKERS, m)
        sent.append(m.utime)
        t_end = time.monotonic() + 1 / 30
        while time.monotonic() < t_end:
            bus.handle(0.005)
    assert p.poll() is None
    assert len(targets) >= 5, "no HANDOVER_TARGET from the tracker"
    valid = [t for t in targets if t.valid]
    assert valid, [t.reason for t in targets]
    assert all(t.utime in sent for t in targets)  # utime = capture time = the SIM_MARKERS it shows
    np.testing.assert_allclose(valid[-1].bd, p_D - p_B, atol=0.015)
    assert markers and markers[-1].num_markers == 2
    bus.close()


def test_tracker_process_missing_camera_is_a_fault_not_a_crash(procs, lcm_url, tmp_path: Path):
    cal = tmp_path / "cam.json"
    cal.write_text(json.dumps({"K": [[600, 0, 320], [0, 600, 240], [0, 0, 1]], "dist": [0, 0, 0, 0, 0]}))
    bus = Bus(lcm_url)
    p1 = procs.start(*SCRIPT, "--source", "opencv", "--device", "/dev/video-none", "--calibration", str(cal),
                     "--name", "tracker_cam")
    p2 = procs.start(*SCRIPT, "--source", "realsense", "--name", "tracker_rs")
    hb1 = _heartbeats(bus, "tracker_cam", 6.0, until=lambda m: m.state == msgs.heartbeat_t.FAULT)
    hb2 = _heartbeats(bus, "tracker_rs", 3.0, until=lambda m: m.state == msgs.heartbeat_t.FAULT)
    assert hb1 and hb1[-1].state == msgs.heartbeat_t.FAULT and "/dev/video-none" in hb1[-1].detail
    if importlib.util.find_spec("pyrealsense2") is None:
        assert hb2 and hb2[-1].state == msgs.heartbeat_t.FAULT and "pyrealsense2" in hb2[-1].detail
    assert p1.poll() is None and p2.poll() is None  # still alive, retrying
    p3 = procs.start(*SCRIPT, "--source", "opencv", "--name", "tracker_nocal")  # bad config: exit 2, no traceback
    out, _ = p3.communicate(timeout=10)
    assert p3.returncode == 2
    assert b"needs --calibration" in out and b"Traceback" not in out
    bus.close()
