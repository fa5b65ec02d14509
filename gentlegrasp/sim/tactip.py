"""A pure, deterministic renderer of mini-TacTip camera frames, and the fingertip skin's force law.

The mini-TacTip is a soft dome (radius ~10 mm) whose inner surface carries white pin tips on a dark
background, seen by a camera inside the finger. Pins sit at their rest layout (one centre pin, ring i
of 6i pins: 1 + 3n(n+1) pins, 217 for n = 8, 331 for n = 10). Pressing an object into the skin moves
the pins, and the sensor measures that as Delta = 1 - SSIM against an undeformed reference frame.

Physics, kept cheap and monotonic (docs/tactile.md):

* Hertz contact: indentation d of the tip (radius R) gives a contact radius a = sqrt(R d).
* Pins move radially away from the contact centre c by g d (r/a) inside the contact and g d (a/r)
  outside (r = distance from c along the skin), so every pin's motion grows with d.
* Tangential skin displacement (shear) moves the pins in the contact by the shear vector, decaying as
  (a/r)^2 outside it.
* Pins pushed in by the Hertz surface deflection w(r) come closer to the camera and look larger.
* Skin force law, Hertz-like: F = k d^1.5 (:func:`skin_force_n`, :func:`skin_indentation_mm`).

The frame: pins drawn as anti-aliased discs at sub-pixel positions on the native camera frame, an
optical blur, LED lighting fall-off towards the rim with a small per-frame flicker, then camera noise
(read noise plus shot noise) and 8-bit quantisation. The same preprocessing as the real camera
(gentlegrasp.vision.camera.Preprocess) turns it into the sensor image.

:meth:`TacTipRenderer.render` is a function of (contact, rng) only: the same contact and the same
Generator state give the same frame. A renderer reuses work buffers, so use one per thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from statistics import NormalDist
from typing import Any

import cv2
import numpy as np

# -- fingertip skin: force <-> indentation -------------------------------------------------------

TIP_RADIUS_MM = 10.0
# F = k d^1.5 is Hertz's law F = (4/3) E* sqrt(R) d^1.5 for the tip (R = 10 mm) against a flat, rigid
# object with an effective modulus E* ~ 95 kPa (soft elastomer skin over optically clear gel):
# k = 4/3 * 0.095 N/mm^2 * sqrt(10 mm) = 0.40 N/mm^1.5. It gives ~0.1 N at a light touch (0.4 mm)
# and ~1.6 N at a gentle grasp (2.5 mm) per fingertip; see docs/tactile.md.
SKIN_K_N_PER_MM15 = 0.40


def skin_force_n(indentation_mm: float | np.ndarray, k: float = SKIN_K_N_PER_MM15) -> float | np.ndarray:
    """Normal force (N) of the fingertip skin at an indentation (mm): F = k d^1.5, 0 for d <= 0.

    Takes a float (returns a float) or an array (returns an array).
    """
    d = np.maximum(np.asarray(indentation_mm, dtype=np.float64), 0.0)
    f = k * d**1.5
    return float(f) if f.ndim == 0 else f


def skin_indentation_mm(force_n: float | np.ndarray, k: float = SKIN_K_N_PER_MM15) -> float | np.ndarray:
    """Indentation (mm) at a normal force (N): the inverse of :func:`skin_force_n`, 0 for F <= 0."""
    f = np.maximum(np.asarray(force_n, dtype=np.float64), 0.0)
    d = (f / k) ** (2.0 / 3.0)
    return float(d) if d.ndim == 0 else d


def contact_radius_mm(indentation_mm: float, radius_mm: float = TIP_RADIUS_MM) -> float:
    """Hertz contact radius a = sqrt(R d) (mm)."""
    return math.sqrt(radius_mm * indentation_mm) if indentation_mm > 0.0 else 0.0


def pin_count(rings: int) -> int:
    """1 + 3 n (n + 1): one centre pin and ring i of 6 i pins."""
    return 1 + 3 * rings * (rings + 1)


def pin_layout(rings: int, pitch: float = 1.0) -> np.ndarray:
    """Rest positions (n, 2) in the skin plane: the centre pin, then ring i of 6 i pins at radius i pitch.

    Each ring is turned by half a pin spacing against the previous one, as in a printed TacTip, so
    neighbouring rings interlock instead of lining up in spokes.
    """
    pts = [(0.0, 0.0)]
    for i in range(1, rings + 1):
        m = 6 * i
        phase = (i % 2) * math.pi / m
        for j in range(m):
            t = 2 * math.pi * j / m + phase
            pts.append((i * pitch * math.cos(t), i * pitch * math.sin(t)))
    return np.asarray(pts, dtype=np.float64)


MIN_INDENTATION_MM = 1e-6  # below a nanometre the skin is untouched (and a -> 0 would blow up r/a)


def hertz_deflection(r: np.ndarray, indentation_mm: float, a_mm: float) -> np.ndarray:
    """Surface deflection w(r) of a Hertz sphere contact (Johnson): d (1 - r^2/2a^2) inside, decaying outside."""
    r = np.asarray(r, dtype=np.float64)
    if indentation_mm <= MIN_INDENTATION_MM or a_mm <= 0.0:
        return np.zeros_like(r)
    rho = r / a_mm
    w = np.empty_like(rho)
    inside = rho <= 1.0
    w[inside] = indentation_mm * (1.0 - 0.5 * rho[inside] ** 2)
    near = ~inside & (rho < 50.0)
    ro = rho[near]
    w[near] = indentation_mm / math.pi * ((2.0 - ro**2) * np.arcsin(1.0 / ro) + np.sqrt(ro**2 - 1.0))
    far = rho >= 50.0  # the exact form cancels badly there; its expansion is 4 / (3 pi rho)
    w[far] = indentation_mm * 4.0 / (3.0 * math.pi * rho[far])
    return w


@dataclass(frozen=True)
class Contact:
    """One finger's contact with an object, in the sensor's terms (from sim_finger_contact_t)."""

    indentation_mm: float = 0.0
    x: float = 0.0  # contact centre on the tip, -1..1 (tip frame; 1 = the outermost pin ring)
    y: float = 0.0
    shear_x_mm: float = 0.0  # tangential skin displacement
    shear_y_mm: float = 0.0

    @classmethod
    def from_msg(cls, f: Any) -> Contact:
        """From a gentlegrasp_msgs.sim_finger_contact_t (no contact -> an undeformed tip)."""
        if not f.in_contact:
            return cls()
        clip = lambda v: max(-1.0, min(1.0, float(v)))  # noqa: E731
        return cls(max(0.0, float(f.indentation_mm)), clip(f.contact_x), clip(f.contact_y),
                   float(f.shear_x), float(f.shear_y))

    @property
    def touching(self) -> bool:
        return self.indentation_mm > 0.0


NO_CONTACT = Contact()


@dataclass(frozen=True)
class TacTipConfig:
    """Geometry, optics and camera of a simulated mini-TacTip (defaults: calibrated, docs/tactile.md)."""

    rings: int = 8  # 217 pins
    tip_radius_mm: float = TIP_RADIUS_MM  # dome radius of curvature (also Hertz R)
    pin_pitch_mm: float = 1.1  # arc length between rings
    pin_radius_mm: float = 0.36
    rim_mm: float = 9.7  # arc length from the apex to the edge of the visible skin
    gain: float = 0.15  # g: pin displacement at the contact edge per mm of indentation
    shear_gain: float = 1.0  # pin displacement per mm of skin shear, inside the contact
    camera_distance_mm: float = 8.0  # pins pushed in by w look larger by 1 / (1 - w / distance)
    # camera
    native_size: tuple[int, int] = (640, 480)  # width, height of the raw frame
    image_radius_px: float = 215.0  # radius of the visible skin in the raw frame
    centre_offset_px: tuple[float, float] = (0.0, 0.0)
    blur_px: float = 1.0  # optics (Gaussian sigma, raw pixels)
    background_dn: float = 14.0
    pin_dn: float = 200.0
    pin_spread: float = 0.06  # fixed pin-to-pin brightness variation (printing, paint)
    vignetting: float = 0.35  # lighting falls by this fraction at the rim
    flicker: float = 0.002  # per-frame LED brightness noise (relative sigma)
    read_noise_dn: float = 4.5
    shot_noise_dn2_per_dn: float = 0.1  # shot-noise variance (DN^2) per DN of signal
    seed: int = 2021  # fixes the pin brightness pattern of this tip (not the per-frame noise)

    @property
    def n_pins(self) -> int:
        return pin_count(self.rings)

    def with_(self, **kw: Any) -> TacTipConfig:
        return replace(self, **kw)

    def for_native(self, width: int, height: int) -> TacTipConfig:
        """The same tip seen by a camera of another raw size (the tip fills the same share of the frame)."""
        scale = min(width, height) / min(self.native_size)
        return replace(self, native_size=(width, height), image_radius_px=self.image_radius_px * scale,
                       blur_px=self.blur_px * scale,
                       centre_offset_px=(self.centre_offset_px[0] * scale, self.centre_offset_px[1] * scale))


@dataclass
class _Frame:
    """Work buffers for one native frame size."""

    canvas: np.ndarray
    f: np.ndarray
    g: np.ndarray
    extra: dict = field(default_factory=dict)


class TacTipRenderer:
    """Renders raw (native-resolution, uint8 greyscale) mini-TacTip frames for a contact."""

    def __init__(self, config: TacTipConfig | None = None) -> None:
        self.config = c = config or TacTipConfig()
        if c.rings < 1 or c.pin_pitch_mm <= 0 or c.tip_radius_mm <= 0:
            raise ValueError(f"bad TacTip geometry: {c}")
        self.rest_mm = pin_layout(c.rings, c.pin_pitch_mm)  # skin-plane (arc-length) positions
        self.outer_mm = c.rings * c.pin_pitch_mm  # contact_x = 1 is the outermost ring
        w, h = c.native_size
        self.width, self.height = w, h
        self.cx = (w - 1) / 2.0 + c.centre_offset_px[0]
        self.cy = (h - 1) / 2.0 + c.centre_offset_px[1]
        r_rim = c.tip_radius_mm * math.sin(min(c.rim_mm / c.tip_radius_mm, math.pi / 2))
        self.px_per_mm = c.image_radius_px / r_rim
        tip_rng = np.random.default_rng(c.seed)
        self.pin_level = c.pin_dn * (1.0 + c.pin_spread * tip_rng.standard_normal(c.n_pins))
        self.pin_level = np.clip(self.pin_level, 0.0, 255.0)
        # Only the tip's bounding square (plus a margin for the blur) is rendered: the rest of the raw
        # frame is the dark inside of the finger, which every preprocessing crops away. It stays 0.
        m = c.image_radius_px + 6.0 * max(c.blur_px, 0.5) + 2.0
        self.roi = (max(0, int(self.cx - m)), max(0, int(self.cy - m)),
                    min(w, int(math.ceil(self.cx + m)) + 1), min(h, int(math.ceil(self.cy + m)) + 1))
        x0, y0, x1, y1 = self.roi
        rh, rw = y1 - y0, x1 - x0
        # lighting: LED fall-off towards the rim, dark outside the skin
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        rr = np.hypot(xx - self.cx, yy - self.cy) / c.image_radius_px
        light = 1.0 - c.vignetting * np.clip(rr, 0.0, 1.0) ** 2
        light[rr > 1.0] *= np.exp(-((rr[rr > 1.0] - 1.0) / 0.05) ** 2)
        self.light = light.astype(np.float32)
        self.background = (c.background_dn * light).astype(np.float32)
        # noise: uniform bytes -> standard normal via the inverse CDF (fast and exactly repeatable)
        z = np.array([NormalDist().inv_cdf((k + 0.5) / 256.0) for k in range(256)])
        z /= z.std()
        self.z_lut = z.astype(np.float32).reshape(1, 256)
        sigma = np.sqrt(c.read_noise_dn**2 + c.shot_noise_dn2_per_dn * np.arange(256.0))
        self.sigma_lut = sigma.astype(np.float32).reshape(1, 256)
        self._buf = _Frame(np.zeros((rh, rw), np.uint8), np.empty((rh, rw), np.float32),
                           np.empty((rh, rw), np.float32))
        ksize = 2 * int(math.ceil(2.5 * c.blur_px)) + 1  # +-2.5 sigma is plenty for an 8-bit image
        self._blur_ksize = (ksize, ksize)
        self._canvas_contact: Contact | None = None  # the contact whose pins the canvas holds

    # -- geometry ------------------------------------------------------------------------------
    def pin_positions(self, contact: Contact = NO_CONTACT) -> tuple[np.ndarray, np.ndarray]:
        """Displaced pins in the skin plane (n, 2) mm, and each pin's Hertz deflection w (n,) mm."""
        c = self.config
        p = self.rest_mm
        d = contact.indentation_mm if contact.indentation_mm > MIN_INDENTATION_MM else 0.0
        if d <= 0.0 and contact.shear_x_mm == 0.0 and contact.shear_y_mm == 0.0:
            return p.copy(), np.zeros(len(p))
        centre = np.array([contact.x, contact.y]) * self.outer_mm
        v = p - centre
        r = np.hypot(v[:, 0], v[:, 1])
        a = contact_radius_mm(d, c.tip_radius_mm)
        out = p.copy()
        if d > 0.0:
            safe = np.maximum(r, 1e-9)
            u = np.where(r < a, c.gain * d * r / a, c.gain * d * a / safe)
            out += v * (u / safe)[:, None]
        if contact.shear_x_mm or contact.shear_y_mm:
            a_s = max(a, 1e-6)
            weight = np.where(r < a_s, 1.0, (a_s / np.maximum(r, a_s)) ** 2)
            out += c.shear_gain * weight[:, None] * np.array([contact.shear_x_mm, contact.shear_y_mm])
        return out, hertz_deflection(r, d, a)

    def project(self, skin_mm: np.ndarray) -> np.ndarray:
        """Skin-plane (arc-length) positions -> raw image pixels: the dome seen straight on."""
        c = self.config
        s = np.hypot(skin_mm[:, 0], skin_mm[:, 1])
        theta = np.minimum(s / c.tip_radius_mm, math.pi / 2)
        rho = c.tip_radius_mm * np.sin(theta) * self.px_per_mm
        scale = np.where(s > 1e-12, rho / np.maximum(s, 1e-12), self.px_per_mm)
        return np.column_stack((self.cx + skin_mm[:, 0] * scale, self.cy + skin_mm[:, 1] * scale))

    # -- rendering -----------------------------------------------------------------------------
    def _draw_pins(self, contact: Contact, canvas: np.ndarray) -> None:
        """The pins of this contact, antialiased and blurred, into canvas (uint8, the roi)."""
        c = self.config
        skin, w = self.pin_positions(contact)
        px = self.project(skin)
        s = np.hypot(skin[:, 0], skin[:, 1])
        # foreshortening of the dome (area-preserving disc for the ellipse) and nearer pins look larger
        fore = np.sqrt(np.cos(np.minimum(s / c.tip_radius_mm, 1.5)))
        near = 1.0 / np.maximum(1.0 - w / c.camera_distance_mm, 0.2)
        radius = c.pin_radius_mm * self.px_per_mm * fore * near
        canvas.fill(0)
        shift = 4  # sub-pixel positions and radii in 1/16 px: motion stays smooth, not pixel steps
        xy = np.rint((px - (self.roi[0], self.roi[1])) * (1 << shift)).astype(np.int64).tolist()
        rad = np.maximum(np.rint(radius * (1 << shift)), 1).astype(np.int64).tolist()
        for (x, y), r16, lev in zip(xy, rad, self.pin_level.tolist(), strict=True):
            cv2.circle(canvas, (x, y), r16, lev, -1, cv2.LINE_AA, shift)
        if c.blur_px > 0:
            cv2.GaussianBlur(canvas, self._blur_ksize, c.blur_px, dst=canvas)

    def render_clean(self, contact: Contact = NO_CONTACT, light_gain: float = 1.0) -> np.ndarray:
        """The noise-free tip region (float32, DN, the roi of the raw frame): pins, blur, lighting, background."""
        b = self._buf
        canvas = b.canvas
        if contact != self._canvas_contact:  # the pins moved: draw them (an untouched tip, most frames, did not)
            self._draw_pins(contact, canvas)
            self._canvas_contact = contact
        cv2.multiply(canvas, self.light, dst=b.f, scale=light_gain, dtype=cv2.CV_32F)
        cv2.add(b.f, self.background, dst=b.f)
        return b.f

    def render(self, contact: Contact = NO_CONTACT, rng: np.random.Generator | None = None,
               lights: bool = True) -> np.ndarray:
        """A raw uint8 frame (height, width) for this contact; rng draws flicker and camera noise.

        lights=False renders a dark frame (LED failure): only background and camera noise. Without rng the
        frame is noise-free (deterministic by construction).
        """
        c = self.config
        b = self._buf
        gain = 1.0
        if rng is not None and c.flicker > 0:
            gain = 1.0 + c.flicker * float(rng.standard_normal())
        if lights:
            clean = self.render_clean(contact, gain)
        else:
            b.f.fill(0.5)
            clean = b.f
        x0, y0, x1, y1 = self.roi
        frame = np.zeros((self.height, self.width), np.uint8)
        if rng is None:
            frame[y0:y1, x0:x1] = cv2.add(clean, 0.0, dtype=cv2.CV_8U)
            return frame
        h, w = clean.shape
        z = np.frombuffer(rng.bytes(h * w), dtype=np.uint8).reshape(h, w)
        cv2.LUT(z, self.z_lut, dst=b.g)  # standard normal
        level = cv2.add(clean, 0.0, dtype=cv2.CV_8U)
        sigma = cv2.LUT(level, self.sigma_lut)
        cv2.multiply(b.g, sigma, dst=b.g)
        cv2.add(clean, b.g, dst=frame[y0:y1, x0:x1], dtype=cv2.CV_8U)  # rounds and saturates to 0..255
        return frame


