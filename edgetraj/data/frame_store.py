"""The frame store: each recording's preprocessed frames as one memory-mapped .npy on disk.

A store entry holds all frames of one recording at one model size, (N, H, W, 3) uint8 RGB,
exactly as `frames.read_frame` makes them. It is opened with `np.load(mmap_mode="r")`, so
32 Level 2 drives (~6 GB at 128x96) are paged in from disk as batches touch them instead of
being held in RAM, and a mined drive's few frames are read by fancy-indexing the map.

An entry is named by a key over everything that decides its pixels: the table's path and
bytes, each image's size and mtime, the target size, the preprocessing code itself
(`preprocess_frame` and `read_frame`: a change to them is a new key, with no version to bump
by hand), OpenCV's version (it does the decoding and resizing) and STORE_VERSION for the layout.

Beside `KEY.npy` a sidecar `KEY.json` is written last, so an entry without one is unfinished.
It records the shape, the file's size and a sha256 over 64 blocks of 4 KiB spread over the
data: opening checks header, shape, size and those blocks (a few hundred KiB read, not the
whole file), so a truncated, damaged or stale entry is rebuilt, never used.

Building takes an exclusive `fcntl.flock` on `KEY.lock`: of two processes asking for the
same entry, one decodes while the other waits and then reuses it. The .npy is written under
a temporary name and renamed (edgetraj.atomic), so a reader never sees a torn file; a reader
still mapping an older file keeps its inode until it lets go.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import inspect
import json
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from edgetraj.data.frames import (
    DEFAULT_RESIZE,
    FramePreprocessor,
    cache_dir,
    decode_frame,
    preprocess_frame,
    read_frame,
    resize_steps,
    thread_map,
)
from edgetraj.errors import EdgetrajError

STORE_VERSION = "store-v2"  # bump when the file layout or the sidecar changes
SAMPLE_BLOCKS = 64
SAMPLE_BLOCK_BYTES = 4096


def store_dir(root: str | os.PathLike | None = None) -> Path:
    """Where entries live: `root`, else EDGETRAJ_CACHE/frame-store (frames.cache_dir)."""
    return Path(root) if root is not None else cache_dir() / "frame-store"


def _code_fingerprint() -> str:
    """What decides the pixels besides the inputs: the preprocessing source and OpenCV."""
    import cv2

    try:
        code = "".join(inspect.getsource(f) for f in (preprocess_frame, resize_steps,
                                                        FramePreprocessor, read_frame))
    except (OSError, TypeError):  # no source shipped (a frozen build): the version alone
        code = "no-source"
    return f"{STORE_VERSION}|cv2 {cv2.__version__}|" + hashlib.sha256(code.encode()).hexdigest()


def entry_key(rec, width: int, height: int, resize: str = DEFAULT_RESIZE) -> str:
    """The name of `rec`'s entry at width x height made by `resize` (see the module
    docstring)."""
    h = hashlib.sha256()
    h.update(f"{rec.table_path.resolve()}|{width}x{height}|{resize}|{_code_fingerprint()}"
             .encode())
    h.update(rec.table_path.read_bytes())
    for name in rec.image_names:
        p = rec.root / name
        st = p.stat() if p.is_file() else None
        h.update(f"{name}:{st.st_size if st else -1}:{st.st_mtime_ns if st else -1}".encode())
    return h.hexdigest()[:32]


def _sample_checksum(path: Path, offset: int, nbytes: int) -> str:
    """sha256 of SAMPLE_BLOCKS blocks spread evenly over the data's `nbytes` bytes from
    `offset`. Read with pread, not through the map: a touched map page drags a whole large
    folio (~1 MB) into the process's RSS, a read only warms the page cache."""
    h = hashlib.sha256(f"{nbytes}".encode())
    last = max(0, nbytes - SAMPLE_BLOCK_BYTES)
    with open(path, "rb") as f:
        for start in np.unique(np.linspace(0, last, SAMPLE_BLOCKS).astype(np.int64)):
            h.update(os.pread(f.fileno(), SAMPLE_BLOCK_BYTES, offset + int(start)))
    return h.hexdigest()


