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


def make_detector(dictionary: str = "DICT_4X4_50") -> cv2.aruco.ArucoDetector:
    """The detector the tracker uses: sub-pixel corner refinement for accurate poses."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(get_dictionary(dictionary), params)
