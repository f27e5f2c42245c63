"""Read, validate and write recordings in the paper's annotation format.

A recording is a folder holding one annotation table (any name ending .csv or .tsv, such as the
paper's `new_data200.csv`) and the PNG frames its ImageName column names. Commands accept the
folder or the table's path.

The table, as published with the paper (see ../shared/reference/ and docs/format.md):
- tab- or comma-separated (we sniff it), with an unnamed leading index column;
- Frame, Timestamp (unix seconds), x/y/z_vehicle_coordinates (CARLA world metres),
  speed_vehicle (km/h), steering_angle, imu_X/Y/Z (m/s^2, gravity on Z), gyr_X/Y/Z (rad/s),
  ImageName;
- frames unevenly spaced; no heading column; spawn artefacts in the first IMU rows.

Axis conventions. CARLA's world frame is left-handed: x forward/east, y to the *right*, z up,
and yaw is positive clockwise seen from above. We keep the file in CARLA's convention (so the
published data and our simulator's output are read the same way) and convert once, here, to a
right-handed map frame: `map_xy = (x, -y)`, heading counter-clockwise from +x. Everything
downstream (windows, metrics, plots) uses the right-handed frame.

Extra columns our simulator writes, read when present:
- `yaw_deg`: the ego's yaw in CARLA's convention (clockwise positive), the true heading;
- `tags`: `;`-separated scenario tags (see TAGS).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edgetraj.errors import EdgetrajError

REQUIRED_COLUMNS = (
    "Frame", "Timestamp",
    "x_vehicle_coordinates", "y_vehicle_coordinates", "z_vehicle_coordinates",
    "speed_vehicle", "steering_angle",
    "imu_X", "imu_Y", "imu_Z", "gyr_X", "gyr_Y", "gyr_Z",
    "ImageName",
)
NUMERIC_COLUMNS = REQUIRED_COLUMNS[1:-1]
OPTIONAL_NUMERIC_COLUMNS = ("yaw_deg",)

# Scenario tags the simulator writes, one vocabulary for inspect, evaluate and the report.
TAGS = (
    "ped_on_crossing_ahead",    # a pedestrian is on a zebra crossing in front of the ego
    "stopping_for_pedestrian",  # ego braking or standing because of that pedestrian
    "stopped",                  # ego speed below 0.1 m/s
    "braking",                  # longitudinal deceleration below -0.5 m/s^2
    "overtaken",                # another vehicle passes the ego
    "overtaking",               # the ego passes another vehicle
    "bend",                     # ego on a curve (|yaw rate| above 3 deg/s)
    "cruising",                 # none of the above
)

# Below this displacement (metres) between frames the car stands still and heading is held.
STANDING_STEP_M = 0.05
# Accelerometer magnitudes above this are not physics but sensor/spawn artefacts (CARLA's
# first frames read 21016 and -43944 m/s^2).
IMU_OUTLIER_MS2 = 100.0
TABLE_SUFFIXES = (".csv", ".tsv")
# A gap between two frames longer than this is not a dropped frame but two drives in one
# table: windows across it would pair a past with an unrelated future.
MAX_TIME_GAP_S = 60.0


@dataclass
class Problem:
    """One finding of validation: `row` is the 0-based data row (None for the whole file)."""

    kind: str
    message: str
    row: int | None = None
    fatal: bool = False

    def __str__(self) -> str:
        where = f"row {self.row}: " if self.row is not None else ""
        return f"{where}{self.kind}: {self.message}"


@dataclass
class Recording:
    table_path: Path
    frame: np.ndarray        # (N,) int64
    t: np.ndarray            # (N,) float64, seconds (as in the file; unix time)
    x: np.ndarray            # (N,) float64, CARLA world x
    y: np.ndarray            # (N,) float64, CARLA world y (left-handed: + is right)
    z: np.ndarray            # (N,) float64
    speed_kmh: np.ndarray    # (N,) float64
    steering: np.ndarray     # (N,) float64
    imu: np.ndarray          # (N, 3) float64
    gyro: np.ndarray         # (N, 3) float64
    image_names: list[str]
    yaw_deg: np.ndarray | None = None        # extra column, CARLA convention
    tags: list[frozenset[str]] | None = None  # extra column
    problems: list[Problem] = field(default_factory=list)

    @property
    def root(self) -> Path:
        return self.table_path.parent

    def __len__(self) -> int:
        return len(self.t)

    @property
    def map_xy(self) -> np.ndarray:
        """(N, 2) positions in the right-handed map frame (x, -y_carla)."""
        return np.stack([self.x, -self.y], axis=1)

    @property
    def heading(self) -> np.ndarray:
        """(N,) heading in radians, counter-clockwise from map +x.

        From the `yaw_deg` column when present; else from the motion (see heading_from_motion).
        """
        if self.yaw_deg is not None:
            return -np.radians(self.yaw_deg)
        return heading_from_motion(self.map_xy)

    def image_path(self, i: int) -> Path:
        return self.root / self.image_names[i]

    def missing_images(self) -> list[int]:
        return [i for i in range(len(self)) if not self.image_path(i).is_file()]


def heading_from_motion(xy: np.ndarray, standing_step_m: float = STANDING_STEP_M) -> np.ndarray:
    """Heading at each frame from the motion that led to it (causal: no peeking ahead).

    Heading at frame i is the direction of the last step into i that was longer than
    `standing_step_m`; while the car stands it is held. Frames before the first movement take
    the direction of the first movement (there is nothing better to know).
    """
    n = len(xy)
    heading = np.full(n, np.nan)
    step = np.diff(xy, axis=0)
    # accumulate displacement since the last heading update so slow creeping still counts
    acc = np.zeros(2)
    last = np.nan
    for i in range(1, n):
        acc += step[i - 1]
        if math.hypot(*acc) > standing_step_m:
            last = math.atan2(acc[1], acc[0])
            acc[:] = 0.0
        heading[i] = last
    valid = ~np.isnan(heading)
    if not valid.any():
        return np.zeros(n)
    first = int(np.argmax(valid))
    heading[:first] = heading[first]
    return np.unwrap(heading)


def find_table(path: str | Path) -> Path:
    """The annotation table of a recording given as a folder or as the table's path."""
    path = Path(path)
    if not path.exists():
        raise EdgetrajError(f"{path}: no such file or folder")
    if path.is_file():
        if path.suffix.lower() not in TABLE_SUFFIXES:
            raise EdgetrajError(f"{path}: not an annotation table (expected .csv or .tsv)")
        return path
    tables = sorted(p for p in path.iterdir()
                    if p.is_file() and p.suffix.lower() in TABLE_SUFFIXES and not p.name.startswith("."))
    if not tables:
        raise EdgetrajError(f"{path}: no annotation table (.csv or .tsv) in this folder")
    if len(tables) > 1:
        names = ", ".join(p.name for p in tables)
        raise EdgetrajError(f"{path}: several annotation tables ({names}); pass the table's path")
    return tables[0]


