"""The TacTip's pin displacement field: shear (the load) apart from squeeze, and incipient slip.

Δ = 1 − SSIM mixes the squeeze (normal indentation) with the load (skin shear as the object's weight
comes onto the tips), so a controller on Δ alone opens the hand exactly when the load rises. The
pins tell the two apart, as the TacTip group measures them (pin centroids by blob detection, tracked
from frame to frame against the reference frame's pins; James & Lepora, "Slip detection for grasp
stabilisation with a multi-fingered tactile robot hand", 2020, classify slip from these displacements):

* squeeze: a contact pushes the pins radially away from its centre and nearer the camera, where they
  look larger. That field is symmetric about the contact centre.
* load: skin shear moves the pins in the contact together, the same way.
* so the mean displacement of the pins in the contact, weighted by how much each one grew (a weight
  that is itself symmetric about the contact centre), cancels the squeeze and keeps the shear.
* incipient slip: as the tangential load nears friction the contact's rim slips first (Cattaneo-Mindlin)
  and the shear runs away; at gross slip the traction drops to kinetic friction and the skin snaps
  back. Either shows as a fast change of that shear between frames.

Units: displacements in pin pitches (the mean spacing of the reference's pins, so the numbers do not
depend on the image size), x = image columns, y = image rows. Pure: numpy and OpenCV on the sensor
image, no I/O; one PinField per sensor (it reuses buffers and keeps the tracking state).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


class ShearConfigError(ValueError):
    """A shear-measurement setting is out of range; the message names it."""


@dataclass(frozen=True)
class ShearConfig:
    threshold: int = 130  # grey level above which a pixel is pin (white tips on a dark skin)
    min_area_px: int = 6  # a smaller blob is noise
    merged_area: float = 2.6  # a blob this many times its pin's reference area holds two pins: not used
    match_radius: float = 0.45  # a lost pin is looked for this far (pitches) from where it was
    pressed_growth: float = 0.12  # a pin grown by more than this share of its reference area is in the contact
    min_pressed: int = 3  # fewer pressed pins: no contact, no shear
    # incipient slip: the shear changes faster than slip_rate (pitches/s) between frames, or jumps by more
    # than slip_jump (pitches) in one frame; the flag then stays up hold_s
    slip_rate: float = 1.0
    slip_jump: float = 0.05
    hold_s: float = 0.1
    max_gap_s: float = 0.2  # frames further apart than this are not compared (a camera gap)
    downsample: int = 1  # find the pins in the image shrunk by this factor (INTER_AREA): cheaper, coarser

    def validate(self) -> ShearConfig:
        if not 0 < self.threshold < 255:
            raise ShearConfigError(f"threshold must be in 1..254, got {self.threshold!r}")
        for name in ("min_area_px", "min_pressed"):
            if getattr(self, name) < 1:
                raise ShearConfigError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("merged_area", "match_radius", "pressed_growth", "slip_rate", "slip_jump", "max_gap_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ShearConfigError(f"{name} must be a positive number, got {v!r}")
        if not (math.isfinite(self.hold_s) and self.hold_s >= 0):
            raise ShearConfigError(f"hold_s must be >= 0, got {self.hold_s!r}")
        return self


@dataclass(frozen=True)
class ShearReading:
    utime: int  # capture time of the frame
    pins: int  # reference pins found in this frame
    pressed: int  # pins in the contact (grown past pressed_growth)
    shear_x: float  # shear: growth-weighted mean displacement of the pressed pins, pitches
    shear_y: float
    dshear_x: float  # its change since the previous frame, pitches (0 for the first frame compared)
    dshear_y: float
    dt_s: float  # time since that frame (0: nothing to compare with)
    growth: float  # mean area growth of the pressed pins (the squeeze seen by the pins)
    slip_score: float  # how fast the shear changes, pitches/s
    slip: bool  # incipient slip flagged (held hold_s)

    @property
    def shear(self) -> float:
        return math.hypot(self.shear_x, self.shear_y)


def _blobs(binary: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels, areas and centroids of the connected pin blobs (8-connected)."""
    _n, labels, stats, centroids = cv2.connectedComponentsWithStatsWithAlgorithm(
        binary, 8, cv2.CV_32S, cv2.CCL_GRANA)
    return labels, stats[:, cv2.CC_STAT_AREA], centroids


