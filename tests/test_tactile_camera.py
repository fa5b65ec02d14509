"""The OpenCV camera source, driven by a video file standing in for a TacTip camera: capture thread,
preprocessing, a camera that disappears and comes back; and the sensor process on that source."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp import channels
from gentlegrasp.bus import Bus
from gentlegrasp.camera import CameraError, OpenCVCamera, OpenCVConfig, Preprocess, PreprocessConfig
from gentlegrasp.tactip import Contact, TacTipRenderer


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
    p = procs.start("procs/tactile_sensor.py", "--finger", "ring", "--source", "opencv", "--device", str(video),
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
