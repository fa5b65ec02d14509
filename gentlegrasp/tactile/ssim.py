"""SSIM of a TacTip frame against its reference frame, and the deformation Delta = 1 - SSIM.

The numbers equal scikit-image's ``structural_similarity(image, reference, data_range=255)`` with its
defaults (7x7 uniform window, sample covariance, K1 = 0.01, K2 = 0.03, mean over the map with a 3 px
border cropped) to well within 1e-6, for any pair of uint8 greyscale images of the same size.

With window sums Sx, Sy, Sxx, Syy, Sxy over N = 49 pixels, skimage's map is
``S = (2 Sx Sy + C1 N^2)(2 Vxy + C2 N(N-1)) / ((Sx^2 + Sy^2 + C1 N^2)(Vx + Vy + C2 N(N-1)))`` where
``Vx = N Sxx - Sx^2``, ``Vy = N Syy - Sy^2``, ``Vxy = N Sxy - Sx Sy`` (the 1/N^2 and 1/(N(N-1))
factors cancel between numerator and denominator).

Why it is fast and still exact:

* The reference frame does not change during a grasp, so its window statistics (Sy, Syy) are
  computed once (:class:`Deformation`); a frame costs its own three window sums and the formula.
* Every window statistic of uint8 data is an integer, and so are the variance/covariance numerators
  ``N*sum(x^2) - sum(x)^2``: they are formed exactly (in int32 or float64, both exact here). That
  removes the cancellation ``E[x^2] - mu^2`` that makes a naive float32 SSIM fail on bright flat images.
* Two interchangeable kernels (``backend``):

  - ``"numba"`` (the default when numba is installed): one compiled pass over the frame with
    running column sums, 7-tap row sums and the formula in float64, fused so nothing full-size is
    written; it releases the GIL. Error ~1e-15.
  - ``"opencv"`` (always available): integer box filters (``cv2.boxFilter``/``sqrBoxFilter`` to
    CV_32S) and then the formula in float32 over in-place reused buffers, in strips of rows for large
    frames so the working set stays in cache. After the exact integer part every factor is a sum of
    non-negative terms, a product or a quotient, so float32 is safe: at most about ten roundings per
    pixel, |error| < 6e-7 (typically 1e-8); the mean is accumulated in double. OpenCV releases the
    GIL in every call.

  ``GENTLEGRASP_SSIM_BACKEND=opencv|numba`` overrides the default for a whole process.

A :class:`Deformation` reuses buffers, so one instance must not be called from two threads at once.
"""

from __future__ import annotations

import importlib.util
import os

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
STRIP_ROWS = 64  # rows of SSIM map per strip for large frames (working set ~ 70 x width x 30 bytes)
SINGLE_STRIP_PIXELS = 320 * 320  # frames up to this size are measured in one go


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