class PinField:
    """Tracks a TacTip's pins from its reference frame and measures shear and incipient slip per frame."""

    def __init__(self, reference: np.ndarray, config: ShearConfig | None = None) -> None:
        self.config = (config or ShearConfig()).validate()
        self._binary: np.ndarray | None = None
        self.set_reference(reference)

    def set_reference(self, reference: np.ndarray) -> None:
        """Take the pins of an undeformed frame as the reference (and restart the tracking)."""
        ref = self._check(reference)
        c = self.config
        self._binary = np.empty_like(ref)
        labels, area, cen = self._find(ref, 0, ref.shape[0], 0, ref.shape[1])
        keep = np.flatnonzero(area[1:] >= c.min_area_px) + 1
        if keep.size < 7:
            raise ValueError(f"reference frame shows {keep.size} pins: not a TacTip image (or a wrong threshold)")
        self.p0 = cen[keep].astype(np.float64)
        self.a0 = area[keep].astype(np.float64)
        d = np.sqrt(((self.p0[:, None, :] - self.p0[None, :, :]) ** 2).sum(-1))
        np.fill_diagonal(d, np.inf)
        self.pitch = float(np.median(d.min(axis=1)))  # once per reference: a dense matrix is fine
        self.shape = ref.shape
        self.reset()

    def reset(self) -> None:
        """Forget the tracking (pins back at their reference places) and the previous frame."""
        self.p = self.p0.copy()
        self._near: np.ndarray | None = None  # pins pressed in the previous frame (where to look)
        self._prev: tuple[int, float, float] | None = None  # (utime, shear x, shear y)
        self._slip_until = -1

    @property
    def n_pins(self) -> int:
        return len(self.p0)

    def _check(self, image: np.ndarray) -> np.ndarray:
        a = np.asarray(image)
        if a.ndim != 2 or a.dtype != np.uint8:
            raise ValueError(f"sensor image must be 2-D uint8 greyscale, got shape {a.shape} dtype {a.dtype}")
        if hasattr(self, "shape") and a.shape != self.shape:
            raise ValueError(f"image shape {a.shape} differs from the reference's {self.shape}")
        return a

    def _threshold(self, image: np.ndarray) -> np.ndarray:
        k = self.config.downsample
        if k > 1:
            h, w = image.shape
            image = cv2.resize(image, (w // k, h // k), interpolation=cv2.INTER_AREA)
            if self._binary is None or self._binary.shape != image.shape:
                self._binary = np.empty_like(image)
        cv2.threshold(image, self.config.threshold, 255, cv2.THRESH_BINARY, dst=self._binary)
        return self._binary

    def _find(self, image: np.ndarray, r0: int, r1: int, c0: int, c1: int):
        """Pin blobs in rows r0..r1, columns c0..c1: labels (of the window, at the working scale), areas
        (in full-scale pixels) and centroids (full-scale image coordinates)."""
        k = self.config.downsample
        if k > 1:
            r0, c0 = r0 // k * k, c0 // k * k
        binary = self._threshold(image)
        labels, area, cen = _blobs(binary[r0 // k:(r1 + k - 1) // k, c0 // k:(c1 + k - 1) // k])
        if k > 1:
            return labels, area * (k * k), (cen + (c0 // k, r0 // k) + 0.5) * k - 0.5
        if r0 or c0:
            cen = cen + (c0, r0)
        return labels, area, cen

    def _window(self) -> tuple[int, int, int, int]:
        """Rows and columns to look at: around the pins pressed in the previous frame (the contact moves
        little between frames), or the whole image when there was none."""
        h, w = self.shape
        if self._near is None:
            return 0, h, 0, w
        m = 2.0 * self.pitch
        q = self.p[self._near]
        x0, y0 = q.min(axis=0) - m
        x1, y1 = q.max(axis=0) + m
        return max(0, int(y0)), min(h, int(y1) + 2), max(0, int(x0)), min(w, int(x1) + 2)

    def measure(self, image: np.ndarray, utime: int) -> ShearReading:
        """Find the pins in this frame, update the tracking, and measure shear and incipient slip."""
        c = self.config
        img = self._check(image)
        r0, r1, c0, c1 = self._window()
        labels, area, cen = self._find(img, r0, r1, c0, c1)
        p = self.p
        k = c.downsample
        col = np.rint((p[:, 0] + 0.5) / k - 0.5).astype(np.intp) - c0 // k  # centroids lie in the image
        row = np.rint((p[:, 1] + 0.5) / k - 0.5).astype(np.intp) - r0 // k
        hh, ww = labels.shape
        inside = (col >= 0) & (col < ww) & (row >= 0) & (row < hh)
        idx = np.zeros(len(p), np.intp)
        idx[inside] = labels[row[inside], col[inside]]  # the blob under each pin's last position
        claimed = np.bincount(idx, minlength=len(area))
        a = area[idx].astype(np.float64)
        ok = (idx > 0) & (claimed[idx] == 1) & (a >= c.min_area_px) & (a <= c.merged_area * self.a0)
        lost = np.flatnonzero((idx == 0) & inside)
        if lost.size:  # moved further than its radius (or vanished): the nearest unclaimed blob nearby
            free = np.flatnonzero((claimed == 0) & (area >= c.min_area_px))
            free = free[free > 0]
            if free.size:
                d2 = ((p[lost, None, :] - cen[None, free, :]) ** 2).sum(-1)
                j = d2.argmin(axis=1)
                near = d2[np.arange(lost.size), j] <= (c.match_radius * self.pitch) ** 2
                hit = free[j[near]]
                uniq = np.bincount(hit, minlength=len(area))[hit] == 1
                li, hi = lost[near][uniq], hit[uniq]
                idx[li], a[li] = hi, area[hi]
                ok[li] = (a[li] <= c.merged_area * self.a0[li])
        before = p[ok].copy()
        p[ok] = cen[idx[ok]]
        growth = np.where(ok, a / self.a0 - 1.0, 0.0)
        wgt = np.maximum(growth - c.pressed_growth, 0.0)
        pressed = int(np.count_nonzero(wgt))
        sw = float(wgt.sum())
        self._near = np.flatnonzero(wgt > 0.0) if pressed >= c.min_pressed else None
        if pressed >= c.min_pressed and sw > 0.0:
            disp = (p - self.p0) / self.pitch
            sx = float(wgt @ disp[:, 0]) / sw
            sy = float(wgt @ disp[:, 1]) / sw
            g = float(wgt @ growth) / sw
        else:
            sx = sy = g = 0.0
            pressed = 0
            # no contact: every found pin is back at (or near) its reference place; re-anchor so that
            # tracking errors cannot accumulate from one touch to the next
            p[ok] = self.p0[ok]
        # change since the previous frame, of the pins found in both (a pin that drops in or out of the
        # found set must not read as motion)
        dsx = dsy = dt = score = 0.0
        prev = self._prev
        if prev is not None and pressed:
            gap = (utime - prev[0]) * 1e-6
            both = ok & prev[1]
            wb = np.where(both[ok], wgt[ok], 0.0)
            swb = float(wb.sum())
            if 0.0 < gap <= c.max_gap_s and swb > 0.0:
                moved = (p[ok] - before) / self.pitch
                dt, dsx, dsy = gap, float(wb @ moved[:, 0]) / swb, float(wb @ moved[:, 1]) / swb
                step = math.hypot(dsx, dsy)
                score = step / gap
                if score > c.slip_rate or step > c.slip_jump:
                    self._slip_until = utime + int(c.hold_s * 1e6)
        # only a frame with a contact is compared with the next (the first frame of a touch is not a slip)
        self._prev = (utime, ok) if pressed else None
        slip = bool(pressed) and utime <= self._slip_until
        return ShearReading(utime, int(np.count_nonzero(ok)), pressed, sx, sy, dsx, dsy, dt, g, score, slip)

    def idle(self, utime: int) -> ShearReading:
        """A frame without contact (the sensor's Delta says so): no pins measured, tracking re-anchored."""
        self.reset()
        return ShearReading(utime, 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False)


class ShearSensor:
    """One fingertip's shear measurement beside its TactileSensor: a PinField on the sensor's current
    reference, re-made when the reference is retaken; pins measured only on frames in contact."""

    def __init__(self, config: ShearConfig | None = None) -> None:
        self.config = (config or ShearConfig()).validate()
        self.field: PinField | None = None
        self.reference_utime = 0

    def on_reading(self, image: np.ndarray, utime: int, contact: bool, reference: np.ndarray,
                   reference_utime: int) -> ShearReading:
        """The shear reading of a frame the TactileSensor turned into a reading (its contact flag and
        reference)."""
        if self.field is None or reference_utime != self.reference_utime:
            self.field = PinField(reference, self.config)
            self.reference_utime = reference_utime
        if not contact:
            return self.field.idle(utime)
        return self.field.measure(image, utime)

    def idle(self, utime: int) -> ShearReading:
        """A frame known to be untouched without looking at it."""
        if self.field is not None:
            return self.field.idle(utime)
        return ShearReading(utime, 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False)


NO_SHEAR = ShearReading(0, 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False)


def shear_message(finger: int, seq: int, r: ShearReading, reference_utime: int, processing_us: int) -> object:
    """The tactile_shear_t of one frame's reading."""
    import gentlegrasp_msgs as msgs

    m = msgs.tactile_shear_t()
    m.utime = int(r.utime)
    m.seq = int(seq)
    m.finger = int(finger)
    m.pins, m.pressed = int(r.pins), int(r.pressed)
    m.shear_x, m.shear_y = float(r.shear_x), float(r.shear_y)
    m.dshear_x, m.dshear_y = float(r.dshear_x), float(r.dshear_y)
    m.dt_s = float(r.dt_s)
    m.growth = float(r.growth)
    m.slip_score = float(r.slip_score)
    m.slip = bool(r.slip)
    m.processing_us = int(max(0, min(2**31 - 1, processing_us)))
    m.reference_utime = int(reference_utime)
    return m
