"""Tactile sensor process: one TacTip fingertip camera -> Delta = 1 - SSIM on TACTILE_<FINGER> at the camera rate.

One instance per finger: the sensor node (gentlegrasp.tactile.sensor_node) with an OpenCV camera or the
simulated mini-TacTip (gentlegrasp.sim.tactile_source: contact from SIM_CONTACT; camera faults scheduled
with --sim-fault disconnected@3+2, from 3 s after start for 2 s, or sent at run time on SIM_EVENT with
kind 'camera_fault' and detail '<finger|all> <none|frozen|dark|disconnected>').
"""

from __future__ import annotations

import argparse
import logging
import math
import sys

import cv2

from gentlegrasp import ConfigError
from gentlegrasp.comms import channels
from gentlegrasp.comms.bus import Bus, BusError
from gentlegrasp.node.runtime import Heartbeat, StopFlag, base_parser, setup_logging
from gentlegrasp.sim.camera import FAULTS
from gentlegrasp.sim.tactile_source import ScheduledFault, SimInputs, apply_faults, sim_source
from gentlegrasp.tactile.sensor import SensorConfig, TactileSensor
from gentlegrasp.tactile.sensor_node import SensorNode, opencv_source
from gentlegrasp.tactile.shear import ShearSensor

log = logging.getLogger("tactile_sensor")


def build_parser() -> argparse.ArgumentParser:
    ap = base_parser(__doc__.splitlines()[0], "")
    ap.add_argument("--finger", required=True, choices=channels.FINGERS)
    ap.add_argument("--source", choices=("sim", "opencv"), default="sim")
    ap.add_argument("--rate", type=float, default=30.0, help="camera frame rate, Hz")
    g = ap.add_argument_group("OpenCV camera")
    g.add_argument("--device", default="0", help="camera index or path (/dev/videoN, or a video file)")
    g.add_argument("--width", type=int, default=0, help="capture width (0 = camera default)")
    g.add_argument("--height", type=int, default=0, help="capture height (0 = camera default)")
    g.add_argument("--exposure", type=float, default=None,
                   help="manual exposure in V4L2 units of 100 us (78 = 7.8 ms, the TacTip code's -7 on Windows); "
                        "a camera whose exposure or white balance stays automatic is refused")
    g.add_argument("--white-balance", type=float, default=None,
                   help="manual white balance, K (default: automatic white balance switched off where it is)")
    g.add_argument("--no-mjpg", action="store_true", help="do not ask for MJPG")
    g.add_argument("--discard", type=int, default=5, help="frames discarded after opening")
    g = ap.add_argument_group("preprocessing")
    g.add_argument("--crop", default=None, help="x,y,w,h in the raw frame (default: sim: around the tip; "
                   "opencv: --crop-size square, else the whole frame)")
    g.add_argument("--crop-size", type=int, default=0, help="centred square crop of this side (raw px)")
    g.add_argument("--size", default="256", help="output size after INTER_AREA resize: N or WxH (0 = keep)")
    g.add_argument("--mask", type=float, default=None,
                   help="circular mask radius as a fraction of half the short side (0 = none; sim: 0.98)")
    g = ap.add_argument_group("sensor")
    g.add_argument("--threshold", type=float, default=0.05, help="contact when Delta exceeds this")
    g.add_argument("--reference-frames", type=int, default=5, help="frames averaged into the reference")
    g.add_argument("--frame-timeout", type=float, default=0.5, help="no frame for this long: camera lost (s)")
    g.add_argument("--frozen-frames", type=int, default=5, help="identical frames in a row: camera frozen")
    g.add_argument("--dark-level", type=float, default=6.0, help="mean grey level below which a frame is dark")
    g.add_argument("--preview-hz", type=float, default=2.0, help="preview image rate (0 = none)")
    g.add_argument("--preview-size", type=int, default=96, help="preview image side, px")
    g.add_argument("--ssim-backend", choices=("auto", "numba", "opencv"), default="opencv",
                   help="SSIM kernel; both give skimage's value. opencv by default: numba is faster alone (0.36 vs "
                        "0.59 ms at 256x256) but five sensor processes at 30 Hz use no less CPU with it, and it "
                        "costs ~115 MB and ~0.5 s start-up a process (docs/perf-tactile.md; auto: numba if installed)")
    g.add_argument("--cv-threads", type=int, default=1,
                   help="OpenCV worker threads (1: five sensors share the cores; more only adds spin-waiting)")
    g = ap.add_argument_group("simulated TacTip")
    g.add_argument("--seed", type=int, default=None, help="camera noise seed (default: from the clock)")
    g.add_argument("--sim-rings", type=int, default=8, help="pin rings: 8 -> 217 pins, 10 -> 331")
    g.add_argument("--sim-native", default="640x480", help="raw frame size WxH")
    g.add_argument("--sim-render", choices=("sensor", "raw"), default="sensor",
                   help="sensor: render straight at the sensor image's size (what crop + resize of the raw frame "
                        "gives, at a third of the cost); raw: render the raw frame and preprocess it as a real "
                        "camera's (a custom --crop/--crop-size implies raw)")
    g.add_argument("--sim-fault", action="append", default=[], metavar="MODE@START[+DURATION]",
                   help=f"scheduled camera fault, s after start; MODE one of {', '.join(FAULTS)} (repeatable)")
    return ap


def main(argv: list[str] | None = None, bus: Bus | None = None) -> int:
    """Run the node; bus: the bus to use (a recorded log's, a test's), else one on --lcm-url."""
    ap = build_parser()
    args = ap.parse_args(argv)
    args.name = args.name or f"tactile_{args.finger}"
    setup_logging(args.log_level, args.name)
    try:
        if not (math.isfinite(args.rate) and 1.0 <= args.rate <= 240.0):
            raise ConfigError(f"--rate must be between 1 and 240 Hz, got {args.rate}")
        scfg = SensorConfig(threshold=args.threshold, reference_frames=args.reference_frames,
                            frame_timeout_s=args.frame_timeout, frozen_frames=args.frozen_frames,
                            dark_level=args.dark_level, rate_hz=args.rate,
                            backend=None if args.ssim_backend == "auto" else args.ssim_backend).validate()
        schedule = [ScheduledFault.parse(s) for s in args.sim_fault]
        if schedule and args.source != "sim":
            raise ConfigError("--sim-fault needs --source sim")
        sim = SimInputs(args.finger)
        source = sim_source(args, lambda: sim.contact) if args.source == "sim" else opencv_source(args)
    except (ConfigError, ValueError) as exc:
        log.error("bad configuration: %s", exc)
        return 2
    if bus is None:
        try:
            bus = Bus(args.lcm_url, name=args.name)
        except BusError as exc:
            log.error("%s", exc)
            return 1

    cv2.setNumThreads(max(1, args.cv_threads))
    stop = StopFlag().install()
    hb = Heartbeat(bus, args.name)
    hb.target_hz = args.rate
    shear = ShearSensor()  # the pins' displacement field from the same frames (TACTILE_SHEAR_<FINGER>)
    node = SensorNode(bus, source, TactileSensor(scfg), args.finger, hb, stop, rate=args.rate,
                      preview_hz=args.preview_hz, preview_size=args.preview_size, shear=shear)
    if args.source == "sim":
        sim.subscribe(bus)
        return node.run(lambda t: apply_faults(source, sim, schedule, t))
    return node.run()


if __name__ == "__main__":
    sys.exit(main())
