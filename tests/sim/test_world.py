"""World: object states and events, load model (palm, fingertips, friction, slip, fall), determinism."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp.sim.contact import Placement
from gentlegrasp.sim.objects import ObjectSpec, object_by_id
from gentlegrasp.sim.truth import sim_contact_msg, sim_event_msg, sim_object_msg
from gentlegrasp.sim.world import (
    DEPOSITED,
    DROPPED,
    FALLING,
    IN_HAND,
    ON_OPERATOR,
    SLIPPING,
    HandMotion,
    WorldParams,
)
from gentlegrasp.sim.world import World as _World

FAST = WorldParams(dt_s=0.002)  # 2 ms lockstep keeps the tests quick; the plant still substeps at 1 ms


def World(spec: ObjectSpec, seed: int = 0) -> _World:  # noqa: N802 - stands in for the class
    return _World(spec, seed=seed, params=FAST)


BIN_ABOVE = (0.25, -0.50, 0.30)  # the executive's bin pose (palm down there)
AWAY = (0.60, 0.20, 0.30)


def cylinder(mass_g: float, friction: float, d: float = 40.0, length: float = 120.0) -> ObjectSpec:
    return ObjectSpec(id=101, name="test cylinder", category="rigid", shape="cylinder", size=(d, length),
                      mass_g=mass_g, stiffness_n_per_mm=1000.0, friction=friction)


def grasp(world: World, target_mm: float = 2.5, dt: float = 0.002) -> float:
    """A stand-in for the controller: close until the fingers on the object average target_mm of skin
    indentation, then hold that reference. Returns the reference."""
    plant, c = world.plant, world.contact
    plant.activate(True)
    ref = 0.0
    for _ in range(2000):
        ind = c.skin_indentation_mm(plant.finger_closure)
        on = c.object_touch(plant.finger_closure)
        if on.any() and ind[on].mean() >= target_mm:
            break
        ref = min(19000.0, ref + 12000.0 * dt)
        plant.set_reference(ref)
        world.step(dt)
    world.step(0.3)
    return ref


def turn(world: World, angle: float, seconds: float, position=(0.40, -0.25, 0.35), dt: float = 0.002) -> None:
    """Turn the hand about world x from palm up to `angle`, smoothly, then keep it there."""
    n = int(round(seconds / dt))
    for k in range(1, n + 1):
        a = angle * (0.5 - 0.5 * math.cos(math.pi * k / n))
        world.step(dt, HandMotion.turned_about_x(a, position))


def test_object_starts_with_operator_then_rests_on_the_open_palm() -> None:
    w = World(object_by_id(28), seed=1)
    assert w.state == ON_OPERATOR and not w.in_hand
    w.place_in_hand()
    w.step(0.5)
    t = w.object_truth()
    assert w.state == IN_HAND and t.slip_mm == 0.0 and t.total_force_n == 0.0
    assert t.palm_force_n == pytest.approx(w.spec.mass_kg * 9.81, rel=0.02)  # the palm carries it
    assert t.delta_mm < 0.0  # pressed (slightly) into the palm
    assert [e.kind for e in w.events] == ["placed"]
    with pytest.raises(RuntimeError):
        w.place_in_hand()


def test_open_hand_turned_over_the_bin_deposits_elsewhere_drops() -> None:
    for pos, final in ((BIN_ABOVE, DEPOSITED), (AWAY, DROPPED)):
        w = World(object_by_id(28), seed=2)
        w.place_in_hand()
        w.step(0.1, HandMotion(position_m=np.array(pos)))
        turn(w, math.pi, 1.0, pos)
        w.step(1.0)
        assert w.state == final
        kinds = [e.kind for e in w.events]
        assert kinds[0] == "placed" and "falling" in kinds
        assert kinds[-1] == ("deposited" if final == DEPOSITED else "dropped")
        assert w.object_truth().position_m[2] < 0.1


def test_tilted_open_palm_object_slides_off() -> None:
    """Friction on the palm only: beyond atan(mu_palm) the object slides off."""
    w = World(object_by_id(2), seed=3)
    w.place_in_hand()
    turn(w, math.radians(20), 0.3)
    w.step(0.3)
    assert w.state == IN_HAND and w.slip_mm == 0.0
    turn(w, math.radians(60), 0.3)
    w.step(1.0)
    assert w.state in (FALLING, DROPPED) and w.slip_mm > 10


def test_gentle_grasp_holds_through_the_turn_and_reads_the_load() -> None:
    w = World(object_by_id(28), seed=4)
    w.place_in_hand()
    grasp(w)
    t0 = w.object_truth()
    assert t0.grip_margin_n > 0 and t0.total_force_n > 2.0
    turn(w, math.pi, 2.0)
    w.step(0.5)
    t1 = w.object_truth()
    assert w.state == IN_HAND and t1.grip_margin_n > 0
    assert t1.load_n[2] == pytest.approx(w.spec.mass_kg * 9.81, rel=0.01)  # palm down: load away from the palm


def test_palm_down_weight_loads_the_fingertips() -> None:
    """Same grip reference: palm-down, a heavy object's weight comes onto the fingertips (normal force
    and skin shear, what the tactile sensors see); a light one stays pressed against the palm."""
    res = {}
    for mass in (20.0, 600.0):
        spec = dataclasses.replace(object_by_id(28), mass_g=mass, friction=1.2)
        w = World(spec, seed=5)
        w.place_in_hand(Placement.nominal(spec))
        grasp(w)
        f0 = w.object_truth().total_force_n
        turn(w, math.pi, 1.5)
        w.step(0.5)
        t = w.object_truth()
        shear = max(math.hypot(f.shear_x, f.shear_y) for f in w.finger_contacts())
        res[mass] = (t.total_force_n - f0, shear, t.palm_force_n)
        assert w.in_hand
    assert res[20.0][2] > 0.5 and res[600.0][2] < 0.05  # light: still on the palm; heavy: hangs on the tips
    assert res[600.0][0] > res[20.0][0] + 0.1  # more normal force on the tips
    assert res[600.0][1] > 0.3 and res[20.0][1] < 0.05  # skin shear from the weight


def test_slips_when_friction_is_below_the_load() -> None:
    """A cylinder across the palm, turned so gravity runs along its axis: friction alone holds it."""
    out = {}
    for friction in (0.08, 1.2):
        w = World(cylinder(150.0, friction), seed=6)
        w.place_in_hand(Placement(0.0, 0.0, 0.0))
        grasp(w)
        t = w.object_truth()
        capacity = friction * (t.total_force_n + t.palm_force_n)
        turn(w, math.pi / 2, 0.8)
        w.step(1.0)
        out[friction] = (w.state, w.slip_mm, capacity, [e.kind for e in w.events])
    weight = 0.150 * 9.81
    state, slip, capacity, kinds = out[0.08]
    assert capacity < weight
    assert state in (FALLING, DROPPED) and slip > 10 and "slip" in kinds
    state, slip, capacity, kinds = out[1.2]
    assert capacity > weight
    assert state == IN_HAND and slip < 1.0


def test_slipping_state_and_margin_sign() -> None:
    w = World(cylinder(150.0, 0.08), seed=7)
    w.place_in_hand(Placement(0.0, 0.0, 0.0))
    grasp(w)
    assert w.object_truth().grip_margin_n > 0
    seen = set()
    for k in range(200):
        w.step(0.002, HandMotion.turned_about_x(min(1.0, k / 100) * math.pi / 2))
        seen.add(w.state)
        if w.state == SLIPPING:
            assert w.object_truth().grip_margin_n < 0 or w._slip_speed > 0
    assert SLIPPING in seen


def test_deterministic_same_seed_same_trajectory() -> None:
    def run(seed: int) -> list[tuple]:
        w = World(object_by_id(31), seed=seed)
        pl = w.place_in_hand()
        out = [(pl.x_mm, pl.y_mm, pl.yaw_deg)]
        w.plant.activate(True)
        for k in range(600):
            w.plant.set_reference(min(19000, 40 * k))
            w.step(0.002, HandMotion.turned_about_x(math.pi * max(0.0, (k - 300) / 300)))
            if k % 20 == 0:
                t = w.object_truth()
                out.append((w.state, *t.position_m.round(9), t.slip_mm, *w.plant.encoders(), *w.plant.currents_ma(),
                            *(round(f.indentation_mm, 9) for f in w.finger_contacts())))
        return out

    a, b, c = run(11), run(11), run(12)
    assert a == b
    assert a[0] != c[0]


def test_truth_messages_fill_and_encode() -> None:
    w = World(object_by_id(22), seed=8)
    w.place_in_hand()
    grasp(w)
    m = sim_contact_msg(w, 123)
    m2 = msgs.sim_contact_t.decode(m.encode())
    assert m2.utime == 123 and any(f.in_contact for f in m2.fingers)
    assert all(-1 <= f.contact_x <= 1 and -1 <= f.contact_y <= 1 for f in m2.fingers)
    o = msgs.sim_object_t.decode(sim_object_msg(w, 124).encode())
    assert o.state == msgs.sim_object_t.IN_HAND and o.object_id == 22 and o.total_force_n > 0
    assert abs(sum(q * q for q in o.quaternion) - 1) < 1e-9
    e = msgs.sim_event_t.decode(sim_event_msg(w.events[0], 125).encode())
    assert e.kind == "placed" and e.object_id == 22


def test_from_tcp_matches_executive_convention() -> None:
    up = HandMotion.from_tcp([0.4, -0.25, 0.35, 0.0, 0.0, 0.0])
    down = HandMotion.from_tcp([0.25, -0.5, 0.3, math.pi, 0.0, 0.0])
    g = np.array([0.0, 0.0, -9.81])
    assert (up.rotation.T @ g)[2] == pytest.approx(-9.81)  # palm up: gravity into the palm
    assert (down.rotation.T @ g)[2] == pytest.approx(9.81)  # palm down: away from the palm
