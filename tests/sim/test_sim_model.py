"""gentlegrasp.sim.model: the ideal model is the plain defaults; each mechanism the calibrated model adds
does what its physics says (and nothing when it is off)."""

from __future__ import annotations

import math
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels as C
from gentlegrasp.comms.bus import Bus
from gentlegrasp.sim import experiment as ex
from gentlegrasp.sim.contact import ObjectContact, Placement
from gentlegrasp.sim.model import CALIBRATED, IDEAL, MODELS, SensorPath, sim_model
from gentlegrasp.sim.objects import object_by_id
from gentlegrasp.sim.plant import ScriptedObject, SoftHandParams, SoftHandPlant
from gentlegrasp.sim.world import HandMotion, World, WorldParams


def test_models_by_name_and_the_ideal_one_is_the_defaults():
    assert set(MODELS) == {"ideal", "calibrated"} and sim_model("calibrated") is CALIBRATED
    plain = {f.name: getattr(SoftHandParams(), f.name) for f in fields(SoftHandParams) if f.init}
    assert {k: getattr(IDEAL.plant, k) for k in plain} == plain
    assert IDEAL.world == WorldParams() and IDEAL.sensor == SensorPath()
    with pytest.raises(KeyError, match="known: ideal, calibrated"):
        sim_model("real")


def hold(plant: SoftHandPlant, ref: float, seconds: float) -> None:
    plant.set_reference(ref)
    for _ in range(int(seconds * 1000)):
        plant.step(0.001)


def test_tendon_friction_is_a_play_with_current_hysteresis():
    tendon = replace(CALIBRATED.plant, firmware_pwm_per_tick=0.0)  # the tendon alone (a stiff position loop)
    cal = SoftHandPlant(tendon, contact=ScriptedObject([0.4] * 5, 3.0))
    cal.activate(True)
    hold(cal, 12000, 1.5)
    closing = cal.current_ma
    fingers_closed = cal.finger_force.copy()
    hold(cal, cal.motor_position - 60, 0.5)  # back a little: inside the play the fingers stay put
    assert np.allclose(cal.finger_force, fingers_closed, rtol=0.02)
    assert cal.current_ma < closing * 0.99  # the motor side's tension dropped, the fingers' did not
    ideal = SoftHandPlant(contact=ScriptedObject([0.4] * 5, 3.0))
    ideal.activate(True)
    hold(ideal, 12000, 1.5)
    f0 = ideal.finger_force.copy()
    hold(ideal, ideal.motor_position - 60, 0.5)
    assert np.all(ideal.finger_force < f0 - 0.05)  # no play: the fingers follow at once


def test_firmware_p_loop_settles_short_of_a_loaded_reference():
    p = CALIBRATED.plant
    plant = SoftHandPlant(p, contact=ScriptedObject([0.5] * 5, 3.0))
    plant.activate(True)
    hold(plant, 14000, 2.0)
    err = plant.reference - plant.motor_position
    load = plant.current_ma / p.stall_current_ma  # PWM share that holds the load
    # short by the PWM that holds the load (the firmware's gain is on its own units: 8 per API tick)
    assert err > 20 and err == pytest.approx(load / p.firmware_pwm_per_tick, rel=0.35)
    free = SoftHandPlant(p)
    free.activate(True)
    hold(free, 5000, 2.0)
    assert abs(free.reference - free.motor_position) < 250  # unloaded: only the friction dead band


def test_viscoelastic_skin_relaxes_to_half_at_rest():
    spec = object_by_id(2)  # a rigid cube: the skin is the whole compliance
    g = CALIBRATED.world.skin_viscoelastic_gain
    c = ObjectContact(spec, Placement.nominal(spec), viscoelastic_gain=g, viscoelastic_tau_s=1.0)
    q = np.full(5, 0.6)
    first = c.finger_forces(q)  # a quick press meets the elastic law
    elastic = ObjectContact(spec, Placement.nominal(spec)).finger_forces(q)
    assert np.allclose(first, elastic)
    for _ in range(10000):  # held 10 s at the same closure
        c.relax(q, 0.001)
    on = elastic > 0
    assert np.allclose(c.finger_forces(q)[on], elastic[on] / (1 + g), rtol=1e-3)


