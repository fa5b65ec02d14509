"""Object contact: geometry -> closure at touch, series springs (skin + object), the object's displacement."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gentlegrasp.sim import tactip
from gentlegrasp.sim.contact import HandGeometry, ObjectContact, Placement, SeriesSpring, finger_geometry
from gentlegrasp.sim.objects import ObjectSpec, load_objects, object_by_id
from gentlegrasp.sim.plant import ContactModel, SoftHandParams, SoftHandPlant, solve_link_equilibrium

P = SoftHandParams()


def sphere(d: float, k: float = 1000.0, **kw) -> ObjectSpec:
    base = dict(id=100, name=f"sphere {d}", category="rigid", shape="sphere", size=(d,), mass_g=100.0,
                stiffness_n_per_mm=k, friction=0.6)
    base.update(kw)
    return ObjectSpec(**base)


def fingers_at(contact: ContactModel, s: float) -> tuple[np.ndarray, np.ndarray]:
    return solve_link_equilibrium(np.minimum(1.0, P.synergy_arr * s), P.link_stiffness_n, contact)


def test_is_a_contact_model_and_uses_the_tactile_skin_law() -> None:
    c = ObjectContact(sphere(60))
    assert isinstance(c, ContactModel)
    # rigid object: all penetration goes into the skin, and the force is the skin's own law
    spring = c.object_spring
    p = np.array([0.5, 1.0, 2.5])
    assert np.allclose(spring.skin_indentation_mm(p), p, atol=0.01)
    assert np.allclose(spring.force_n(p), tactip.skin_force_n(spring.skin_indentation_mm(p)), rtol=1e-3)


def test_smaller_objects_touch_at_greater_closure() -> None:
    hand = HandGeometry()
    closures = [finger_geometry(sphere(d), Placement(0, 8, 0), hand).contact_closure[2] for d in (100, 75, 50, 30)]
    assert all(b > a for a, b in zip(closures, closures[1:], strict=False)), closures


def test_finger_beside_a_small_object_meets_the_palm() -> None:
    g = finger_geometry(sphere(30), Placement(0, 20, 0), HandGeometry())
    assert g.on_object[1] and not g.on_object[4]  # index on it, little finger far beside it
    assert g.contact_closure[4] == HandGeometry().palm_contact_closure[4]


def test_force_grows_monotonically_with_closure() -> None:
    for spec in (sphere(60), sphere(60, k=0.5), object_by_id(21)):
        c = ObjectContact(spec, Placement.nominal(spec))
        totals = [fingers_at(c, s)[1].sum() for s in np.linspace(0.0, 1.0, 60)]
        assert totals[0] == 0.0
        assert np.all(np.diff(totals) >= -1e-9), spec.name
        assert totals[-1] > 5.0


def test_series_spring_shares_penetration() -> None:
    soft = SeriesSpring(0.5, tactip.skin_force_n)
    rigid = SeriesSpring(2000.0, tactip.skin_force_n)
    p = np.linspace(0.1, 20, 50)
    d_soft, d_rigid = soft.skin_indentation_mm(p), rigid.skin_indentation_mm(p)
    assert np.all(d_soft < d_rigid)
    # force balance in the series: skin force = object force
    f = soft.force_n(p)
    assert np.allclose(f, 0.5 * (p - d_soft), rtol=1e-3, atol=1e-4)
    assert np.allclose(f, tactip.skin_force_n(d_soft), rtol=1e-3, atol=1e-4)


def test_stiffness_orders_indentation_at_same_motor_closure() -> None:
    """Softer object -> less skin indentation at the same motor closure (it gives way)."""
    base = sphere(65)
    indent = {}
    for k in (0.3, 3.0, 30.0, 3000.0):
        c = ObjectContact(dataclasses.replace(base, stiffness_n_per_mm=k), Placement(0, 6, 0))
        q, _ = fingers_at(c, 0.62)
        indent[k] = c.skin_indentation_mm(q)[1:4].mean()
    vals = [indent[k] for k in sorted(indent)]
    assert all(b > a for a, b in zip(vals, vals[1:], strict=False)), indent
    assert vals[0] < 0.8 * vals[-1]  # the elastic links take a share too, so not all of it


def test_object_pushed_out_presses_harder_on_the_tips() -> None:
    c = ObjectContact(sphere(60), Placement(0, 6, 0))
    q, f0 = fingers_at(c, 0.62)
    ind0 = c.skin_indentation_mm(q)
    c.delta_mm = 1.0  # the object moves away from the palm (palm down, its weight on the tips)
    q1, f1 = fingers_at(c, 0.62)
    pressing = f0 > 0.0
    assert pressing.sum() >= 3
    assert np.all(f1[pressing] > f0[pressing])
    assert np.all(c.skin_indentation_mm(q1)[1:4] > ind0[1:4])
    # fingers yield through their links: closure falls where they are pushed
    assert np.all(q1[1:4] < q[1:4])
    # beyond the escape distance the tips no longer hold it
    c.delta_mm = float(np.max(c.geometry.escape_mm[np.isfinite(c.geometry.escape_mm)])) + 1
    assert np.all(c.support_at() == 0.0)


def test_absent_object_leaves_only_the_palm() -> None:
    c = ObjectContact(sphere(60), Placement(0, 6, 0))
    c.present = False
    q, f = fingers_at(c, 0.7)
    assert np.all(f == 0.0)
    q, f = fingers_at(c, 1.0)
    assert np.all(f[1:] > 0.0)  # the tips curl into the palm


def test_placement_draw_is_seeded() -> None:
    spec = load_objects()[0]
    a = [Placement.draw(spec, np.random.default_rng(5)) for _ in range(2)]
    b = Placement.draw(spec, np.random.default_rng(6))
    assert a[0] == a[1]
    assert b != a[0]


def test_contact_positions_within_tip() -> None:
    c = ObjectContact(sphere(40), Placement(2, 14, 10))
    q, _ = fingers_at(c, 0.9)
    cx, cy = c.contact_position(q)
    assert np.all(np.abs(cx) <= 1) and np.all(np.abs(cy) <= 1)
    # the middle finger sits on the ulnar side of an object centred by the index: contact towards +y
    assert cy[2] > 0.0


@pytest.mark.parametrize("oid", [9, 13, 22, 31, 43])
def test_in_plant_gentle_grasp_below_350_ma(oid: int) -> None:
    """Closing until the fingers on the object reach ~2.5 mm skin indentation stays below 350 mA."""
    spec = object_by_id(oid)
    c = ObjectContact(spec, Placement.nominal(spec))
    plant = SoftHandPlant(contact=c)
    plant.activate(True)
    ref = 0.0
    for _ in range(3000):
        ind = c.skin_indentation_mm(plant.finger_closure)
        touching = ind > 0.3
        if touching.any() and ind[touching].mean() >= 2.5:
            break
        ref = min(19000.0, ref + 6.0)
        plant.set_reference(ref)
        plant.step(0.001)
    plant.step(0.5)
    assert plant.currents_ma()[0] < 350


class _ArrayOnly:
    """The same contact model seen without its scalar link solve: solve_link_equilibrium's array path."""

    def __init__(self, c: ObjectContact) -> None:
        self.finger_forces = c.finger_forces
        self.finger_forces_and_stiffness = c.finger_forces_and_stiffness


