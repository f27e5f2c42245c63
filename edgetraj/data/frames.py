"""Decode, resize and cache frames as uint8 RGB arrays (N, H, W, 3), channels-last.

`preprocess_frame` is the one definition of what the model sees; training, export calibration
and the torch-free runtime all call it, so a deployed model gets exactly the pixels it was
trained on. One rule for the camera's frames everywhere (train, export, predict): any 4:3
size is accepted and resized here (`check_frame_size`), and all frames of one recording
must share one size (`decode_frame` callers compare against the first). `data.resize`
says how: "bilinear" (the default) is one bilinear step straight to the model's size. It
reads about 2 of every 6 rows and columns of an 800x600 frame, so it costs about a quarter
of the averaging resize and aliases fine texture; measured on 3 seeds of Level 1 and Level
2 the models trained on it are within seed noise of the averaging one's (docs/results.md,
"Preprocessing"). "halvings" averages: halvings by area while the frame is at least twice
the target, then one bilinear step of less than 2x, where every source pixel still
contributes (OpenCV's fast path; a seventh of a direct INTER_AREA at the factor 6.25).
Files exported before data.resize existed were trained on "halvings" and keep it.
`FramePreprocessor` is the same function for a stream, into buffers it keeps (the deployed
Predictor).

A recording's frames are decoded once into the frame store (edgetraj.data.frame_store: one
memory-mapped .npy per recording and size, keyed by the table, the images' sizes and mtimes,
the target size and the preprocessing code), so epochs and later runs never decode PNGs.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from edgetraj.errors import EdgetrajError

# data.resize: how a camera frame becomes the model's input (the config's and every
# exported file's: ModelSpec.resize)
RESIZES = ("halvings", "bilinear")
DEFAULT_RESIZE = "bilinear"
# what files exported before data.resize existed were trained on
LEGACY_RESIZE = "halvings"


def preprocess_frame(bgr: np.ndarray, width: int, height: int, source: str = "frame",
                     resize: str = DEFAULT_RESIZE) -> np.ndarray:
    """An OpenCV BGR image (any size, 3 channels, uint8) -> RGB uint8 (height, width, 3)."""
    return FramePreprocessor(width, height, resize)(bgr, source)


def check_resize(resize: str, source: str = "data.resize") -> str:
    if resize not in RESIZES:
        raise EdgetrajError(f"{source}: unknown resize {resize!r} (one of: "
                            f"{', '.join(RESIZES)})")
    return resize


def resize_steps(src_width: int, src_height: int, width: int, height: int,
                 resize: str = DEFAULT_RESIZE) -> list[tuple]:
    """The resizes `preprocess_frame` makes: ((width, height), OpenCV interpolation) each.
    (INTER_LINEAR_EXACT gives the same bytes at exactly 2x, but measured no faster on a cold
    800x600 frame, whose reading is the cost: docs/bench.md, issue 23.)"""
    import cv2

    if check_resize(resize) == "bilinear":
        return [] if (src_width, src_height) == (width, height) else \
            [((width, height), cv2.INTER_LINEAR)]
    steps, w, h = [], src_width, src_height
    while w >= 2 * width and h >= 2 * height:
        w, h = w // 2, h // 2
        steps.append(((w, h), cv2.INTER_AREA))
    if (w, h) != (width, height):
        steps.append(((width, height), cv2.INTER_LINEAR))
    return steps


class FramePreprocessor:
    """`preprocess_frame` for a stream of frames: the same steps into buffers allocated on
    the first frame of a size, and the RGB result into `out` if given (the Predictor passes
    its model input buffer), so a frame allocates nothing (the Predictor's push)."""

    def __init__(self, width: int, height: int, resize: str = DEFAULT_RESIZE):
        self.width, self.height, self.resize = width, height, check_resize(resize)
        self._shape: tuple | None = None
        self._steps: list[tuple] = []

    def __call__(self, bgr: np.ndarray, source: str = "frame",
                 out: np.ndarray | None = None) -> np.ndarray:
        import cv2

        if not isinstance(bgr, np.ndarray) or bgr.dtype != np.uint8:
            raise EdgetrajError(f"{source}: expected a uint8 image array")
        if bgr.ndim != 3 or bgr.shape[2] != 3:
            raise EdgetrajError(f"{source}: expected 3 colour channels, got shape {bgr.shape}")
        if bgr.shape != self._shape:
            check_frame_size(bgr.shape[1], bgr.shape[0], source)
            self._steps = [(size, interp, np.empty((size[1], size[0], 3), np.uint8))
                           for size, interp in resize_steps(bgr.shape[1], bgr.shape[0],
                                                            self.width, self.height,
                                                            self.resize)]
            self._shape = bgr.shape
        for size, interp, buf in self._steps:
            bgr = cv2.resize(bgr, size, dst=buf, interpolation=interp)
        if out is None:
            out = np.empty((self.height, self.width, 3), np.uint8)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=out)


