"""Camera sources behind one interface: preprocessing, an OpenCV camera.

Every source delivers :class:`Frame` objects (preprocessed uint8 greyscale image, capture utime,
source sequence number) from a capture thread that keeps only the newest frame, as the TacTip
group's and the seed paper's asynchronous pipelines do: a slow consumer never sees an old frame, it
just skips frames. A consumer calls ``wait(timeout)`` for the next frame newer than the last one it
got; ``status()`` says whether the camera is delivering.

* :class:`OpenCVCamera` opens a device index or /dev/videoN with V4L2 (a video file works too, which
  tests use), sets frame size, frame rate, MJPG and manual exposure / white balance in V4L2's units,
  reads them back (and can refuse to deliver while they are automatic), discards the first frames, and
  reopens the device when it disappears.

The simulated TacTip camera (gentlegrasp.sim.camera.SimulatedCamera) is a source behind the same
interface.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from gentlegrasp.comms.bus import now_utime

log = logging.getLogger("gentlegrasp.vision.camera")


# -- preprocessing -------------------------------------------------------------------------------

@dataclass(frozen=True)
class PreprocessConfig:
    """What turns a raw camera frame into the sensor image (the same for real and simulated frames)."""

    crop: tuple[int, int, int, int] | None = None  # x, y, width, height in the raw frame
    crop_size: int = 0  # if no crop: a centred square of this side (0 = the whole frame)
    size: tuple[int, int] | None = (256, 256)  # output width, height (INTER_AREA); None = keep
    mask: float = 0.0  # circular mask radius as a fraction of half the output's short side; 0 = none

    def validate(self) -> PreprocessConfig:
        if self.crop is not None and (len(self.crop) != 4 or self.crop[2] < 7 or self.crop[3] < 7 or
                                      self.crop[0] < 0 or self.crop[1] < 0):
            raise ValueError(f"crop must be x,y,width,height with width, height >= 7, got {self.crop}")
        if self.size is not None and (len(self.size) != 2 or min(self.size) < 7):
            raise ValueError(f"output size must be at least 7x7, got {self.size}")
        if not 0.0 <= self.mask <= 2.0:
            raise ValueError(f"mask must be a radius fraction in 0..2, got {self.mask}")
        if self.crop_size < 0:
            raise ValueError(f"crop size must be >= 0, got {self.crop_size}")
        return self


class Preprocess:
    """grey -> crop -> resize (INTER_AREA) -> circular mask. Pure; keeps only the mask it reuses."""

    def __init__(self, config: PreprocessConfig | None = None) -> None:
        self.config = (config or PreprocessConfig()).validate()
        self._mask: np.ndarray | None = None

    def crop_box(self, width: int, height: int) -> tuple[int, int, int, int]:
        c = self.config
        if c.crop is not None:
            x, y, w, h = c.crop
            if x + w > width or y + h > height:
                raise ValueError(f"crop {c.crop} does not fit a {width}x{height} frame")
            return x, y, w, h
        if c.crop_size:
            s = min(c.crop_size, width, height)
            return (width - s) // 2, (height - s) // 2, s, s
        return 0, 0, width, height

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        img = frame
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        if img.dtype != np.uint8:
            raise ValueError(f"camera frame must be 8-bit, got dtype {img.dtype}")
        x, y, w, h = self.crop_box(img.shape[1], img.shape[0])
        img = img[y:y + h, x:x + w]
        size = self.config.size
        if size is not None and (w, h) != tuple(size):
            img = cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)
        else:
            img = img.copy()  # never hand out a view of the camera's buffer
        if self.config.mask > 0:
            if self._mask is None or self._mask.shape != img.shape:
                self._mask = circular_mask(img.shape, self.config.mask)
            cv2.bitwise_and(img, self._mask, dst=img)
        return img


def circular_mask(shape: tuple[int, int], fraction: float) -> np.ndarray:
    """255 inside a centred circle of radius fraction * half the short side, 0 outside (uint8)."""
    h, w = shape
    m = np.zeros((h, w), np.uint8)
    r = fraction * min(h, w) / 2.0
    shift = 4
    cv2.circle(m, (round((w - 1) / 2 * 16), round((h - 1) / 2 * 16)), max(1, round(r * 16)), 255, -1,
               cv2.LINE_8, shift)
    return m


class Grey:
    """Preprocessing that only turns BGR into grey (uint8): for sources whose frames need nothing else (the tracker)."""

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        if frame.ndim == 3:
            return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        return frame


# -- the interface -------------------------------------------------------------------------------

@dataclass(frozen=True)
class Frame:
    image: np.ndarray  # preprocessed uint8 greyscale
    utime: int  # capture time
    seq: int  # source counter, +1 per captured frame


class FrameSource:
    """Capture in a thread, keep only the newest frame. Subclasses implement _open/_grab/_close."""

    name = "source"

    def __init__(self, preprocess: Preprocess | None = None) -> None:
        self.preprocess = preprocess or Preprocess()
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._taken = -1  # seq of the last frame handed out by wait()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.connected = False
        self.error = ""  # why the camera is not delivering, '' when it is
        self.captured = 0
        self.reconnects = 0
        self.last_capture_mono = 0.0

    # subclass hooks: _grab returns (raw image, capture utime) or None if the camera failed
    def _open(self) -> None: ...
    def _grab(self) -> tuple[np.ndarray, int] | None: ...
    def _close(self) -> None: ...
    def _retry_s(self) -> float:
        return 0.5

    def start(self) -> FrameSource:
        """Open the camera (raising a clear error if it cannot) and start the capture thread."""
        self._open()
        self.connected = True
        self._thread = threading.Thread(target=self._run, name=f"capture-{self.name}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread:
            self._thread.join(timeout=2.0)
            self._thread = None
        try:
            self._close()
        except Exception:  # closing a vanished device may fail; we are leaving anyway
            log.debug("close failed", exc_info=True)

    def _run(self) -> None:
        seq = 0
        while not self._stop.is_set():
            if not self.connected:
                try:
                    self._open()
                    self.connected = True
                    self.error = ""
                    self.reconnects += 1
                    log.info("%s: camera back", self.name)
                except Exception as exc:
                    self.error = str(exc)
                    self._stop.wait(self._retry_s())
                    continue
            try:
                got = self._grab()
            except Exception as exc:  # a driver error is a lost camera, not a dead process
                got = None
                self.error = f"capture failed: {exc}"
            if got is None:
                if self._stop.is_set():
                    break
                self.connected = False
                if not self.error or self.error.startswith("bad frame"):
                    self.error = "camera delivered no frame"
                log.warning("%s: camera lost (%s)", self.name, self.error)
                try:
                    self._close()
                except Exception:
                    log.debug("close failed", exc_info=True)
                self._stop.wait(self._retry_s())
                continue
            raw, utime = got
            if raw is None:  # a source may skip a frame (simulated "no new frame" without a failure)
                continue
            try:
                image = self.preprocess(raw)
            except ValueError as exc:
                self.error = f"bad frame: {exc}"
                continue
            seq += 1
            self.captured += 1
            self.error = ""
            self.last_capture_mono = time.monotonic()
            with self._cond:
                self._latest = Frame(image, utime, seq)
                self._cond.notify_all()

    # -- consumer side --------------------------------------------------------------------------
    def latest(self) -> Frame | None:
        with self._cond:
            return self._latest

    def wait(self, timeout: float) -> Frame | None:
        """The newest frame not yet returned by wait(), waiting up to timeout s; None if none came."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._latest is None or self._latest.seq == self._taken:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stop.is_set():
                    return None
                self._cond.wait(remaining)
            self._taken = self._latest.seq
            return self._latest

    def status(self) -> tuple[bool, str]:
        return self.connected, self.error