class _OpenCVKernel:
    """Integer box filters + float32 formula (see the module docstring); works on any frame size."""

    def __init__(self, shape: tuple[int, int]) -> None:
        """Work buffers for one strip of rows, reused for every strip and every frame.

        A large frame is measured in strips of STRIP_ROWS output rows (each read with its 3-row halo),
        so the working set (about 30 bytes a pixel: four int32 buffers, each later viewed as float32)
        stays in L2 cache; a frame up to SINGLE_STRIP_PIXELS is one strip. The box filters also fill
        each strip's border rows and columns from reflected windows: those are still 49 real pixel
        values, so every variance is >= 0 and every denominator > 0; they are computed and ignored.
        """
        h, w = shape
        inner_rows = h - 2 * PAD
        k = inner_rows if h * w <= SINGLE_STRIP_PIXELS else STRIP_ROWS
        self._strips = [(r, min(r + k, inner_rows)) for r in range(0, inner_rows, k)]
        self._sy = np.empty(shape, np.int32)  # reference statistics, whole frame
        self._rb1 = np.empty(shape, np.float32)
        self._rb2 = np.empty(shape, np.float32)
        self._w = [np.empty((k + 2 * PAD, w), np.int32) for _ in range(4)]  # work buffers, one strip
        self._wf = [b.view(np.float32) for b in self._w]  # the same memory as float32
        self._p16 = self._w[3].view(np.uint16)[:, :w]  # x*y lives in buffer 3 until Sx Sy overwrites it
        self.reference: np.ndarray | None = None

    def set_reference(self, ref: np.ndarray) -> None:
        self.reference = ref
        cv2.boxFilter(ref, cv2.CV_32S, _KSIZE, dst=self._sy, normalize=False)
        sy = self._sy.astype(np.float64)
        syy = cv2.sqrBoxFilter(ref, cv2.CV_64F, _KSIZE, normalize=False)
        self._rb1[...] = sy * sy + _C1N  # Sy^2 + C1 N^2 (exact in float64, then one rounding)
        self._rb2[...] = (N * syy - sy * sy) + _C2N  # Vy + C2 N (N-1)

    def map_sum(self, x: np.ndarray) -> float:
        """Sum of the SSIM map over the interior."""
        total = 0.0
        for r0, r1 in self._strips:  # output rows r0..r1 of the interior = frame rows r0+3..r1+3
            total += self._strip_sum(x, r0, r1 + 2 * PAD)
        return total

    def _strip_sum(self, frame: np.ndarray, lo: int, hi: int) -> float:
        """Sum of the SSIM map over the interior of frame rows lo..hi (their first and last 3 rows excluded)."""
        n = hi - lo
        x, y = frame[lo:hi], self.reference[lo:hi]
        a, b, c, d = (w[:n] for w in self._w)
        af, bf, cf, df = (w[:n] for w in self._wf)
        f32 = cv2.CV_32F
        cv2.boxFilter(x, cv2.CV_32S, _KSIZE, dst=a, normalize=False)  # a = Sx
        cv2.sqrBoxFilter(x, cv2.CV_32S, _KSIZE, dst=b, normalize=False)  # b = Sxx
        p16 = self._p16[:n]
        cv2.multiply(x, y, dst=p16, dtype=cv2.CV_16U)  # x*y <= 65025 fits uint16
        cv2.boxFilter(p16, cv2.CV_32S, _KSIZE, dst=c, normalize=False)  # c = Sxy
        np.multiply(a, self._sy[lo:hi], out=d)  # d = Sx Sy, exact in int32 (<= 12495^2); numpy's is SIMD
        np.multiply(a, a, out=a)  # a = Sx^2, exact
        cv2.addWeighted(c, N, d, -1.0, _C2N / 2, dst=cf, dtype=f32)  # c = A2/2 = Vxy + C2N/2: exact, 1 rounding
        cv2.add(d, _C1N / 2, dst=df, dtype=f32)  # d = A1/2 = Sx Sy + C1N/2
        cv2.multiply(cf, df, dst=cf)  # c = numerator / 4
        cv2.addWeighted(b, N, a, -1.0, 0.0, dst=bf, dtype=f32)  # b = Vx: exact, 1 rounding
        cv2.add(bf, self._rb2[lo:hi], dst=bf)  # b = B2 = Vx + Vy + C2N
        cv2.add(a, self._rb1[lo:hi], dst=df, dtype=f32)  # d = B1 = Sx^2 + Sy^2 + C1N
        cv2.multiply(bf, df, dst=bf)  # b = denominator
        cv2.divide(cf, bf, dst=cf, scale=4.0)  # c = SSIM map
        interior = cf[PAD:n - PAD, PAD:cf.shape[1] - PAD]
        if interior.size <= 4:  # OpenCV's bindings would read a tiny array as a scalar
            return float(interior.sum(dtype=np.float64))
        return cv2.sumElems(interior)[0]  # accumulated in double


_NUMBA_SUM = None


