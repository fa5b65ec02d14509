"""SSIM of a TacTip frame against its reference frame, and the deformation Delta = 1 - SSIM.

The numbers equal scikit-image's ``structural_similarity(image, reference, data_range=255)`` with its
defaults (7x7 uniform window, sample covariance, K1 = 0.01, K2 = 0.03, mean over the map with a 3 px
border cropped) to well within 1e-6, for any pair of uint8 greyscale images of the same size.

Why it is fast and still exact:

* The reference frame does not change during a grasp, so its window statistics are computed once
  (:class:`Deformation`); a frame then costs three box filters and a handful of array operations.
* Every window statistic of uint8 data is an integer, so the box filters run on integers
  (``cv2.boxFilter``/``sqrBoxFilter`` to CV_32S, ``normalize=False``) and the variance/covariance
  numerators ``N*sum(x^2) - sum(x)^2`` are formed exactly (they fit in int32; ``addWeighted``
  computes in double before rounding). This removes the cancellation ``E[x^2] - mu^2`` that makes
  naive float32 SSIM fail on bright, flat images.
* After that every quantity is a sum of non-negative terms or a product/quotient, so the rest runs
  in float32 (twice the SIMD width of float64) with a bounded error: each per-pixel SSIM is off by
  at most about ten float32 roundings (~6e-7, typically ~1e-8), and the mean is accumulated in double.
* All buffers are allocated once per frame size and reused, and kept full-size and contiguous
  (the 3 px border is computed and ignored: cheaper than strided interior views); only the cropped
  interior that skimage averages is summed. OpenCV releases the GIL in every call, so a
  capture thread keeps running while a frame is measured.

With window sums Sx, Sy, Sxx, Syy, Sxy over N = 49 pixels, skimage's map is
``S = (2 Sx Sy + C1 N^2)(2 Vxy + C2 N(N-1)) / ((Sx^2 + Sy^2 + C1 N^2)(Vx + Vy + C2 N(N-1)))`` where
``Vx = N Sxx - Sx^2``, ``Vy = N Syy - Sy^2``, ``Vxy = N Sxy - Sx Sy`` (the 1/N^2 and 1/(N(N-1))
factors cancel between numerator and denominator).

A :class:`Deformation` reuses buffers, so one instance must not be called from two threads at once.
"""

from __future__ import annotations

import cv2
import numpy as np

WIN = 7
PAD = (WIN - 1) // 2  # skimage crops (win_size - 1) // 2 from every border
N = WIN * WIN
DATA_RANGE = 255.0
C1 = (0.01 * DATA_RANGE) ** 2
C2 = (0.03 * DATA_RANGE) ** 2
_C1N = C1 * N * N  # C1 in units of (window sum)^2
_C2N = C2 * N * (N - 1)  # C2 in units of variance numerators
_KSIZE = (WIN, WIN)


def _check_frame(image: np.ndarray, what: str = "image") -> np.ndarray:
    """A 2-D uint8 array at least 7x7, or a clear ValueError."""
    a = np.asarray(image)
    if a.ndim != 2:
        raise ValueError(f"{what} must be a 2-D greyscale image, got shape {a.shape}")
    if a.dtype != np.uint8:
        raise ValueError(f"{what} must be uint8 greyscale, got dtype {a.dtype}")
    if min(a.shape) < WIN:
        raise ValueError(f"{what} must be at least {WIN}x{WIN} (the SSIM window), got shape {a.shape}")
    return a


def _check_pair(image: np.ndarray, reference_shape: tuple[int, ...], reference_dtype: np.dtype) -> np.ndarray:
    a = np.asarray(image)
    if a.shape != tuple(reference_shape) or a.dtype != reference_dtype:
        raise ValueError(
            f"image and reference differ: image shape {a.shape} dtype {a.dtype}, "
            f"reference shape {tuple(reference_shape)} dtype {reference_dtype}"
        )
    return _check_frame(a)


