"""ArUco detection: the pinhole camera model, the marker dictionaries and the detector the tracker uses."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

Array = np.ndarray


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera. Defaults: 640x480, f = 600 px, principal point at the image centre."""

    width: int = 640
    height: int = 480
    fx: float = 600.0
    fy: float = 600.0
    cx: float = 319.5
    cy: float = 239.5

    @property
    def K(self) -> Array:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> Array:
        return np.zeros(5)


def get_dictionary(name: str) -> cv2.aruco.Dictionary:
    try:
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    except AttributeError:
        raise ValueError(f"unknown ArUco dictionary {name!r} (e.g. DICT_4X4_50, DICT_5X5_100)") from None


OPENCV_THRESHOLD_WINDOWS = (3, 23, 10)  # OpenCV's defaults: adaptive threshold windows of 3, 13 and 23 px


def parse_threshold_windows(text: str) -> tuple[int, int, int]:
    """'7' -> (7, 7, 10): one window; '3,23,10' -> min, max, step (px), as OpenCV's DetectorParameters."""
    try:
        vals = [int(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"threshold windows must be N or MIN,MAX,STEP (odd pixel sizes), got {text!r}") from None
    if len(vals) == 1:
        vals = [vals[0], vals[0], 10]
    if len(vals) != 3 or not 3 <= vals[0] <= vals[1] or vals[2] < 1 or vals[0] % 2 == 0 or vals[1] % 2 == 0:
        raise ValueError(f"threshold windows must be N or MIN,MAX,STEP with odd sizes >= 3, got {text!r}")
    return vals[0], vals[1], vals[2]


def make_detector(dictionary: str = "DICT_4X4_50",
                  threshold_windows: tuple[int, int, int] = OPENCV_THRESHOLD_WINDOWS) -> cv2.aruco.ArucoDetector:
    """The detector the tracker uses: sub-pixel corner refinement for accurate poses.

    threshold_windows (min, max, step, px) are the adaptive threshold's window sizes: each is a pass over
    the frame. OpenCV's three suit any camera; an evenly lit, sharp image (the simulated camera) needs one
    (`tools/bench_aruco.py --threshold-windows 7`: the same markers found, the same pose errors, the
    tracker's processing of a frame about 2x faster).
    """
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    lo, hi, step = threshold_windows
    params.adaptiveThreshWinSizeMin, params.adaptiveThreshWinSizeMax, params.adaptiveThreshWinSizeStep = lo, hi, step
    return cv2.aruco.ArucoDetector(get_dictionary(dictionary), params)