# -- the real camera -----------------------------------------------------------------------------

class CameraError(RuntimeError):
    """The camera could not be opened or configured; the message says which and why."""


class CameraConfigError(CameraError):
    """The camera works but its settings make it unusable for the job (retrying will not help)."""


# V4L2's V4L2_CID_EXPOSURE_AUTO menu, which OpenCV's V4L2 backend passes through as CAP_PROP_AUTO_EXPOSURE:
# 0 auto, 1 manual, 2 shutter priority (exposure time fixed), 3 aperture priority (what UVC cameras call
# auto). Builds with range normalisation (OPENCV_VIDEOIO_V4L_RANGE_NORMALIZED) report 0.25 / 0.75.
V4L2_EXPOSURE_MANUAL = 1
_EXPOSURE_FIXED = (1.0, 2.0, 0.25)
_EXPOSURE_AUTO = (0.0, 3.0, 0.75)
MAX_EXPOSURE_100US = 100000  # 10 s; V4L2's exposure_time_absolute is in 100 us units


@dataclass(frozen=True)
class OpenCVConfig:
    device: str = "0"  # index (0) or path (/dev/video2, a video file)
    width: int = 0  # requested capture size; 0 = the camera's default
    height: int = 0
    fps: float = 30.0
    # Manual exposure in V4L2's units (exposure_time_absolute, 100 us: 78 = 7.8 ms, about the 1/128 s the
    # TacTip code sets on Windows as DirectShow's -7); None = leave the camera's setting.
    exposure: float | None = None
    # Manual white balance, kelvin; None = only switch automatic white balance off (when locked is asked)
    white_balance: float | None = None
    # Refuse to deliver frames while exposure or white balance reads back automatic: a TacTip reference
    # taken under automatic exposure drifts with the light and reads as contact.
    require_locked: bool = False
    mjpg: bool = True  # ask for MJPG (USB bandwidth for several cameras)
    discard: int = 5  # frames thrown away after opening (auto-exposure/white balance settling)
    backend: int | None = None  # None: V4L2 for a device (index or /dev/videoN), OpenCV's choice for a file

    def validate(self) -> OpenCVConfig:
        if self.exposure is not None and not 0 < self.exposure <= MAX_EXPOSURE_100US:
            hint = (" (-7 is a DirectShow value, log2 seconds; V4L2 counts 100 us: 78 is 1/128 s)"
                    if self.exposure < 0 else "")
            raise ValueError(f"exposure {self.exposure:g} is outside 1..{MAX_EXPOSURE_100US} (units of 100 us){hint}")
        if self.white_balance is not None and not 1000 <= self.white_balance <= 15000:
            raise ValueError(f"white balance {self.white_balance:g} K is outside 1000..15000 K")
        return self


