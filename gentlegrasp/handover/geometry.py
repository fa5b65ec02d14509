"""Handover geometry (Ford et al., section on the handover task, equations (1)-(3)): pure, no I/O.

Frames (docs/handover.md has the full description and a figure in words):

* O, the camera frame: OpenCV optical convention, x right, y down, z forward along the optical
  axis, origin at the optical centre, metres.
* A, the wrist marker, and C, the glove marker: OpenCV ArUco convention, origin at the centre of
  the black square, x toward the marker's right edge, y toward its top edge (as printed), z out of
  the printed face toward the viewer. Corner order 0..3 = top-left, top-right, bottom-right,
  bottom-left, i.e. object points (-L/2, L/2, 0), (L/2, L/2, 0), (L/2, -L/2, 0), (-L/2, -L/2, 0).
* B, the wrist point (the robot TCP point), is fixed in A's frame at (0, dy_AB, dz_AB).
* D, the palm point, is fixed in C's frame at (0, 0, dz_CD) (the palm is behind the glove back:
  dz_CD < 0).

Equations: T_AB = T_OA * Trans(0, dy_AB, dz_AB) (1); T_CD = T_OC * Trans(0, 0, dz_CD) (2); AB and CD
are the translational parts of T_AB and T_CD, i.e. the camera-frame positions of B and D; BD = CD -
AB (3), a vector in the camera frame. The robot moves its TCP by R_base_camera * BD.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from gentlegrasp.arm.ur5 import inv_transform, is_rotation, pose_to_matrix, rotation_angle

Array = np.ndarray

# ---------------------------------------------------------------------- default geometry ----
MARKER_LENGTH_M = 0.08  # side of the black square (8 cm: ~5 mm BD error at 1 m, docs/perf-arm.md)
MARKER_A_ID = 1  # wrist marker (DICT_4X4_50)
MARKER_C_ID = 2  # glove marker
DICTIONARY = "DICT_4X4_50"
DY_AB = 0.08  # B is 8 cm from A along +y_A: A sits below the wrist, clear of the glove at the handover
DZ_AB = -0.02  # and 2 cm behind the marker face
DZ_CD = -0.04  # D (palm centre) is 4 cm behind the glove-back marker C
CAMERA_EYE = (0.50, -1.00, 0.60)  # camera position, robot base frame (m): ~1 m from the zone
CAMERA_TARGET = (0.50, 0.00, 0.30)  # the centre of the handover zone it looks at


def trans(x: float, y: float, z: float) -> Array:
    """Homogeneous pure translation Trans(x, y, z)."""
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def validate_transform(T: object, name: str = "T") -> Array:
    """T as a float 4x4 rigid transform, or ValueError saying what is wrong with it."""
    try:
        M = np.asarray(T, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} is not a numeric array: {exc}") from None
    if M.shape == (16,):
        M = M.reshape(4, 4)
    if M.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 homogeneous transform, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name} contains NaN or infinity")
    if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise ValueError(f"{name} bottom row must be [0, 0, 0, 1], got {M[3].tolist()}")
    R = M[:3, :3]
    if not is_rotation(R, tol=1e-6):
        det = float(np.linalg.det(R))
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        raise ValueError(
            f"{name} rotation is not a proper rotation (det {det:.6f}, |R^T R - I| max {err:.2e})"
        )
    return M


def _offset(value: float, name: str) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def wrist_point(T_OA: Array, dy_AB: float, dz_AB: float) -> Array:
    """Equation (1): the translational part of T_AB = T_OA Trans(0, dy_AB, dz_AB) (B in O)."""
    T_OA = validate_transform(T_OA, "T_OA")
    return (T_OA @ trans(0.0, _offset(dy_AB, "dy_AB"), _offset(dz_AB, "dz_AB")))[:3, 3]


def palm_point(T_OC: Array, dz_CD: float) -> Array:
    """Equation (2): the translational part of T_CD = T_OC Trans(0, 0, dz_CD) (D in O)."""
    T_OC = validate_transform(T_OC, "T_OC")
    return (T_OC @ trans(0.0, 0.0, _offset(dz_CD, "dz_CD")))[:3, 3]


def bd_vector(T_OA: Array, T_OC: Array, dy_AB: float, dz_AB: float, dz_CD: float) -> Array:
    """Equation (3): BD = CD - AB, in the camera frame O (metres)."""
    AB = wrist_point(T_OA, dy_AB, dz_AB)
    CD = palm_point(T_OC, dz_CD)
    return CD - AB


def bd_to_base(bd: Sequence[float], T_base_camera: Array) -> Array:
    """BD (a free vector) in the robot base frame: only the camera's rotation applies."""
    T = validate_transform(T_base_camera, "T_base_camera")
    v = np.asarray(bd, dtype=float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"bd must be 3 finite numbers, got {v!r}")
    return T[:3, :3] @ v


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0)) -> Array:
    """T_base_camera of an OpenCV camera at eye looking at target (z forward, x right, y down;
    the image's "up" is as close to `up` as possible)."""
    eye_v, tgt = np.asarray(eye, float), np.asarray(target, float)
    z = tgt - eye_v
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = eye_v
    return T


