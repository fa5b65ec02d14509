"""The fast SSIM equals scikit-image's structural_similarity(image, reference, data_range=255).

Property tests over random, flat, saturated, textured and TacTip-like uint8 images of many sizes (odd
ones and the 7x7 minimum included); one Deformation reused over many frames; clear mismatch errors.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from skimage.metrics import structural_similarity

from gentlegrasp.tactile.ssim import BACKENDS, Deformation, available_backends, default_backend, deformation, ssim

TOL = 1e-6
backends = pytest.mark.parametrize("backend", available_backends())


def reference_ssim(a: np.ndarray, b: np.ndarray) -> float:
    return float(structural_similarity(a, b, data_range=255))


def make_image(kind: str, h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A uint8 image of one of the kinds the sensor can meet (or that break naive implementations)."""
    if kind == "random":
        return rng.integers(0, 256, (h, w), dtype=np.uint8)
    if kind == "flat":
        return np.full((h, w), int(rng.integers(0, 256)), np.uint8)
    if kind == "saturated":  # only 0 and 255, or all 255
        if rng.random() < 0.3:
            return np.full((h, w), 255, np.uint8)
        return (rng.random((h, w)) < rng.random()).astype(np.uint8) * 255
    if kind == "bright":  # bright and nearly flat: the case where E[x^2] - mu^2 cancels catastrophically
        lo = int(rng.integers(230, 256))
        return rng.integers(lo, 256, (h, w), dtype=np.uint8)
    if kind == "textured":  # smooth texture: blurred noise plus a sinusoid
        base = rng.normal(128, 60, (h, w)).astype(np.float32)
        base = cv2.GaussianBlur(base, (0, 0), float(rng.uniform(0.5, 3)))
        yy, xx = np.mgrid[0:h, 0:w]
        base += 40 * np.sin(xx * rng.uniform(0.1, 1) + yy * rng.uniform(0.1, 1))
        return np.clip(base, 0, 255).astype(np.uint8)
    if kind == "tactip":  # bright discs on a dark background with noise
        img = np.full((h, w), int(rng.integers(5, 30)), np.uint8)
        pitch = int(rng.integers(5, 15))
        for y in range(pitch // 2, h, pitch):
            for x in range(pitch // 2, w, pitch):
                cv2.circle(img, (x * 16 + int(rng.integers(0, 16)), y * 16), pitch * 4, int(rng.integers(150, 255)),
                           -1, cv2.LINE_AA, 4)
        noise = rng.normal(0, 3, (h, w))
        return np.clip(cv2.GaussianBlur(img, (0, 0), 1.0) + noise, 0, 255).astype(np.uint8)
    raise AssertionError(kind)


KINDS = ("random", "flat", "saturated", "bright", "textured", "tactip")
sizes = st.tuples(st.integers(7, 70), st.integers(7, 70))


@backends
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(size=sizes, ka=st.sampled_from(KINDS), kb=st.sampled_from(KINDS), seed=st.integers(0, 2**32 - 1))
def test_matches_skimage(backend, size, ka, kb, seed) -> None:
    rng = np.random.default_rng(seed)
    h, w = size
    a = make_image(ka, h, w, rng)
    b = make_image(kb, h, w, rng)
    expected = reference_ssim(a, b)
    assert abs(ssim(a, b, backend) - expected) <= TOL
    d = Deformation(b, backend)
    delta = d(a)
    assert abs(delta - (1.0 - expected)) <= TOL
    assert d.last_ssim == pytest.approx(1.0 - delta, abs=1e-15)  # last_ssim is the SSIM of that call


@backends
@settings(max_examples=40, deadline=None)
@given(size=sizes, kind=st.sampled_from(KINDS), seed=st.integers(0, 2**32 - 1))
def test_nearby_frames_against_one_reference(backend, size, kind, seed) -> None:
    """One Deformation, many frames: buffers reused across calls give every frame its own exact value."""
    rng = np.random.default_rng(seed)
    h, w = size
    ref = make_image(kind, h, w, rng)
    d = Deformation(ref, backend)
    for _ in range(4):
        noise = rng.integers(-int(rng.integers(1, 40)), 40, (h, w))
        frame = np.clip(ref.astype(int) + noise, 0, 255).astype(np.uint8)
        assert abs(d.ssim(frame) - reference_ssim(frame, ref)) <= TOL
    assert abs(d.ssim(ref) - 1.0) <= TOL


@pytest.mark.parametrize("shape", [(7, 7), (7, 8), (8, 7), (7, 200), (200, 7), (9, 9), (255, 257), (480, 640),
                                   (71, 2000), (70, 1500), (7, 16000), (135, 777)])
@backends
def test_edge_sizes(shape, backend) -> None:
    rng = np.random.default_rng(sum(shape))
    for ka, kb in [("random", "random"), ("flat", "flat"), ("bright", "saturated"), ("tactip", "textured")]:
        a, b = make_image(ka, *shape, rng), make_image(kb, *shape, rng)
        assert abs(ssim(a, b, backend) - reference_ssim(a, b)) <= TOL, (shape, ka, kb)


def test_full_hd() -> None:
    """A 1080p frame (the opencv kernel: many strips, the last one short), both backends."""
    rng = np.random.default_rng(9)
    for ka, kb in [("random", "textured"), ("bright", "flat")]:
        a, b = make_image(ka, 1080, 1920, rng), make_image(kb, 1080, 1920, rng)
        expected = reference_ssim(a, b)
        for backend in available_backends():
            assert abs(ssim(a, b, backend) - expected) <= TOL, (ka, kb, backend)


@backends
def test_extreme_flat_pairs(backend) -> None:
    """Every flat/flat pair at the extremes: 0, 1, 254, 255 and the middle."""
    for va in (0, 1, 127, 254, 255):
        for vb in (0, 1, 127, 254, 255):
            a = np.full((16, 19), va, np.uint8)
            b = np.full((16, 19), vb, np.uint8)
            assert abs(ssim(a, b, backend) - reference_ssim(a, b)) <= TOL, (va, vb)


def test_identical_frames_give_zero_deformation() -> None:
    """Never a negative Delta; float64 (numba) gives 0 to 1e-12, float32 (opencv) to a few ulps."""
    rng = np.random.default_rng(4)
    for backend in available_backends():
        for kind in KINDS:
            a = make_image(kind, 40, 33, rng)
            delta = Deformation(a, backend)(a.copy())
            assert 0.0 <= delta <= (1e-12 if backend == "numba" else 1e-6), (backend, kind, delta)


def test_backend_choice(monkeypatch) -> None:
    a = np.zeros((10, 10), np.uint8)
    assert Deformation(a, "opencv").backend == "opencv"
    monkeypatch.setenv("GENTLEGRASP_SSIM_BACKEND", "opencv")
    assert default_backend() == "opencv" and Deformation(a).backend == "opencv"
    monkeypatch.setenv("GENTLEGRASP_SSIM_BACKEND", "cuda")
    with pytest.raises(ValueError, match="GENTLEGRASP_SSIM_BACKEND"):
        default_backend()
    with pytest.raises(ValueError, match="unknown SSIM backend"):
        Deformation(a, "cuda")
    assert set(available_backends()) <= set(BACKENDS)


def test_rendered_tactip_frames() -> None:
    """The frames the sensor really sees: rendered and preprocessed mini-TacTip images."""
    from gentlegrasp.sim.camera import sim_preprocess_config
    from gentlegrasp.sim.tactip import Contact, TacTipRenderer
    from gentlegrasp.vision.camera import Preprocess

    r = TacTipRenderer()
    pp = Preprocess(sim_preprocess_config(r.config, size=128))
    rng = np.random.default_rng(3)
    ref = pp(r.render(Contact(), rng))
    ds = [Deformation(ref, b) for b in available_backends()]
    for depth in (0.0, 0.5, 2.0, 4.0):
        frame = pp(r.render(Contact(depth, 0.3, -0.2, 0.2, 0.1), rng))
        for d in ds:
            assert abs(d.ssim(frame) - reference_ssim(frame, ref)) <= TOL


@backends
def test_views_and_rereference(backend) -> None:
    rng = np.random.default_rng(5)
    big = make_image("textured", 90, 120, rng)
    a = big[5:69, 7:91]  # a non-contiguous view, as a crop of a camera frame is
    b = make_image("tactip", 64, 84, rng)
    d = Deformation(b, backend)
    assert abs(d.ssim(a) - reference_ssim(np.ascontiguousarray(a), b)) <= TOL
    d.set_reference(a)
    assert abs(d.ssim(b) - reference_ssim(b, np.ascontiguousarray(a))) <= TOL
    c = make_image("random", 30, 31, rng)
    d.set_reference(c)  # another size: buffers are reallocated
    e = make_image("random", 30, 31, rng)
    assert abs(d.ssim(e) - reference_ssim(e, c)) <= TOL
    assert deformation(e, c) == pytest.approx(1.0 - reference_ssim(e, c), abs=TOL)


@backends
def test_reference_is_copied(backend) -> None:
    """The caller may reuse its frame buffer after handing it over as the reference."""
    rng = np.random.default_rng(6)
    ref = make_image("tactip", 40, 40, rng)
    keep = ref.copy()
    d = Deformation(ref, backend)
    ref[:] = 0
    frame = make_image("textured", 40, 40, rng)
    assert abs(d.ssim(frame) - reference_ssim(frame, keep)) <= TOL


def test_shape_mismatch_names_both_shapes() -> None:
    a = np.zeros((20, 30), np.uint8)
    b = np.zeros((30, 20), np.uint8)
    with pytest.raises(ValueError, match=r"\(20, 30\).*\(30, 20\)"):
        ssim(a, b)
    with pytest.raises(ValueError, match=r"\(20, 30\).*\(30, 20\)"):
        Deformation(b)(a)


def test_dtype_mismatch_names_both_dtypes() -> None:
    a = np.zeros((20, 30), np.uint16)
    b = np.zeros((20, 30), np.uint8)
    with pytest.raises(ValueError, match=r"uint16.*uint8"):
        ssim(a, b)
    with pytest.raises(ValueError, match=r"uint16.*uint8"):
        Deformation(b).ssim(a)
    with pytest.raises(ValueError, match=r"float64"):
        ssim(a.astype(float), b.astype(float))


def test_bad_images() -> None:
    with pytest.raises(ValueError, match="at least 7x7"):
        ssim(np.zeros((6, 30), np.uint8), np.zeros((6, 30), np.uint8))
    with pytest.raises(ValueError, match="greyscale"):
        Deformation(np.zeros((20, 20, 3), np.uint8))
    with pytest.raises(ValueError, match=r"\(20, 20, 3\).*\(20, 20\)"):
        Deformation(np.zeros((20, 20), np.uint8))(np.zeros((20, 20, 3), np.uint8))