def _numba_map_sum():
    """The compiled kernel (compiled on first use, cached on disk by numba)."""
    global _NUMBA_SUM
    if _NUMBA_SUM is not None:
        return _NUMBA_SUM
    import numba

    c1n, c2n, n_win = _C1N, _C2N, float(N)

    # reassoc lets the row sums vectorise; every integer-valued intermediate stays exact in float64
    # (< 2^53) whatever the association, so only the last few roundings can move (by ~1e-16).
    @numba.njit(cache=True, nogil=True, boundscheck=False, fastmath={"reassoc", "contract", "nsz"})
    def map_sum(x, y, sy, rb1, rb2, cx, cxx, cxy, hx, hxx, hxy, row):  # pragma: no cover - compiled
        height, width = x.shape
        h = height - 6
        w = width - 6
        for j in range(width):  # column sums over the first 7 rows (int32: <= 7 * 65025)
            cx[j] = 0
            cxx[j] = 0
            cxy[j] = 0
        for r in range(7):
            for j in range(width):
                a = np.int32(x[r, j])
                cx[j] += a
                cxx[j] += a * a
                cxy[j] += a * np.int32(y[r, j])
        total = 0.0
        for i in range(h):
            if i > 0:  # slide the column sums down one row
                xa = x[i + 6]
                xb = x[i - 1]
                ya = y[i + 6]
                yb = y[i - 1]
                for j in range(width):
                    a = np.int32(xa[j])
                    b = np.int32(xb[j])
                    cx[j] += a - b
                    cxx[j] += a * a - b * b
                    cxy[j] += a * np.int32(ya[j]) - b * np.int32(yb[j])
            for j in range(w):  # 7-tap row sums: the window sums (int32: <= 49 * 65025)
                hx[j] = cx[j] + cx[j + 1] + cx[j + 2] + cx[j + 3] + cx[j + 4] + cx[j + 5] + cx[j + 6]
            for j in range(w):
                hxx[j] = cxx[j] + cxx[j + 1] + cxx[j + 2] + cxx[j + 3] + cxx[j + 4] + cxx[j + 5] + cxx[j + 6]
            for j in range(w):
                hxy[j] = cxy[j] + cxy[j + 1] + cxy[j + 2] + cxy[j + 3] + cxy[j + 4] + cxy[j + 5] + cxy[j + 6]
            syi = sy[i]
            r1 = rb1[i]
            r2 = rb2[i]
            for j in range(w):
                sx = np.float64(hx[j])
                p = sx * syi[j]  # Sx Sy, exact
                q = sx * sx
                num = (2.0 * p + c1n) * (2.0 * (n_win * np.float64(hxy[j]) - p) + c2n)
                den = (q + r1[j]) * ((n_win * np.float64(hxx[j]) - q) + r2[j])
                row[j] = num / den
            s = 0.0
            for j in range(w):
                s += row[j]
            total += s
        return total

    _NUMBA_SUM = map_sum
    return map_sum


class _NumbaKernel:
    """One fused compiled pass (see the module docstring)."""

    def __init__(self, shape: tuple[int, int]) -> None:
        h, w = shape
        self._fn = _numba_map_sum()
        self._cols = [np.zeros(w, np.int32) for _ in range(3)]
        self._rows = [np.zeros(w - 2 * PAD, np.int32) for _ in range(3)]
        self._row = np.zeros(w - 2 * PAD, np.float64)
        self.reference: np.ndarray | None = None

    def set_reference(self, ref: np.ndarray) -> None:
        self.reference = ref
        inner = (slice(PAD, ref.shape[0] - PAD), slice(PAD, ref.shape[1] - PAD))
        sy = np.ascontiguousarray(cv2.boxFilter(ref, cv2.CV_64F, _KSIZE, normalize=False)[inner])
        syy = cv2.sqrBoxFilter(ref, cv2.CV_64F, _KSIZE, normalize=False)[inner]
        self._sy = sy
        self._rb1 = sy * sy + _C1N
        self._rb2 = (N * syy - sy * sy) + _C2N

    def map_sum(self, x: np.ndarray) -> float:
        return self._fn(np.ascontiguousarray(x), self.reference, self._sy, self._rb1, self._rb2,
                        *self._cols, *self._rows, self._row)


