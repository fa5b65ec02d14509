"""The simulated sensor's inputs: the finger's contact from the newest SIM_CONTACT, decoded when a frame
asks for it; bad data is counted and the last good contact kept."""

from __future__ import annotations

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels
from gentlegrasp.comms.bus import Bus
from gentlegrasp.sim.tactile_source import SimInputs
from gentlegrasp.sim.tactip import NO_CONTACT


def contact_msg(index: int, indentation_mm: float) -> msgs.sim_contact_t:
    m = msgs.sim_contact_t()
    for i in range(len(channels.FINGERS)):
        f = msgs.sim_finger_contact_t()
        if i == index:
            f.in_contact, f.indentation_mm, f.contact_x, f.contact_y = True, indentation_mm, 0.2, -0.1
        m.fingers[i] = f
    return m


def test_the_newest_contact_of_this_finger_is_rendered() -> None:
    bus = Bus("memq://")
    sim = SimInputs("middle")
    sim.subscribe(bus)
    assert sim.contact == NO_CONTACT and sim.contacts == 0
    idx = channels.FINGERS.index("middle")
    for mm in (0.5, 1.0, 1.5):
        bus.publish(channels.SIM_CONTACT, contact_msg(idx, mm))
    bus.drain()
    c = sim.contact
    assert c.indentation_mm == 1.5 and (c.x, c.y) == (0.2, -0.1)
    assert sim.contacts == 3
    bus.publish(channels.SIM_CONTACT, contact_msg(idx + 1, 2.0))  # another finger pressed, this one free
    bus.drain()
    assert sim.contact == NO_CONTACT


def test_undecodable_contact_data_is_counted_and_the_last_good_contact_kept() -> None:
    bus = Bus("memq://")
    sim = SimInputs("thumb")
    sim.subscribe(bus)
    bus.publish(channels.SIM_CONTACT, contact_msg(0, 0.8))
    bus.drain()
    assert sim.contact.indentation_mm == 0.8
    bus.publish_raw(channels.SIM_CONTACT, b"\x00garbage")
    bus.drain()
    assert sim.contact.indentation_mm == 0.8
    assert bus.stats[channels.SIM_CONTACT].undecodable == 1
