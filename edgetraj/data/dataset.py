"""Recordings -> one in-memory data set: cached frames plus the windows over them.

Mined recordings (`edgetraj train --mine REC`) add training data where it is scarce: of each
such drive only the zebra-approach windows are kept (`zebra_approach`: a pedestrian on a
crossing ahead, or a stop within the horizon, while the ego moves), every one of them in the
train split, and only the frames those windows read are decoded. Stops before braking are a
few windows per drive, so this is how many drives' worth of them fit in memory and in an
epoch; a mined drive is never evaluated on, so it must not be one of the --data drives.

A dataset folder (edgetraj.data.manifest: drives plus dataset.json) is accepted wherever a
recording is, in `paths` and in `mine`: it stands for its drives, each split on its own.

Frames come from the frame store (edgetraj.data.frame_store): each --data recording is a
memory-mapped entry and a mined drive's rows are read out of its entry, so `Dataset.frames`
is a FrameStack that copies out only the frames a batch indexes, never all drives at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgetraj.config import DataConfig
from edgetraj.data.camera import recording_camera_ahead_m
from edgetraj.data.frame_store import FrameStack, read_rows
from edgetraj.data.frames import load_frames
from edgetraj.data.manifest import expand_recordings, table_hash
from edgetraj.data.recording import load_recording
from edgetraj.data.stops import stopping_windows
from edgetraj.data.windows import SPLIT_NAMES, TRAIN, Windows, concat_windows, make_windows
from edgetraj.errors import EdgetrajError

MINE_MIN_SPEED_MS = 1.0  # a mined window's ego moves at its last frame (standing is plenty)


@dataclass
class Dataset:
    frames: FrameStack | np.ndarray  # (F, H, W, 3) uint8, all recordings end to end
    windows: Windows     # frame_idx points into `frames`
    sources: list[dict]  # per recording: table path, frames, sha256 of the table
    camera_ahead_m: float = 0.0  # the recordings' camera offset (edgetraj.data.camera), all equal

    def split(self, name: str) -> Windows:
        return self.windows.select(self.windows.split == SPLIT_NAMES[name])


def zebra_approach(w: Windows) -> np.ndarray:
    """Mask of the windows a mined drive contributes: the ego moves at the last frame, and a
    pedestrian is on a crossing ahead or the ego stops within the horizon. The look-alikes
    (a pedestrian ahead, no stop yet) come along: they teach when not to brake."""
    ped = np.array(["ped_on_crossing_ahead" in t for t in w.tags], dtype=bool)
    return (ped | stopping_windows(w)[0]) & (w.odometry[:, -1, 0] > MINE_MIN_SPEED_MS)


def _source(rec, frames: int, windows: int) -> dict:
    """What run.json records of a recording (its table, what was used of it, its hash)."""
    return {"table": str(rec.table_path), "frames": frames, "windows": windows,
            "sha256": table_hash(rec.table_path),
            "camera_ahead_m": recording_camera_ahead_m(rec.root)}


def _check_images(rec) -> None:
    missing = rec.missing_images()
    if missing:
        raise EdgetrajError(
            f"{rec.image_path(missing[0])} (row {missing[0]}): image not found"
            + (f" ({len(missing)} of {len(rec)} images missing)" if len(missing) > 1 else ""))


def _mined_windows(rec, cfg: DataConfig) -> tuple[Windows, np.ndarray]:
    """A mined drive's zebra-approach windows, all in the train split, renumbered to index
    the frames they read (returned too: the drive's rows, ascending)."""
    w = make_windows(rec, cfg)
    w = w.select(zebra_approach(w))
    rows, inverse = np.unique(w.frame_idx, return_inverse=True)
    w.frame_idx = inverse.reshape(w.frame_idx.shape)
    w.split = np.full(len(w), TRAIN, dtype=w.split.dtype)
    return w, rows


def load_dataset(paths, cfg: DataConfig, progress: bool = False, with_frames: bool = True,
                 mine=()) -> Dataset:
    """`paths` (recordings or datasets) as one data set; `mine` adds the zebra-approach
    windows of more drives to the train split (see the module docstring)."""
    if not paths:
        raise EdgetrajError("no recording given (use --data REC)")
    size = (cfg.image_width, cfg.image_height)
    tables = set()
    frames, parts, offsets, sources, total = [], [], [], [], 0
    for p in expand_recordings(paths):
        rec = load_recording(p)
        tables.add(rec.table_path.resolve())
        w = make_windows(rec, cfg)
        if with_frames:
            _check_images(rec)
            frames.append(load_frames(rec, *size, progress=progress))
        parts.append(w)
        offsets.append(total)
        total += len(rec)
        sources.append(_source(rec, len(rec), len(w)))
    for p in expand_recordings(mine):
        rec = load_recording(p)
        if rec.table_path.resolve() in tables:  # its test windows would be trained on
            raise EdgetrajError(f"--mine {p}: also given as --data (a mined drive is all "
                                "training data; mine other drives)")
        tables.add(rec.table_path.resolve())
        w, rows = _mined_windows(rec, cfg)
        if with_frames:
            _check_images(rec)
            frames.append(read_rows(rec, rows, *size, progress=progress))
        parts.append(w)
        offsets.append(total)
        total += len(rows)
        sources.append(_source(rec, len(rows), len(w)) | {"mined": True})
    aheads = {s["camera_ahead_m"] for s in sources}
    if len(aheads) > 1:  # one model sees one camera: mixing them would blur what it learns
        raise EdgetrajError("--data: the recordings come from different cameras (camera_ahead_m "
                            + ", ".join(f"{Path(s['table']).parent}: {s['camera_ahead_m']:g} m"
                                        for s in sources) + "); give recordings of one camera")
    all_frames = FrameStack(frames) if with_frames else \
        np.zeros((0, cfg.image_height, cfg.image_width, 3), np.uint8)
    return Dataset(all_frames, concat_windows(parts, offsets), sources, aheads.pop())
