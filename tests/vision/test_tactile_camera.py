"""The OpenCV camera source, driven by a video file standing in for a TacTip camera: capture thread,
preprocessing, a camera that disappears and comes back; and the sensor process on that source."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels
from gentlegrasp.comms.bus import Bus
from gentlegrasp.sim.tactip import Contact, TacTipRenderer
from gentlegrasp.vision.camera import CameraError, OpenCVCamera, OpenCVConfig, Preprocess, PreprocessConfig


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    """A short MJPG AVI of rendered TacTip frames (colour, as a USB camera delivers them)."""
    path = tmp_path_factory.mktemp("cam") / "tactip.avi"
    r = TacTipRenderer()
    rng = np.random.default_rng(0)
    w, h = r.config.native_size
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (w, h), True)
    assert out.isOpened()
    for i in range(20):
        grey = r.render(Contact(0.0 if i < 10 else 2.0), rng)
        out.write(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR))
    out.release()
    return path


def test_file_camera_frames_and_disappearing(video: Path, tmp_path: Path) -> None:
    dev = tmp_path / "video0.avi"
    dev.write_bytes(video.read_bytes())
    cam = OpenCVCamera(OpenCVConfig(device=str(dev), fps=60.0, discard=2),
                       Preprocess(PreprocessConfig(crop_size=440, size=(64, 64), mask=1.0)))
    cam.start()
    try:
        f = cam.wait(3.0)
        assert f is not None and f.image.shape == (64, 64) and f.image.dtype == np.uint8
        g = cam.wait(3.0)
        assert g.seq > f.seq and g.utime > f.utime
        time.sleep(0.6)  # past the end of the 20-frame file: it is reopened and keeps delivering
        assert cam.wait(1.0) is not None and cam.loops >= 1 and cam.connected and cam.reconnects == 0
        hidden = dev.with_suffix(".gone")
        dev.rename(hidden)  # unplugged
        deadline = time.monotonic() + 3
        while (cam.connected or "no such device" not in cam.error) and time.monotonic() < deadline:
            cam.wait(0.05)
        assert not cam.connected and "no such device" in cam.error
        cam.wait(0.0)
        assert cam.wait(0.3) is None  # nothing new while it is gone
        hidden.rename(dev)  # plugged back in
        assert cam.wait(3.0) is not None and cam.connected and cam.error == "" and cam.reconnects == 1
    finally:
        cam.stop()


def test_missing_camera_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(CameraError, match="no such device"):
        OpenCVCamera(OpenCVConfig(device=str(tmp_path / "none.avi"))).start()
    bad = tmp_path / "junk.avi"
    bad.write_bytes(b"not a video")
    with pytest.raises(CameraError, match="cannot open|no frames"):
        OpenCVCamera(OpenCVConfig(device=str(bad))).start()


def test_crop_that_does_not_fit_fails_at_start(video: Path) -> None:
    cam = OpenCVCamera(OpenCVConfig(device=str(video)), Preprocess(PreprocessConfig(crop=(500, 0, 400, 400))))
    with pytest.raises(ValueError, match="does not fit"):
        cam.start()


def test_sensor_process_on_a_video_file(procs, lcm_url, video: Path) -> None:
    got: list[msgs.tactile_state_t] = []
    bus = Bus(lcm_url)
    bus.subscribe(channels.tactile_channel("ring"), msgs.tactile_state_t, lambda m, c, r: got.append(m))
    p = procs.start("-m", "procs.tactile_sensor", "--finger", "ring", "--source", "opencv", "--device", str(video),
                    "--crop-size", "440", "--size", "128", "--mask", "0.98", "--discard", "0", "--log-level", "WARNING")
    try:
        deadline = time.monotonic() + 30  # generous: start-up on a loaded machine
        while len(got) < 40 and time.monotonic() < deadline:
            bus.handle(0.05)
        assert len(got) >= 40, p.poll()
        assert all(m.finger == 3 for m in got)
        deltas = [m.deformation for m in got]
        assert min(deltas) < 0.05 < max(deltas)  # the file's pressed frames read as contact
    finally:
        bus.close()


# -- a V4L2 camera, faked (tests/fakes.py, the fake_v4l2 fixture in conftest.py) ------------------------

def _tactip(device: str, **kw) -> OpenCVCamera:
    return OpenCVCamera(OpenCVConfig(device=device, require_locked=True, discard=0, **kw),
                        Preprocess(PreprocessConfig(size=(64, 64))))


def test_device_is_opened_with_v4l2_and_manual_exposure_in_its_units(fake_v4l2) -> None:
    cam = _tactip("/dev/video4", exposure=78, white_balance=4000)
    cam.start()
    try:
        assert fake_v4l2.opened == [("/dev/video4", cv2.CAP_V4L2)]  # not FFMPEG's guess for a path
        assert cam.controls.exposure_locked and cam.controls.exposure == 78
        assert cam.controls.white_balance_locked and cam.controls.white_balance == 4000
        assert "manual 78 x 100 us" in cam.controls.describe()
        assert cam.wait(2.0) is not None
    finally:
        cam.stop()
    _tactip("2", exposure=78).start().stop()
    assert fake_v4l2.opened[-1] == (2, cv2.CAP_V4L2)


def test_directshow_exposure_is_refused_with_the_v4l2_value(fake_v4l2) -> None:
    with pytest.raises(ValueError, match="DirectShow.*78"):
        _tactip("/dev/video0", exposure=-7)


def test_no_reference_while_exposure_is_automatic(fake_v4l2) -> None:
    with pytest.raises(CameraError, match="exposure is still automatic.*give --exposure.*drift with the light"):
        _tactip("/dev/video0").start()
    fake_v4l2.ignores_auto_exposure = True  # asked for manual, the camera stays automatic
    with pytest.raises(CameraError, match="exposure is still automatic.*refused manual mode"):
        _tactip("/dev/video0", exposure=78).start()


def test_exposure_out_of_the_cameras_range_is_refused(fake_v4l2) -> None:
    with pytest.raises(CameraError, match="reads back 156, not the 5000"):
        _tactip("/dev/video0", exposure=5000).start()


def test_no_reference_while_white_balance_is_automatic(fake_v4l2) -> None:
    fake_v4l2.ignores_auto_wb = True
    with pytest.raises(CameraError, match="white balance is still automatic"):
        _tactip("/dev/video0", exposure=78).start()


def test_the_arm_camera_may_stay_automatic(fake_v4l2) -> None:
    cam = OpenCVCamera(OpenCVConfig(device="/dev/video6", discard=0))  # the ArUco tracker's: not locked
    cam.start()
    try:
        assert cam.controls.exposure_locked is False and cam.wait(2.0) is not None
    finally:
        cam.stop()


def test_realsense_distortion_models_opencv_understands() -> None:
    from gentlegrasp.vision.camera import opencv_distortion

    k = [0.1, -0.2, 0.001, 0.002, 0.05]
    assert opencv_distortion("distortion.brown_conrady", k).tolist() == k
    assert not opencv_distortion("distortion.inverse_brown_conrady", [0, 0, 0, 0, 0]).any()  # D4xx colour
    assert not opencv_distortion("distortion.none", [0.3, 0, 0, 0, 0]).any()
    for model in ("distortion.inverse_brown_conrady", "distortion.modified_brown_conrady",
                  "distortion.kannala_brandt4", "distortion.ftheta"):
        with pytest.raises(CameraError, match="does not implement.*--calibration"):
            opencv_distortion(model, k)


FAKE_REALSENSE = '''
class stream:
    color = "color"
class format:
    bgr8 = "bgr8"
class _Intrinsics:
    fx = fy = 615.0
    ppx, ppy = 320.0, 240.0
    model = "distortion.inverse_brown_conrady"
    coeffs = [0.12, -0.25, 0.001, 0.0005, 0.1]
class _Stream:
    def as_video_stream_profile(self):
        return self
    def get_intrinsics(self):
        return _Intrinsics()
class _Profile:
    def get_stream(self, _s):
        return _Stream()
class config:
    def enable_stream(self, *a):
        pass
class pipeline:
    def start(self, _cfg):
        return _Profile()
    def stop(self):
        pass
    def wait_for_frames(self, _t):
        raise RuntimeError("fake: no frames")
'''


def test_tracker_refuses_realsense_intrinsics_opencv_cannot_use(procs, tmp_path: Path) -> None:
    pkg = tmp_path / "pyrealsense2"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(FAKE_REALSENSE)
    p = procs.start("-m", "procs.aruco_tracker", "--source", "realsense", env={"PYTHONPATH": str(tmp_path)})
    out, _ = p.communicate(timeout=60)
    text = out.decode()
    assert p.returncode == 2, text
    assert "inverse_brown_conrady" in text and "--calibration" in text and "Traceback" not in text
