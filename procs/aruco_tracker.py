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

The tracker node (gentlegrasp.handover.tracker_node) with the frame source --source names. A missing
camera or package is a FAULT heartbeat with the reason, retried every few seconds, never a crash loop.
Bad configuration (calibration file, arguments) is a clear error and exit code 2.
"""

from __future__ import annotations

import logging
import sys
from typing import Any

import cv2

import gentlegrasp_msgs as msgs
from gentlegrasp import ConfigError
from gentlegrasp.comms.bus import Bus, BusError
from gentlegrasp.handover import geometry as ho
from gentlegrasp.handover.tracker_node import TrackerNode, tracker_from_args
from gentlegrasp.node.runtime import Heartbeat, StopFlag, base_parser, setup_logging
from gentlegrasp.sim.aruco_render import MarkerRenderer
from gentlegrasp.sim.marker_source import SimSource
from gentlegrasp.vision.aruco import OPENCV_THRESHOLD_WINDOWS, parse_threshold_windows
from gentlegrasp.vision.camera import Grey, OpenCVCamera, OpenCVConfig
from gentlegrasp.vision.realsense import RealSenseCamera

log = logging.getLogger("aruco_tracker")
HB = msgs.heartbeat_t


def _floats(n: int):
    def parse(text: str) -> list[float]:
        vals = [float(x) for x in text.replace(" ", "").split(",") if x]
        if len(vals) != n:
            raise ValueError(f"expected {n} comma-separated numbers")
        return vals

    parse.__name__ = f"{n} comma-separated numbers"
    return parse


def _windows(text: str) -> tuple[int, int, int]:
    return parse_threshold_windows(text)


_windows.__name__ = "N or MIN,MAX,STEP"


def build_parser() -> Any:
    ap = base_parser("ArUco tracker: markers A and C -> ARUCO_MARKERS, HANDOVER_TARGET", "aruco_tracker")
    ap.add_argument("--source", choices=("sim", "opencv", "realsense"), default="sim")
    ap.add_argument("--device", default="0", help="OpenCV camera index or path (a video file works)")
    ap.add_argument("--calibration", help="camera calibration, JSON or OpenCV YAML (K, dist)")
    ap.add_argument("--marker-a", type=int, default=ho.MARKER_A_ID, help="wrist marker id")
    ap.add_argument("--marker-c", type=int, default=ho.MARKER_C_ID, help="glove marker id")
    ap.add_argument("--marker-length", type=float, default=ho.MARKER_LENGTH_M, help="black square side, m")
    ap.add_argument("--dictionary", default=ho.DICTIONARY)
    ap.add_argument("--threshold-windows", type=_windows, default=OPENCV_THRESHOLD_WINDOWS, metavar="N|MIN,MAX,STEP",
                    help="adaptive threshold window sizes, px (default OpenCV's 3,23,10: three passes; one window, "
                         "e.g. 7, is enough for an evenly lit sharp image such as the simulated camera's)")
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


def main(argv: list[str] | None = None, bus: Bus | None = None) -> int:
    """Run the node; bus: the bus to use (a recorded log's, a test's), else one on --lcm-url."""
    args = build_parser().parse_args(argv)
    cv2.setNumThreads(max(1, args.cv_threads))
    setup_logging(args.log_level, args.name)
    stop = StopFlag().install()
    if bus is None:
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
        tracker, cam_model = tracker_from_args(args)
    except (ConfigError, ValueError) as exc:
        return fail(f"bad configuration: {exc}")
    sim: SimSource | None = None
    cam: Any = None
    if args.source == "sim":
        try:
            renderer = MarkerRenderer(cam_model, args.dictionary, args.supersample, args.noise, args.seed)
        except ValueError as exc:
            return fail(f"bad configuration: {exc}")
        sim = SimSource(bus, renderer, tracker.ids, args.marker_length, args.rate)
    elif args.source == "opencv":
        cam = OpenCVCamera(OpenCVConfig(device=args.device, width=args.width, height=args.height, fps=args.rate,
                                        mjpg=False), preprocess=Grey())  # type: ignore[arg-type]
    else:
        cam = RealSenseCamera(args.width, args.height, int(round(args.rate)), factory_intrinsics=not args.calibration)
    node = TrackerNode(bus, tracker, hb, stop, rate=args.rate, source_name=args.source, device=args.device, sim=sim,
                       cam=cam, calibrated=bool(args.calibration))
    return node.run()


if __name__ == "__main__":
    sys.exit(main())
