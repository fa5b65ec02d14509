"""Simulated world: owns the physics and stands behind the hardware interfaces.

The SoftHand plant answers the real qbrobotics protocol on a pseudo-terminal (the hand driver's
port); the object sits in the operator's hand until the robot hand arrives; the arm's motion comes
from the emulated UR controller (SIM_ARM); the fingertip contact states go out on SIM_CONTACT for
the simulated TacTip sources, marker poses on SIM_MARKERS for the simulated camera, and ground
truth on SIM_OBJECT / SIM_EVENT for scoring. One thread: select on the pty and the bus until the
next 1 kHz physics step.
"""

from __future__ import annotations

import logging
import select
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a script: this checkout, not whatever gentlegrasp is installed
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import gentlegrasp_msgs as msgs
from gentlegrasp.bus import Bus, BusError, now_utime
from gentlegrasp.channels import HANDOVER_STATUS, SIM_ARM, SIM_CONTACT, SIM_EVENT, SIM_MARKERS, SIM_OBJECT
from gentlegrasp.runtime import Heartbeat, StopFlag, base_parser, setup_logging
from gentlegrasp.sim.model import MODELS, sim_model
from gentlegrasp.sim.objects import ObjectSpecError, load_objects, object_by_id
from gentlegrasp.sim.scene import NextOffer, Operator, SceneConfig, markers_in_camera
from gentlegrasp.sim.softhand_emulator import Firmware, PtyServer
from gentlegrasp.sim.truth import sim_contact_msg, sim_event_msg, sim_object_msg
from gentlegrasp.sim.world import HandMotion, World
from gentlegrasp.ur5 import pose_to_matrix

log = logging.getLogger("sim_world")
HB = msgs.heartbeat_t
S = msgs.handover_status_t


class Every:
    """True once per period of simulated time."""

    def __init__(self, hz: float) -> None:
        self.period, self.next = 1.0 / hz, 0.0

    def due(self, t: float) -> bool:
        if t + 1e-12 >= self.next:
            self.next = max(self.next + self.period, t)
            return True
        return False


