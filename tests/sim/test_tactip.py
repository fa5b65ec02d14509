"""The simulated mini-TacTip: pin layout, the indentation/shear model, determinism, calibration, the skin
force law, preprocessing and the simulated camera's faults."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import gentlegrasp_msgs as msgs
from gentlegrasp.sim.camera import SimulatedCamera, sim_preprocess_config, sim_sensor_config
from gentlegrasp.sim.tactip import (
    CURVE_DEFORMATION,
    CURVE_INDENTATION_MM,
    NO_CONTACT,
    Contact,
    TacTipConfig,
    TacTipRenderer,
    contact_radius_mm,
    deformation_curve,
    pin_count,
    pin_layout,
    skin_force_n,
    skin_indentation_mm,
)
from gentlegrasp.tactile.sensor import CONTACT_THRESHOLD
from gentlegrasp.tactile.ssim import Deformation
from gentlegrasp.vision.camera import Preprocess, PreprocessConfig, circular_mask

R = TacTipRenderer()
PP = Preprocess(sim_preprocess_config(R.config))


def sensor_reference(rng: np.random.Generator, n: int = 5) -> Deformation:
    """As the sensor process takes it: the mean of n noisy frames."""
    frames = [PP(R.render(NO_CONTACT, rng)) for _ in range(n)]
    return Deformation(np.rint(np.mean(np.stack(frames), axis=0, dtype=np.float32)).astype(np.uint8))


# -- layout and geometry --------------------------------------------------------------------------------

@pytest.mark.parametrize("rings,pins", [(6, 127), (8, 217), (10, 331)])
def test_pin_layout(rings, pins) -> None:
    assert pin_count(rings) == pins
    p = pin_layout(rings, pitch=1.5)
    assert p.shape == (pins, 2)
    r = np.hypot(p[:, 0], p[:, 1])
    assert r[0] == 0
    for i in range(1, rings + 1):  # ring i: 6i pins at radius i * pitch
        assert np.sum(np.isclose(r, 1.5 * i)) == 6 * i
    assert TacTipRenderer(TacTipConfig(rings=rings)).rest_mm.shape == (pins, 2)


def test_no_contact_keeps_rest_layout() -> None:
    pos, w = R.pin_positions(NO_CONTACT)
    assert np.array_equal(pos, R.rest_mm) and not w.any()


def test_radial_displacement_follows_hertz_model() -> None:
    """Pins move radially from the contact centre by g d r/a inside the contact, g d a/r outside."""
    c = R.config
    d = 1.6
    a = contact_radius_mm(d, c.tip_radius_mm)
    assert a == pytest.approx(math.sqrt(c.tip_radius_mm * d))
    pos, w = R.pin_positions(Contact(d))
    rest = R.rest_mm
    r = np.hypot(rest[:, 0], rest[:, 1])
    moved = pos - rest
    u = np.hypot(moved[:, 0], moved[:, 1])
    expected = np.where(r < a, c.gain * d * r / a, c.gain * d * a / np.maximum(r, 1e-9))
    assert np.allclose(u, expected)
    outward = (moved * rest).sum(axis=1)
    assert np.all(outward[1:] > 0)  # radially away from the centre
    assert u[0] == 0  # the centre pin stays
    assert w[0] == pytest.approx(d) and np.all(w <= d + 1e-12) and np.all(w > 0)
    # inside, the motion peaks at the contact edge: g d
    assert u.max() <= c.gain * d + 1e-12


def test_off_centre_contact_and_shear() -> None:
    c = R.config
    pos, _ = R.pin_positions(Contact(1.0, x=0.5, y=-0.25))
    centre = np.array([0.5, -0.25]) * R.outer_mm
    near = np.argmin(np.hypot(*(R.rest_mm - centre).T))
    far = np.argmax(np.hypot(*(R.rest_mm - centre).T))
    assert np.hypot(*(pos[near] - R.rest_mm[near])) < c.gain * 1.0  # the pin under the contact barely moves
    sheared, _ = R.pin_positions(Contact(1.0, x=0.5, y=-0.25, shear_x_mm=0.4))
    shift = sheared - pos
    assert shift[near, 0] == pytest.approx(0.4 * c.shear_gain) and shift[near, 1] == pytest.approx(0)
    assert 0 < shift[far, 0] < 0.1  # decays away from the contact


def test_contact_from_message() -> None:
    f = msgs.sim_finger_contact_t()
    f.in_contact, f.indentation_mm, f.contact_x, f.contact_y, f.shear_x, f.shear_y = True, 1.2, 3.0, -0.5, 0.1, 0.2
    c = Contact.from_msg(f)
    assert (c.indentation_mm, c.x, c.y, c.shear_x_mm, c.shear_y_mm) == (1.2, 1.0, -0.5, 0.1, 0.2)
    f.in_contact = False
    assert Contact.from_msg(f) == NO_CONTACT
    f.in_contact, f.indentation_mm = True, -1.0
    assert Contact.from_msg(f).indentation_mm == 0.0


# -- the skin force law ----------------------------------------------------------------------------------

def test_skin_force_law() -> None:
    assert skin_force_n(0.0) == 0.0 and skin_force_n(-1.0) == 0.0
    assert skin_indentation_mm(0.0) == 0.0 and skin_indentation_mm(-2.0) == 0.0
    assert skin_force_n(4.0) == pytest.approx(8 * skin_force_n(1.0))  # d^1.5
    d = np.linspace(0, 6, 61)
    f = skin_force_n(d)
    assert isinstance(f, np.ndarray) and np.all(np.diff(f) > 0)
    assert isinstance(skin_force_n(1.0), float)


@given(st.floats(0.0, 20.0))
def test_skin_law_inverse(d) -> None:
    assert skin_indentation_mm(skin_force_n(d)) == pytest.approx(d, abs=1e-9)


# -- rendering ----------------------------------------------------------------------------------------------

def test_render_shape_and_determinism() -> None:
    c = Contact(1.3, 0.2, 0.1, 0.2, -0.1)
    a = R.render(c, np.random.default_rng(42))
    b = R.render(c, np.random.default_rng(42))
    assert a.dtype == np.uint8 and a.shape == (R.config.native_size[1], R.config.native_size[0])
    assert np.array_equal(a, b)  # the same Generator state gives the same frame
    assert not np.array_equal(a, R.render(c, np.random.default_rng(43)))  # noise differs
    assert np.array_equal(R.render(c), R.render(c))  # no rng: noise-free
    other = TacTipRenderer()  # a renderer holds no hidden state that changes frames
    assert np.array_equal(other.render(c, np.random.default_rng(42)), a)


def test_dark_frame_and_pins_visible() -> None:
    rng = np.random.default_rng(0)
    lit = PP(R.render(NO_CONTACT, rng))
    dark = PP(R.render(NO_CONTACT, rng, lights=False))
    assert lit.mean() > 30 and lit.max() > 180  # white pins on a dark background
    assert dark.mean() < 4


@settings(max_examples=15, deadline=None)
@given(rings=st.sampled_from([6, 8, 10]), d=st.floats(0, 5), x=st.floats(-1, 1), y=st.floats(-1, 1))
def test_render_any_contact(rings, d, x, y) -> None:
    r = TacTipRenderer(TacTipConfig(rings=rings))
    img = r.render(Contact(d, x, y, 0.5 * x, 0.5 * y), np.random.default_rng(1))
    assert img.shape == (480, 640) and img.dtype == np.uint8


# -- calibration ------------------------------------------------------------------------------------------

def test_deformation_rises_monotonically_with_indentation() -> None:
    """Noise-free frames against a noise-free reference: Delta strictly increases with depth."""
    ref = Deformation(PP(R.render(NO_CONTACT)))
    depths = np.arange(0.0, 5.01, 0.25)
    deltas = [ref(PP(R.render(Contact(d)))) for d in depths]
    assert deltas[0] == 0.0
    assert np.all(np.diff(deltas) > 0), deltas


def test_calibration_points() -> None:
    """As the sensor runs it (noisy frames, reference = mean of 5): the documented calibration holds."""
    rng = np.random.default_rng(11)
    d = sensor_reference(rng)

    def delta(depth: float, n: int = 3) -> float:
        return float(np.mean([d(PP(R.render(Contact(depth), rng))) for _ in range(n)]))

    untouched = delta(0.0)
    assert 0.001 < untouched < 0.02  # camera noise alone: small but not zero, well under the threshold
    assert delta(0.3) < CONTACT_THRESHOLD < delta(0.7)  # a light touch: 0.05 between 0.3 and 0.7 mm
    assert delta(2.0) < 0.5 < delta(3.0)  # a gentle grasp: 0.5 between 2 and 3 mm
    for depth in (0.5, 1.0, 2.5, 4.0):  # the cheap curve is this renderer's
        assert deformation_curve(depth) == pytest.approx(delta(depth), abs=0.01), depth


@pytest.mark.parametrize("x, y", [(0.0, 0.0), (0.4, -0.3)])
def test_sensor_resolution_render_reads_as_the_raw_path(x: float, y: float) -> None:
    """The simulated sensors render straight at the sensor image's size (sim_sensor_config); at every depth
    that gives the Delta of the raw frame cropped and resized as a real camera's is, within 0.01, and the
    untouched reading stays well under the contact threshold."""
    tip, pp_cfg = sim_sensor_config(R.config)
    small, pp_small = TacTipRenderer(tip), Preprocess(pp_cfg)
    assert pp_cfg.crop is None and pp_cfg.size is None and tip.native_size == (256, 256)

    def curve(render, pp) -> list[float]:
        rng = np.random.default_rng(7)
        frames = [pp(render(NO_CONTACT, rng)) for _ in range(5)]
        d = Deformation(np.rint(np.mean(np.stack(frames), axis=0, dtype=np.float32)).astype(np.uint8))
        return [float(np.mean([d(pp(render(Contact(depth, x, y), rng))) for _ in range(6)]))
                for depth in (0.0, 0.5, 1.0, 2.0, 3.0, 4.0)]

    raw, direct = curve(R.render, PP), curve(small.render, pp_small)
    assert direct[0] < CONTACT_THRESHOLD / 4
    assert direct == pytest.approx(raw, abs=0.01)


def test_deformation_curve_shape() -> None:
    assert np.all(np.diff(CURVE_DEFORMATION) > 0) and np.all(np.diff(CURVE_INDENTATION_MM) > 0)
    assert deformation_curve(-1.0) == deformation_curve(0.0) == CURVE_DEFORMATION[0]
    assert deformation_curve(100.0) == CURVE_DEFORMATION[-1]
    xs = np.linspace(0, 7, 200)
    assert np.all(np.diff([deformation_curve(x) for x in xs]) >= 0)


def test_untouched_noise_varies_frame_to_frame() -> None:
    rng = np.random.default_rng(2)
    d = sensor_reference(rng)
    vals = [d(PP(R.render(NO_CONTACT, rng))) for _ in range(4)]
    assert len(set(vals)) == 4 and max(vals) < CONTACT_THRESHOLD / 2


# -- preprocessing -------------------------------------------------------------------------------------------

def test_preprocess_grey_crop_resize_mask() -> None:
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    pp = Preprocess(PreprocessConfig(crop=(100, 20, 440, 440), size=(128, 128), mask=1.0))
    out = pp(bgr)
    assert out.shape == (128, 128) and out.dtype == np.uint8
    assert out[0, 0] == 0 and out[64, 64] > 0  # masked corner, open centre
    assert out[64, 0] > 0 or out[64, 1] > 0  # the mask touches the edges at mid-height
    plain = Preprocess(PreprocessConfig(crop_size=200, size=None))(bgr[:, :, 0])
    assert plain.shape == (200, 200) and np.array_equal(plain, bgr[140:340, 220:420, 0])
    m = circular_mask((50, 80), 0.5)
    assert m[25, 40] == 255 and m[25, 10] == 0 and m[0, 40] == 0


def test_preprocess_errors() -> None:
    with pytest.raises(ValueError, match="crop"):
        Preprocess(PreprocessConfig(crop=(0, 0, 3, 100)))
    with pytest.raises(ValueError, match="does not fit"):
        Preprocess(PreprocessConfig(crop=(300, 0, 400, 100)))(np.zeros((480, 640), np.uint8))
    with pytest.raises(ValueError, match="8-bit"):
        Preprocess()(np.zeros((480, 640), np.uint16))
    with pytest.raises(ValueError, match="size"):
        Preprocess(PreprocessConfig(size=(5, 5)))


# -- the simulated camera -------------------------------------------------------------------------------------

def test_simulated_camera_faults_synchronously() -> None:
    cam = SimulatedCamera(rng=np.random.default_rng(4))
    a = cam.capture(Contact(1.0), 1)
    b = cam.capture(Contact(1.0), 2)
    assert a is not None and b is not None and not np.array_equal(a.image, b.image)
    cam.fault = "frozen"
    f1, f2 = cam.capture(Contact(2.0), 3), cam.capture(Contact(0.0), 4)
    assert np.array_equal(f1.image, b.image) and np.array_equal(f2.image, b.image)  # the last frame, again
    assert f2.utime == 4
    cam.fault = "dark"
    assert cam.capture(NO_CONTACT, 5).image.mean() < 4
    cam.fault = "disconnected"
    assert cam.capture(NO_CONTACT, 6) is None
    cam.fault = "none"
    assert cam.capture(NO_CONTACT, 7).image.mean() > 30
    with pytest.raises(ValueError, match="unknown camera fault"):
        cam.fault = "melted"


def test_simulated_camera_thread_keeps_newest_frame() -> None:
    depth = [0.0]
    cam = SimulatedCamera(contact_fn=lambda: Contact(depth[0]), fps=60.0, rng=np.random.default_rng(5))
    cam.start()
    try:
        f = cam.wait(2.0)
        assert f is not None and f.image.shape == (256, 256)
        g = cam.wait(2.0)
        assert g is not None and g.seq > f.seq and g.utime > f.utime
        cam.fault = "disconnected"
        deadline = 50
        while cam.connected and deadline:
            cam.wait(0.05)
            deadline -= 1
        assert not cam.connected and "disconnected" in cam.error
        cam.fault = "none"
        h = cam.wait(2.0)
        assert h is not None and h.seq > g.seq and cam.connected and cam.reconnects == 1
    finally:
        cam.stop()


def test_the_pin_canvas_cache_never_shows_an_old_contact() -> None:
    """An untouched tip reuses its drawn pins; any other contact redraws them, never a stale picture."""
    from gentlegrasp.sim.tactip import NO_CONTACT, Contact, TacTipRenderer

    cached, fresh = TacTipRenderer(), TacTipRenderer()
    press = Contact(1.5, 0.2, -0.1, 0.3, 0.0)
    for c in (NO_CONTACT, press, NO_CONTACT, NO_CONTACT, press, Contact(1.5, 0.2, -0.1, 0.3, 0.01)):
        want = TacTipRenderer().render(c)  # a renderer that never drew anything else
        assert np.array_equal(cached.render(c), want)
    assert not np.array_equal(fresh.render(press), fresh.render(NO_CONTACT))