def _open_valid(npy: Path, meta: Path, key: str, shape: tuple[int, ...]) -> np.memmap | None:
    """The entry mapped read-only if it is whole and what `key` asks for, else None."""
    try:
        info = json.loads(meta.read_text())
        arr = np.load(npy, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError):  # missing, unfinished, truncated or not an .npy
        return None
    ok = (isinstance(info, dict) and info.get("key") == key
          and info.get("version") == STORE_VERSION
          and isinstance(arr, np.memmap) and arr.dtype == np.uint8 and arr.shape == shape
          and tuple(info.get("shape", ())) == shape
          and npy.stat().st_size == arr.offset + arr.nbytes == info.get("bytes")
          and info.get("sample_sha256") == _sample_checksum(npy, arr.offset, arr.nbytes))
    return arr if ok else None


@contextlib.contextmanager
def _exclusive(lock: Path) -> Iterator[None]:
    with open(lock, "a+b") as f:
        fcntl.flock(f, fcntl.LOCK_EX)  # released when the file closes, or the process dies
        yield


def _decode_into(out: np.ndarray, rec, width: int, height: int, progress: bool,
                 resize: str) -> None:
    if len(rec) == 0:
        return
    img = decode_frame(rec.image_path(0), row=0)
    first = (img.shape[1], img.shape[0])

    def one(i: int) -> None:
        out[i] = read_frame(rec.image_path(i), width, height, row=i, first_size=first,
                            resize=resize)

    thread_map(one, range(len(rec)), f"frames {rec.root.name}" if progress else None)


def _build(rec, width: int, height: int, npy: Path, meta: Path, key: str,
           progress: bool, resize: str) -> None:
    """Decode every frame into a temporary .npy (mapped, so RAM holds no whole drive), make
    it durable, rename it into place, then commit the entry with its sidecar."""
    from edgetraj.atomic import atomic_path, write_json

    shape = (len(rec), height, width, 3)
    meta.unlink(missing_ok=True)  # the old entry is no longer whole from here on
    with atomic_path(npy) as tmp:
        arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=shape)
        _decode_into(arr, rec, width, height, progress, resize)
        arr.flush()
        offset, nbytes = arr.offset, arr.nbytes
        del arr
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        checksum = _sample_checksum(tmp, offset, nbytes)
    write_json(meta, {"version": STORE_VERSION, "key": key, "table": str(rec.table_path),
                      "resize": resize, "shape": list(shape), "bytes": offset + nbytes, "sample_sha256": checksum})


def ensure_entry(rec, width: int, height: int, progress: bool = False,
                 root: str | os.PathLike | None = None,
                 resize: str = DEFAULT_RESIZE) -> tuple[np.memmap, bool]:
    """`rec`'s entry at width x height, mapped read-only, and whether this call built it.

    Raises OSError when the store cannot be written (the caller decides what then)."""
    key = entry_key(rec, width, height, resize)
    folder = store_dir(root)
    npy, meta = folder / f"{key}.npy", folder / f"{key}.json"
    shape = (len(rec), height, width, 3)
    arr = _open_valid(npy, meta, key, shape)
    if arr is not None:
        return arr, False
    folder.mkdir(parents=True, exist_ok=True)
    with _exclusive(folder / f"{key}.lock"):
        arr = _open_valid(npy, meta, key, shape)  # built by another process while we waited
        if arr is not None:
            return arr, False
        _build(rec, width, height, npy, meta, key, progress, resize)
    arr = _open_valid(npy, meta, key, shape)
    if arr is None:
        raise EdgetrajError(f"{npy}: frame store entry is damaged right after it was built "
                            "(is the disk full, or another program writing there?)")
    return arr, True


def decode_frames(rec, width: int, height: int, progress: bool = False,
                  resize: str = DEFAULT_RESIZE) -> np.ndarray:
    """All frames of `rec` decoded into RAM (the path when no store can be written)."""
    out = np.empty((len(rec), height, width, 3), np.uint8)
    _decode_into(out, rec, width, height, progress, resize)
    return out