class Deformation:
    """Delta = 1 - SSIM of frames against one reference frame, whose statistics are computed once.

    ``d = Deformation(ref); delta = d(frame)`` (``d.last_ssim`` then holds the SSIM), or
    ``d.ssim(frame)``. ``d.set_reference(frame)`` re-references (after a re-reference request).
    """

    def __init__(self, reference: np.ndarray) -> None:
        self.last_ssim = float("nan")
        self.set_reference(reference)

    # -- reference ---------------------------------------------------------------------------
    def set_reference(self, reference: np.ndarray) -> None:
        """Take a new reference frame; buffers are reallocated only if the size changed."""
        ref = np.ascontiguousarray(_check_frame(reference, "reference"))
        if getattr(self, "shape", None) != ref.shape:
            self._alloc(ref.shape)
        self.reference = ref.copy()  # the caller may reuse its frame buffer
        cv2.boxFilter(ref, cv2.CV_32S, _KSIZE, dst=self._sy, normalize=False)
        sy = self._sy.astype(np.float64)
        syy = cv2.sqrBoxFilter(ref, cv2.CV_64F, _KSIZE, normalize=False)
        self._rb1[...] = sy * sy + _C1N  # Sy^2 + C1 N^2 (exact in float64, then one rounding)
        self._rb2[...] = (N * syy - sy * sy) + _C2N  # Vy + C2 N (N-1)

    def _alloc(self, shape: tuple[int, int]) -> None:
        """Buffers of the full frame size, so every array is contiguous (faster than interior views).

        The border pixels of the box filters see reflected windows: still 49 real pixel values, so
        their variances are >= 0 and every denominator is > 0; they are computed and then ignored.
        """
        h, w = shape
        self.shape = shape
        self.dtype = np.dtype(np.uint8)
        self._inner = (slice(PAD, h - PAD), slice(PAD, w - PAD))
        self._count = (h - 2 * PAD) * (w - 2 * PAD)
        self._bx = np.empty(shape, np.int32)  # window sums of the frame
        self._bxx = np.empty(shape, np.int32)
        self._bxy = np.empty(shape, np.int32)
        self._p16 = np.empty(shape, np.uint16)
        self._sy = np.empty(shape, np.int32)  # reference statistics
        self._rb1 = np.empty(shape, np.float32)
        self._rb2 = np.empty(shape, np.float32)
        self._p = np.empty(shape, np.int32)  # work buffers
        self._q = np.empty(shape, np.int32)
        self._fa = np.empty(shape, np.float32)
        self._fb = np.empty(shape, np.float32)
        self._fc = np.empty(shape, np.float32)

    # -- measuring ---------------------------------------------------------------------------
    def ssim(self, frame: np.ndarray) -> float:
        """Mean SSIM of frame against the reference (skimage's value)."""
        x = _check_pair(frame, self.shape, self.dtype)
        sx, sxx, sxy = self._bx, self._bxx, self._bxy
        p, q, fa, fb, fc = self._p, self._q, self._fa, self._fb, self._fc
        f32 = cv2.CV_32F
        cv2.boxFilter(x, cv2.CV_32S, _KSIZE, dst=sx, normalize=False)
        cv2.sqrBoxFilter(x, cv2.CV_32S, _KSIZE, dst=sxx, normalize=False)
        cv2.multiply(x, self.reference, dst=self._p16, dtype=cv2.CV_16U)  # x*y <= 65025 fits uint16
        cv2.boxFilter(self._p16, cv2.CV_32S, _KSIZE, dst=sxy, normalize=False)
        np.multiply(sx, self._sy, out=p)  # Sx Sy, exact in int32 (<= 12495^2); numpy's is SIMD
        np.multiply(sx, sx, out=q)  # Sx^2, exact
        cv2.addWeighted(sxy, N, p, -1.0, _C2N / 2, dst=fa, dtype=f32)  # A2/2 = Vxy + C2N/2: exact, 1 rounding
        cv2.add(p, _C1N / 2, dst=fb, dtype=f32)  # A1/2 = Sx Sy + C1N/2
        cv2.multiply(fa, fb, dst=fa)  # numerator / 4
        cv2.addWeighted(sxx, N, q, -1.0, 0.0, dst=fb, dtype=f32)  # Vx: exact, 1 rounding
        cv2.add(fb, self._rb2, dst=fb)  # B2 = Vx + Vy + C2N
        cv2.add(q, self._rb1, dst=fc, dtype=f32)  # B1 = Sx^2 + Sy^2 + C1N
        cv2.multiply(fb, fc, dst=fb)  # denominator
        cv2.divide(fa, fb, dst=fa, scale=4.0)  # SSIM map
        interior = fa[self._inner]
        if self._count <= 4:  # OpenCV's bindings would read a tiny array as a scalar
            value = float(interior.sum(dtype=np.float64)) / self._count
        else:
            value = cv2.sumElems(interior)[0] / self._count  # accumulated in double
        self.last_ssim = value
        return value

    def __call__(self, frame: np.ndarray) -> float:
        """Delta = 1 - SSIM of frame against the reference; the SSIM is kept in last_ssim."""
        return 1.0 - self.ssim(frame)


def ssim(image: np.ndarray, reference: np.ndarray) -> float:
    """skimage's structural_similarity(image, reference, data_range=255) for uint8 greyscale images.

    For many frames against one reference use :class:`Deformation`, which computes the reference's
    statistics once.
    """
    ref = np.asarray(reference)
    _check_pair(image, ref.shape, ref.dtype)
    return Deformation(ref).ssim(image)


def deformation(image: np.ndarray, reference: np.ndarray) -> float:
    """Delta = 1 - SSIM (the paper's deformation measure)."""
    return 1.0 - ssim(image, reference)
