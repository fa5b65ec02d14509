"""The tactile sensor node: one fingertip camera -> Delta = 1 - SSIM on TACTILE_<FINGER> at the camera rate.

The loop takes each new frame of its source once, checks it (frozen, dark), computes Delta against the
reference frame (gentlegrasp.tactile.sensor.TactileSensor says how the reference is taken) and
publishes tactile_state_t with the frame's capture utime, and a small preview image now and then. The
reference is retaken on a TACTILE_REREFERENCE request for this finger (or -1, all). A lost, frozen or
dark camera is a FAULT in the heartbeat with the reason, and nothing is published until good frames
come back. The node takes its bus and its frame source (an OpenCV camera, or the simulated TacTip the
process shell builds from gentlegrasp.sim); the bus is drained by this loop between frames (no bus
thread): re-reference requests wait at most one frame wait (20 ms).
"""

from __future__ import annotations

import logging
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp import ConfigError
from gentlegrasp.comms import channels
from gentlegrasp.comms.bus import now_utime
from gentlegrasp.node.runtime import Heartbeat, StopFlag
from gentlegrasp.vision.camera import CameraError, FrameSource, OpenCVCamera, OpenCVConfig, Preprocess, PreprocessConfig

from .sensor import HEALTH_DEGRADED, HEALTH_FAULT, HEALTH_OK, HEALTH_STARTING, TactileSensor
from .shear import ShearSensor, shear_message
from .ssim import default_backend

log = logging.getLogger("tactile_sensor")
HB_STATE = {HEALTH_STARTING: msgs.heartbeat_t.STARTING, HEALTH_OK: msgs.heartbeat_t.OK,
            HEALTH_DEGRADED: msgs.heartbeat_t.DEGRADED, HEALTH_FAULT: msgs.heartbeat_t.FAULT}


def parse_ints(text: str, n: int, what: str) -> tuple[int, ...]:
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
    return parse_ints(text, 2, "--size")  # type: ignore[return-value]


def opencv_source(args: Any) -> FrameSource:
    """The OpenCV camera the process's settings describe (procs.tactile_sensor.build_parser)."""
    size = parse_size(args.size)
    crop = parse_ints(args.crop, 4, "--crop") if args.crop else None
    pp = PreprocessConfig(crop=crop, crop_size=args.crop_size, size=size, mask=args.mask or 0.0)
    cfg = OpenCVConfig(device=args.device, width=args.width, height=args.height, fps=args.rate,
                       exposure=args.exposure, white_balance=args.white_balance, require_locked=True,
                       mjpg=not args.no_mjpg, discard=max(0, args.discard))
    return OpenCVCamera(cfg, Preprocess(pp))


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


class SensorNode:
    """One fingertip's sensor on one bus with one frame source."""

    def __init__(self, bus: Any, source: FrameSource, sensor: TactileSensor, finger: str, hb: Heartbeat,
                 stop: StopFlag, *, rate: float, preview_hz: float, preview_size: int,
                 shear: ShearSensor | None = None) -> None:
        self.bus, self.source, self.sensor, self.hb, self.stop = bus, source, sensor, hb, stop
        self.finger_name = finger
        self.finger = channels.FINGERS.index(finger)
        self.channel = channels.tactile_channel(finger)
        self.rate, self.preview_hz, self.preview_size = rate, preview_hz, preview_size
        self.shear = shear  # the pins' displacement field from the same frames, when given
        self.shear_channel = channels.shear_channel(finger)
        self.reref = threading.Event()
        bus.subscribe(channels.TACTILE_REREFERENCE, msgs.tactile_rereference_t, self._on_reref)

    def _on_reref(self, msg: Any, _ch: str, _recv: int) -> None:
        if msg.finger in (-1, self.finger):
            self.reref.set()

    def run(self, before_frame: Callable[[float], None] | None = None) -> int:
        """Frames until stopped: 0, or 2 when the camera cannot start. before_frame(t) runs first in every
        turn of the loop, t seconds after the start (the simulated camera's faults)."""
        bus, hb, sensor, source, stop = self.bus, self.hb, self.sensor, self.source, self.stop
        finger, channel, args_rate = self.finger, self.channel, self.rate
        hb.send()
        try:
            source.start()
        except (CameraError, ValueError) as exc:
            log.error("%s", exc)
            hb.set(msgs.heartbeat_t.FAULT, str(exc))
            bus.close()
            return 2
        log.info("%s: %s at %g Hz -> %s (SSIM %s)", self.finger_name, source.name, args_rate, channel,
                 sensor.config.backend or default_backend())
        counters = hb.counters
        seq = 0
        t0 = time.monotonic()
        next_preview = 0.0
        preview_period = 1.0 / self.preview_hz if self.preview_hz > 0 else math.inf
        pub_times: deque[float] = deque()
        try:
            while not stop:
                now_s = time.monotonic()
                if before_frame is not None:
                    before_frame(now_s - t0)
                if self.reref.is_set():
                    self.reref.clear()
                    sensor.request_reference()
                    log.info("re-reference requested")
                bus.drain()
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
                        hb.events = seq
                        pub_times.append(now_s)
                        counters["processing_us"] = m.processing_us
                        if self.shear is not None:
                            sr = self.shear.on_reading(frame.image, reading.utime, reading.contact,
                                                       sensor.deformation.reference, reading.reference_utime)
                            bus.publish(self.shear_channel, shear_message(finger, seq - 1, sr, reading.reference_utime,
                                                                          now_utime() - reading.utime))
                        if now_s >= next_preview:
                            next_preview = now_s + preview_period
                            bus.publish(channels.preview_channel(finger),
                                        preview_message(finger, frame.image, frame.utime, self.preview_size))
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