def _sniff_delimiter(header: str, table: Path) -> str:
    counts = {d: header.count(d) for d in ("\t", ",", ";")}
    delim = max(counts, key=counts.get)
    if counts[delim] == 0:
        raise EdgetrajError(f"{table}: header has no tab, comma or semicolon; not an annotation table")
    return delim


def load_recording(path: str | Path, strict: bool = True) -> Recording:
    """Read a recording. With `strict`, the first fatal problem raises EdgetrajError naming
    file, row and field; without, fatal problems are collected in `.problems` where the table
    can still be parsed (what `edgetraj inspect` shows)."""
    table = find_table(path)
    try:
        text = table.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise EdgetrajError(f"{table}: not a text table ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise EdgetrajError(f"{table}: cannot read ({e.strerror})") from None
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise EdgetrajError(f"{table}: empty file")
    reader = csv.reader(io.StringIO(text), delimiter=_sniff_delimiter(lines[0], table))
    header = [h.strip() for h in next(reader)]
    # The published table has an unnamed leading index column (pandas' to_csv default).
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise EdgetrajError(f"{table}: missing column(s) {', '.join(missing)}")
    col = {name: i for i, name in enumerate(header) if name}
    rows = [r for r in reader if any(cell.strip() for cell in r)]
    if not rows:
        raise EdgetrajError(f"{table}: no data rows")

    problems: list[Problem] = []
    n = len(rows)
    numeric = {c: np.full(n, np.nan) for c in (*NUMERIC_COLUMNS, "Frame")}
    has_yaw = "yaw_deg" in col
    yaw = np.full(n, np.nan) if has_yaw else None
    has_tags = "tags" in col
    tags: list[frozenset[str]] | None = [] if has_tags else None
    names: list[str] = []
    for r, cells in enumerate(rows):
        given = len(cells)
        if given < len(header):
            problems.append(Problem("short row", f"{given} fields, header has {len(header)}",
                                    r, fatal=True))
            cells = cells + [""] * (len(header) - given)
        for c in (*NUMERIC_COLUMNS, "Frame") + (("yaw_deg",) if has_yaw else ()):
            raw = cells[col[c]].strip()
            if col[c] >= given:  # a cell the short row lacks: reported once, as the short row
                continue
            try:
                v = float(raw)
            except ValueError:
                problems.append(Problem("not a number", f"{c}={raw!r}", r, fatal=True))
                continue
            if c == "yaw_deg":
                yaw[r] = v
            else:
                numeric[c][r] = v
        names.append(cells[col["ImageName"]].strip())
        if has_tags:
            tags.append(frozenset(t for t in cells[col["tags"]].strip().split(";") if t))
        if not names[-1] and col["ImageName"] < given:
            problems.append(Problem("no image name", "ImageName is empty", r, fatal=True))

    _validate(numeric, names, problems)
    rec = Recording(
        table_path=table,
        frame=np.nan_to_num(numeric["Frame"], nan=-1, posinf=-1, neginf=-1).astype(np.int64),
        t=numeric["Timestamp"],
        x=numeric["x_vehicle_coordinates"], y=numeric["y_vehicle_coordinates"],
        z=numeric["z_vehicle_coordinates"],
        speed_kmh=numeric["speed_vehicle"], steering=numeric["steering_angle"],
        imu=np.stack([numeric[f"imu_{a}"] for a in "XYZ"], axis=1),
        gyro=np.stack([numeric[f"gyr_{a}"] for a in "XYZ"], axis=1),
        image_names=names, yaw_deg=yaw, tags=tags, problems=problems,
    )
    if strict:
        fatal = [p for p in problems if p.fatal]
        if fatal:
            raise EdgetrajError(f"{table}: {fatal[0]}"
                                + (f" (and {len(fatal) - 1} more problems; see edgetraj inspect)"
                                   if len(fatal) > 1 else ""))
    return rec


def _validate(numeric: dict[str, np.ndarray], names: list[str], problems: list[Problem]) -> None:
    t = numeric["Timestamp"]
    for c in ("Timestamp", "x_vehicle_coordinates", "y_vehicle_coordinates"):
        for r in np.flatnonzero(~np.isfinite(numeric[c])):
            if not any(p.row == r and p.kind in ("not a number", "short row") for p in problems):
                problems.append(Problem("NaN", f"{c} is not finite", int(r), fatal=True))
    for c in NUMERIC_COLUMNS[3:]:
        bad = np.flatnonzero(~np.isfinite(numeric[c]))
        short = {p.row for p in problems if p.kind in ("short row", "not a number")}
        for r in bad:
            if r in short:
                continue
            problems.append(Problem("NaN", f"{c} is not finite", int(r), fatal=False))
    dt = np.diff(t)
    for r in np.flatnonzero(dt <= 0):
        problems.append(Problem("time not increasing",
                                f"Timestamp {float(t[r + 1])!r} after {float(t[r])!r}",
                                int(r + 1), fatal=True))
    for r in np.flatnonzero(dt > MAX_TIME_GAP_S):
        problems.append(Problem("time gap", f"{float(dt[r]):.1f} s after the previous frame "
                                f"(over {MAX_TIME_GAP_S:g} s: two drives in one table?)",
                                int(r + 1), fatal=True))
    for r in np.flatnonzero(numeric["speed_vehicle"] < 0):
        problems.append(Problem("negative speed", f"speed_vehicle="
                                f"{float(numeric['speed_vehicle'][r])!r} km/h", int(r), fatal=True))
    frames = numeric["Frame"]
    seen: dict[float, int] = {}
    for r, f in enumerate(frames):
        if not np.isfinite(f) or f != np.floor(f):
            if not any(p.row == r and p.kind == "not a number" for p in problems):
                problems.append(Problem("not a frame number", f"Frame={float(f)!r} is not a "
                                        "whole number", r, fatal=True))
            continue
        if f in seen:
            problems.append(Problem("duplicate frame", f"Frame {int(f)} also at row {seen[f]}",
                                    r, fatal=True))
        seen.setdefault(f, r)
    seen_names: dict[str, int] = {}
    for r, name in enumerate(names):
        if name and name in seen_names:
            problems.append(Problem("duplicate image", f"{name} also at row {seen_names[name]}",
                                    r, fatal=True))
        seen_names.setdefault(name, r)
    acc = np.stack([numeric[f"imu_{a}"] for a in "XYZ"], axis=1)
    # NaN cells are reported above; nan_to_num keeps an all-NaN row from warning here
    for r in np.flatnonzero(np.abs(np.nan_to_num(acc)).max(axis=1) > IMU_OUTLIER_MS2):
        problems.append(Problem("outlier", f"accelerometer {acc[r].round(1).tolist()} m/s^2 "
                                f"(> {IMU_OUTLIER_MS2:g}; a sensor or spawn artefact)", int(r)))
    # A jump no car makes: faster than 50 m/s between frames.
    xy = np.stack([numeric["x_vehicle_coordinates"], numeric["y_vehicle_coordinates"]], 1)
    step = np.hypot(*np.diff(xy, axis=0).T)
    with np.errstate(invalid="ignore", divide="ignore"):
        v = step / np.where(dt > 0, dt, np.nan)
    for r in np.flatnonzero(v > 50.0):
        problems.append(Problem("position jump", f"{step[r]:.1f} m in {dt[r]:.2f} s", int(r + 1)))


def write_recording(out_dir: str | Path, columns: dict[str, np.ndarray | list],
                    table_name: str = "annotations.tsv") -> Path:
    """Write an annotation table in the paper's layout (tab-separated, unnamed index column).

    `columns` holds every REQUIRED_COLUMNS entry and optional extras (yaw_deg, tags as
    `;`-joined strings or sets, anything else). Floats are written with repr precision so a
    round trip is exact. The table is written atomically; images are the caller's business.
    """
    from edgetraj.atomic import write_text

    missing = [c for c in REQUIRED_COLUMNS if c not in columns]
    if missing:
        raise ValueError(f"write_recording: missing column(s) {', '.join(missing)}")
    order = list(REQUIRED_COLUMNS) + [c for c in columns if c not in REQUIRED_COLUMNS]
    n = len(columns["Frame"])
    for c in order:
        if len(columns[c]) != n:
            raise ValueError(f"write_recording: column {c} has {len(columns[c])} rows, not {n}")

    def fmt(c: str, v) -> str:
        if c == "tags" and not isinstance(v, str):
            return ";".join(sorted(v))
        if c in ("Frame",):
            return str(int(v))
        if isinstance(v, (float, np.floating)):
            return repr(float(v))
        return str(v)

    buf = io.StringIO()
    buf.write("\t" + "\t".join(order) + "\n")
    for i in range(n):
        buf.write(str(i) + "\t" + "\t".join(fmt(c, columns[c][i]) for c in order) + "\n")
    path = Path(out_dir) / table_name
    write_text(path, buf.getvalue())
    return path