DEFAULT_T_BASE_CAMERA = look_at(CAMERA_EYE, CAMERA_TARGET)


def marker_for_point(T_frame_point: Array, offset: Sequence[float]) -> Array:
    """The marker pose that puts a point at `offset` in the marker's own frame onto the origin
    of T_frame_point, with the marker axes = T_frame_point's axes.

    For the simulated world: marker A from the TCP pose, offset (0, dy_AB, dz_AB); marker C from
    the palm pose, offset (0, 0, dz_CD). Rotate T_frame_point first to choose how the marker faces.
    """
    T = validate_transform(T_frame_point, "T_frame_point")
    return T @ trans(*(-np.asarray(offset, float)))


def camera_from_base(T_base_camera: Array, T_base_x: Array) -> Array:
    """T_camera_x = inv(T_base_camera) T_base_x."""
    return inv_transform(validate_transform(T_base_camera, "T_base_camera")) @ validate_transform(T_base_x, "T")


def parse_pose6(text: str) -> Array:
    """'x,y,z,rx,ry,rz' (m, axis-angle rad) -> 4x4."""
    vals = [float(v) for v in text.replace(" ", "").split(",") if v]
    if len(vals) != 6:
        raise ValueError(f"a pose is 6 comma-separated numbers x,y,z,rx,ry,rz, got {text!r}")
    return pose_to_matrix(vals)


# ------------------------------------------------------------------------- marker pose ------
def marker_object_points(marker_length_m: float) -> Array:
    """The four corners of the black square in the marker frame, ArUco corner order."""
    h = marker_length_m / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]], dtype=np.float64)


