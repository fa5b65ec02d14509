"""Fakes shared by the tests: devices this machine does not have."""

from __future__ import annotations

import time

import cv2
import numpy as np

import gentlegrasp_msgs as msgs
from gentlegrasp.comms import channels as C
from gentlegrasp.comms.bus import Bus, now_utime


class FakeV4L2Capture:
    """A cv2.VideoCapture standing in for a UVC camera behind OpenCV's V4L2 backend: auto_exposure is the
    V4L2 menu (1 manual, 3 aperture priority = auto), the exposure time is in 100 us and writable only in
    manual mode, within the camera's range; white balance temperature only with auto white balance off."""

    opened: list[tuple[object, int]] = []
    ignores_auto_exposure = False  # some cameras keep auto exposure whatever is asked
    ignores_auto_wb = False
    delivers_fps = 0.0  # frames per second it really delivers (0: as fast as asked for)

    def __init__(self, target, backend: int = cv2.CAP_ANY) -> None:
        FakeV4L2Capture.opened.append((target, backend))
        self.props = {cv2.CAP_PROP_AUTO_EXPOSURE: 3.0, cv2.CAP_PROP_EXPOSURE: 156.0, cv2.CAP_PROP_AUTO_WB: 1.0,
                      cv2.CAP_PROP_WB_TEMPERATURE: 4600.0, cv2.CAP_PROP_FRAME_WIDTH: 640.0,
                      cv2.CAP_PROP_FRAME_HEIGHT: 480.0, cv2.CAP_PROP_FPS: 30.0}
        self.sets: list[tuple[int, float]] = []
        self.rng = np.random.default_rng(0)

    def isOpened(self) -> bool:  # noqa: N802 (OpenCV's name)
        return True

    def getBackendName(self) -> str:  # noqa: N802
        return "V4L2"

    def set(self, prop: int, value: float) -> bool:
        self.sets.append((prop, value))
        p = self.props
        if prop == cv2.CAP_PROP_AUTO_EXPOSURE:
            if self.ignores_auto_exposure or value not in (1, 3):
                return False
        elif prop == cv2.CAP_PROP_EXPOSURE:
            if p[cv2.CAP_PROP_AUTO_EXPOSURE] != 1 or not 3 <= value <= 2047:
                return False
        elif prop == cv2.CAP_PROP_AUTO_WB:
            if self.ignores_auto_wb:
                return False
        elif prop == cv2.CAP_PROP_WB_TEMPERATURE:
            if p[cv2.CAP_PROP_AUTO_WB] != 0 or not 2800 <= value <= 6500:
                return False
        elif prop not in p:
            return False
        p[prop] = float(value)
        return True

    def get(self, prop: int) -> float:
        return self.props.get(prop, -1.0)

    def grab(self) -> bool:  # frames on the camera's own clock, whatever the reader does in between
        fps = self.delivers_fps or self.props[cv2.CAP_PROP_FPS]
        now = time.monotonic()
        self._next = max(getattr(self, "_next", now), now - 1.0 / fps) + 1.0 / fps
        time.sleep(max(0.0, self._next - now))
        return True

    def retrieve(self):  # noqa: ANN201
        w, h = int(self.props[cv2.CAP_PROP_FRAME_WIDTH]), int(self.props[cv2.CAP_PROP_FRAME_HEIGHT])
        if getattr(self, "_frame", np.empty(0)).shape[:2] != (h, w):
            self._frame = self.rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        self._frame[0, 0, 0] ^= 1  # not frozen
        return True, self._frame.copy()

    def read(self):  # noqa: ANN201
        self.grab()
        return self.retrieve()

    def release(self) -> None:
        pass


def tactile(finger: int, utime: int, d: float) -> msgs.tactile_state_t:
    m = msgs.tactile_state_t()
    m.utime, m.finger, m.deformation, m.contact = utime, finger, d, d > 0.05
    return m


class ControllerRig:
    """Plays the hand driver (HAND_STATE at 500 Hz) and the five tactile sensors (30 Hz) to a grasp controller
    on the bus; collects its GRASP_STATE, HAND_COMMAND and heartbeats."""

    def __init__(self, url: str, position: int = 3000, deformation: float = 0.0) -> None:
        self.bus = Bus(url)
        self.states: list = []
        self.commands: list = []
        self.heartbeats: list = []
        self.position = position
        self.defs = [deformation] * 5
        self.tactile_on = True
        self.bus.subscribe(C.GRASP_STATE, msgs.grasp_state_t, lambda m, c, r: self.states.append(m),
                           queue=5000)
        self.bus.subscribe(C.HAND_COMMAND, msgs.hand_command_t, lambda m, c, r: self.commands.append(m),
                           queue=5000)
        self.bus.subscribe(C.HEARTBEAT, msgs.heartbeat_t, lambda m, c, r: self.heartbeats.append(m))
        self._next_hand = self._next_tactile = 0
        self.last_tactile_utime = 0

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            now = now_utime()
            if now >= self._next_hand:
                h = msgs.hand_state_t()
                h.utime, h.position, h.current_ma, h.active = now, [self.position] * 3, [40, 40], True
                self.bus.publish(C.HAND_STATE, h)
                self._next_hand = now + 2000
            if now >= self._next_tactile and self.tactile_on:
                for i, ch in enumerate(C.TACTILE_CHANNELS):
                    self.bus.publish(ch, tactile(i, now, self.defs[i]))
                self.last_tactile_utime = now
                self._next_tactile = now + 33_333
            self.bus.handle(0.0005)

    def request(self, mode: int, setpoint: float | None = None) -> None:
        r = msgs.grasp_request_t()
        r.utime, r.mode, r.source = now_utime(), mode, "test"
        r.has_setpoint, r.setpoint = setpoint is not None, setpoint or 0.0
        self.bus.publish(C.GRASP_REQUEST, r)

    def estop(self, engaged: bool) -> None:
        e = msgs.estop_t()
        e.utime, e.engaged, e.source, e.reason = now_utime(), engaged, "test", "test"
        self.bus.publish(C.ESTOP, e)

    def wait_for(self, pred, timeout: float = 3.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.pump(0.02)
            if self.states and pred(self.states[-1]):
                return self.states[-1]
        raise AssertionError(f"timed out; last state {self.states[-1] if self.states else None}")

    def wait_first_state(self, timeout_s: float = 20.0) -> None:
        """Until a GRASP_STATE that has seen a hand state."""
        end = time.monotonic() + timeout_s
        while not any(s.hand_utime for s in self.states) and time.monotonic() < end:
            self.pump(0.02)
        assert self.states, "no GRASP_STATE from the controller"
