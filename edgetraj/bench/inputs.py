"""The inputs every runner of a round shares: consecutive windows or frames of a recording,
or a small pool of fixed-seed tensors of the declared shape (latency does not depend on the
pixel values, but cycling a pool keeps caches honest)."""

from __future__ import annotations

import os

import numpy as np

from edgetraj.errors import EdgetrajError

POOL_SIZE = 8  # distinct fixed-seed inputs cycled when no recording is given
SEED = 0


class InputPool:
    """Fixed-seed (or recording) inputs shared by all runners, keyed by shape."""

    def __init__(self, batch: int, data: str | os.PathLike | None = None):
        self.batch, self.data = batch, data
        self._frames: dict[tuple[int, int], np.ndarray] = {}
        self._cache: dict[tuple, list[np.ndarray]] = {}
        self.size = POOL_SIZE

    def _recording_frames(self, h: int, w: int) -> np.ndarray:
        if (h, w) not in self._frames:
            from edgetraj.data.frames import load_frames
            from edgetraj.data.recording import load_recording

            rec = load_recording(self.data)
            self._frames[(h, w)] = load_frames(rec, w, h)
        return self._frames[(h, w)]

    def windows(self, shape: tuple[int, ...]) -> list[np.ndarray]:
        """uint8 (B, n, H, W, 3) batches: consecutive windows of the recording, or noise."""
        key = ("win", shape)
        if key not in self._cache:
            b, n, h, w, _ = shape
            if self.data is None:
                rng = np.random.default_rng(SEED)
                self._cache[key] = [rng.integers(0, 256, shape, dtype=np.uint8)
                                    for _ in range(self.size)]
            else:
                f = self._recording_frames(h, w)
                if len(f) < n:
                    raise EdgetrajError(f"{self.data}: {len(f)} frames, fewer than the "
                                        f"model's window of {n}")
                n_starts = len(f) - n + 1  # batch k holds windows k*b ... k*b+b-1 (wrapping)
                self._cache[key] = [
                    np.ascontiguousarray(np.stack([f[s:s + n] for s in
                                                   (np.arange(b) + k * b) % n_starts]))
                    for k in range(self.size)]
        return self._cache[key]

    def frames(self, shape: tuple[int, ...]) -> list[np.ndarray]:
        """uint8 (B, H, W, 3) single frames: consecutive frames of the recording, or noise."""
        key = ("frame", shape)
        if key not in self._cache:
            b, h, w, _ = shape
            if self.data is None:
                rng = np.random.default_rng(SEED + 1)
                self._cache[key] = [rng.integers(0, 256, shape, dtype=np.uint8)
                                    for _ in range(self.size)]
            else:
                f = self._recording_frames(h, w)
                self._cache[key] = [np.ascontiguousarray(f[(np.arange(b) + k * b) % len(f)])
                                    for k in range(self.size)]
        return self._cache[key]

    def camera_frames(self, height: int, width: int) -> list[np.ndarray]:
        """BGR uint8 (height, width, 3) frames as the camera delivers them, before any
        preprocessing: consecutive images of the recording decoded at full size (they must
        be that size), or fixed-seed noise (the resize costs the same on any pixels)."""
        key = ("camera", height, width)
        if key not in self._cache:
            if self.data is None:
                rng = np.random.default_rng(SEED + 2)
                self._cache[key] = [rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
                                    for _ in range(self.size)]
            else:
                self._cache[key] = self._decoded_images(height, width)
        return self._cache[key]

    def _decoded_images(self, height: int, width: int) -> list[np.ndarray]:
        import cv2

        from edgetraj.data.recording import load_recording

        rec = load_recording(self.data)
        out = []
        for i in np.arange(self.size) % len(rec):
            path = rec.image_path(int(i))
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise EdgetrajError(f"{path} (row {i}): cannot decode image")
            if img.shape[:2] != (height, width):
                raise EdgetrajError(f"{path} (row {i}): frame is {img.shape[1]}x{img.shape[0]}, "
                                    f"end-to-end timing needs the camera's {width}x{height}")
            out.append(img)
        return out

    def floats(self, shape: tuple[int, ...], salt: int) -> list[np.ndarray]:
        """float32 side inputs (odometry, cached features): fixed-seed, small values. Their
        values do not change the cost of an LSTM or a linear layer."""
        key = ("float", shape, salt)
        if key not in self._cache:
            rng = np.random.default_rng(SEED + 100 + salt)
            self._cache[key] = [rng.normal(0, 1, shape).astype(np.float32)
                                for _ in range(self.size)]
        return self._cache[key]

    def feeds(self, per_entry: dict[str, list[np.ndarray]],
              fixed: dict[str, np.ndarray] | None = None) -> list[dict[str, np.ndarray]]:
        """One feed dict per pool entry: entry i of every list in `per_entry`, plus the
        `fixed` arrays (a state or cache the runner updates in place) in every dict."""
        return [{**(fixed or {}), **{k: v[i] for k, v in per_entry.items()}}
                for i in range(self.size)]
