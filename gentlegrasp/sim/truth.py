"""Fill the simulation ground-truth messages (SIM_CONTACT, SIM_OBJECT, SIM_EVENT) from a World.

Pure: no bus. The live world process calls these and publishes the result.
"""

from __future__ import annotations

import gentlegrasp_msgs as msgs

from .world import World, WorldEvent


def sim_contact_msg(world: World, utime: int) -> msgs.sim_contact_t:
    m = msgs.sim_contact_t()
    m.utime = int(utime)
    for i, fc in enumerate(world.finger_contacts()):
        f = msgs.sim_finger_contact_t()
        f.in_contact = bool(fc.in_contact)
        f.indentation_mm = float(fc.indentation_mm)
        f.contact_x = float(fc.contact_x)
        f.contact_y = float(fc.contact_y)
        f.shear_x = float(fc.shear_x)
        f.shear_y = float(fc.shear_y)
        f.force_n = float(fc.force_n)
        f.closure = float(fc.closure)
        m.fingers[i] = f
    return m


def sim_object_msg(world: World, utime: int) -> msgs.sim_object_t:
    t = world.object_truth()
    m = msgs.sim_object_t()
    m.utime = int(utime)
    m.object_id = int(t.object_id)
    m.name = t.name
    m.state = int(t.state)
    m.position = [float(v) for v in t.position_m]
    m.quaternion = [float(v) for v in t.quaternion]
    m.grip_margin_n = float(t.grip_margin_n)
    m.slip_mm = float(t.slip_mm)
    m.total_force_n = float(t.total_force_n)
    return m


def sim_event_msg(event: WorldEvent, utime: int) -> msgs.sim_event_t:
    m = msgs.sim_event_t()
    m.utime = int(utime)
    m.kind = event.kind
    m.object_id = int(event.object_id)
    m.detail = event.detail
    return m