def _numba_available() -> bool:
    """Whether numba is installed, without importing it (the import alone costs ~150 MB and ~0.4 s)."""
    return importlib.util.find_spec("numba") is not None


BACKENDS = ("numba", "opencv")


def default_backend() -> str:
    """GENTLEGRASP_SSIM_BACKEND if set, else numba when it is installed, else opencv."""
    env = os.environ.get("GENTLEGRASP_SSIM_BACKEND", "").strip().lower()
    if env:
        if env not in BACKENDS:
            raise ValueError(f"GENTLEGRASP_SSIM_BACKEND must be one of {', '.join(BACKENDS)}, got {env!r}")
        return env
    return "numba" if _numba_available() else "opencv"


def available_backends() -> tuple[str, ...]:
    return BACKENDS if _numba_available() else ("opencv",)


class Deformation:
    """Delta = 1 - SSIM of frames against one reference frame, whose statistics are computed once.

    ``d = Deformation(ref); delta = d(frame)`` (``d.last_ssim`` then holds the SSIM), or
    ``d.ssim(frame)``. ``d.set_reference(frame)`` re-references (after a re-reference request).
    ``backend`` is "numba" or "opencv" (default: :func:`default_backend`); both give skimage's value.
    """

    def __init__(self, reference: np.ndarray, backend: str | None = None) -> None:
        self.backend = backend or default_backend()
        if self.backend not in BACKENDS:
            raise ValueError(f"unknown SSIM backend {self.backend!r}; expected one of {', '.join(BACKENDS)}")
        if self.backend == "numba" and not _numba_available():
            raise ValueError("SSIM backend 'numba' needs the numba package (pip install numba)")
        self.last_ssim = float("nan")
        self.shape: tuple[int, int] | None = None
        self.dtype = np.dtype(np.uint8)
        self.set_reference(reference)

    def set_reference(self, reference: np.ndarray) -> None:
        """Take a new reference frame; buffers are reallocated only if the size changed."""
        ref = np.ascontiguousarray(_check_frame(reference, "reference")).copy()  # the caller may reuse it
        if self.shape != ref.shape:
            self.shape = ref.shape
            self._count = (ref.shape[0] - 2 * PAD) * (ref.shape[1] - 2 * PAD)
            self._kernel = (_NumbaKernel if self.backend == "numba" else _OpenCVKernel)(ref.shape)
        self.reference = ref
        self._kernel.set_reference(ref)

    def ssim(self, frame: np.ndarray) -> float:
        """Mean SSIM of frame against the reference (skimage's value)."""
        x = _check_pair(frame, self.shape, self.dtype)
        value = self._kernel.map_sum(x) / self._count
        # SSIM lies in [-1, 1]; float32 rounding can overshoot by ~1e-8 (identical frames: 1 + 4e-9), which
        # would make Delta slightly negative. Clamping only moves the value towards the exact one.
        value = min(1.0, max(-1.0, value))
        self.last_ssim = value
        return value

    def __call__(self, frame: np.ndarray) -> float:
        """Delta = 1 - SSIM of frame against the reference; the SSIM is kept in last_ssim."""
        return 1.0 - self.ssim(frame)


def ssim(image: np.ndarray, reference: np.ndarray, backend: str | None = None) -> float:
    """skimage's structural_similarity(image, reference, data_range=255) for uint8 greyscale images.

    For many frames against one reference use :class:`Deformation`, which computes the reference's
    statistics once.
    """
    ref = np.asarray(reference)
    _check_pair(image, ref.shape, ref.dtype)
    return Deformation(ref, backend).ssim(image)


def deformation(image: np.ndarray, reference: np.ndarray, backend: str | None = None) -> float:
    """Delta = 1 - SSIM (the paper's deformation measure)."""
    return 1.0 - ssim(image, reference, backend)