def test_scalar_link_solve_and_lookups_give_the_array_numbers_exactly() -> None:
    # ObjectContact.solve_links and SeriesSpring.force1/stiffness1 exist for speed only: the live world and
    # the batch experiments must get the same numbers as the array forms, bit for bit
    rng = np.random.default_rng(7)
    for spec in load_objects()[::3]:
        c = ObjectContact(spec, Placement.nominal(spec))
        arr = _ArrayOnly(c)
        p = np.concatenate([[0.0, c.object_spring.p_grid[5], c.object_spring.p_grid[-1]],
                            rng.uniform(-1.0, 1.2 * c.object_spring.p_grid[-1], 40)])
        f, k = c.object_spring.force_and_stiffness(p)
        assert [c.object_spring.force1(x) for x in p.tolist()] == f.tolist()
        assert [c.object_spring.stiffness1(x) for x in p.tolist()] == k.tolist()
        for trial in range(30):
            c.delta_mm = float(rng.uniform(-1.0, 8.0))
            c.present = trial % 10 != 9  # now and then the object has left the hand
            free = np.minimum(1.0, P.synergy_arr * rng.uniform(0.0, 1.0))
            guess = None if trial % 3 == 0 else free * rng.uniform(0.3, 1.0, 5)
            q1, f1 = solve_link_equilibrium(free, P.link_stiffness_n, c, guess=guess)
            q2, f2 = solve_link_equilibrium(free, P.link_stiffness_n, arr, guess=guess)
            assert q1.tolist() == q2.tolist() and f1.tolist() == f2.tolist(), (spec.name, trial)
