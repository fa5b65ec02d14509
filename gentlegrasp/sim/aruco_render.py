"""Synthetic camera frames with ArUco markers at known poses: pure (numpy + OpenCV, no I/O).

The simulated camera of the handover task: the wrist marker A and the glove marker C are drawn
at their camera-frame poses onto a textured background, so that the real detector
(cv2.aruco.ArucoDetector) and pose estimator (handover.marker_pose) run on them unchanged.

How a frame is made: each marker image (generateImageMarker, 1-cell border, plus a white quiet
zone of one cell) is mapped by the homography from its image corners to the projections of its
3-D corners (projectPoints at the chosen pose), with warpPerspective, at `supersample` times the
output resolution; the frame is then reduced with INTER_AREA (anti-aliased edges, sub-pixel
accurate corners), and Gaussian noise from a seeded numpy Generator is added. Only the markers'
regions are drawn at the supersampled size; the rest of each frame is the background reduced once. Markers facing
away from the camera or behind it are not drawn; nearer markers are drawn over farther ones.
Lens distortion is ignored (the projections are of an ideal pinhole camera).
"""

from __future__ import annotations

from collections.abc import Sequence
from statistics import NormalDist

import cv2
import numpy as np

from gentlegrasp.vision.aruco import CameraModel, get_dictionary

Array = np.ndarray