# Delta of the default simulated sensor (TacTipConfig(), sim_preprocess_config, reference = mean of 5
# frames) at a central contact, mean of 8 noisy frames: `tools/bench_tactile.py --calibrate` prints it.
# tests/sim/test_tactip.py re-renders points of it, so a renderer change that moves the curve fails there.
_CURVE = (  # (indentation mm, Delta)
    (0, 0.0044), (0.1, 0.0051), (0.2, 0.0078), (0.3, 0.0136), (0.4, 0.0232), (0.5, 0.0384),
    (0.6, 0.0534), (0.7, 0.0722), (0.8, 0.0941), (0.9, 0.1182), (1, 0.1452), (1.25, 0.2133),
    (1.5, 0.2852), (1.75, 0.3578), (2, 0.4267), (2.25, 0.4878), (2.5, 0.5416), (2.75, 0.5896),
    (3, 0.6309), (3.5, 0.6900), (4, 0.7281), (5, 0.7766), (6, 0.8007),
)
CURVE_INDENTATION_MM = tuple(p[0] for p in _CURVE)
CURVE_DEFORMATION = tuple(p[1] for p in _CURVE)


def deformation_curve(indentation_mm: float) -> float:
    """Delta of the default simulated sensor at a central contact, from the calibration table.

    A cheap stand-in (np.interp) for batch runs that do not render frames; the real path is
    render + Preprocess + SSIM. Off-centre and curved contacts read somewhat differently (docs/tactile.md).
    Past the table's end Delta stays at its last value (the SSIM saturates).
    """
    return float(np.interp(max(0.0, float(indentation_mm)), CURVE_INDENTATION_MM, CURVE_DEFORMATION))