def is_camera_device(device: str) -> bool:
    """An index or a /dev/videoN path (opened with V4L2), not a video file."""
    d = str(device)
    return d.isdigit() or d.startswith("/dev/")


@dataclass(frozen=True)
class CameraControls:
    """What the camera reports after it was configured (OpenCV get(); -1 or None where it has no control)."""

    backend: str
    width: int
    height: int
    fps: float
    auto_exposure: float | None
    exposure: float | None
    auto_white_balance: float | None
    white_balance: float | None

    @property
    def exposure_locked(self) -> bool | None:
        if self.auto_exposure is None or self.auto_exposure < 0:
            return None
        if self.auto_exposure in _EXPOSURE_FIXED:
            return True
        return False if self.auto_exposure in _EXPOSURE_AUTO else None

    @property
    def white_balance_locked(self) -> bool | None:
        if self.auto_white_balance is None or self.auto_white_balance < 0:
            return None
        return self.auto_white_balance == 0

    def describe(self) -> str:
        def mode(locked: bool | None) -> str:
            return {True: "manual", False: "AUTOMATIC", None: "no control"}[locked]
        exp = f"exposure {mode(self.exposure_locked)}"
        if self.exposure_locked and self.exposure is not None:
            exp += f" {self.exposure:g} x 100 us"
        wb = f"white balance {mode(self.white_balance_locked)}"
        if self.white_balance_locked and self.white_balance is not None and self.white_balance > 0:
            wb += f" {self.white_balance:g} K"
        return f"{self.backend} {self.width}x{self.height} at {self.fps:g} fps, {exp}, {wb}"


