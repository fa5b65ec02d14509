"""Fakes shared by the tests: devices this machine does not have."""

from __future__ import annotations

import time

import cv2
import numpy as np


class FakeV4L2Capture:
    """A cv2.VideoCapture standing in for a UVC camera behind OpenCV's V4L2 backend: auto_exposure is the
    V4L2 menu (1 manual, 3 aperture priority = auto), the exposure time is in 100 us and writable only in
    manual mode, within the camera's range; white balance temperature only with auto white balance off."""

    opened: list[tuple[object, int]] = []
    ignores_auto_exposure = False  # some cameras keep auto exposure whatever is asked
    ignores_auto_wb = False
    delivers_fps = 0.0  # frames per second it really delivers (0: as fast as asked for)

    def __init__(self, target, backend: int = cv2.CAP_ANY) -> None:
        FakeV4L2Capture.opened.append((target, backend))
        self.props = {cv2.CAP_PROP_AUTO_EXPOSURE: 3.0, cv2.CAP_PROP_EXPOSURE: 156.0, cv2.CAP_PROP_AUTO_WB: 1.0,
                      cv2.CAP_PROP_WB_TEMPERATURE: 4600.0, cv2.CAP_PROP_FRAME_WIDTH: 640.0,
                      cv2.CAP_PROP_FRAME_HEIGHT: 480.0, cv2.CAP_PROP_FPS: 30.0}
        self.sets: list[tuple[int, float]] = []
        self.rng = np.random.default_rng(0)

    def isOpened(self) -> bool:  # noqa: N802 (OpenCV's name)
        return True

    def getBackendName(self) -> str:  # noqa: N802
        return "V4L2"

    def set(self, prop: int, value: float) -> bool:
        self.sets.append((prop, value))
        p = self.props
        if prop == cv2.CAP_PROP_AUTO_EXPOSURE:
            if self.ignores_auto_exposure or value not in (1, 3):
                return False
        elif prop == cv2.CAP_PROP_EXPOSURE:
            if p[cv2.CAP_PROP_AUTO_EXPOSURE] != 1 or not 3 <= value <= 2047:
                return False
        elif prop == cv2.CAP_PROP_AUTO_WB:
            if self.ignores_auto_wb:
                return False
        elif prop == cv2.CAP_PROP_WB_TEMPERATURE:
            if p[cv2.CAP_PROP_AUTO_WB] != 0 or not 2800 <= value <= 6500:
                return False
        elif prop not in p:
            return False
        p[prop] = float(value)
        return True

    def get(self, prop: int) -> float:
        return self.props.get(prop, -1.0)

    def grab(self) -> bool:  # frames on the camera's own clock, whatever the reader does in between
        fps = self.delivers_fps or self.props[cv2.CAP_PROP_FPS]
        now = time.monotonic()
        self._next = max(getattr(self, "_next", now), now - 1.0 / fps) + 1.0 / fps
        time.sleep(max(0.0, self._next - now))
        return True

    def retrieve(self):  # noqa: ANN201
        w, h = int(self.props[cv2.CAP_PROP_FRAME_WIDTH]), int(self.props[cv2.CAP_PROP_FRAME_HEIGHT])
        if getattr(self, "_frame", np.empty(0)).shape[:2] != (h, w):
            self._frame = self.rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        self._frame[0, 0, 0] ^= 1  # not frozen
        return True, self._frame.copy()

    def read(self):  # noqa: ANN201
        self.grab()
        return self.retrieve()

    def release(self) -> None:
        pass
