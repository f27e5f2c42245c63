"""Recordings -> one in-memory data set: cached frames plus the windows over them."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgetraj.camera import recording_camera_ahead_m
from edgetraj.config import DataConfig
from edgetraj.errors import EdgetrajError
from edgetraj.frames import load_frames
from edgetraj.recording import load_recording
from edgetraj.windows import SPLIT_NAMES, Windows, concat_windows, make_windows


@dataclass
class Dataset:
    frames: np.ndarray   # (F, H, W, 3) uint8, all recordings concatenated
    windows: Windows     # frame_idx points into `frames`
    sources: list[dict]  # per recording: table path, frames, sha256 of the table
    camera_ahead_m: float = 0.0  # the recordings' camera offset (edgetraj.camera), all equal

    def split(self, name: str) -> Windows:
        return self.windows.select(self.windows.split == SPLIT_NAMES[name])


def table_hash(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_dataset(paths, cfg: DataConfig, progress: bool = False, with_frames: bool = True) -> Dataset:
    if not paths:
        raise EdgetrajError("no recording given (use --data REC)")
    frames, parts, offsets, sources, total = [], [], [], [], 0
    for p in paths:
        rec = load_recording(p)
        w = make_windows(rec, cfg)
        if with_frames:
            missing = rec.missing_images()
            if missing:
                raise EdgetrajError(
                    f"{rec.image_path(missing[0])} (row {missing[0]}): image not found"
                    + (f" ({len(missing)} of {len(rec)} images missing)" if len(missing) > 1 else ""))
            frames.append(load_frames(rec, cfg.image_width, cfg.image_height, progress=progress))
        parts.append(w)
        offsets.append(total)
        total += len(rec)
        sources.append({"table": str(rec.table_path), "frames": len(rec),
                        "windows": len(w), "sha256": table_hash(rec.table_path),
                        "camera_ahead_m": recording_camera_ahead_m(rec.root)})
    aheads = {s["camera_ahead_m"] for s in sources}
    if len(aheads) > 1:  # one model sees one camera: mixing them would blur what it learns
        raise EdgetrajError("--data: the recordings come from different cameras (camera_ahead_m "
                            + ", ".join(f"{Path(s['table']).parent}: {s['camera_ahead_m']:g} m"
                                        for s in sources) + "); give recordings of one camera")
    all_frames = (np.concatenate(frames) if len(frames) > 1 else frames[0]) if with_frames else \
        np.zeros((0, cfg.image_height, cfg.image_width, 3), np.uint8)
    return Dataset(all_frames, concat_windows(parts, offsets), sources, aheads.pop())