def lock_problems(controls: CameraControls, cfg: OpenCVConfig) -> list[str]:
    """Why a tactile reference may not be taken with these settings ([] when it may)."""
    out = []
    if controls.exposure_locked is False:
        out.append(f"exposure is still automatic (auto_exposure reads {controls.auto_exposure:g}; "
                   f"{'the camera refused manual mode' if cfg.exposure is not None else 'give --exposure'})")
    elif cfg.exposure is None and controls.exposure_locked is None:
        pass  # a camera without an exposure control: nothing drifts that we could fix
    elif cfg.exposure is not None and controls.exposure is not None and controls.exposure >= 0 and \
            abs(controls.exposure - cfg.exposure) > max(1.0, 0.1 * cfg.exposure):
        out.append(f"exposure reads back {controls.exposure:g}, not the {cfg.exposure:g} asked for "
                   "(outside the camera's range? v4l2-ctl --list-ctrls shows it)")
    if controls.white_balance_locked is False:
        out.append(f"white balance is still automatic (auto_wb reads {controls.auto_white_balance:g})")
    return out


def _get(cap: cv2.VideoCapture, prop: int) -> float | None:
    try:
        v = float(cap.get(prop))
    except cv2.error:
        return None
    return v if math.isfinite(v) else None


class OpenCVCamera(FrameSource):
    """A cv2.VideoCapture in a capture thread; reopens the device when it disappears.

    A device (an index or /dev/videoN) is opened with the V4L2 backend (OpenCV may otherwise try FFMPEG
    on a path) and configured in V4L2's own units: manual exposure is auto_exposure = 1 and the exposure
    time in 100 us. The settings are read back into `controls`; with `require_locked` the camera refuses
    to deliver frames (CameraError, saying why) while exposure or white balance reads back automatic.

    The capture utime is taken when grab() returns (the frame has arrived); it is later than the
    exposure by the transfer time, which the driver does not report reliably. A video file is read
    at cfg.fps and restarted at its end, so recorded TacTip videos can stand in for a camera.
    """

    def __init__(self, config: OpenCVConfig, preprocess: Preprocess | None = None) -> None:
        super().__init__(preprocess)
        self.config = config.validate()
        self.name = f"opencv:{config.device}"
        self._cap: cv2.VideoCapture | None = None
        dev = config.device
        self._index = int(dev) if str(dev).isdigit() else None
        self._is_file = not is_camera_device(str(dev))
        self._next_read = 0.0
        self.loops = 0  # times a video file was restarted at its end
        self.controls: CameraControls | None = None  # as read back after opening (None for a file)
        self.raw_shape: tuple[int, ...] = ()  # shape of the newest raw frame

    def _configure(self, cap: cv2.VideoCapture) -> None:
        c = self.config
        if c.mjpg:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG"))
        if c.width and c.height:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, c.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, c.height)
        if c.fps:
            cap.set(cv2.CAP_PROP_FPS, c.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones
        if c.exposure is not None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_EXPOSURE_MANUAL)  # first: the time is writable only then
            cap.set(cv2.CAP_PROP_EXPOSURE, c.exposure)
        if c.white_balance is not None or c.require_locked:
            cap.set(cv2.CAP_PROP_AUTO_WB, 0)
            if c.white_balance is not None:
                cap.set(cv2.CAP_PROP_WB_TEMPERATURE, c.white_balance)

    def _read_controls(self, cap: cv2.VideoCapture) -> CameraControls:
        try:
            backend = cap.getBackendName()
        except cv2.error:
            backend = "?"
        return CameraControls(
            backend=backend,
            width=int(_get(cap, cv2.CAP_PROP_FRAME_WIDTH) or 0),
            height=int(_get(cap, cv2.CAP_PROP_FRAME_HEIGHT) or 0),
            fps=_get(cap, cv2.CAP_PROP_FPS) or 0.0,
            auto_exposure=_get(cap, cv2.CAP_PROP_AUTO_EXPOSURE),
            exposure=_get(cap, cv2.CAP_PROP_EXPOSURE),
            auto_white_balance=_get(cap, cv2.CAP_PROP_AUTO_WB),
            white_balance=_get(cap, cv2.CAP_PROP_WB_TEMPERATURE),
        )

    def _open(self) -> None:
        c = self.config
        target: int | str = self._index if self._index is not None else str(c.device)
        if self._index is None and not Path(str(c.device)).exists():
            raise CameraError(f"camera {c.device}: no such device or file")
        backend = c.backend if c.backend is not None else (cv2.CAP_ANY if self._is_file else cv2.CAP_V4L2)
        cap = cv2.VideoCapture(target, backend)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"camera {c.device}: cannot open (busy, unplugged or not a camera)")
        if not self._is_file:
            self._configure(cap)
            controls = self._read_controls(cap)
            problems = lock_problems(controls, c) if c.require_locked else []
            if problems:
                cap.release()
                raise CameraConfigError(f"camera {c.device}: {'; '.join(problems)}: a tactile reference taken "
                                        "now would drift with the light and read as contact")
            self.controls = controls
        for _ in range(c.discard):
            if not cap.grab():
                break
        ok, frame = cap.read()
        if not ok or frame is None:
            cap.release()
            raise CameraError(f"camera {c.device}: opened but delivers no frames")
        self.raw_shape = frame.shape
        self.preprocess(frame)  # a crop that does not fit fails here, at start, with a clear message
        self._cap = cap
        self._next_read = time.monotonic()

    def _grab(self) -> tuple[np.ndarray, int] | None:
        cap = self._cap
        if cap is None:
            return None
        if self._is_file and self.config.fps > 0:  # pace a file like a camera
            self._next_read += 1.0 / self.config.fps
            delay = self._next_read - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                self._next_read = time.monotonic()
        if not cap.grab():
            if not self._is_file:
                self.error = f"camera {self.config.device}: no frame (unplugged?)"
                return None
            # the end of a video file: start it again (a removed file is a lost camera)
            self._close()
            try:
                self._open()
            except CameraError as exc:
                self.error = str(exc)
                return None
            self.loops += 1
            cap = self._cap
            if cap is None or not cap.grab():
                self.error = f"camera {self.config.device}: file delivers no frames"
                return None
        utime = now_utime()
        ok, frame = cap.retrieve()
        if not ok or frame is None:
            self.error = f"camera {self.config.device}: frame could not be decoded"
            return None
        self.raw_shape = frame.shape
        return frame, utime

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


