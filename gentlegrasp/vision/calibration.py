"""A camera's calibration from a file: K, distortion coefficients and image size (JSON or OpenCV YAML/XML)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gentlegrasp import ConfigError


def _matrix(value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    if isinstance(value, dict) and "data" in value:  # OpenCV-style {rows, cols, data}
        value = value["data"]
    arr = np.asarray(value, dtype=float)
    if arr.size != int(np.prod(shape)):
        raise ConfigError(f"{what} needs {int(np.prod(shape))} numbers, got {arr.size}")
    return arr.reshape(shape)


def _node_values(node: Any) -> list[float]:
    if node.isSeq():
        out: list[float] = []
        for i in range(node.size()):
            out.extend(_node_values(node.at(i)))
        return out
    if node.isReal() or node.isInt():
        return [node.real()]
    m = node.mat()
    return [] if m is None else np.asarray(m, float).ravel().tolist()


def _first_node(fs: Any, names: tuple[str, ...]) -> np.ndarray | None:
    for name in names:
        node = fs.getNode(name)
        if not node.empty():
            return np.array(_node_values(node), float)
    return None


def load_calibration(path: str | Path) -> tuple[np.ndarray, np.ndarray, tuple[int, int] | None]:
    """(K 3x3, dist coefficients, (width, height) or None) from JSON or OpenCV YAML/XML.

    Keys: K or camera_matrix; dist, dist_coeffs or distortion_coefficients; optional
    image_width/image_height (or width/height).
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"calibration file {p} does not exist")
    K = dist = None
    size = None
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"calibration file {p}: not valid JSON ({exc})") from None
        k = next((data[n] for n in ("K", "camera_matrix") if n in data), None)
        d = next((data[n] for n in ("dist", "dist_coeffs", "distortion_coefficients") if n in data), None)
        if k is None:
            raise ConfigError(f"calibration file {p}: no 'K' or 'camera_matrix'")
        K = _matrix(k, (3, 3), "K")
        dist = np.zeros(5) if d is None else np.asarray(d.get("data", d) if isinstance(d, dict) else d, float).ravel()
        w = data.get("image_width", data.get("width"))
        h = data.get("image_height", data.get("height"))
        size = (int(w), int(h)) if w and h else None
    else:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
        if not fs.isOpened():
            raise ConfigError(f"calibration file {p}: OpenCV cannot read it (YAML with %YAML:1.0, XML or JSON)")
        try:
            K = _first_node(fs, ("camera_matrix", "K"))
            dist = _first_node(fs, ("distortion_coefficients", "dist_coeffs", "dist"))
            wn, hn = fs.getNode("image_width"), fs.getNode("image_height")
            if not wn.empty() and not hn.empty():
                size = (int(wn.real()), int(hn.real()))
        finally:
            fs.release()
        if K is None:
            raise ConfigError(f"calibration file {p}: no camera_matrix (or K)")
        K = _matrix(K, (3, 3), "camera_matrix")
        dist = np.zeros(5) if dist is None else np.asarray(dist, float).ravel()
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ConfigError(f"calibration file {p}: camera matrix has a non-positive focal length")
    if dist.size not in (4, 5, 8, 12, 14):
        raise ConfigError(f"calibration file {p}: {dist.size} distortion coefficients (expected 4, 5, 8, 12 or 14)")
    return K, dist, size