def marker_pose(
    corners: Array, marker_length_m: float, K: Array, dist: Array | None
) -> tuple[Array, float]:
    """(T_camera_marker 4x4, RMS reprojection error px) from the 4 image corners of a marker.

    solvePnP with SOLVEPNP_IPPE_SQUARE (exact for a square planar target). Raises ValueError on
    bad input or when no pose is found.
    """
    img = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    if img.shape != (4, 2) or not np.all(np.isfinite(img)):
        raise ValueError(f"corners must be 4 finite (u, v) points, got shape {np.shape(corners)}")
    if not (marker_length_m > 0 and math.isfinite(marker_length_m)):
        raise ValueError(f"marker length must be > 0 m, got {marker_length_m!r}")
    Km = np.asarray(K, dtype=np.float64)
    if Km.shape != (3, 3):
        raise ValueError(f"camera matrix K must be 3x3, got shape {Km.shape}")
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    obj = marker_object_points(marker_length_m)
    ok, rvec, tvec = cv2.solvePnP(obj, img, Km, d, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        raise ValueError("solvePnP found no pose for these corners")
    proj, _ = cv2.projectPoints(obj, rvec, tvec, Km, d)
    err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    T = np.eye(4)
    T[:3, :3], _ = cv2.Rodrigues(rvec)
    T[:3, 3] = tvec.ravel()
    return T, err


# --------------------------------------------------------------- the arm as a witness -----
class ArmWitness:
    """The wrist point B must be where the arm says its TCP was when the frame was captured.

    B comes from marker A in the same camera frame as the operator's marker C, so a frozen or replayed
    frame with a fresh timestamp, or a marker knocked on the wrist, gives a BD that looks valid but
    points at where the hand used to be. The arm's own state (ARM_STATE, from the controller's encoders)
    is the independent check: B in the base frame (through the camera extrinsic) against the TCP
    position interpolated at the capture time. Pure: feed it arm states, ask it about frames.
    """

    def __init__(self, tolerance_m: float = 0.05, max_gap_s: float = 0.1, history_s: float = 2.0) -> None:
        if not tolerance_m > 0:
            raise ValueError("the arm check's tolerance must be > 0 m")
        self.tolerance_m, self.max_gap_us, self.history_us = tolerance_m, int(max_gap_s * 1e6), int(history_s * 1e6)
        self._t: list[int] = []
        self._p: list[Array] = []

    def add(self, utime: int, tcp_xyz: Sequence[float]) -> None:
        """One arm state (utime, TCP position in the base frame); out-of-order ones are dropped."""
        p = np.asarray(tcp_xyz, dtype=float)[:3]
        if not np.all(np.isfinite(p)) or (self._t and utime <= self._t[-1]):
            return
        self._t.append(int(utime))
        self._p.append(p)
        cut = 0
        while cut < len(self._t) - 2 and self._t[-1] - self._t[cut] > self.history_us:
            cut += 1
        if cut:
            del self._t[:cut], self._p[:cut]

    def tcp_at(self, utime: int) -> Array | None:
        """The TCP position at utime: interpolated between the states around it (each within max_gap),
        or the nearest state within max_gap; None when the arm was not heard near that time."""
        t = self._t
        if not t:
            return None
        i = int(np.searchsorted(t, utime))
        if 0 < i < len(t) and t[i] - t[i - 1] <= 2 * self.max_gap_us:
            w = (utime - t[i - 1]) / (t[i] - t[i - 1])
            return self._p[i - 1] + w * (self._p[i] - self._p[i - 1])
        j = min(range(max(0, i - 1), min(len(t), i + 1)), key=lambda k: abs(t[k] - utime))
        return self._p[j] if abs(t[j] - utime) <= self.max_gap_us else None

    def check(self, capture_utime: int, b_base: Sequence[float]) -> str:
        """'' if B agrees with the arm at the frame's capture time, else why not."""
        tcp = self.tcp_at(capture_utime)
        if tcp is None:
            return "no arm state at the frame's capture time to check the wrist marker against"
        err = float(np.linalg.norm(np.asarray(b_base, dtype=float)[:3] - tcp))
        if err > self.tolerance_m:
            return (f"wrist marker {100 * err:.0f} cm from where the arm is (max {100 * self.tolerance_m:.0f} cm): "
                    "a frozen or stale frame, or a moved marker or camera")
        return ""


# ------------------------------------------------------------------ plausibility filter -----
@dataclass
class PlausibilityConfig:
    max_speed_mps: float = 1.5  # a marker moving faster than this between frames is a jump
    # ... and so is one farther than this from the last accepted (or candidate) position, however long
    # ago: a speed gate alone widens with the time since the last good frame (0.75 m after 0.5 s) and
    # would take a spurious detection 25-60 cm away for the hand having moved there. A hand that
    # really moved that far while hidden is re-anchored by confirm_frames consistent frames.
    max_jump_m: float = 0.10
    max_age_s: float = 0.2  # a frame older than this when processed is stale
    min_range_m: float = 0.15  # marker distance from the camera, m
    max_range_m: float = 2.0
    max_reproj_px: float = 2.0  # RMS reprojection error above this: a bad detection
    reacquire_s: float = 0.5  # after this long without an accepted pose, the track is acquired anew
    confirm_frames: int = 3  # this many mutually consistent frames after a jump re-anchor the track
    acquire_frames: int = 3  # and (re)acquire it at the start or after reacquire_s without a pose


@dataclass
class Verdict:
    valid: bool
    reason: str
    quality: float
    positions: dict[str, Array] = field(default_factory=dict)


@dataclass
class _Track:
    p: Array | None = None
    utime: int = 0
    candidates: list[tuple[int, Array]] = field(default_factory=list)
    streak: int = 0  # consecutive accepted frames


class PlausibilityFilter:
    """Decides, frame by frame, whether the markers' poses can be trusted to move the arm.

    Pure: give it the frame's capture utime, the processing time and each marker's detection
    (T_camera_marker, reprojection px) or None; it keeps the last accepted position per marker.
    A frame is valid only if every required marker is seen, within range, well fitted, not
    stale and not jumping faster than max_speed_mps from its last accepted position.
    """

    def __init__(self, config: PlausibilityConfig | None = None, markers: Sequence[str] = ("A", "C")) -> None:
        self.cfg = config or PlausibilityConfig()
        self.markers = tuple(markers)
        self.tracks = {m: _Track() for m in self.markers}
        self.last_utime = 0

    def reset(self) -> None:
        self.tracks = {m: _Track() for m in self.markers}
        self.last_utime = 0

    def update(
        self, capture_utime: int, now_utime: int, detections: dict[str, tuple[Array, float] | None]
    ) -> Verdict:
        cfg = self.cfg
        age = (now_utime - capture_utime) * 1e-6
        if capture_utime <= self.last_utime:
            return Verdict(False, f"stale frame: capture time {capture_utime} not after {self.last_utime}", 0.0)
        self.last_utime = capture_utime
        if age > cfg.max_age_s:
            return Verdict(False, f"stale frame: {1e3 * age:.0f} ms old (max {1e3 * cfg.max_age_s:.0f} ms)", 0.0)
        reasons: list[str] = []
        qualities: list[float] = []
        positions: dict[str, Array] = {}
        for m in self.markers:
            det = detections.get(m)
            tr = self.tracks[m]
            if det is None:
                reasons.append(f"marker {m} not visible")
                tr.streak = 0
                continue
            T, reproj = det
            p = np.asarray(T, float)[:3, 3]
            positions[m] = p
            rng = float(np.linalg.norm(p))
            if not (cfg.min_range_m <= rng <= cfg.max_range_m):
                reasons.append(f"marker {m} at {rng:.2f} m, outside [{cfg.min_range_m:.2f}, {cfg.max_range_m:.2f}] m")
                tr.streak = 0
                continue
            if reproj > cfg.max_reproj_px:
                reasons.append(f"marker {m} reprojection {reproj:.2f} px > {cfg.max_reproj_px:.2f} px")
                tr.streak = 0
                continue
            why = self._jump(tr, capture_utime, p)
            if why:
                reasons.append(f"marker {m} {why}")
                tr.streak = 0
                continue
            tr.streak += 1
            qualities.append(max(0.0, 1.0 - reproj / cfg.max_reproj_px) * min(1.0, tr.streak / cfg.confirm_frames))
        if reasons:
            return Verdict(False, "; ".join(reasons), 0.0, positions)
        return Verdict(True, "", float(min(qualities)) if qualities else 0.0, positions)

    def _jump(self, tr: _Track, utime: int, p: Array) -> str:
        cfg = self.cfg
        if tr.p is None or (utime - tr.utime) * 1e-6 > cfg.reacquire_s:
            # (Re)acquiring: no track to compare with, so the position must confirm itself. Accepting the
            # first frame after an occlusion outright let one spurious detection through as a valid target.
            self._add_candidate(tr, utime, p)
            if len(tr.candidates) >= cfg.acquire_frames:
                tr.p, tr.utime, tr.candidates = p, utime, []
                return ""
            return f"acquiring: {len(tr.candidates)} of {cfg.acquire_frames} consistent frames"
        dt = max((utime - tr.utime) * 1e-6, 1e-6)
        dist = float(np.linalg.norm(p - tr.p))
        speed = dist / dt
        if speed <= cfg.max_speed_mps and dist <= cfg.max_jump_m:
            tr.p, tr.utime, tr.candidates = p, utime, []
            return ""
        # A jump. If the new positions agree with each other for confirm_frames frames, the marker
        # really is there (e.g. it moved while hidden): re-anchor instead of rejecting forever.
        self._add_candidate(tr, utime, p)
        if len(tr.candidates) >= cfg.confirm_frames:
            tr.p, tr.utime, tr.candidates = p, utime, []
            return ""
        return (f"jumped {100 * dist:.1f} cm in {1e3 * dt:.0f} ms (limits {cfg.max_speed_mps:.1f} m/s, "
                f"{100 * cfg.max_jump_m:.0f} cm)")

    def _add_candidate(self, tr: _Track, utime: int, p: Array) -> None:
        """A position waiting for confirmation; one inconsistent with the previous candidate starts over."""
        if tr.candidates:
            cu, cp = tr.candidates[-1]
            cdt = max((utime - cu) * 1e-6, 1e-6)
            d = float(np.linalg.norm(p - cp))
            if d / cdt > self.cfg.max_speed_mps or d > self.cfg.max_jump_m:
                tr.candidates = []
        tr.candidates.append((utime, p))


def rotation_error_deg(R_est: Array, R_true: Array) -> float:
    return math.degrees(rotation_angle(np.asarray(R_est).T @ np.asarray(R_true)))
