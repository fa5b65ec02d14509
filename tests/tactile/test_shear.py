"""gentlegrasp.tactile.shear: the pins' displacement field measured from rendered TacTip frames (the
renderer's own pin motion is the truth the measurement never reads)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gentlegrasp.sim.camera import sim_preprocess_config
from gentlegrasp.sim.tactip import NO_CONTACT, Contact, TacTipConfig, TacTipRenderer
from gentlegrasp.tactile.shear import PinField, ShearConfig, ShearConfigError, ShearSensor, shear_message
from gentlegrasp.vision.camera import Preprocess

FRAME_US = 33_333


@pytest.fixture(scope="module")
def tip():
    cfg = TacTipConfig()
    renderer = TacTipRenderer(cfg)
    pre = Preprocess(sim_preprocess_config(cfg, 256))
    rng = np.random.default_rng(7)

    def frame(contact: Contact = NO_CONTACT) -> np.ndarray:
        return pre(renderer.render(contact, rng))

    ref = np.rint(np.mean([frame().astype(np.float32) for _ in range(5)], axis=0)).astype(np.uint8)
    return frame, ref


def run(field: PinField, frame, contacts) -> list:
    field.reset()
    return [field.measure(frame(c), (k + 1) * FRAME_US) for k, c in enumerate(contacts)]


def test_reference_finds_every_pin(tip):
    _frame, ref = tip
    f = PinField(ref)
    assert f.n_pins >= 210  # 217 pins; a few at the rim may fall under the mask
    assert 12.0 < f.pitch < 15.0  # 1.1 mm rings at ~12.6 px/mm in the 256 px image


def test_a_still_press_reads_no_shear_and_no_slip(tip):
    frame, ref = tip
    for x, y in ((0.0, 0.0), (0.3, 0.2)):  # centred and off-centre: the squeeze's radial field cancels
        rs = run(PinField(ref), frame, [Contact(2.3, x, y)] * 20)
        assert rs[-1].pressed > 50
        assert rs[-1].shear < 0.06, (x, y, rs[-1])  # pitches (0.05 pitch = 55 um)
        assert not any(r.slip for r in rs)
        assert max(r.slip_score for r in rs[2:]) < 0.2


def test_a_squeeze_that_changes_is_not_shear(tip):
    """The PI's small adjustments of the squeeze (here +-0.15 mm at 30 Hz) raise no slip flag."""
    frame, ref = tip
    rs = run(PinField(ref), frame, [Contact(2.3 + 0.15 * math.sin(k / 3), 0.3, 0.2) for k in range(40)])
    assert not any(r.slip for r in rs)


def test_shear_is_measured_along_its_direction(tip):
    frame, ref = tip
    rs = run(PinField(ref), frame, [Contact(2.3, 0.2, 0.1, 0.025 * k, 0.0) for k in range(30)])  # to 0.73 mm
    last = rs[-1]
    assert last.shear_x > 0.35 and abs(last.shear_y) < 0.1 * last.shear_x  # pitches, along +x
    ys = run(PinField(ref), frame, [Contact(2.3, 0.2, 0.1, 0.0, -0.025 * k) for k in range(30)])[-1]
    assert ys.shear_y < -0.35 and abs(ys.shear_x) < 0.1 * abs(ys.shear_y)
    # a steady load (shear growing 0.025 mm a frame) is load, not slip
    assert not any(r.slip for r in rs)


def test_a_sudden_shear_change_is_flagged_and_held(tip):
    frame, ref = tip
    contacts = [Contact(2.3, 0.2, 0.1, 0.3, 0.0)] * 10 + [Contact(2.3, 0.2, 0.1, 0.6, 0.0)] * 10
    f = PinField(ref, ShearConfig(hold_s=0.1))
    f.reset()
    rs = [f.measure(frame(c), (k + 1) * FRAME_US) for k, c in enumerate(contacts)]
    assert not any(r.slip for r in rs[:10])
    assert rs[10].slip and rs[10].slip_score > 3.0
    assert rs[12].slip and not rs[14].slip  # held 0.1 s (3 frames), then down


def test_the_first_frame_of_a_touch_is_not_compared(tip):
    frame, ref = tip
    rs = run(PinField(ref), frame, [NO_CONTACT] * 3 + [Contact(2.3, 0.2, 0.1, 0.4, 0.0)] * 3)
    assert rs[3].pressed and rs[3].dt_s == 0.0 and not rs[3].slip


def test_a_camera_gap_is_not_compared(tip):
    frame, ref = tip
    f = PinField(ref)
    a = f.measure(frame(Contact(2.3, 0.2, 0.1, 0.2, 0.0)), FRAME_US)
    b = f.measure(frame(Contact(2.3, 0.2, 0.1, 0.4, 0.0)), FRAME_US + 500_000)  # 0.5 s later
    assert a.pressed and b.pressed and b.dt_s == 0.0 and not b.slip


def test_shear_sensor_follows_the_reference_and_the_contact_flag(tip):
    frame, ref = tip
    s = ShearSensor()
    r = s.on_reading(frame(Contact(2.3, 0.2, 0.1, 0.3, 0.0)), 1, False, ref, 10)
    assert r.pressed == 0 and r.shear == 0.0  # the sensor's Delta says no contact: pins not measured
    r = s.on_reading(frame(Contact(2.3, 0.2, 0.1)), 2, True, ref, 10)
    assert r.pressed > 50
    first = s.field
    s.on_reading(frame(), 3, False, ref, 20)  # a new reference: a new field
    assert s.field is not first and s.reference_utime == 20
    m = shear_message(2, 5, r, 10, 1234)
    assert (m.finger, m.seq, m.pressed, m.reference_utime, m.processing_us) == (2, 5, r.pressed, 10, 1234)


def test_bad_input_is_a_clear_error(tip):
    _frame, ref = tip
    f = PinField(ref)
    with pytest.raises(ValueError, match="uint8"):
        f.measure(ref.astype(np.float32), 1)
    with pytest.raises(ValueError, match="differs"):
        f.measure(ref[:100, :100], 1)
    with pytest.raises(ValueError, match="pins"):
        PinField(np.zeros((64, 64), np.uint8))
    with pytest.raises(ShearConfigError, match="slip_rate"):
        ShearConfig(slip_rate=0).validate()