def main(argv: list[str] | None = None) -> int:
    ap = base_parser(__doc__, "sim_world")
    ap.add_argument("--pty-link", required=True, help="symlink for the SoftHand pty (the driver's --port)")
    ap.add_argument("--object", type=int, default=20, help="object ID (gentlegrasp/data/objects.toml)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--model", choices=sorted(MODELS), default="ideal",
                    help="simulation model (gentlegrasp.sim.model); calibrated also delays SIM_CONTACT by the "
                         "cameras' exposure latency")
    ap.add_argument("--rate", type=float, default=1000.0, help="physics step rate, Hz")
    ap.add_argument("--contact-rate", type=float, default=200.0, help="SIM_CONTACT rate, Hz")
    ap.add_argument("--markers-rate", type=float, default=60.0, help="SIM_MARKERS rate, Hz")
    ap.add_argument("--object-rate", type=float, default=50.0, help="SIM_OBJECT rate, Hz")
    ap.add_argument("--next-trial-s", type=float, default=2.0,
                    help="after a handover ends, offer the next object this much later (0 = never)")
    args = ap.parse_args(argv)
    setup_logging(args.log_level, args.name)
    stop = StopFlag().install()
    try:
        specs = load_objects()
        spec = object_by_id(args.object, specs)
    except (ObjectSpecError, KeyError, ValueError) as exc:
        print(f"sim_world: {exc}", file=sys.stderr)
        return 2
    try:
        bus = Bus(args.lcm_url, name=args.name)
    except BusError as exc:
        print(exc, file=sys.stderr)
        return 2
    hb = Heartbeat(bus, args.name)
    model = sim_model(args.model)
    trial = [0]

    def new_trial(plant=None) -> tuple[World, Operator]:
        """A fresh object and operator; the same hand (behind the same pty) carries on."""
        trial[0] += 1
        w = World(spec, seed=args.seed * 1000 + trial[0], plant=plant, plant_params=model.plant, params=model.world)
        return w, Operator(SceneConfig())

    world, op = new_trial()
    fw = Firmware(world.plant)
    try:
        server = PtyServer(fw, args.pty_link)
    except (ValueError, OSError) as exc:
        print(f"sim_world: cannot create the SoftHand pty at {args.pty_link}: {exc}", file=sys.stderr)
        return 2
    arm: dict = {"msg": None, "used": None}
    offer = NextOffer(args.next_trial_s)
    bus.subscribe(SIM_ARM, msgs.sim_arm_t, lambda m, c, t: arm.__setitem__("msg", m))

    def on_status(m: msgs.handover_status_t, _c: str, _t: int) -> None:
        offer.on_status(m.phase in (S.DONE, S.ABORTED), time.monotonic())

    bus.subscribe(HANDOVER_STATUS, msgs.handover_status_t, on_status)
    dt = 1.0 / args.rate
    contact_tick, marker_tick, object_tick = Every(args.contact_rate), Every(args.markers_rate), Every(
        args.object_rate)
    pty_fd = server.fileno()
    steps = late = 0
    truth, holds = world.object_truth(), False
    exposure = model.sensor.exposure_latency_s
    contact_queue: deque = deque()
    nxt = time.monotonic()
    log.info("object %d %s, seed %d, model %s, pty %s", spec.id, spec.name, args.seed, model.name, args.pty_link)
    hb.set(HB.OK, f"object {spec.id} {spec.name}")
    while not stop:
        now = time.monotonic()
        # Serial requests are answered before anything else, even when physics runs behind. The bus is
        # drained once a step, not woken by each datagram (a wake-up per message cost more than the
        # physics when every process heard the 1 kHz hand loop; that now has its own group).
        try:
            ready, _, _ = select.select([pty_fd], [], [], max(0.0, nxt - now))
        except InterruptedError:
            continue
        if ready:
            server.handle_readable()
        now = time.monotonic()
        if now < nxt:
            continue
        bus.drain(200)
        # -- one physics step ------------------------------------------------------------------
        m = arm["msg"]
        motion = None  # None: the world keeps the hand's last motion (SIM_ARM comes at 125 Hz, steps at 1 kHz)
        if m is not None and m is not arm["used"]:
            motion, arm["used"] = HandMotion.from_tcp(m.tcp_pose, m.tcp_speed, m.tcp_accel), m
        world.step(dt, motion)
        fw.poll()
        steps += 1
        nxt += dt
        if now - nxt > 0.05:  # far behind (a slow contact solve): slip rather than burst
            late += 1
            nxt = now + dt
        tcp = np.asarray(m.tcp_pose[:3]) if m is not None else np.full(3, np.inf)
        speed = float(np.linalg.norm(m.tcp_speed[:3])) if m is not None else 0.0
        u = now_utime()
        t = world.time_s
        if object_tick.due(t):  # ground truth (and what the operator feels) at the object rate
            truth = world.object_truth()
            holds = world.in_hand and truth.total_force_n > 0 and truth.grip_margin_n > 0
            bus.publish(SIM_OBJECT, sim_object_msg(world, u))
        if op.step(dt, tcp, speed, holds) == "place":
            world.place_in_hand(handover=True)
        for ev in world.pop_events():
            bus.publish(SIM_EVENT, sim_event_msg(ev, u))
            log.info("event %s %s", ev.kind, ev.detail)
        if contact_tick.due(t):
            if exposure > 0:  # what a camera shows is that old when its frame is read out
                contact_queue.append((t, sim_contact_msg(world, u)))
                while len(contact_queue) > 1 and contact_queue[1][0] <= t - exposure + 1e-9:
                    contact_queue.popleft()
                bus.publish(SIM_CONTACT, contact_queue[0][1])
            else:
                bus.publish(SIM_CONTACT, sim_contact_msg(world, u))
        if marker_tick.due(t):
            mk = msgs.sim_markers_t()
            mk.utime = u
            if m is not None:
                Ta, Tc = markers_in_camera(pose_to_matrix(m.tcp_pose), op)
                mk.T_camera_a, mk.T_camera_c = Ta.ravel().tolist(), Tc.ravel().tolist()
                mk.a_visible, mk.c_visible = True, True
            bus.publish(SIM_MARKERS, mk)
        if offer.due(time.monotonic()):
            world, op = new_trial(world.plant)
            arm["used"] = None  # the new world starts from rest: give it the arm's motion at its first step
            for tick in (contact_tick, marker_tick, object_tick):  # the new world's clock starts at 0
                tick.next = 0.0
            contact_queue.clear()
            log.info("trial %d: new object offered", trial[0])
        if steps % 250 == 0:
            hb.counters.update(steps=steps, late=late, trial=trial[0], object_state=truth.state)
            hb.poll(u)
    server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
