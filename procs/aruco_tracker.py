"""ArUco tracker: wrist marker A and glove marker C -> ARUCO_MARKERS and HANDOVER_TARGET.

    python -m procs.aruco_tracker --source sim                     # renders SIM_MARKERS at 30 Hz
    python -m procs.aruco_tracker --source opencv --device 0 --calibration cam.yaml
    python -m procs.aruco_tracker --source realsense               # needs pyrealsense2

Every frame: detect markers (cv2.aruco.ArucoDetector, sub-pixel corners), estimate each pose
(solvePnP IPPE_SQUARE), publish ARUCO_MARKERS (utime = capture time), then the paper's
BD = CD - AB (gentlegrasp.handover.geometry) through a plausibility filter (both markers seen, range,
reprojection error, no jumps faster than --max-speed, frame not stale, the wrist point B where
ARM_STATE says the TCP was at the capture time: --arm-check) and publish
HANDOVER_TARGET (valid, bd in the camera frame, bd_base in the robot base frame, quality, reason,
utime = capture time of the frame). Frames and conventions: docs/handover.md.

A missing camera or package is a FAULT heartbeat with the reason, retried every few seconds, never
a crash loop. Bad configuration (calibration file, arguments) is a clear error and exit code 2.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp import ConfigError
from gentlegrasp.comms.bus import Bus, BusError, now_utime
from gentlegrasp.comms.channels import ARM_STATE, ARUCO_MARKERS, HANDOVER_TARGET, SIM_MARKERS
from gentlegrasp.handover import geometry as ho
from gentlegrasp.node.runtime import Heartbeat, StopFlag, base_parser, setup_logging
from gentlegrasp.sim.aruco_render import MarkerRenderer
from gentlegrasp.vision.aruco import CameraModel, make_detector
from gentlegrasp.vision.camera import CameraConfigError

ROOT = Path(__file__).resolve().parent.parent

log = logging.getLogger("aruco_tracker")
HB = msgs.heartbeat_t


# ------------------------------------------------------------------------- calibration -------
def _matrix(value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    if isinstance(value, dict) and "data" in value:  # OpenCV-style {rows, cols, data}
        value = value["data"]
    arr = np.asarray(value, dtype=float)
    if arr.size != int(np.prod(shape)):
        raise ConfigError(f"{what} needs {int(np.prod(shape))} numbers, got {arr.size}")
    return arr.reshape(shape)


def _node_values(node: Any) -> list[float]:
    if node.isSeq():
        out: list[float] = []
        for i in range(node.size()):
            out.extend(_node_values(node.at(i)))
        return out
    if node.isReal() or node.isInt():
        return [node.real()]
    m = node.mat()
    return [] if m is None else np.asarray(m, float).ravel().tolist()


def _first_node(fs: Any, names: tuple[str, ...]) -> np.ndarray | None:
    for name in names:
        node = fs.getNode(name)
        if not node.empty():
            return np.array(_node_values(node), float)
    return None


def load_calibration(path: str | Path) -> tuple[np.ndarray, np.ndarray, tuple[int, int] | None]:
    """(K 3x3, dist coefficients, (width, height) or None) from JSON or OpenCV YAML/XML.

    Keys: K or camera_matrix; dist, dist_coeffs or distortion_coefficients; optional
    image_width/image_height (or width/height).
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"calibration file {p} does not exist")
    K = dist = None
    size = None
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"calibration file {p}: not valid JSON ({exc})") from None
        k = next((data[n] for n in ("K", "camera_matrix") if n in data), None)
        d = next((data[n] for n in ("dist", "dist_coeffs", "distortion_coefficients") if n in data), None)
        if k is None:
            raise ConfigError(f"calibration file {p}: no 'K' or 'camera_matrix'")
        K = _matrix(k, (3, 3), "K")
        dist = np.zeros(5) if d is None else np.asarray(d.get("data", d) if isinstance(d, dict) else d, float).ravel()
        w = data.get("image_width", data.get("width"))
        h = data.get("image_height", data.get("height"))
        size = (int(w), int(h)) if w and h else None
    else:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
        if not fs.isOpened():
            raise ConfigError(f"calibration file {p}: OpenCV cannot read it (YAML with %YAML:1.0, XML or JSON)")
        try:
            K = _first_node(fs, ("camera_matrix", "K"))
            dist = _first_node(fs, ("distortion_coefficients", "dist_coeffs", "dist"))
            wn, hn = fs.getNode("image_width"), fs.getNode("image_height")
            if not wn.empty() and not hn.empty():
                size = (int(wn.real()), int(hn.real()))
        finally:
            fs.release()
        if K is None:
            raise ConfigError(f"calibration file {p}: no camera_matrix (or K)")
        K = _matrix(K, (3, 3), "camera_matrix")
        dist = np.zeros(5) if dist is None else np.asarray(dist, float).ravel()
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ConfigError(f"calibration file {p}: camera matrix has a non-positive focal length")
    if dist.size not in (4, 5, 8, 12, 14):
        raise ConfigError(f"calibration file {p}: {dist.size} distortion coefficients (expected 4, 5, 8, 12 or 14)")
    return K, dist, size


