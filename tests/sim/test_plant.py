"""SoftHand plant: speed limit, no jump on activate, clipping, link equilibrium, current behaviour."""

from __future__ import annotations

import numpy as np
import pytest

from gentlegrasp.sim.plant import (
    ContactModel,
    NoObject,
    ScriptedObject,
    SoftHandParams,
    SoftHandPlant,
    solve_link_equilibrium,
)


def run(plant: SoftHandPlant, seconds: float, dt: float = 0.002) -> int:
    """Step for `seconds`; return the peak motor current seen."""
    peak = 0
    for _ in range(int(round(seconds / dt))):
        plant.step(dt)
        peak = max(peak, plant.currents_ma()[0])
    return peak


def test_contact_models_satisfy_protocol() -> None:
    assert isinstance(NoObject(), ContactModel)
    assert isinstance(ScriptedObject([0.5] * 5), ContactModel)


def test_speed_limit_full_closure_takes_about_a_second() -> None:
    plant = SoftHandPlant()
    plant.activate(True)
    plant.set_reference(19000)
    run(plant, 0.5)
    # Half a second in, the hand is about half closed: the speed limit, not the position gain, rules.
    assert 0.40 < plant.motor_closure < 0.55
    run(plant, 0.3)
    assert plant.motor_position < 19000 - 1000
    run(plant, 0.6)
    assert plant.encoders()[0] == 19000
    # Never faster than the limit on any step.
    plant2 = SoftHandPlant()
    plant2.activate(True)
    plant2.set_reference(19000)
    prev = plant2.motor_position
    for _ in range(200):
        plant2.step(0.005)
        assert plant2.motor_position - prev <= plant2.params.max_speed_ticks_s * 0.005 + 1e-6
        prev = plant2.motor_position


def test_activate_sets_reference_to_position_no_jump() -> None:
    plant = SoftHandPlant()
    plant.activate(True)
    plant.set_reference(8000)
    run(plant, 1.0)
    pos = plant.motor_position
    plant.activate(False)
    plant.set_reference(19000)  # a stale reference written while off
    run(plant, 0.2)
    assert plant.motor_position == pytest.approx(pos)  # off: does not move
    assert plant.currents_ma()[0] == 0
    plant.activate(True)
    assert plant.reference == pytest.approx(pos)
    run(plant, 0.2)
    assert abs(plant.motor_position - pos) < 1.0


def test_reference_clipped_to_range() -> None:
    plant = SoftHandPlant()
    plant.set_reference(25000)
    assert plant.reference == 19000
    plant.set_reference(-5)
    assert plant.reference == 0


def test_free_fingers_follow_motor_blocked_fingers_stretch_links() -> None:
    obj = ScriptedObject([None, 0.5, 0.5, None, None], stiffness_n_per_mm=5.0)
    plant = SoftHandPlant(contact=obj)
    plant.activate(True)
    plant.set_reference(0.7 * 19000)
    run(plant, 1.5)
    q, f = plant.finger_closure, plant.finger_force
    assert q[3] == pytest.approx(0.7) and f[3] == 0.0  # free ring finger follows the motor
    assert 0.5 < q[1] < 0.52  # index blocked just past contact
    # Force balance through the link: k (s - q) = F.
    k = plant.params.link_stiffness_n
    assert f[1] == pytest.approx(k * (0.7 - q[1]), rel=1e-6)
    assert f[1] == pytest.approx(obj.finger_forces(q)[1], rel=1e-6)


def test_force_grows_monotonically_with_closure() -> None:
    obj = ScriptedObject([0.45] * 5, stiffness_n_per_mm=3.0)
    p = SoftHandParams()
    forces = []
    for s in np.linspace(0.3, 1.0, 30):
        _, f = solve_link_equilibrium(np.minimum(1.0, p.synergy_arr * s), p.link_stiffness_n, obj)
        forces.append(f.sum())
    assert forces[0] == 0.0
    assert np.all(np.diff(forces) >= 0.0)
    assert forces[-1] > 50.0