def check_frame_size(width: int, height: int, source: str = "frame") -> None:
    """The camera-frame rule: any 4:3 size (the paper's camera is 800x600)."""
    if width * 3 != height * 4 or width < 4:
        raise EdgetrajError(f"{source}: {width}x{height} is not 4:3 (the paper's camera is "
                            "800x600; any 4:3 size is resized to the model's)")


def check_same_size(img: np.ndarray, first: tuple[int, int], source: str) -> None:
    """All frames of a recording share one size: `first` is the (width, height) of its first."""
    if (img.shape[1], img.shape[0]) != tuple(first):
        raise EdgetrajError(f"{source}: frame is {img.shape[1]}x{img.shape[0]}, the "
                            f"recording's first frame {first[0]}x{first[1]} (all frames of a "
                            "recording must be one size)")


def decode_frame(path: Path, row: int | None = None) -> np.ndarray:
    """An image file as OpenCV BGR uint8, or one line naming the file and row."""
    import cv2

    where = f"{path}" + (f" (row {row})" if row is not None else "")
    if not path.is_file():
        raise EdgetrajError(f"{where}: image not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise EdgetrajError(f"{where}: cannot decode image (corrupt or not an image)")
    return img


def read_frame(path: Path, width: int, height: int, row: int | None = None,
               first_size: tuple[int, int] | None = None,
               resize: str = DEFAULT_RESIZE) -> np.ndarray:
    """An image file as the model sees it; `first_size`: the recording's first frame's
    (width, height), which this one must match."""
    img = decode_frame(path, row)
    where = f"{path}" + (f" (row {row})" if row is not None else "")
    if first_size is not None:
        check_same_size(img, first_size, where)
    return preprocess_frame(img, width, height, where, resize)


def decode_threads() -> int:
    """Threads that decode a drive's frames: this process's cores, at most 8. PNG inflate and
    OpenCV's resize release the GIL: on a 2-core host 2 threads take about half a loop's time
    (benchmarks/bench_decode.py, docs/bench.md)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(8, cores))


def thread_map(fn: Callable, items: Iterable, progress: str | None = None) -> list:
    """[fn(x) for x in items] on decode_threads() threads, in order. The first item that
    raises (in the items' order) raises here, and the items not started are dropped.
    `progress`: a tqdm bar's label."""
    items = list(items)
    pool = ThreadPoolExecutor(decode_threads())
    try:
        results = pool.map(fn, items)
        if progress is not None:
            from tqdm import tqdm

            results = tqdm(results, total=len(items), desc=progress, unit="frame", leave=False)
        return list(results)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def cache_dir() -> Path:
    return Path(os.environ.get("EDGETRAJ_CACHE", Path.home() / ".cache" / "edgetraj"))


def load_frames(rec, width: int, height: int, progress: bool = False,
                use_cache: bool = True, resize: str = DEFAULT_RESIZE) -> np.ndarray:
    """All frames of a recording as (N, height, width, 3) uint8 RGB: with `use_cache`, a
    read-only memory map of its frame store entry (built on first use), else decoded in RAM."""
    from edgetraj.data import frame_store

    if use_cache:
        return frame_store.open_frames(rec, width, height, progress=progress, resize=resize)
    return frame_store.decode_frames(rec, width, height, progress=progress, resize=resize)
