"""The ArUco tracker node: frames from a camera source through the Tracker, ARUCO_MARKERS and HANDOVER_TARGET out.

A missing camera or package is a FAULT heartbeat with the reason, retried every few seconds, never a crash
loop; a camera whose own settings cannot work (CameraConfigError) ends the run with code 2. The node
takes its bus and its frame source: a camera (vision.camera.FrameSource: start, wait, status, stop) or
the simulation's marker source (wait_s, frame; gentlegrasp.sim.marker_source), which the process shell
builds, so nothing here imports the simulation.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp import ConfigError
from gentlegrasp.comms.channels import ARM_STATE, ARUCO_MARKERS, HANDOVER_TARGET
from gentlegrasp.node.runtime import Heartbeat, StopFlag
from gentlegrasp.vision.aruco import CameraModel
from gentlegrasp.vision.calibration import load_calibration
from gentlegrasp.vision.camera import CameraConfigError

from . import geometry as ho
from .tracker import Tracker

log = logging.getLogger("aruco_tracker")
HB = msgs.heartbeat_t


def tracker_from_args(args: Any) -> tuple[Tracker, CameraModel]:
    """The Tracker the process's settings describe (procs.aruco_tracker.build_parser), and the pinhole model
    of its simulated camera; ConfigError or ValueError for bad settings."""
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
                      args.dz_cd, T_bc, args.dictionary, fcfg, arm, args.threshold_windows)
    return tracker, cam_model


class TrackerNode:
    """One tracker on one bus with one frame source: sim (the simulation's marker source) or cam (a camera)."""

    def __init__(self, bus: Any, tracker: Tracker, hb: Heartbeat, stop: StopFlag, *, rate: float, source_name: str,
                 device: str = "", sim: Any = None, cam: Any = None, calibrated: bool = False) -> None:
        self.bus, self.tracker, self.hb, self.stop = bus, tracker, hb, stop
        self.rate, self.source_name, self.device, self.calibrated = rate, source_name, device, calibrated
        self.sim, self.cam = sim, cam
        arm = tracker.arm
        if arm is not None:
            bus.subscribe(ARM_STATE, msgs.arm_state_t, lambda m, _c, _t: arm.add(m.utime, m.tcp_pose[:3]))

    def _fail(self, msg: str) -> int:
        log.error("%s", msg)
        self.hb.set(HB.FAULT, msg)
        return 2

    def run(self) -> int:
        """Frames until stopped: 0, or 2 when the camera's settings cannot work."""
        bus, hb, stop, tracker, sim, cam = self.bus, self.hb, self.stop, self.tracker, self.sim, self.cam
        started = cam is None
        next_try = 0.0
        last_logged = ""
        period = 1.0 / self.rate
        next_frame = 0.0
        log.info("aruco tracker: source %s, markers A=%d C=%d, %.3f m, BD offsets dy_AB %.3f dz_AB %.3f dz_CD %.3f",
                 self.source_name, tracker.ids["A"], tracker.ids["C"], tracker.length, tracker.dy_ab, tracker.dz_ab,
                 tracker.dz_cd)
        hb.set(HB.STARTING, f"source {self.source_name}")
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
                        if getattr(cam, "K", None) is not None and not self.calibrated:
                            tracker.K, tracker.dist = cam.K, cam.dist  # RealSense factory intrinsics
                        hb.set(HB.STARTING, f"camera {cam.name} open, waiting for its first frame")
                        log.info("camera %s open", cam.name)
                    except CameraConfigError as exc:  # the camera's own settings: retrying cannot help
                        return self._fail(f"camera {self.source_name}: {exc}")
                    except Exception as exc:  # CameraError, or a driver exception: report, retry later
                        msg = f"camera {self.source_name}:{self.device}: {exc}"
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
