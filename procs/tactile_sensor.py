"""Tactile sensor process: one TacTip fingertip camera -> Delta = 1 - SSIM on TACTILE_<FINGER> at the camera rate.

One instance per finger. A capture thread keeps only the newest frame (OpenCV camera or the simulated
mini-TacTip); the main loop takes each new frame once, checks it (frozen, dark), computes Delta against
the reference frame and publishes tactile_state_t with the frame's capture utime. The reference is the
mean of the first few good frames (gentlegrasp.tactile.TactileSensor says why), retaken on a
TACTILE_REREFERENCE request for this finger (or -1, all). A lost, frozen or dark camera is a FAULT in
the heartbeat with the reason, and nothing is published until good frames come back.

The simulated source renders the finger's contact from SIM_CONTACT. Its camera faults can be scheduled
(--sim-fault disconnected@3+2: from 3 s after start, for 2 s) or sent at run time on SIM_EVENT with kind
'camera_fault' and detail '<finger|all> <none|frozen|dark|disconnected>'.
"""

from __future__ import annotations

import logging
import math
import re
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import cv2
import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp import channels
from gentlegrasp.bus import Bus, BusError, now_utime
from gentlegrasp.camera import (
    FAULTS,
    CameraError,
    FrameSource,
    OpenCVCamera,
    OpenCVConfig,
    Preprocess,
    PreprocessConfig,
    SimulatedCamera,
    sim_preprocess_config,
)
from gentlegrasp.runtime import Heartbeat, StopFlag, base_parser, setup_logging
from gentlegrasp.tactile import (
    HEALTH_DEGRADED,
    HEALTH_FAULT,
    HEALTH_OK,
    HEALTH_STARTING,
    SensorConfig,
    TactileSensor,
    default_backend,
)
from gentlegrasp.tactile_shear import ShearSensor, shear_message
from gentlegrasp.tactip import NO_CONTACT, Contact, TacTipConfig, TacTipRenderer

log = logging.getLogger("tactile_sensor")
HB_STATE = {HEALTH_STARTING: msgs.heartbeat_t.STARTING, HEALTH_OK: msgs.heartbeat_t.OK,
            HEALTH_DEGRADED: msgs.heartbeat_t.DEGRADED, HEALTH_FAULT: msgs.heartbeat_t.FAULT}
FAULT_EVENT = "camera_fault"


class ConfigError(ValueError):
    pass


def _ints(text: str, n: int, what: str) -> tuple[int, ...]:
    parts = re.split(r"[x,]", text.strip())
    try:
        vals = tuple(int(p) for p in parts)
    except ValueError:
        raise ConfigError(f"{what} must be {n} integers, got {text!r}") from None
    if len(vals) != n:
        raise ConfigError(f"{what} must be {n} integers, got {text!r}")
    return vals


def parse_size(text: str) -> tuple[int, int] | None:
    """'256' -> (256, 256); '320x240' -> (320, 240); '0' -> None (keep the crop's size)."""
    if text.strip() in ("0", "none", ""):
        return None
    if re.fullmatch(r"\d+", text.strip()):
        return (int(text), int(text))
    return _ints(text, 2, "--size")  # type: ignore[return-value]


@dataclass(frozen=True)
class ScheduledFault:
    mode: str
    start_s: float
    duration_s: float  # inf = until the end

    @classmethod
    def parse(cls, text: str) -> ScheduledFault:
        m = re.fullmatch(r"(\w+)@([\d.]+)(?:\+([\d.]+))?", text.strip())
        if not m or m.group(1) not in FAULTS:
            raise ConfigError(f"--sim-fault must be MODE@START[+DURATION] with MODE in {', '.join(FAULTS)}, "
                              f"got {text!r}")
        return cls(m.group(1), float(m.group(2)), float(m.group(3)) if m.group(3) else math.inf)