def test_current_rises_with_load() -> None:
    currents = []
    for past_contact in (0.0, 0.03, 0.06, 0.12):
        plant = SoftHandPlant(contact=ScriptedObject([0.5] * 5, stiffness_n_per_mm=3.0))
        plant.activate(True)
        plant.set_reference((0.5 + past_contact) * 19000)
        run(plant, 1.5)
        currents.append(plant.currents_ma()[0])
    assert all(b > a for a, b in zip(currents, currents[1:], strict=False)), currents


def test_current_rises_near_full_closure_and_no_load_current_small() -> None:
    plant = SoftHandPlant()
    plant.activate(True)
    plant.set_reference(19000)
    at = {}
    for _ in range(700):
        plant.step(0.002)
        at[round(plant.motor_closure, 2)] = plant.currents_ma()[0]
    mid = max(v for k, v in at.items() if 0.2 <= k <= 0.5)
    assert mid < 80  # small while closing freely
    run(plant, 1.0)
    held = plant.currents_ma()[0]
    assert held > 2 * mid  # the ligaments near closure


def test_small_object_needs_more_current_for_same_force() -> None:
    """Same fingertip force, more closure -> more current (the paper's small-object PMC)."""
    out = {}
    for c in (0.4, 0.8):
        plant = SoftHandPlant(contact=ScriptedObject([c] * 5, stiffness_n_per_mm=3.0))
        plant.activate(True)
        plant.set_reference((c + 0.06) * 19000)
        run(plant, 1.5)
        out[c] = (plant.currents_ma()[0], plant.finger_force[1:].mean())
    assert out[0.4][1] == pytest.approx(out[0.8][1], rel=0.02)
    assert out[0.8][0] > out[0.4][0] + 40


def test_gentle_grasp_below_350_hard_squeeze_hits_limit() -> None:
    gentle = SoftHandPlant(contact=ScriptedObject([0.5] * 5, stiffness_n_per_mm=3.0))
    gentle.activate(True)
    gentle.set_reference((0.5 + 0.05) * 19000)  # ~2 N per finger
    assert run(gentle, 1.5) < 350
    squeeze = SoftHandPlant(contact=ScriptedObject([0.45] * 5, stiffness_n_per_mm=3.0))
    squeeze.activate(True)
    squeeze.set_reference(19000)
    peak = run(squeeze, 2.0)
    assert peak == pytest.approx(750, abs=2)  # capped at the firmware limit
    assert squeeze.stalled
    assert squeeze.motor_position < 19000  # the motor stalled before full closure


def test_current_limit_yields_when_load_rises() -> None:
    """If the object pushes harder than the limit allows, the motor is back-driven, not overloaded."""
    obj = ScriptedObject([0.5] * 5, stiffness_n_per_mm=3.0)
    plant = SoftHandPlant(contact=obj)
    plant.activate(True)
    plant.set_reference(0.8 * 19000)
    run(plant, 1.5)
    pos = plant.motor_position
    obj.contact_closure[:] = 0.3  # the object grows (e.g. pushed in): load far above the limit
    run(plant, 0.5)
    assert plant.motor_position < pos
    assert plant.currents_ma()[0] <= 750


def test_encoders_and_current_estimate() -> None:
    plant = SoftHandPlant(contact=ScriptedObject([0.5] * 5, stiffness_n_per_mm=3.0))
    plant.activate(True)
    plant.set_reference(0.6 * 19000)
    run(plant, 1.5)
    e1, e2, e3 = plant.encoders()
    assert all(isinstance(e, int) for e in (e1, e2, e3))
    assert e1 < e2 < e1 + 50  # second encoder: slightly different reading
    assert e3 < e1  # synergy encoder lags behind the motor when the links stretch
    i, est = plant.currents_ma()
    assert abs(i - est) <= 2  # estimate settles to the current


def test_deterministic() -> None:
    def trace() -> list[tuple[int, int, int]]:
        plant = SoftHandPlant(contact=ScriptedObject([0.5, 0.55, 0.5, 0.6, None], 2.0))
        plant.activate(True)
        out = []
        for k in range(400):
            plant.set_reference(19000 * (0.5 + 0.4 * np.sin(k / 50.0)))
            plant.step(0.003)
            out.append(plant.encoders() + plant.currents_ma())
        return out

    assert trace() == trace()