# --------------------------------------------------------------------------- the core ------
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
        self.detector = make_detector(dictionary)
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


# -------------------------------------------------------------------------- sources --------
class _Grey:
    """Preprocessing for the tracker's camera sources: BGR (or grey) -> uint8 grey, nothing else."""

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        if frame.ndim == 3:
            return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        return frame


class SimSource:
    """The simulated camera: renders SIM_MARKERS ground truth into frames, at most --rate Hz.

    The capture utime of a frame is the utime of the SIM_MARKERS state it shows.
    """

    def __init__(self, bus: Bus, renderer: MarkerRenderer, ids: dict[str, int], length: float, rate: float) -> None:
        self.renderer = renderer
        self.ids = ids
        self.length = length
        self.period = 1.0 / rate
        self._latest: Any = None
        self._fresh = False
        self._next = 0.0
        self.received = 0
        self.render_ms = 0.0
        bus.subscribe(SIM_MARKERS, msgs.sim_markers_t, self._on)

    def _on(self, msg: Any, _ch: str, _recv: int) -> None:
        self._latest = msg
        self._fresh = True
        self.received += 1

    def wait_s(self) -> float:
        """How long to wait before the next frame may be taken: until it is due (at most 50 ms, so that the
        loop stays responsive), or 5 ms while it is due and no new SIM_MARKERS has come."""
        left = self._next - time.monotonic()
        if left > 0:
            return min(0.05, left)
        return 0.0 if self._fresh else 0.005

    def frame(self) -> tuple[int, np.ndarray] | None:
        if not self._fresh or time.monotonic() < self._next:
            return None
        m = self._latest
        self._fresh = False
        self._next = max(self._next + self.period, time.monotonic())
        markers = []
        try:
            if m.a_visible:
                markers.append((self.ids["A"], ho.validate_transform(m.T_camera_a, "T_camera_a"), self.length))
            if m.c_visible:
                markers.append((self.ids["C"], ho.validate_transform(m.T_camera_c, "T_camera_c"), self.length))
        except ValueError as exc:
            log.warning("SIM_MARKERS ignored: %s", exc)
            return None
        t0 = time.perf_counter()
        img = self.renderer.render(markers)
        self.render_ms = 1e3 * (time.perf_counter() - t0)
        return int(m.utime), img


def realsense_camera_class() -> type:
    """A gentlegrasp.vision.camera.FrameSource for an Intel RealSense colour stream (pyrealsense2)."""
    from gentlegrasp.vision.camera import CameraError, FrameSource, opencv_distortion

    class RealSenseCamera(FrameSource):
        name = "realsense"

        def __init__(self, width: int, height: int, fps: int, factory_intrinsics: bool = True) -> None:
            super().__init__(_Grey())  # type: ignore[arg-type]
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

    return RealSenseCamera


# ----------------------------------------------------------------------------- main ---------
def _floats(n: int):
    def parse(text: str) -> list[float]:
        vals = [float(x) for x in text.replace(" ", "").split(",") if x]
        if len(vals) != n:
            raise ValueError(f"expected {n} comma-separated numbers")
        return vals

    parse.__name__ = f"{n} comma-separated numbers"
    return parse