def build_parser():
    ap = base_parser(__doc__.splitlines()[0], "")
    ap.add_argument("--finger", required=True, choices=channels.FINGERS)
    ap.add_argument("--source", choices=("sim", "opencv"), default="sim")
    ap.add_argument("--rate", type=float, default=30.0, help="camera frame rate, Hz")
    g = ap.add_argument_group("OpenCV camera")
    g.add_argument("--device", default="0", help="camera index or path (/dev/videoN, or a video file)")
    g.add_argument("--width", type=int, default=0, help="capture width (0 = camera default)")
    g.add_argument("--height", type=int, default=0, help="capture height (0 = camera default)")
    g.add_argument("--exposure", type=float, default=None, help="manual exposure (driver units, e.g. -7)")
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
                        "0.59 ms at 256x256) but five sensor processes used no less CPU with it (docs/perf-tactile.md) "
                        "and costs ~115 MB and ~0.5 s start-up a process (auto: numba if installed)")
    g.add_argument("--cv-threads", type=int, default=1,
                   help="OpenCV worker threads (1: five sensors share the cores; more only adds spin-waiting)")
    g = ap.add_argument_group("simulated TacTip")
    g.add_argument("--seed", type=int, default=None, help="camera noise seed (default: from the clock)")
    g.add_argument("--sim-rings", type=int, default=8, help="pin rings: 8 -> 217 pins, 10 -> 331")
    g.add_argument("--sim-native", default="640x480", help="raw frame size WxH")
    g.add_argument("--sim-fault", action="append", default=[], metavar="MODE@START[+DURATION]",
                   help=f"scheduled camera fault, s after start; MODE one of {', '.join(FAULTS)} (repeatable)")
    return ap


def make_source(args, contact_fn) -> FrameSource:
    size = parse_size(args.size)
    crop = _ints(args.crop, 4, "--crop") if args.crop else None
    if args.source == "sim":
        w, h = _ints(args.sim_native, 2, "--sim-native")
        if args.sim_rings < 1 or w < 64 or h < 64:
            raise ConfigError("--sim-rings must be >= 1 and --sim-native at least 64x64")
        tip = TacTipConfig(rings=args.sim_rings).for_native(w, h)
        base = sim_preprocess_config(tip, size=size[0] if size else 256)
        pp = PreprocessConfig(crop=crop or (None if args.crop_size else base.crop), crop_size=args.crop_size,
                              size=size, mask=base.mask if args.mask is None else args.mask)
        fi = channels.FINGERS.index(args.finger)
        seed = args.seed if args.seed is not None else time.time_ns()
        rng = np.random.default_rng([seed, fi])
        return SimulatedCamera(TacTipRenderer(tip), Preprocess(pp), contact_fn, args.rate, rng,
                               name=f"sim:{args.finger}")
    pp = PreprocessConfig(crop=crop, crop_size=args.crop_size, size=size, mask=args.mask or 0.0)
    cfg = OpenCVConfig(device=args.device, width=args.width, height=args.height, fps=args.rate,
                       exposure=args.exposure, mjpg=not args.no_mjpg, discard=max(0, args.discard))
    return OpenCVCamera(cfg, Preprocess(pp))


class SimInputs:
    """This finger's contact from SIM_CONTACT, and camera faults from SIM_EVENT (bus thread)."""

    def __init__(self, finger: str) -> None:
        self.finger = finger
        self.index = channels.FINGERS.index(finger)
        self.contact: Contact = NO_CONTACT
        self.fault: str | None = None  # a fault asked for on the bus, until taken
        self.contacts = 0

    def on_contact(self, msg, _ch: str, _recv: int) -> None:
        self.contact = Contact.from_msg(msg.fingers[self.index])
        self.contacts += 1

    def on_event(self, msg, _ch: str, _recv: int) -> None:
        if msg.kind != FAULT_EVENT:
            return
        parts = msg.detail.split()
        if len(parts) == 2 and parts[0] in (self.finger, "all") and parts[1] in FAULTS:
            self.fault = parts[1]
        elif len(parts) != 2 or parts[1] not in FAULTS:
            log.warning("ignored camera_fault event with detail %r", msg.detail)


