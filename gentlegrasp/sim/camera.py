"""The simulated TacTip camera: mini-TacTip frames (gentlegrasp.sim.tactip) behind the camera interface.

:class:`SimulatedCamera` renders frames for the contact state given by a callable (the process feeds
it from SIM_CONTACT), and can simulate camera faults (frozen frame, dark frame, camera gone) for fault
tests. ``capture(contact, utime)`` is the same thing synchronously, for batch runs on a simulated clock.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from gentlegrasp.comms.bus import now_utime
from gentlegrasp.vision.camera import CameraError, Frame, FrameSource, Preprocess, PreprocessConfig

from .tactip import NO_CONTACT, Contact, TacTipConfig, TacTipRenderer

log = logging.getLogger("gentlegrasp.sim.camera")

FAULTS = ("none", "frozen", "dark", "disconnected")


def sim_preprocess_config(tip: TacTipConfig, size: int = 256, mask: float = 0.98) -> PreprocessConfig:
    """The preprocessing a real TacTip is set up with, for the simulated frame: a square around the tip."""
    side = int(math.ceil(2 * tip.image_radius_px + 10))
    w, h = tip.native_size
    side = min(side, w, h)
    x = int(round((w - side) / 2 + tip.centre_offset_px[0]))
    y = int(round((h - side) / 2 + tip.centre_offset_px[1]))
    x, y = max(0, min(x, w - side)), max(0, min(y, h - side))
    return PreprocessConfig(crop=(x, y, side, side), size=(size, size), mask=mask)


def sim_sensor_config(tip: TacTipConfig, size: int = 256, mask: float = 0.98) -> tuple[TacTipConfig, PreprocessConfig]:
    """The same tip rendered straight at the sensor image's resolution: what the raw frame would be after
    sim_preprocess_config's crop and INTER_AREA resize, without rendering the raw frame.

    The crop's side over the output size is the downscale k: the tip's radius, blur and centre shrink by k,
    and area averaging over ~k^2 raw pixels divides the camera noise's variance by k^2 (read and shot noise
    alike). The sensor then only applies the mask. The raw path stays available for real cameras and for
    the tests that check this one against it (same Delta at the same contact)."""
    raw = sim_preprocess_config(tip, size=size, mask=mask)
    x, y, side, _ = raw.crop  # type: ignore[misc]
    k = side / float(size)
    w, h = tip.native_size
    # The tip centre in raw pixels, then in the output (pixel centres map as (u + 0.5) / k - 0.5).
    cx_raw = (w - 1) / 2.0 + tip.centre_offset_px[0] - x
    cy_raw = (h - 1) / 2.0 + tip.centre_offset_px[1] - y
    cx, cy = (cx_raw + 0.5) / k - 0.5, (cy_raw + 0.5) / k - 0.5
    small = replace(
        tip, native_size=(size, size), image_radius_px=tip.image_radius_px / k, blur_px=tip.blur_px / k,
        centre_offset_px=(cx - (size - 1) / 2.0, cy - (size - 1) / 2.0),
        read_noise_dn=tip.read_noise_dn / k, shot_noise_dn2_per_dn=tip.shot_noise_dn2_per_dn / (k * k),
    )
    return small, PreprocessConfig(crop=None, size=None, mask=mask)


class SimulatedCamera(FrameSource):
    """Renders mini-TacTip frames at fps for the contact that contact_fn() returns.

    fault (settable at any time): 'none'; 'frozen' (the same frame over and over, as a stuck driver
    delivers); 'dark' (LEDs off); 'disconnected' (no frames at all, the source reports it lost, and
    it comes back when the fault is cleared).
    """

    def __init__(self, renderer: TacTipRenderer | None = None, preprocess: Preprocess | None = None,
                 contact_fn: Callable[[], Contact] | None = None, fps: float = 30.0,
                 rng: np.random.Generator | None = None, name: str = "sim") -> None:
        self.renderer = renderer or TacTipRenderer()
        super().__init__(preprocess or Preprocess(sim_preprocess_config(self.renderer.config)))
        self.contact_fn = contact_fn or (lambda: NO_CONTACT)
        self.fps = fps
        self.rng = rng if rng is not None else np.random.default_rng()
        self.name = name
        self._fault = "none"
        self._frozen: np.ndarray | None = None
        self._next = 0.0
        self._last_raw: np.ndarray | None = None

    @property
    def fault(self) -> str:
        return self._fault

    @fault.setter
    def fault(self, mode: str) -> None:
        if mode not in FAULTS:
            raise ValueError(f"unknown camera fault {mode!r}; expected one of {', '.join(FAULTS)}")
        if mode == "frozen":
            self._frozen = self._last_raw
        self._fault = mode

    # synchronous use (batch runs on a simulated clock) --------------------------------------------
    def render_raw(self, contact: Contact) -> np.ndarray | None:
        """The raw frame the camera would deliver now under the current fault (None: no frame)."""
        mode = self._fault
        if mode == "disconnected":
            return None
        if mode == "frozen" and self._frozen is not None:
            return self._frozen
        raw = self.renderer.render(contact, self.rng, lights=(mode != "dark"))
        self._last_raw = raw
        if mode == "frozen":
            self._frozen = raw
        return raw

    def capture(self, contact: Contact, utime: int) -> Frame | None:
        """Render, apply faults and preprocess one frame at utime, without the thread."""
        raw = self.render_raw(contact)
        if raw is None:
            return None
        self.captured += 1
        return Frame(self.preprocess(raw), utime, self.captured)

    # live use: frames at fps, rendered in the consumer's thread ----------------------------------
    # A simulated camera has no device to keep up with, so it needs no capture thread: wait() renders
    # each frame when it is due, in the caller's thread. The observable behaviour is a camera's (frames
    # at fps stamped with their exposure time, a late consumer skips frames rather than receiving a
    # burst, faults as a real camera shows them); a thread per camera would only add interpreter
    # switches and cache traffic for five sensors sharing two cores.
    def _open(self) -> None:
        if self._fault == "disconnected":
            raise CameraError("simulated camera disconnected")
        self._next = time.monotonic()

    def start(self) -> SimulatedCamera:
        self._open()
        self.connected = True
        self._stop.clear()
        return self

    def stop(self) -> None:
        self._stop.set()

    def wait(self, timeout: float) -> Frame | None:
        """The next frame, rendered when its exposure time comes (None if that is after timeout s)."""
        now = time.monotonic()
        if self._next - now > timeout or self._stop.is_set():
            if timeout > 0:
                self._stop.wait(timeout)
            return None
        if self._next > now:
            self._stop.wait(self._next - now)
            now = time.monotonic()
        period = 1.0 / self.fps
        self._next += period
        if now - self._next > period:  # fell behind (a loaded machine): skip frames, never burst
            self._next = now + period
        utime = now_utime()  # exposure time of this frame
        raw = self.render_raw(self.contact_fn())
        if raw is None:
            if self.connected:
                log.warning("%s: camera lost (simulated camera disconnected)", self.name)
            self.connected, self.error = False, "simulated camera disconnected"
            return None
        if not self.connected:
            self.connected, self.reconnects = True, self.reconnects + 1
            log.info("%s: camera back", self.name)
        try:
            image = self.preprocess(raw)
        except ValueError as exc:
            self.error = f"bad frame: {exc}"
            return None
        self.captured += 1
        self.error = ""
        self.last_capture_mono = time.monotonic()
        self._latest = Frame(image, utime, self.captured)
        self._taken = self.captured
        return self._latest

