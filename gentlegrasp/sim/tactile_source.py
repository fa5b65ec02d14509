"""The tactile sensor's simulated TacTip source: contact from SIM_CONTACT, camera faults by schedule or SIM_EVENT.

The simulated source renders the finger's contact from SIM_CONTACT. Its camera faults can be scheduled
(--sim-fault disconnected@3+2: from 3 s after start, for 2 s) or sent at run time on SIM_EVENT with kind
'camera_fault' and detail '<finger|all> <none|frozen|dark|disconnected>'.
"""

from __future__ import annotations

import logging
import math
import re
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp import ConfigError
from gentlegrasp.comms import channels
from gentlegrasp.comms.bus import Latest
from gentlegrasp.tactile.sensor_node import parse_ints, parse_size
from gentlegrasp.vision.camera import Preprocess, PreprocessConfig

from .camera import FAULTS, SimulatedCamera, sim_preprocess_config, sim_sensor_config
from .tactip import NO_CONTACT, Contact, TacTipConfig, TacTipRenderer

log = logging.getLogger("tactile_sensor")
FAULT_EVENT = "camera_fault"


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


def sim_source(args: Any, contact_fn: Any) -> SimulatedCamera:
    """The simulated TacTip the process's settings describe (procs.tactile_sensor.build_parser)."""
    size = parse_size(args.size)
    crop = parse_ints(args.crop, 4, "--crop") if args.crop else None
    w, h = parse_ints(args.sim_native, 2, "--sim-native")
    if args.sim_rings < 1 or w < 64 or h < 64:
        raise ConfigError("--sim-rings must be >= 1 and --sim-native at least 64x64")
    tip = TacTipConfig(rings=args.sim_rings).for_native(w, h)
    mask = 0.98 if args.mask is None else args.mask
    if args.sim_render == "sensor" and not crop and not args.crop_size and size and size[0] == size[1]:
        tip, pp = sim_sensor_config(tip, size=size[0], mask=mask)
    else:
        base = sim_preprocess_config(tip, size=size[0] if size else 256)
        pp = PreprocessConfig(crop=crop or (None if args.crop_size else base.crop), crop_size=args.crop_size,
                              size=size, mask=mask)
    fi = channels.FINGERS.index(args.finger)
    seed = args.seed if args.seed is not None else time.time_ns()
    rng = np.random.default_rng([seed, fi])
    return SimulatedCamera(TacTipRenderer(tip), Preprocess(pp), contact_fn, args.rate, rng,
                           name=f"sim:{args.finger}")


class SimInputs:
    """This finger's contact from SIM_CONTACT, and camera faults from SIM_EVENT (bus thread).

    SIM_CONTACT comes at 100 Hz for a 30 Hz camera: its newest bytes are kept and decoded when a frame
    asks for the contact (Latest's lazy tracking, which also counts and logs undecodable data)."""

    def __init__(self, finger: str) -> None:
        self.finger = finger
        self.index = channels.FINGERS.index(finger)
        self._contact: Contact = NO_CONTACT
        self._from: Any = None  # the SIM_CONTACT message _contact was taken from
        self._latest: Latest | None = None
        self.fault: str | None = None  # a fault asked for on the bus, until taken

    @property
    def contact(self) -> Contact:
        """This finger's contact in the newest SIM_CONTACT (none until the first)."""
        if self._latest is not None:
            msg, _ = self._latest.get(channels.SIM_CONTACT)
            if msg is not None and msg is not self._from:
                self._contact, self._from = Contact.from_msg(msg.fingers[self.index]), msg
        return self._contact

    @property
    def contacts(self) -> int:
        """SIM_CONTACT messages received."""
        return self._latest.counts.get(channels.SIM_CONTACT, 0) if self._latest is not None else 0

    def on_event(self, msg, _ch: str, _recv: int) -> None:
        if msg.kind != FAULT_EVENT:
            return
        parts = msg.detail.split()
        if len(parts) == 2 and parts[0] in (self.finger, "all") and parts[1] in FAULTS:
            self.fault = parts[1]
        elif len(parts) != 2 or parts[1] not in FAULTS:
            log.warning("ignored camera_fault event with detail %r", msg.detail)

    def subscribe(self, bus: Any) -> None:
        self._latest = Latest(bus).track(channels.SIM_CONTACT, msgs.sim_contact_t, lazy=True)
        bus.subscribe(channels.SIM_EVENT, msgs.sim_event_t, self.on_event)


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
