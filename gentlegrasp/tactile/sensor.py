"""One fingertip's sensor logic: the reference, frame checks (stale, frozen, dark, late), readings.

Pure (frames in, readings out); the process shell adds the camera and the bus.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from .ssim import Deformation, available_backends

log = logging.getLogger("gentlegrasp.tactile.sensor")

CONTACT_THRESHOLD = 0.05  # Delta above which a finger is in contact (the seed paper, after James et al.)


@dataclass(frozen=True)
class SensorConfig:
    threshold: float = CONTACT_THRESHOLD
    reference_frames: int = 5  # frames averaged into a reference
    still_delta: float = 0.025  # a reference frame further than this from their mean: not still, retake
    reference_tries: int = 3  # then accept a moving reference (and say so)
    frame_timeout_s: float = 0.5  # no new frame for this long: camera lost
    late_frames: float = 3.0  # no frame for this many periods: degraded
    frozen_frames: int = 5  # this many identical frames in a row: camera frozen
    dark_level: float = 6.0  # mean grey level below which a frame is dark (LEDs off, lens covered)
    dark_fraction: float = 0.25  # ... or below this fraction of the reference's mean
    rate_hz: float = 30.0  # the camera's nominal rate
    backend: str | None = None  # SSIM kernel; None = default_backend()

    def validate(self) -> SensorConfig:
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"contact threshold must be in (0, 1), got {self.threshold}")
        if self.reference_frames < 1 or self.reference_tries < 1 or self.frozen_frames < 2:
            raise ValueError("reference frames and tries must be >= 1, frozen frames >= 2")
        if not (self.frame_timeout_s > 0 and self.rate_hz > 0):
            raise ValueError("frame timeout and rate must be positive")
        if self.backend is not None and self.backend not in available_backends():
            raise ValueError(f"SSIM backend {self.backend!r} is not available here ({', '.join(available_backends())})")
        return self


@dataclass(frozen=True)
class Reading:
    utime: int  # capture utime of the frame
    deformation: float
    ssim: float
    contact: bool
    reference_utime: int


HEALTH_STARTING, HEALTH_OK, HEALTH_DEGRADED, HEALTH_FAULT = "starting", "ok", "degraded", "fault"


class TactileSensor:
    """One fingertip's logic: takes its reference, checks every frame, turns good frames into readings.

    * Reference: the mean of ``reference_frames`` consecutive good frames (rounded to uint8). A mean
      rather than one frame because it divides the reference's camera noise by sqrt(n), so an untouched
      sensor's Delta is mostly the live frame's noise (simulated tip: 0.0044, against 0.0072 with a
      single-frame reference); a mean rather than a median because a median of few frames removes less
      Gaussian noise. If any
      of the frames is more than ``still_delta`` from their mean the tip moved while it was taken, and
      it is retaken (``reference_tries`` times, then kept and reported as degraded).
    * A re-reference request collects a new reference while readings continue against the old one.
    * A frame identical to the previous one is stale (a live camera's noise never repeats): it gives
      no reading, and ``frozen_frames`` of them in a row is a frozen-camera fault. A dark frame gives
      no reading either (its Delta would read as a hard squeeze). No frame within ``frame_timeout_s``
      is a lost camera. Recovery is automatic on the next good frame; the reference is kept (taking a
      new one could happen mid-grasp and zero the reading of a loaded finger).
    """

    def __init__(self, config: SensorConfig | None = None) -> None:
        self.config = (config or SensorConfig()).validate()
        self.deformation: Deformation | None = None
        self.reference_utime = 0
        self._collect: list[np.ndarray] = []
        self._collect_utime = 0
        self._tries = 0
        self._collecting = True
        self._prev: np.ndarray | None = None
        self._identical = 0
        self._last_frame_s: float | None = None
        self._started_s: float | None = None
        self.health = HEALTH_STARTING
        self.detail = "taking the reference"
        self.counters = {"frames": 0, "readings": 0, "identical": 0, "dark": 0, "lost": 0, "frozen": 0,
                         "references": 0, "moving_references": 0}
        self._fault_kind = ""
        self._retake = ""  # why the last reference attempt was discarded
        self._moving_reference = ""  # why the current reference is suspect ('' = it is good)

    # -- requests ------------------------------------------------------------------------------
    def request_reference(self) -> None:
        """Take a new reference from the next good frames (readings continue meanwhile)."""
        self._collecting = True
        self._collect = []
        self._tries = 0

    @property
    def collecting(self) -> bool:
        return self._collecting

    # -- frames --------------------------------------------------------------------------------
    def on_frame(self, image: np.ndarray, utime: int, now_s: float) -> Reading | None:
        """Check one new frame; a Reading if it is good and a reference exists, else None."""
        c = self.config
        self.counters["frames"] += 1
        self._last_frame_s = now_s
        if self._prev is not None and self._prev.shape == image.shape and np.array_equal(self._prev, image):
            self._identical += 1
            self.counters["identical"] += 1
            if self._identical + 1 >= c.frozen_frames:
                self._fault("frozen", f"camera frozen: {self._identical + 1} identical frames")
            else:
                self._set(HEALTH_DEGRADED, f"repeated frame ({self._identical + 1} identical)")
            return None
        self._identical = 0
        self._prev = image.copy()
        mean = float(cv2.mean(image)[0])
        ref_mean = float(cv2.mean(self.deformation.reference)[0]) if self.deformation is not None else 0.0
        if mean < max(c.dark_level, c.dark_fraction * ref_mean):
            self.counters["dark"] += 1
            self._fault("dark", f"camera dark: mean grey {mean:.1f} (reference {ref_mean:.1f})")
            return None
        if self.deformation is not None and image.shape != self.deformation.shape:
            self._fault("size", f"frame size changed: {image.shape} vs reference {self.deformation.shape}")
            return None
        self._fault_kind = ""
        if self._collecting:
            self._add_reference_frame(image, utime)
        if self.deformation is None:
            self._set(HEALTH_STARTING, self._retake or "taking the reference")
            return None
        delta = self.deformation(image)
        self.counters["readings"] += 1
        if self._moving_reference:
            self._set(HEALTH_DEGRADED, self._moving_reference)
        else:
            self._set(HEALTH_OK, "re-referencing" if self._collecting else "")
        return Reading(utime, delta, self.deformation.last_ssim, delta > c.threshold, self.reference_utime)

    def _add_reference_frame(self, image: np.ndarray, utime: int) -> None:
        c = self.config
        self._collect.append(image.copy())
        self._collect_utime = utime
        if len(self._collect) < c.reference_frames:
            return
        frames, self._collect = self._collect, []
        ref = np.rint(np.mean(np.stack(frames), axis=0, dtype=np.float32)).astype(np.uint8)
        self._tries += 1
        d = Deformation(ref, c.backend)
        worst = max(d(f) for f in frames) if len(frames) > 1 else 0.0
        if worst > c.still_delta and self._tries < c.reference_tries:
            self._retake = f"reference frames not still (Delta {worst:.3f}); retaking"
            log.info(self._retake)
            return
        self._collecting = False
        self.deformation = d
        self.reference_utime = self._collect_utime
        self.counters["references"] += 1
        self._moving_reference = self._retake = ""
        if worst > c.still_delta:
            self.counters["moving_references"] += 1
            self._moving_reference = f"reference taken while moving (Delta {worst:.3f}); re-reference"
            log.warning(self._moving_reference)

    def on_idle(self, now_s: float) -> None:
        """Call when no frame came (e.g. a wait timed out): detects a late or lost camera."""
        c = self.config
        if self._started_s is None:
            self._started_s = now_s
        last = self._last_frame_s if self._last_frame_s is not None else self._started_s
        silent = now_s - last
        if silent > c.frame_timeout_s:
            if self._fault_kind != "lost":
                self.counters["lost"] += 1
            self._fault("lost", f"camera lost: no frame for {silent:.1f} s")
        elif silent > c.late_frames / c.rate_hz and self.health == HEALTH_OK:
            self._set(HEALTH_DEGRADED, f"late frame: none for {silent * 1e3:.0f} ms")

    def _fault(self, kind: str, detail: str) -> None:
        if kind != self._fault_kind and kind == "frozen":
            self.counters["frozen"] += 1
        self._fault_kind = kind
        self._set(HEALTH_FAULT, detail)

    def _set(self, health: str, detail: str) -> None:
        self.health, self.detail = health, detail