def open_frames(rec, width: int, height: int, progress: bool = False,
                root: str | os.PathLike | None = None,
                resize: str = DEFAULT_RESIZE) -> np.ndarray:
    """All frames of `rec` as (N, height, width, 3) uint8 RGB: a read-only np.memmap of its
    store entry, built on first use; decoded into RAM where the store is not writable (a
    read-only cache is slower, not wrong)."""
    try:
        return ensure_entry(rec, width, height, progress=progress, root=root,
                            resize=resize)[0]
    except OSError:
        return decode_frames(rec, width, height, progress=progress, resize=resize)


def read_rows(rec, rows, width: int, height: int, progress: bool = False,
              root: str | os.PathLike | None = None,
              resize: str = DEFAULT_RESIZE) -> np.ndarray:
    """Frames `rows` of `rec` (K, height, width, 3) in RAM, read from its store entry: only
    those rows leave the disk. Where the store is not writable, only those rows are decoded."""
    rows = np.asarray(rows, dtype=np.int64)
    try:
        return np.asarray(ensure_entry(rec, width, height, progress, root, resize)[0][rows])
    except OSError:
        out = np.empty((len(rows), height, width, 3), np.uint8)
        for j, i in enumerate(rows):
            out[j] = read_frame(rec.image_path(int(i)), width, height, row=int(i),
                                resize=resize)
        return out


class FrameStack:
    """Several recordings' frames read as one (F, H, W, 3) uint8 array.

    The parts are store entries (memory-mapped) or small in-RAM arrays (a mined drive's
    rows); indexing by an int, a slice or an integer array of any shape copies out only the
    frames asked for, as a new writable ndarray, so nothing concatenates the drives in RAM.
    """

    def __init__(self, parts: list[np.ndarray]):
        if not parts:
            raise ValueError("FrameStack needs at least one part")
        frame_shape = parts[0].shape[1:]
        if any(p.shape[1:] != frame_shape or p.dtype != np.uint8 for p in parts):
            raise ValueError("FrameStack parts must share one frame shape and be uint8")
        self.parts = parts
        self._starts = np.cumsum([0] + [len(p) for p in parts])
        self.shape = (int(self._starts[-1]),) + tuple(frame_shape)
        self.dtype = np.dtype(np.uint8)
        self.ndim = len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape))

    def __getitem__(self, key):
        if isinstance(key, tuple):  # frames[idx, ...]: the first axis here, the rest after
            first = self[key[0]]
            lead = np.ndim(key[0]) if not isinstance(key[0], slice) else 1
            return first[(slice(None),) * lead + key[1:]]
        if isinstance(key, (int, np.integer)):
            return self._gather(np.asarray(key, dtype=np.int64))
        if isinstance(key, slice):
            return self._gather(np.arange(len(self))[key])
        idx = np.asarray(key)
        if idx.dtype == bool:
            if idx.shape != (len(self),):
                raise IndexError(f"boolean index of shape {idx.shape} for {len(self)} frames")
            idx = np.flatnonzero(idx)
        elif not np.issubdtype(idx.dtype, np.integer):
            raise IndexError(f"frames are indexed by integers, not {idx.dtype}")
        return self._gather(idx)

    def _gather(self, idx: np.ndarray) -> np.ndarray:
        flat = idx.astype(np.int64).reshape(-1)
        flat = np.where(flat < 0, flat + len(self), flat)
        if flat.size and (flat.min() < 0 or flat.max() >= len(self)):
            raise IndexError(f"frame index out of range for {len(self)} frames")
        out = np.empty((flat.size,) + self.shape[1:], np.uint8)
        part = np.searchsorted(self._starts, flat, side="right") - 1
        for p in np.unique(part):
            sel = part == p
            out[sel] = self.parts[p][flat[sel] - self._starts[p]]
        return out.reshape(idx.shape + self.shape[1:])

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        whole = self[:]  # materialises every frame: meant for small data sets only
        return whole if dtype is None else whole.astype(dtype)
