"""The ArUco tracker's core: detection, pose, the paper's BD and its plausibility, one frame at a time."""

from __future__ import annotations

from typing import Any

import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp import ConfigError
from gentlegrasp.comms.bus import now_utime
from gentlegrasp.vision.aruco import OPENCV_THRESHOLD_WINDOWS, make_detector

from . import geometry as ho


class Tracker:
    """Detection, pose, BD and plausibility for one frame at a time; builds the two messages.

    No I/O: the process feeds frames; tests feed rendered frames directly.
    """

    def __init__(
        self,
        K: np.ndarray,
        dist: np.ndarray,
        marker_a: int = ho.MARKER_A_ID,
        marker_c: int = ho.MARKER_C_ID,
        marker_length_m: float = ho.MARKER_LENGTH_M,
        dy_ab: float = ho.DY_AB,
        dz_ab: float = ho.DZ_AB,
        dz_cd: float = ho.DZ_CD,
        T_base_camera: np.ndarray | None = None,
        dictionary: str = ho.DICTIONARY,
        filter_config: ho.PlausibilityConfig | None = None,
        arm: ho.ArmWitness | None = None,
        threshold_windows: tuple[int, int, int] = OPENCV_THRESHOLD_WINDOWS,
    ) -> None:
        if marker_a == marker_c:
            raise ConfigError("--marker-a and --marker-c must differ")
        if not marker_length_m > 0:
            raise ConfigError("--marker-length must be > 0 m")
        self.K, self.dist = np.asarray(K, float), np.asarray(dist, float).ravel()
        self.ids = {"A": int(marker_a), "C": int(marker_c)}
        self.length = float(marker_length_m)
        self.dy_ab, self.dz_ab, self.dz_cd = float(dy_ab), float(dz_ab), float(dz_cd)
        self.T_base_camera = ho.validate_transform(
            ho.DEFAULT_T_BASE_CAMERA if T_base_camera is None else T_base_camera, "camera-to-base extrinsic"
        )
        self.detector = make_detector(dictionary, threshold_windows)
        self.filter = ho.PlausibilityFilter(filter_config)
        self.arm = arm  # None: no check against the arm (a camera test bench without a robot)
        self.seq = 0
        self.counters = {"frames": 0, "seen_a": 0, "seen_c": 0, "valid": 0, "invalid": 0}

    def detect(self, gray: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray, float]]:
        """[(id, corners 4x2, T_camera_marker, reprojection px)] of every decodable marker."""
        corners, ids, _ = self.detector.detectMarkers(gray)
        out = []
        if ids is None:
            return out
        for c, i in zip(corners, np.asarray(ids).ravel(), strict=True):
            try:
                T, err = ho.marker_pose(c, self.length, self.K, self.dist)
            except ValueError:
                continue
            out.append((int(i), np.asarray(c, float).reshape(4, 2), T, err))
        return out

    def process(self, gray: np.ndarray, capture_utime: int, now: int | None = None) -> tuple[Any, Any]:
        """(aruco_markers_t, handover_target_t) for one frame."""
        now = now_utime() if now is None else now
        found = self.detect(gray)
        self.seq += 1
        self.counters["frames"] += 1
        am = msgs.aruco_markers_t()
        am.utime, am.seq = capture_utime, self.seq
        am.markers = []
        for mid, c, T, err in found:
            mk = msgs.marker_t()
            mk.id = mid
            mk.corners = c.tolist()
            mk.T_camera_marker = T.ravel().tolist()
            mk.reprojection_px = err
            am.markers.append(mk)
        am.num_markers = len(am.markers)

        dets: dict[str, tuple[np.ndarray, float] | None] = {"A": None, "C": None}
        for role, mid in self.ids.items():
            hits = [(T, err) for i, _, T, err in found if i == mid]
            if len(hits) == 1:
                dets[role] = hits[0]
            elif len(hits) > 1:
                dets[role] = None  # two markers with one id: ambiguous, trust neither
        self.counters["seen_a"] += dets["A"] is not None
        self.counters["seen_c"] += dets["C"] is not None
        verdict = self.filter.update(capture_utime, now, dets)
        dup = [r for r, mid in self.ids.items() if sum(1 for i, *_ in found if i == mid) > 1]

        ht = msgs.handover_target_t()
        ht.utime, ht.seq = capture_utime, self.seq
        ht.bd = [0.0, 0.0, 0.0]
        ht.bd_base = [0.0, 0.0, 0.0]
        if dets["A"] is not None and dets["C"] is not None:
            bd = ho.bd_vector(dets["A"][0], dets["C"][0], self.dy_ab, self.dz_ab, self.dz_cd)
            ht.bd = bd.tolist()
            ht.bd_base = ho.bd_to_base(bd, self.T_base_camera).tolist()
        reason = verdict.reason
        arm_says = ""
        if verdict.valid and not dup and self.arm is not None and dets["A"] is not None:
            b_base = self.T_base_camera @ np.append(ho.wrist_point(dets["A"][0], self.dy_ab, self.dz_ab), 1.0)
            arm_says = self.arm.check(capture_utime, b_base[:3])
            if arm_says:
                self.counters["arm_disagrees"] = self.counters.get("arm_disagrees", 0) + 1
                reason = arm_says
        ht.valid = bool(verdict.valid and not dup and not arm_says)
        ht.quality = float(verdict.quality) if ht.valid else 0.0
        if dup:
            reason = "; ".join([f"marker {r} seen more than once" for r in dup] + ([reason] if reason else []))
        ht.reason = reason
        self.counters["valid" if ht.valid else "invalid"] += 1
        return am, ht
