"""Decode, resize and cache frames as uint8 RGB arrays (N, H, W, 3), channels-last.

`preprocess_frame` is the one definition of what the model sees; training, export calibration
and the torch-free runtime all call it, so a deployed model gets exactly the pixels it was
trained on. Resizing uses INTER_AREA (the right filter for a 6x downscale: it averages instead
of aliasing thin lane markings away).

A recording's frames are decoded once and cached as a .npy file (no pickle) keyed by the
table, the image files' sizes and mtimes, and the target size, so epochs never decode PNGs.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from edgetraj.errors import EdgetrajError


def preprocess_frame(bgr: np.ndarray, width: int, height: int, source: str = "frame") -> np.ndarray:
    """An OpenCV BGR image (any size, 3 channels, uint8) -> RGB uint8 (height, width, 3)."""
    import cv2

    if not isinstance(bgr, np.ndarray) or bgr.dtype != np.uint8:
        raise EdgetrajError(f"{source}: expected a uint8 image array")
    if bgr.ndim != 3 or bgr.shape[2] != 3:
        raise EdgetrajError(f"{source}: expected 3 colour channels, got shape {bgr.shape}")
    if bgr.shape[1] * 3 != bgr.shape[0] * 4:
        raise EdgetrajError(
            f"{source}: {bgr.shape[1]}x{bgr.shape[0]} is not 4:3 (the paper's camera is 800x600)")
    if bgr.shape[:2] != (height, width):
        bgr = cv2.resize(bgr, (width, height), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(bgr[:, :, ::-1])


def read_frame(path: Path, width: int, height: int, row: int | None = None) -> np.ndarray:
    import cv2

    where = f"{path}" + (f" (row {row})" if row is not None else "")
    if not path.is_file():
        raise EdgetrajError(f"{where}: image not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise EdgetrajError(f"{where}: cannot decode image (corrupt or not an image)")
    return preprocess_frame(img, width, height, where)


def cache_dir() -> Path:
    return Path(os.environ.get("EDGETRAJ_CACHE", Path.home() / ".cache" / "edgetraj"))


def _cache_key(rec, width: int, height: int) -> str:
    h = hashlib.sha256()
    h.update(f"{rec.table_path.resolve()}|{width}x{height}|v1".encode())
    h.update(rec.table_path.read_bytes())
    for name in rec.image_names:
        p = rec.root / name
        st = p.stat() if p.is_file() else None
        h.update(f"{name}:{st.st_size if st else -1}:{st.st_mtime_ns if st else -1}".encode())
    return h.hexdigest()[:24]


def load_frames(rec, width: int, height: int, progress: bool = False,
                use_cache: bool = True) -> np.ndarray:
    """All frames of a recording as (N, height, width, 3) uint8 RGB, cached on disk."""
    from edgetraj.atomic import atomic_path

    path = cache_dir() / "frames" / f"{_cache_key(rec, width, height)}.npy"
    if use_cache and path.is_file():
        try:
            arr = np.load(path, allow_pickle=False, mmap_mode=None)
            if arr.shape == (len(rec), height, width, 3) and arr.dtype == np.uint8:
                return arr
        except (ValueError, OSError):
            pass  # a damaged cache entry is rebuilt below
    out = np.empty((len(rec), height, width, 3), np.uint8)
    idx = range(len(rec))
    if progress:
        from tqdm import tqdm

        idx = tqdm(idx, desc=f"frames {rec.root.name}", unit="frame", leave=False)
    for i in idx:
        out[i] = read_frame(rec.image_path(i), width, height, row=i)
    if use_cache:
        try:
            with atomic_path(path) as tmp:
                with open(tmp, "wb") as f:
                    np.save(f, out, allow_pickle=False)
        except OSError:
            pass  # a read-only cache is slower, not wrong
    return out