def test_rate_strengthening_friction_lets_a_slip_stop():
    """The same brief overload: with constant kinetic friction the slip runs on; with friction rising with
    speed it stops after a few millimetres (a partial slip)."""
    spec = replace(object_by_id(28), friction=0.2)

    def slip_after_push(params: WorldParams) -> tuple[float, bool]:
        w = World(spec, seed=3, params=params)
        w.place_in_hand(Placement.nominal(spec))
        w.plant.activate(True)
        w.plant.set_reference(11000)
        w.step(2.0, HandMotion())
        # a jerk of the arm: 0.2 s of 30 m/s^2 along the fingers (the grip just short of it), then still
        push = HandMotion(accel_m_s2=np.array([30.0, 0.0, 0.0]))
        w.step(0.2, push)
        w.step(1.0, HandMotion())
        return w.slip_mm, w.in_hand

    base = replace(WorldParams(), kinetic_friction_ratio=0.9)
    const_mm, const_held = slip_after_push(base)
    rate_mm, held = slip_after_push(replace(base, kinetic_friction_per_decade=0.12))
    assert not const_held and const_mm > 15.0  # slid out
    assert held and 1.0 < rate_mm < 10.0  # slipped a few millimetres and stopped


def test_mindlin_shear_grows_faster_as_the_load_nears_friction():
    """The skin's shear under a rising tangential load: linear in the ideal model up to mu N; Mindlin's
    compliance in the calibrated one, steepening towards full slip."""
    spec = replace(object_by_id(28), friction=0.4)

    def shear_curve(params: WorldParams) -> list[float]:
        w = World(spec, seed=3, params=params)
        w.place_in_hand(Placement.nominal(spec))
        w.plant.activate(True)
        w.plant.set_reference(11000)
        w.step(2.0, HandMotion())
        out = []
        for acc in (2.0, 4.0, 6.0, 8.0):  # along the fingers: tangential for every tip
            w.step(0.05, HandMotion(accel_m_s2=np.array([acc, 0.0, 0.0])))
            out.append(max(math.hypot(f.shear_x, f.shear_y) for f in w.finger_contacts()))
        return out

    lin = shear_curve(WorldParams())
    mind = shear_curve(replace(WorldParams(), mindlin_shear=True))
    assert np.allclose(np.diff(lin), np.diff(lin)[0], rtol=0.05)  # linear
    steps = np.diff(mind)
    assert np.all(np.diff(steps) > 0)  # each step of load moves the skin more than the last


def test_exposure_latency_shows_the_world_as_it_was():
    """The calibrated sensor path: a frame captured at t shows the contact of t - exposure."""
    seen = []

    class Probe(ex.FingerSensors):
        def _frame(self, i, contact, t):
            seen.append((t, contact.indentation_mm))
            return super()._frame(i, contact, t)

    path = replace(CALIBRATED.sensor, processing_sd_s=0.0, poll_period_s=0.0, frame_interval_sd_s=0.0,
                   rate_tolerance=0.0, drop_probability=0.0)
    s = Probe(ex.TactileConfig(untouched_bank=0), seed=1, path=path)
    seen.clear()

    class FC:
        def __init__(self, d):
            self.in_contact, self.indentation_mm, self.contact_x, self.contact_y = d > 0, d, 0.0, 0.0
            self.shear_x = self.shear_y = 0.0

    history = []
    for k in range(400):  # the indentation is the time in mm: what a frame shows says when it was seen
        t = k * 0.005
        history.append((t, [FC(t)] * 5))
        s.poll(t, history[-1][1], history)
    later = [(t, d) for t, d in seen if t > 0.5]
    assert later and all(t - 0.005 - path.exposure_latency_s <= d <= t - path.exposure_latency_s + 1e-9
                         for t, d in later)


@pytest.mark.timeout(60)
def test_sim_world_runs_the_calibrated_model(tmp_path: Path, lcm_url: str, procs) -> None:
    bus = Bus(lcm_url)
    got: list = []
    bus.subscribe(C.SIM_CONTACT, msgs.sim_contact_t, lambda m, c, r: got.append(m), queue=500)
    p = procs.start("procs/sim_world.py", "--pty-link", str(tmp_path / "softhand"), "--model", "calibrated")
    end = time.monotonic() + 30
    while len(got) < 50 and time.monotonic() < end:
        bus.handle(0.05)
        assert p.poll() is None
    assert len(got) >= 50
    bad = procs.start("procs/sim_world.py", "--pty-link", str(tmp_path / "softhand2"), "--model", "real")
    assert bad.wait(timeout=20) == 2


def test_calibrated_batch_trial_runs_and_is_deterministic():
    cfg = ex.TrialConfig(model="calibrated", hold_s=0.5)
    a = ex.run_exp1(object_by_id(28), 5, 0, cfg)
    b = ex.run_exp1(object_by_id(28), 5, 0, cfg)
    assert a.outcome == "stable" and a.settle_time_s == b.settle_time_s and a.pmc_ma == b.pmc_ma
    assert math.isfinite(a.settle_time_s)
