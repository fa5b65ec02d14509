"""An Intel RealSense colour stream as a camera source (pyrealsense2, an optional dependency, imported when
the camera is opened), with the camera's factory intrinsics in OpenCV's model."""

from __future__ import annotations

from typing import Any

import numpy as np

from gentlegrasp.comms.bus import now_utime

from .camera import CameraError, FrameSource, Grey, opencv_distortion


class RealSenseCamera(FrameSource):
    name = "realsense"

    def __init__(self, width: int, height: int, fps: int, factory_intrinsics: bool = True) -> None:
        super().__init__(Grey())  # type: ignore[arg-type]
        self.size, self.fps = (width, height), fps
        self.factory_intrinsics = factory_intrinsics  # K and dist from the camera (no --calibration)
        self._pipe: Any = None
        self.K: np.ndarray | None = None
        self.dist: np.ndarray | None = None

    def _open(self) -> None:
        try:
            import pyrealsense2 as rs  # optional dependency
        except ImportError:
            raise CameraError(
                "--source realsense needs the pyrealsense2 package (pip install pyrealsense2); "
                "it is not installed"
            ) from None
        pipe = rs.pipeline()
        cfg = rs.config()
        cfg.enable_stream(rs.stream.color, self.size[0], self.size[1], rs.format.bgr8, self.fps)
        try:
            profile = pipe.start(cfg)
        except RuntimeError as exc:
            msg = f"RealSense: cannot start the colour stream ({exc}); is a camera connected?"
            raise CameraError(msg) from None
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        if self.factory_intrinsics:
            try:
                self.dist = opencv_distortion(str(intr.model), intr.coeffs)
            except CameraError:
                pipe.stop()
                raise
            self.K = np.array([[intr.fx, 0, intr.ppx], [0, intr.fy, intr.ppy], [0, 0, 1.0]])
        self._pipe = pipe

    def _grab(self) -> tuple[np.ndarray, int] | None:
        try:
            frames = self._pipe.wait_for_frames(1000)
        except RuntimeError as exc:
            self.error = f"RealSense: no frame ({exc})"
            return None
        utime = now_utime()
        color = frames.get_color_frame()
        if not color:
            return None
        return np.asanyarray(color.get_data()).copy(), utime

    def _close(self) -> None:
        if self._pipe is not None:
            try:
                self._pipe.stop()
            finally:
                self._pipe = None
