"""The tracker's simulated camera: SIM_MARKERS ground truth rendered into frames (gentlegrasp.sim.aruco_render)."""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp.comms.channels import SIM_MARKERS
from gentlegrasp.handover import geometry as ho

from .aruco_render import MarkerRenderer

log = logging.getLogger("aruco_tracker")


class SimSource:
    """The simulated camera: renders SIM_MARKERS ground truth into frames, at most --rate Hz.

    The capture utime of a frame is the utime of the SIM_MARKERS state it shows.
    """

    def __init__(self, bus: Any, renderer: MarkerRenderer, ids: dict[str, int], length: float, rate: float) -> None:
        self.renderer = renderer
        self.ids = ids
        self.length = length
        self.period = 1.0 / rate
        self._latest: Any = None
        self._fresh = False
        self._next = 0.0
        self.received = 0
        self.render_ms = 0.0
        bus.subscribe(SIM_MARKERS, msgs.sim_markers_t, self._on)

    def _on(self, msg: Any, _ch: str, _recv: int) -> None:
        self._latest = msg
        self._fresh = True
        self.received += 1

    def wait_s(self) -> float:
        """How long to wait before the next frame may be taken: until it is due (at most 50 ms, so that the
        loop stays responsive), or 5 ms while it is due and no new SIM_MARKERS has come."""
        left = self._next - time.monotonic()
        if left > 0:
            return min(0.05, left)
        return 0.0 if self._fresh else 0.005

    def frame(self) -> tuple[int, np.ndarray] | None:
        if not self._fresh or time.monotonic() < self._next:
            return None
        m = self._latest
        self._fresh = False
        self._next = max(self._next + self.period, time.monotonic())
        markers = []
        try:
            if m.a_visible:
                markers.append((self.ids["A"], ho.validate_transform(m.T_camera_a, "T_camera_a"), self.length))
            if m.c_visible:
                markers.append((self.ids["C"], ho.validate_transform(m.T_camera_c, "T_camera_c"), self.length))
        except ValueError as exc:
            log.warning("SIM_MARKERS ignored: %s", exc)
            return None
        t0 = time.perf_counter()
        img = self.renderer.render(markers)
        self.render_ms = 1e3 * (time.perf_counter() - t0)
        return int(m.utime), img
