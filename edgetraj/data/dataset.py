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

from dataclasses import dataclass, field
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
    # per source, the recording's rows its frames are (None: all, in order; a mined drive's
    # few rows otherwise), so that a frame can be named by its table and row
    source_rows: list = field(default_factory=list)

    def split(self, name: str) -> Windows:
        return self.windows.select(self.windows.split == SPLIT_NAMES[name])

    def previous(self, frames: np.ndarray) -> np.ndarray:
        """Each frame's predecessor in its recording (a recording's first row: itself), the
        pair stem's second input (model.stem = "pair", edgetraj/train/model.py)."""
        if any(s.get("mined") for s in self.sources):
            raise EdgetrajError("--mine: a mined drive keeps only some rows, so the frame "
                                "before each is missing; model.stem = pair cannot mine")
        starts = np.cumsum([0] + [s["frames"] for s in self.sources])[:-1]
        frames = np.asarray(frames)
        return np.where(np.isin(frames, starts), frames, frames - 1)

    def window_rows(self, w: Windows, idx, stem_frames: int = 1) -> np.ndarray:
        """Rows of `frames` that windows w[idx] read, oldest first (B, n): with the pair
        stem (`stem_frames` 2) the first frame's predecessor before them (B, n + 1)."""
        rows = w.frame_idx[idx]
        if stem_frames == 1:
            return rows
        return np.concatenate([self.previous(rows[:, :1]), rows], axis=1)

    def locate(self, frame: int) -> str:
        """`TABLE row R` for index `frame` into `frames` (for messages)."""
        start = 0
        rows = self.source_rows or [None] * len(self.sources)
        for source, picked in zip(self.sources, rows, strict=True):
            if frame < start + source["frames"]:
                r = frame - start
                return f"{source['table']} row {int(picked[r]) if picked is not None else r}"
            start += source["frames"]
        return f"frame {frame}"


def check_finite(ds: Dataset, w: Windows, odometry: bool) -> None:
    """Refuse windows whose targets (or, for a model that reads them, odometry) are not
    finite, naming the table and row: one NaN there makes every loss NaN."""
    bad = ~np.isfinite(w.target).all(axis=(1, 2))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise EdgetrajError(f"{ds.locate(int(w.frame_idx[i, -1]))}: the future positions "
                            "from this row are not finite (x/y_vehicle_coordinates, yaw_deg or "
                            "Timestamp: see edgetraj inspect); the loss would be NaN")
    if not odometry:
        return
    bad = np.argwhere(~np.isfinite(w.odometry))
    if len(bad):
        i, j, k = (int(v) for v in bad[0])
        what = "speed_vehicle" if k == 0 else "the yaw rate (from yaw_deg or the positions)"
        raise EdgetrajError(f"{ds.locate(int(w.frame_idx[i, j]))}: {what} is not finite (NaN "
                            "odometry) and the model reads odometry (model.odometry = true); "
                            "fix the row, or train without odometry")


def run_recordings(run_dir: str | Path, run_meta: dict, say=None) -> tuple[list[Path], list[Path]]:
    """The tables a run was trained on (run.json's `sources`), each checked: the --data
    tables and the mined ones. A table no longer at its path but found where it sits from
    the run folder (`table_from_run`: the project moved as a whole) is used, with a note;
    else one line names the path stored and where it was looked for."""
    run_json = Path(run_dir) / "run.json"
    sources = run_meta.get("sources") or []
    if not sources:
        raise EdgetrajError(f"{run_json}: no data sources recorded; pass --calib-data REC")
    found = []
    for s in sources:
        stored = Path(s["table"])
        expected = stored if stored.is_absolute() else Path.cwd() / stored
        beside_run = (Path(run_dir) / s["table_from_run"]).resolve() \
            if s.get("table_from_run") else None
        here = expected if expected.is_file() or beside_run is None else beside_run
        if not here.is_file():
            looked = [str(p) for p in (expected.resolve(), beside_run) if p is not None]
            how = "" if stored.is_absolute() else " (relative, as given when training)"
            raise EdgetrajError(f"{run_json}: the run's recording {stored}{how} has moved or "
                                f"is gone: not at {' nor '.join(dict.fromkeys(looked))}; pass "
                                "--calib-data REC")
        if s.get("sha256") and table_hash(here) != s["sha256"]:
            raise EdgetrajError(f"{here}: changed since the run was trained (its sha256 is not "
                                f"the one in {run_json}); pass --calib-data REC")
        if here != expected and say is not None:
            say(f"{stored}: moved; using {here} (found from the run folder, same sha256)")
        found.append((here, bool(s.get("mined"))))
    return [p for p, mined in found if not mined], [p for p, mined in found if mined]


def zebra_approach(w: Windows) -> np.ndarray:
    """Mask of the windows a mined drive contributes: the ego moves at the last frame, and a
    pedestrian is on a crossing ahead or the ego stops within the horizon. The look-alikes
    (a pedestrian ahead, no stop yet) come along: they teach when not to brake."""
    ped = np.array(["ped_on_crossing_ahead" in t for t in w.tags], dtype=bool)
    return (ped | stopping_windows(w)[0]) & (w.odometry[:, -1, 0] > MINE_MIN_SPEED_MS)


def _source(rec, frames: int, windows: int) -> dict:
    """What run.json records of a recording (its table, what was used of it, its hash)."""
    # resolved: a run is used from other folders than it was trained in (export, ablate)
    return {"table": str(rec.table_path.resolve()), "frames": frames, "windows": windows,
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
    source_rows: list[np.ndarray | None] = []
    for p in expand_recordings(paths):
        rec = load_recording(p)
        tables.add(rec.table_path.resolve())
        w = make_windows(rec, cfg)
        if with_frames:
            _check_images(rec)
            frames.append(load_frames(rec, *size, progress=progress, resize=cfg.resize))
        parts.append(w)
        offsets.append(total)
        total += len(rec)
        sources.append(_source(rec, len(rec), len(w)))
        source_rows.append(None)
    for p in expand_recordings(mine):
        rec = load_recording(p)
        if rec.table_path.resolve() in tables:  # its test windows would be trained on
            raise EdgetrajError(f"--mine {p}: also given as --data (a mined drive is all "
                                "training data; mine other drives)")
        tables.add(rec.table_path.resolve())
        w, rows = _mined_windows(rec, cfg)
        if with_frames:
            _check_images(rec)
            frames.append(read_rows(rec, rows, *size, progress=progress,
                                    resize=cfg.resize))
        parts.append(w)
        offsets.append(total)
        total += len(rows)
        sources.append(_source(rec, len(rows), len(w)) | {"mined": True})
        source_rows.append(rows)
    aheads = {s["camera_ahead_m"] for s in sources}
    if len(aheads) > 1:  # one model sees one camera: mixing them would blur what it learns
        raise EdgetrajError("--data: the recordings come from different cameras (camera_ahead_m "
                            + ", ".join(f"{Path(s['table']).parent}: {s['camera_ahead_m']:g} m"
                                        for s in sources) + "); give recordings of one camera")
    all_frames = FrameStack(frames) if with_frames else \
        np.zeros((0, cfg.image_height, cfg.image_width, 3), np.uint8)
    return Dataset(all_frames, concat_windows(parts, offsets), sources, aheads.pop(),
                   source_rows)
