"""A dataset: a folder of simulated drives with a manifest, `dataset.json`, that says what
each drive is and fixes its table by hash.

    DATA/
      dataset.json            {"format": ..., "settings": {...}, "drives": [...], "pending": []}
      drive-0000-level2/      a recording (annotations.tsv, PNG frames, simulation.json)
      drive-0001-level2/
      ...

`settings` are what every drive shares (level, frames, frame interval, network or OSM
extract, camera: camera_ahead_m and image size, sensor noise); each entry of `drives` holds
the drive's folder name, seed, the same fields from its simulation.json, its tag counts and
the sha256 of its table. `pending` lists seeds asked for whose drive did not finish.

A dataset is given wherever a recording is (`--data DATA`, `--mine DATA`): it stands for its
drives, each still split on its own (edgetraj.data.windows), so no window leaks across
splits. `load_manifest` refuses a dataset whose drive is missing, unfinished or changed since
(its table's hash), in one line naming the drive. edgetraj.scale writes datasets.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from edgetraj.errors import EdgetrajError

MANIFEST_NAME = "dataset.json"
MANIFEST_FORMAT = "edgetraj-dataset/1"
# The simulation settings all drives of one dataset share (keys of simulation.json).
SETTING_KEYS = ("level", "frames", "frame_interval_s", "network", "osm", "image_size",
                "camera_ahead_m", "sensor_noise", "road_texture")


def _setting(summary: dict, key: str):
    """A drive's value of a dataset setting, from its simulation.json. road_texture is
    recorded there as the texture's parameters (None: flat colours); the dataset says
    whether its drives have one."""
    if key == "road_texture":
        return summary.get(key) is not None
    return summary.get(key)


def table_hash(path: str | os.PathLike) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def drive_name(seed: int, level: int) -> str:
    """The folder of the drive of `seed` in a dataset of `level`."""
    return f"drive-{seed:04d}-level{level}"


@dataclass
class Manifest:
    root: Path
    settings: dict
    drives: list[dict]
    pending: list[int] = field(default_factory=list)

    @property
    def recordings(self) -> list[Path]:
        """The drives' folders, in the manifest's (seed) order."""
        return [self.root / d["name"] for d in self.drives]


def is_dataset(path: str | os.PathLike) -> bool:
    """Whether `path` is a dataset folder or its dataset.json (and not a recording)."""
    path = Path(path)
    if path.is_dir():
        return (path / MANIFEST_NAME).is_file()
    return path.name == MANIFEST_NAME and path.is_file()


def drive_entry(drive_dir: str | os.PathLike) -> dict:
    """The manifest entry of a finished drive folder: from its simulation.json and table."""
    from edgetraj.data.recording import find_table

    drive_dir = Path(drive_dir)
    summary_path = drive_dir / "simulation.json"
    try:
        summary = json.loads(summary_path.read_text())
    except (OSError, ValueError) as e:
        raise EdgetrajError(f"{summary_path}: not readable ({e})") from None
    table = find_table(drive_dir)
    return {"name": drive_dir.name, "seed": summary.get("seed"),
            **{k: _setting(summary, k) for k in SETTING_KEYS},
            "tags": summary.get("tags", {}), "table": table.name,
            "table_sha256": table_hash(table)}


def drive_problem(root: Path, entry: dict) -> str | None:
    """Why the drive of `entry` under `root` is not the one the manifest names, or None."""
    table = root / entry["name"] / entry["table"]
    if not table.parent.is_dir():
        return "is missing"
    if not table.is_file():
        return f"has no table {entry['table']}"
    if table_hash(table) != entry["table_sha256"]:
        return f"{entry['table']} changed since the dataset was made (sha256 differs)"
    return None


def write_manifest(root: str | os.PathLike, settings: dict, drives: list[dict],
                   pending=()) -> Path:
    """Write (atomically) root/dataset.json; drives in seed order."""
    from edgetraj.atomic import write_json

    path = Path(root) / MANIFEST_NAME
    write_json(path, {"format": MANIFEST_FORMAT, "settings": settings,
                      "drives": sorted(drives, key=lambda d: d["seed"]),
                      "pending": sorted(int(s) for s in pending)})
    return path


def read_manifest(root: str | os.PathLike) -> Manifest | None:
    """The manifest of dataset folder `root` as written, without checking its drives; None
    when there is none yet. Raises a one-line EdgetrajError when it is not a manifest."""
    root = Path(root)
    path = root / MANIFEST_NAME
    if not path.is_file():
        return None
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise EdgetrajError(f"{path}: not readable as a dataset manifest ({e})") from None
    if not isinstance(raw, dict) or raw.get("format") != MANIFEST_FORMAT:
        raise EdgetrajError(f"{path}: not a dataset manifest (format is not {MANIFEST_FORMAT})")
    drives = raw.get("drives")
    fields = ("name", "seed", "table", "table_sha256")
    if (not isinstance(drives, list) or not isinstance(raw.get("settings"), dict)
            or not all(isinstance(d, dict) and all(k in d for k in fields) for d in drives)):
        raise EdgetrajError(f"{path}: malformed manifest (settings, or a drive's "
                            f"{'/'.join(fields)}, missing)")
    for d in drives:
        if Path(d["name"]).name != d["name"] or d["name"] in ("", ".", ".."):
            raise EdgetrajError(f"{path}: drive {d['name']!r}: not a folder name in the dataset")
    return Manifest(root, raw["settings"], drives, [int(s) for s in raw.get("pending", [])])


def load_manifest(path: str | os.PathLike) -> Manifest:
    """A dataset (its folder or dataset.json), every drive present and unchanged.

    Raises a one-line EdgetrajError naming the first drive that is missing, changed or
    unfinished; a run never trains on part of a dataset without saying so."""
    path = Path(path)
    root = path.parent if path.name == MANIFEST_NAME and path.is_file() else path
    man = read_manifest(root)
    if man is None:
        raise EdgetrajError(f"{root}: no {MANIFEST_NAME} (not a dataset folder)")
    where = root / MANIFEST_NAME
    for entry in man.drives:
        problem = drive_problem(root, entry)
        if problem:
            raise EdgetrajError(f"{where}: drive {entry['name']} (seed {entry['seed']}) "
                                f"{problem}; simulate it again into {root}")
    if man.pending:
        shown = ", ".join(str(s) for s in man.pending[:8]) + (", ..." if len(man.pending) > 8
                                                              else "")
        raise EdgetrajError(f"{where}: {len(man.pending)} drive(s) not finished (seeds "
                            f"{shown}); simulate them again into {root}")
    if not man.drives:
        raise EdgetrajError(f"{where}: the dataset has no drives")
    return man


def expand_recordings(paths) -> list[Path]:
    """`paths` with each dataset replaced by its drives' folders (validated), in order."""
    out: list[Path] = []
    for p in paths:
        out.extend(load_manifest(p).recordings if is_dataset(p) else [Path(p)])
    return out