class MarkerRenderer:
    """Renders markers (id, T_camera_marker, side length m) into greyscale frames."""

    def __init__(
        self,
        camera: CameraModel | None = None,
        dictionary: str = "DICT_4X4_50",
        supersample: int = 3,
        noise_sigma: float = 2.0,
        seed: int = 0,
        cell_px: int = 24,
    ) -> None:
        if not 1 <= supersample <= 8:
            raise ValueError("supersample must be 1..8")
        self.cam = camera or CameraModel()
        self.dict = get_dictionary(dictionary)
        self.bits = int(self.dict.markerSize)
        self.ss = int(supersample)
        self.noise_sigma = float(noise_sigma)
        self.rng = np.random.default_rng(seed)
        self.cell_px = cell_px
        self._marker_cache: dict = {}
        self.background = self._texture()
        self.background_low = cv2.resize(self.background, (self.cam.width, self.cam.height),
                                         interpolation=cv2.INTER_AREA)
        self._canvas = self.background.copy()  # supersampled; background outside the regions in _dirty
        self._dirty: list[tuple[int, int, int, int]] = []
        z = np.array([NormalDist().inv_cdf((k + 0.5) / 256.0) for k in range(256)])
        self._z_lut = (z / z.std()).astype(np.float32).reshape(1, 256)

    # -- pieces --------------------------------------------------------------------------------
    def _texture(self) -> Array:
        """A smooth, mid-grey, low-contrast background (a table and a wall, roughly), at SS size."""
        w, h = self.cam.width * self.ss, self.cam.height * self.ss
        coarse = self.rng.normal(0.0, 1.0, size=(12, 16))
        blobs = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        fine = cv2.resize(self.rng.normal(0.0, 1.0, size=(120, 160)), (w, h), interpolation=cv2.INTER_LINEAR)
        ramp = np.linspace(-1.0, 1.0, h)[:, None]
        img = 120.0 + 18.0 * blobs + 6.0 * fine + 15.0 * ramp
        return np.clip(img, 30, 220).astype(np.float32)

    def marker_image(self, marker_id: int) -> Array:
        """The marker with its black border and a one-cell white quiet zone (uint8)."""
        if marker_id not in self._marker_cache:
            if not 0 <= marker_id < self.dict.bytesList.shape[0]:
                raise ValueError(f"marker id {marker_id} not in the dictionary (0..{self.dict.bytesList.shape[0] - 1})")
            cells = self.bits + 2
            img = cv2.aruco.generateImageMarker(self.dict, marker_id, cells * self.cell_px, borderBits=1)
            q = self.cell_px
            self._marker_cache[marker_id] = cv2.copyMakeBorder(img, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
        return self._marker_cache[marker_id]

    def quiet_half_size(self, length_m: float) -> float:
        """Half the side of the white quiet-zone square, for a black square of side length_m."""
        return length_m / 2.0 * (self.bits + 4) / (self.bits + 2)

    def _project_ss(self, pts: Array, T: Array) -> Array:
        """Project camera-frame-posed points to supersampled pixel coordinates."""
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        uv, _ = cv2.projectPoints(pts, rvec, T[:3, 3].astype(np.float64), self.cam.K, self.cam.dist)
        # low-res pixel u (centre of pixel u at u) -> high-res: (u + 0.5) * ss - 0.5
        return (uv.reshape(-1, 2) + 0.5) * self.ss - 0.5

    @staticmethod
    def faces_camera(T_camera_marker: Array) -> bool:
        T = np.asarray(T_camera_marker, float)
        return bool(T[2, 3] > 0.0 and float(T[:3, 2] @ -T[:3, 3]) > 0.0)

    # -- rendering -----------------------------------------------------------------------------
    def render(self, markers: Sequence[tuple[int, Array, float]]) -> Array:
        """A uint8 greyscale frame showing each visible marker (id, T_camera_marker, length m).

        Only the markers' regions are drawn and reduced at the supersampled size: the rest of the frame is
        the background, reduced once. The supersampled canvas keeps the background outside the regions
        the previous frame drew (they are restored first), so nearer markers still cover farther ones."""
        ss = self.ss
        canvas = self._canvas
        for x0, y0, x1, y1 in self._dirty:  # undo the previous frame's markers
            canvas[y0:y1, x0:x1] = self.background[y0:y1, x0:x1]
        self._dirty = []
        H, W = canvas.shape
        order = sorted(markers, key=lambda m: -float(np.asarray(m[1])[2, 3]))  # far first
        for marker_id, T, length in order:
            T = np.asarray(T, dtype=float)
            if not self.faces_camera(T):
                continue
            h = self.quiet_half_size(length)
            quad3 = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
            dst = self._project_ss(quad3, T).astype(np.float32)
            if not np.all(np.isfinite(dst)):
                continue
            mk = self.marker_image(marker_id)
            s = float(mk.shape[0])
            # pixel-edge corners of the marker image (the quad's corners are pixel edges, not centres)
            src = np.array([[-0.5, -0.5], [s - 0.5, -0.5], [s - 0.5, s - 0.5], [-0.5, s - 0.5]], np.float32)
            # The quad's bounding box, widened to whole output pixels (multiples of ss).
            x0, y0 = (np.floor(dst.min(axis=0)).astype(int) - 2) // ss * ss
            x1, y1 = -(-(np.ceil(dst.max(axis=0)).astype(int) + 3) // ss) * ss
            x0, y0, x1, y1 = max(int(x0), 0), max(int(y0), 0), min(int(x1), W), min(int(y1), H)
            if x1 <= x0 or y1 <= y0:
                continue
            shift = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
            Hm = shift @ cv2.getPerspectiveTransform(src, dst)
            size = (x1 - x0, y1 - y0)
            warped = cv2.warpPerspective(self._marker_f32(marker_id), Hm, size, flags=cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            mask = cv2.warpPerspective(self._ones_f32(marker_id), Hm, size, flags=cv2.INTER_LINEAR,
                                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            roi = canvas[y0:y1, x0:x1]
            canvas[y0:y1, x0:x1] = roi * (1.0 - mask) + warped * mask
            self._dirty.append((x0, y0, x1, y1))
        out = self.background_low.copy()
        for x0, y0, x1, y1 in self._dirty:  # whole output pixels: INTER_AREA is a block mean, as for the frame
            out[y0 // ss:y1 // ss, x0 // ss:x1 // ss] = cv2.resize(
                canvas[y0:y1, x0:x1], ((x1 - x0) // ss, (y1 - y0) // ss), interpolation=cv2.INTER_AREA)
        if self.noise_sigma > 0:
            # Gaussian read noise from uniform bytes through the inverse normal CDF (as the TacTip renderer
            # draws its noise): a third of the cost of a float normal draw for a whole frame.
            z = np.frombuffer(self.rng.bytes(out.size), dtype=np.uint8).reshape(out.shape)
            cv2.scaleAdd(cv2.LUT(z, self._z_lut), self.noise_sigma, out, dst=out)
        return cv2.add(out, 0.0, dtype=cv2.CV_8U)  # rounds and saturates to 0..255

    def _marker_f32(self, marker_id: int) -> Array:
        key = ("f32", marker_id)
        if key not in self._marker_cache:
            self._marker_cache[key] = self.marker_image(marker_id).astype(np.float32)
        return self._marker_cache[key]

    def _ones_f32(self, marker_id: int) -> Array:
        key = ("ones", marker_id)
        if key not in self._marker_cache:
            self._marker_cache[key] = np.ones(self.marker_image(marker_id).shape, np.float32)
        return self._marker_cache[key]

    def project_corners(self, T_camera_marker: Array, length_m: float) -> Array:
        """Ground-truth image corners (4x2, ArUco order) of a marker's black square."""
        h = length_m / 2.0
        pts = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
        rvec, _ = cv2.Rodrigues(np.asarray(T_camera_marker, float)[:3, :3])
        uv, _ = cv2.projectPoints(pts, rvec, np.asarray(T_camera_marker, float)[:3, 3], self.cam.K, self.cam.dist)
        return uv.reshape(4, 2)
