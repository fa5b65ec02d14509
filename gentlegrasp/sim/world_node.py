"""The simulated world's node: one thread that answers the SoftHand's serial requests first and steps the
physics at its rate, publishing what the simulated devices and the scoring need.

Serial requests are answered before anything else, even when physics runs behind; the bus is drained
once a step, not woken by each datagram (a wake-up per message would cost more than the step). The arm's
motion comes from SIM_ARM; the fingertip contacts go out on SIM_CONTACT, marker poses on SIM_MARKERS,
ground truth on SIM_OBJECT / SIM_EVENT. A machine too slow for real time runs the physics slower than the
clock (DutyCap), reported in the heartbeat, instead of taking a whole core.
"""

from __future__ import annotations

import logging
import math
import select
import sys
import time
from collections import deque
from typing import Any

import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp.arm.ur5 import pose_to_matrix
from gentlegrasp.comms.bus import now_utime
from gentlegrasp.comms.channels import HANDOVER_STATUS, SIM_ARM, SIM_CONTACT, SIM_EVENT, SIM_MARKERS, SIM_OBJECT
from gentlegrasp.node.runtime import DutyCap, Heartbeat, StopFlag

from .model import sim_model
from .objects import ObjectSpec
from .scene import NextOffer, Operator, SceneConfig, markers_in_camera
from .softhand_emulator import PtyServer, firmware_from_args
from .truth import sim_contact_msg, sim_event_msg, sim_object_msg
from .world import HandMotion, World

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


SLOW_SPEED = 0.95  # below this share of real time the world says it is degraded
STEP_SLACK_S = 0.0005  # how late a physics step may be (for a serial request to share its wake-up)


class SpeedMeter:
    """Simulated seconds per wall second over the last second: the figure the heartbeat reports."""

    def __init__(self) -> None:
        self.speed = 1.0
        self._wall = time.monotonic()
        self._sim = 0.0

    def step(self, now: float, dt: float) -> None:
        self._sim += dt
        if now - self._wall >= 1.0:
            self.speed = self._sim / (now - self._wall)
            self._wall, self._sim = now, 0.0


def run_world(bus: Any, args: Any, spec: ObjectSpec, hb: Heartbeat, stop: StopFlag) -> int:
    """The world on one bus until stopped. args: procs.sim_world's parsed command line."""
    hb.target_hz = args.rate  # physics steps a second of wall time: below it, the world runs slow
    model = sim_model(args.model)
    trial = [0]

    def new_trial(plant=None) -> tuple[World, Operator]:
        """A fresh object and operator; the same hand (behind the same pty) carries on."""
        trial[0] += 1
        w = World(spec, seed=args.seed * 1000 + trial[0], plant=plant, plant_params=model.plant, params=model.world)
        return w, Operator(SceneConfig())

    world, op = new_trial()
    try:
        fw = firmware_from_args(world.plant, args)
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
    tcp, speed = np.full(3, np.inf), 0.0  # where the arm's TCP is and how fast it moves (from SIM_ARM)
    truth, holds = world.object_truth(), False
    exposure = model.sensor.exposure_latency_s
    contact_queue: deque = deque()
    nxt = time.monotonic()
    cap = DutyCap(max(0.05, min(1.0, args.max_duty)))  # a slow machine runs the physics slow, not a core hot
    meter = SpeedMeter()
    rest_until = 0.0
    if not 0.05 <= args.max_duty <= 1.0:
        log.warning("--max-duty %g out of 0.05..1: using %g", args.max_duty, cap.duty)
    log.info("object %d %s, seed %d, model %s, pty %s", spec.id, spec.name, args.seed, model.name, args.pty_link)
    hb.set(HB.OK, f"object {spec.id} {spec.name}")
    while not stop:
        now = time.monotonic()
        # Serial requests are answered before anything else, even when physics runs behind. The bus is
        # drained once a step, not woken by each datagram: a wake-up per message would cost more than
        # the physics step.
        wake = max(nxt, rest_until)
        try:  # a step may wait STEP_SLACK_S for a serial request, so that both take one wake-up
            ready, _, _ = select.select([pty_fd], [], [], max(0.0, wake + STEP_SLACK_S - now))
        except InterruptedError:
            continue
        if ready:
            server.handle_readable()
        now = time.monotonic()
        if now < wake:
            continue
        if steps % 2 == 0:  # SIM_ARM comes at 125 Hz: every other step reads it in time
            bus.drain(200)
        # -- one physics step ------------------------------------------------------------------
        m = arm["msg"]
        motion = None  # None: the world keeps the hand's last motion (SIM_ARM comes at 125 Hz, steps at 1 kHz)
        if m is not None and m is not arm["used"]:
            motion, arm["used"] = HandMotion.from_tcp(m.tcp_pose, m.tcp_speed, m.tcp_accel), m
            tcp, speed = np.asarray(m.tcp_pose[:3]), math.hypot(*m.tcp_speed[:3])
        world.step(dt, motion)
        server.poll()
        steps += 1
        hb.events = steps
        nxt += dt
        if now - nxt > 0.05:  # far behind (a slow contact solve): slip rather than burst
            late += 1
            nxt = now + dt
        meter.step(now, dt)
        rest_until = cap.rest_until(now)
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
            hb.counters.update(steps=steps, late=late, trial=trial[0], object_state=truth.state,
                               speed_permille=int(round(1000 * meter.speed)), rested=cap.rests)
            if meter.speed < SLOW_SPEED:
                hb.set(HB.DEGRADED, f"physics at {meter.speed:.2f}x real time (machine busy)")
            elif hb.state == HB.DEGRADED:
                hb.set(HB.OK, f"object {spec.id} {spec.name}")
            hb.poll(u)
    server.close()
    return 0