def preview_message(finger: int, image: np.ndarray, utime: int, side: int) -> msgs.tactile_preview_t:
    small = cv2.resize(image, (side, side), interpolation=cv2.INTER_AREA) if image.shape[0] != side else image
    ok, png = cv2.imencode(".png", small)
    m = msgs.tactile_preview_t()
    m.utime = utime
    m.finger = finger
    m.height, m.width = small.shape[:2]
    m.data = png.tobytes() if ok else b""
    m.size = len(m.data)
    return m


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    args.name = args.name or f"tactile_{args.finger}"
    setup_logging(args.log_level, args.name)
    finger = channels.FINGERS.index(args.finger)
    channel = channels.tactile_channel(args.finger)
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
        source = make_source(args, lambda: sim.contact)
    except (ConfigError, ValueError) as exc:
        log.error("bad configuration: %s", exc)
        return 2
    try:
        bus = Bus(args.lcm_url, name=args.name)
    except BusError as exc:
        log.error("%s", exc)
        return 1

    cv2.setNumThreads(max(1, args.cv_threads))
    stop = StopFlag().install()
    hb = Heartbeat(bus, args.name)
    sensor = TactileSensor(scfg)
    shear = ShearSensor()  # the pins' displacement field from the same frames (TACTILE_SHEAR_<FINGER>)
    shear_ch = channels.shear_channel(args.finger)
    reref = threading.Event()

    def on_reref(msg, _ch: str, _recv: int) -> None:
        if msg.finger in (-1, finger):
            reref.set()

    bus.subscribe(channels.TACTILE_REREFERENCE, msgs.tactile_rereference_t, on_reref)
    if args.source == "sim":
        bus.subscribe(channels.SIM_CONTACT, msgs.sim_contact_t, sim.on_contact, queue=200)
        bus.subscribe(channels.SIM_EVENT, msgs.sim_event_t, sim.on_event)
    hb.send()
    try:
        source.start()
    except (CameraError, ValueError) as exc:
        log.error("%s", exc)
        hb.set(msgs.heartbeat_t.FAULT, str(exc))
        bus.close()
        return 2
    bus.start_thread()
    log.info("%s: %s at %g Hz -> %s (SSIM %s)", args.finger, source.name, args.rate, channel,
             scfg.backend or default_backend())

    counters = hb.counters
    seq = 0
    t0 = time.monotonic()
    next_preview = 0.0
    preview_period = 1.0 / args.preview_hz if args.preview_hz > 0 else math.inf
    pub_times: deque[float] = deque()
    try:
        while not stop:
            now_s = time.monotonic()
            if isinstance(source, SimulatedCamera):
                apply_faults(source, sim, schedule, now_s - t0)
            if reref.is_set():
                reref.clear()
                sensor.request_reference()
                log.info("re-reference requested")
            frame = source.wait(0.02)
            now_s = time.monotonic()
            if frame is None:
                sensor.on_idle(now_s)
            else:
                reading = sensor.on_frame(frame.image, frame.utime, now_s)
                if reading is not None:
                    m = msgs.tactile_state_t()
                    m.utime = reading.utime
                    m.seq = seq
                    m.finger = finger
                    m.deformation = reading.deformation
                    m.ssim = reading.ssim
                    m.contact = reading.contact
                    m.reference_utime = reading.reference_utime
                    m.processing_us = max(0, min(2**31 - 1, now_utime() - reading.utime))
                    bus.publish(channel, m)
                    seq += 1
                    pub_times.append(now_s)
                    counters["processing_us"] = m.processing_us
                    sr = shear.on_reading(frame.image, reading.utime, reading.contact, sensor.deformation.reference,
                                          reading.reference_utime)
                    bus.publish(shear_ch, shear_message(finger, seq - 1, sr, reading.reference_utime,
                                                        now_utime() - reading.utime))
                    if now_s >= next_preview:
                        next_preview = now_s + preview_period
                        bus.publish(channels.preview_channel(finger),
                                    preview_message(finger, frame.image, frame.utime, args.preview_size))
            connected, err = source.status()
            if sensor.health == HEALTH_FAULT and err and err not in sensor.detail:
                sensor.detail = f"{sensor.detail} ({err})"
            while pub_times and pub_times[0] < now_s - 2.0:
                pub_times.popleft()
            counters.update(sensor.counters)
            counters.update(published=seq, captured=source.captured, reconnects=source.reconnects,
                            rate_mhz=int(len(pub_times) / 2.0 * 1000), connected=int(connected))
            state = HB_STATE[sensor.health]
            if state != hb.state or sensor.detail != hb.detail:
                if state != hb.state:
                    log.log(logging.WARNING if sensor.health == HEALTH_FAULT else logging.INFO,
                            "%s %s", sensor.health, sensor.detail)
                hb.set(state, sensor.detail)
            hb.poll()
    finally:
        hb.set(msgs.heartbeat_t.STOPPING, "stopping")
        source.stop()
        bus.close()
        log.info("stopped after %d readings", seq)
    return 0


def apply_faults(source: SimulatedCamera, sim: SimInputs, schedule: list[ScheduledFault], t: float) -> None:
    """The fault in force: a bus request (latest wins) or the schedule."""
    if sim.fault is not None:
        mode, sim.fault = sim.fault, None
        log.info("camera fault %s (SIM_EVENT)", mode)
        source.fault = mode
        return
    for f in schedule:
        active = f.start_s <= t < f.start_s + f.duration_s
        if active and source.fault != f.mode:
            log.info("camera fault %s (scheduled)", f.mode)
            source.fault = f.mode
        elif not active and source.fault == f.mode and t >= f.start_s + f.duration_s:
            log.info("camera fault %s ended", f.mode)
            source.fault = "none"


if __name__ == "__main__":
    sys.exit(main())