def build_parser() -> Any:
    ap = base_parser("ArUco tracker: markers A and C -> ARUCO_MARKERS, HANDOVER_TARGET", "aruco_tracker")
    ap.add_argument("--source", choices=("sim", "opencv", "realsense"), default="sim")
    ap.add_argument("--device", default="0", help="OpenCV camera index or path (a video file works)")
    ap.add_argument("--calibration", help="camera calibration, JSON or OpenCV YAML (K, dist)")
    ap.add_argument("--marker-a", type=int, default=ho.MARKER_A_ID, help="wrist marker id")
    ap.add_argument("--marker-c", type=int, default=ho.MARKER_C_ID, help="glove marker id")
    ap.add_argument("--marker-length", type=float, default=ho.MARKER_LENGTH_M, help="black square side, m")
    ap.add_argument("--dictionary", default=ho.DICTIONARY)
    ap.add_argument("--rate", type=float, default=30.0, help="frames processed per second (at most)")
    ap.add_argument("--cv-threads", type=int, default=1,
                    help="OpenCV worker threads for detection (1: the same result for a third less CPU than 2)")
    ap.add_argument("--dy-ab", type=float, default=ho.DY_AB, help="B in A's frame: y offset, m")
    ap.add_argument("--dz-ab", type=float, default=ho.DZ_AB, help="B in A's frame: z offset, m")
    ap.add_argument("--dz-cd", type=float, default=ho.DZ_CD, help="D in C's frame: z offset, m")
    ap.add_argument("--camera-pose", type=_floats(6), default=None,
                    help="T_base_camera as x,y,z,rx,ry,rz (m, axis-angle); default: looking from "
                    f"{ho.CAMERA_EYE} at {ho.CAMERA_TARGET}")
    ap.add_argument("--camera-matrix16", type=_floats(16), default=None,
                    help="T_base_camera as 16 row-major numbers (instead of --camera-pose)")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--fx", type=float, default=600.0, help="sim camera focal length, px")
    ap.add_argument("--fy", type=float, default=600.0)
    ap.add_argument("--noise", type=float, default=2.0, help="sim camera noise sigma, grey levels")
    ap.add_argument("--supersample", type=int, default=3, help="sim render oversampling")
    ap.add_argument("--seed", type=int, default=0, help="sim noise seed")
    ap.add_argument("--max-speed", type=float, default=1.5, help="marker jump threshold, m/s")
    ap.add_argument("--max-jump", type=float, default=0.10,
                    help="and farther than this (m) from the last accepted position, however long ago, is a jump")
    ap.add_argument("--max-age", type=float, default=0.2, help="stale frame threshold, s")
    ap.add_argument("--min-range", type=float, default=0.15)
    ap.add_argument("--max-range", type=float, default=2.0)
    ap.add_argument("--max-reproj", type=float, default=2.0, help="reprojection error limit, px")
    ap.add_argument("--arm-check", type=float, default=0.05, metavar="M",
                    help="a target is valid only if the wrist point B (marker A through the camera extrinsic) is "
                    "within M metres of the TCP that ARM_STATE reported at the frame's capture time; 0 = no check "
                    "(a camera bench without the arm)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cv2.setNumThreads(max(1, args.cv_threads))
    setup_logging(args.log_level, args.name)
    stop = StopFlag().install()
    try:
        bus = Bus(args.lcm_url, name=args.name)
    except BusError as exc:
        log.error("%s", exc)
        return 2
    hb = Heartbeat(bus, args.name)
    hb.target_hz = args.rate

    def fail(msg: str) -> int:
        log.error("%s", msg)
        hb.set(HB.FAULT, msg)
        return 2

    try:
        if args.rate <= 0:
            raise ConfigError("--rate must be > 0")
        if args.camera_matrix16 is not None:
            T_bc = ho.validate_transform(np.array(args.camera_matrix16).reshape(4, 4), "--camera-matrix16")
        elif args.camera_pose is not None:
            T_bc = ho.validate_transform(ho.parse_pose6(",".join(map(str, args.camera_pose))), "--camera-pose")
        else:
            T_bc = ho.DEFAULT_T_BASE_CAMERA
        cam_model = CameraModel(args.width, args.height, args.fx, args.fy, (args.width - 1) / 2, (args.height - 1) / 2)
        K, dist = cam_model.K, cam_model.dist
        if args.calibration:
            K, dist, _ = load_calibration(args.calibration)
        elif args.source == "opencv":
            raise ConfigError("--source opencv needs --calibration FILE (K and dist of that camera)")
        fcfg = ho.PlausibilityConfig(max_speed_mps=args.max_speed, max_jump_m=args.max_jump, max_age_s=args.max_age,
                                     min_range_m=args.min_range, max_range_m=args.max_range,
                                     max_reproj_px=args.max_reproj)
        arm = ho.ArmWitness(args.arm_check) if args.arm_check > 0 else None
        tracker = Tracker(K, dist, args.marker_a, args.marker_c, args.marker_length, args.dy_ab, args.dz_ab,
                          args.dz_cd, T_bc, args.dictionary, fcfg, arm)
    except (ConfigError, ValueError) as exc:
        return fail(f"bad configuration: {exc}")
    if arm is not None:
        bus.subscribe(ARM_STATE, msgs.arm_state_t, lambda m, _c, _t: arm.add(m.utime, m.tcp_pose[:3]))

    sim: SimSource | None = None
    cam: Any = None
    if args.source == "sim":
        try:
            renderer = MarkerRenderer(cam_model, args.dictionary, args.supersample, args.noise, args.seed)
        except ValueError as exc:
            return fail(f"bad configuration: {exc}")
        sim = SimSource(bus, renderer, tracker.ids, args.marker_length, args.rate)
    elif args.source == "opencv":
        from gentlegrasp.vision.camera import OpenCVCamera, OpenCVConfig

        cam = OpenCVCamera(OpenCVConfig(device=args.device, width=args.width, height=args.height, fps=args.rate,
                                        mjpg=False), preprocess=_Grey())  # type: ignore[arg-type]
    else:
        cam = realsense_camera_class()(args.width, args.height, int(round(args.rate)),
                                       factory_intrinsics=not args.calibration)

    started = cam is None
    next_try = 0.0
    last_logged = ""
    period = 1.0 / args.rate
    next_frame = 0.0
    log.info("aruco tracker: source %s, markers A=%d C=%d, %.3f m, BD offsets dy_AB %.3f dz_AB %.3f dz_CD %.3f",
             args.source, tracker.ids["A"], tracker.ids["C"], tracker.length, tracker.dy_ab, tracker.dz_ab,
             tracker.dz_cd)
    hb.set(HB.STARTING, f"source {args.source}")
    detect_ms = 0.0
    try:
        while not stop:
            hb.counters.update(tracker.counters)
            if sim is not None:
                hb.counters.update(sim_received=sim.received, render_us=int(1e3 * sim.render_ms),
                                   detect_us=int(1e3 * detect_ms))
            hb.poll()
            if not started:  # open (or re-open) the camera; a missing one is a FAULT, retried
                now_m = time.monotonic()
                if now_m < next_try:
                    bus.handle(min(0.1, next_try - now_m))
                    continue
                try:
                    cam.start()
                    started = True
                    if getattr(cam, "K", None) is not None and not args.calibration:
                        tracker.K, tracker.dist = cam.K, cam.dist  # RealSense factory intrinsics
                    hb.set(HB.STARTING, f"camera {cam.name} open, waiting for its first frame")
                    log.info("camera %s open", cam.name)
                except CameraConfigError as exc:  # the camera's own settings: retrying cannot help
                    return fail(f"camera {args.source}: {exc}")
                except Exception as exc:  # CameraError, or a driver exception: report, retry later
                    msg = f"camera {args.source}:{args.device}: {exc}"
                    if msg != last_logged:
                        log.error("%s (retrying every 3 s)", msg)
                        last_logged = msg
                    hb.set(HB.FAULT, msg)
                    next_try = now_m + 3.0
                continue
            if sim is not None:
                stop.wait(sim.wait_s())  # until the next frame may be taken: SIM_MARKERS wait in the socket
                bus.drain()
                got = sim.frame()
                if got is None:
                    if sim.received == 0:
                        hb.set(HB.STARTING, "waiting for SIM_MARKERS")
                    continue
                utime, gray = got
            else:
                bus.drain()
                f = cam.wait(0.05)
                ok, err = cam.status()
                if f is None:
                    if not ok:
                        hb.set(HB.FAULT, f"camera lost: {err}")
                    continue
                if time.monotonic() < next_frame:
                    continue
                next_frame = max(next_frame + period, time.monotonic())
                utime, gray = f.utime, f.image
            t0 = time.perf_counter()
            am, ht = tracker.process(gray, utime)
            hb.events += 1
            detect_ms = 1e3 * (time.perf_counter() - t0)
            bus.publish(ARUCO_MARKERS, am)
            bus.publish(HANDOVER_TARGET, ht)
            state = HB.OK if ht.valid else HB.DEGRADED
            hb.set(state, "tracking" if ht.valid else ht.reason[:200])
    finally:
        hb.set(HB.STOPPING, "stopping")
        if cam is not None and started:
            cam.stop()
        bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