# RealSense distortion models (pyrealsense2 rs.distortion) and whether OpenCV's pinhole model with
# (k1, k2, p1, p2, k3) is the same mapping: only Brown-Conrady is. "Modified" applies the tangential terms
# to the radially distorted point, "inverse" maps distorted to undistorted, Kannala-Brandt and F-theta are
# fisheye models.
OPENCV_DISTORTION_MODELS = ("none", "brown_conrady")


def opencv_distortion(model: str, coeffs) -> np.ndarray:  # noqa: ANN001
    """The distortion coefficients of a RealSense stream's intrinsics for OpenCV, or CameraError.

    model: str(intrinsics.model) (e.g. 'distortion.inverse_brown_conrady'); all-zero coefficients mean no
    distortion whatever the model (D4xx colour streams often report them so)."""
    name = str(model).rsplit(".", 1)[-1].lower()
    k = np.asarray(list(coeffs), float).ravel()
    if not np.all(np.isfinite(k)):
        raise CameraError(f"RealSense intrinsics: distortion coefficients {k.tolist()} are not finite")
    if name == "none" or not np.any(k):
        return np.zeros(5)
    if name == "brown_conrady":
        return np.pad(k[:5], (0, max(0, 5 - k.size)))
    raise CameraConfigError(
        f"RealSense intrinsics use the {name} distortion model with coefficients {k.round(5).tolist()}, "
        f"which OpenCV's camera model does not implement (only {' or '.join(OPENCV_DISTORTION_MODELS)}): "
        "calibrate the colour stream with OpenCV and pass it with --calibration FILE")
