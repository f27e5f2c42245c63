"""`edgetraj inspect`: what a recording holds and everything wrong with it, row by row."""

from __future__ import annotations

from collections import Counter

import numpy as np

from edgetraj.data.frames import thread_map
from edgetraj.data.recording import TAGS, Problem, load_recording

STOPPED_MS = 0.1  # below this speed (m/s) the ego counts as standing
# A stand longer than this without a pedestrian reason is reported (not fatal: a red light
# or a queue is real traffic, but a drive that is mostly one still frame teaches nothing).
LONG_STANDSTILL_S = 30.0


def inspect_recording(path, quick: bool = False) -> dict:
    """Everything a recording holds and every problem with its row. Every image's header is
    read (its size); every frame is decoded unless `quick` (then a sample of about 50)."""
    rec = load_recording(path, strict=False)
    problems = list(rec.problems)
    usable_rows = np.isfinite(rec.t) & np.isfinite(rec.x) & np.isfinite(rec.y)
    missing = rec.missing_images()
    present = len(rec) - len(missing)
    if missing and not present:
        problems.append(_p("missing images", f"none of the {len(rec)} ImageName files exist "
                           "(an annotation table without frames: fine to inspect, not to train)",
                           None))
    else:
        problems += _listed([_p("missing image", f"{rec.image_names[i]} not found", i)
                             for i in missing if rec.image_names[i]], "missing image")
    missing_set = set(missing)
    present_rows = [i for i in range(len(rec)) if i not in missing_set]
    sizes, image_problems = _image_checks(rec, present_rows, quick)
    problems += image_problems
    problems += _long_standstills(rec, usable_rows)

    t = rec.t[usable_rows]
    dt = np.diff(t) if len(t) > 1 else np.array([np.nan])
    speed = rec.speed_kmh[np.isfinite(rec.speed_kmh)]
    step = np.hypot(*np.diff(rec.map_xy[usable_rows], axis=0).T) if len(t) > 1 else np.zeros(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        motion_speed = step / dt if len(step) else np.zeros(0)
    stopped = motion_speed < STOPPED_MS
    stops = int(np.sum(stopped[1:] & ~stopped[:-1]) + (1 if len(stopped) and stopped[0] else 0))

    fatal = [str(p) for p in problems if getattr(p, "fatal", False)]
    report = {
        "table": str(rec.table_path),
        "frames": len(rec),
        "duration_s": float(t[-1] - t[0]) if len(t) > 1 else 0.0,
        "spacing_s": _stats(dt),
        "speed_kmh": _stats(speed),
        "motion_speed_kmh": _stats(motion_speed * 3.6),
        "stops": stops,
        "path_length_m": float(step.sum()),
        "images_present": present,
        "image_size": sizes[0] if len(sizes) == 1 else None,
        "images_decoded": "sample" if quick else "all",
        "images_missing": len(missing),
        "heading_source": "yaw_deg column" if rec.yaw_deg is not None else "derived from motion",
        "tags": _tag_counts(rec.tags),
        "problems": [str(p) for p in problems],
        "fatal": fatal,
        "usable": not fatal,
    }
    return report


def _p(kind, message, row, fatal=False):
    return Problem(kind, message, row, fatal=fatal)


def _listed(found: list[Problem], kind: str, most: int = 20) -> list[Problem]:
    """The first `most` problems of a kind, then one line counting the rest."""
    if len(found) <= most:
        return found
    return found[:most] + [_p(kind, f"... and {len(found) - most} more", None, found[0].fatal)]


def _png_size(path) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk: 24 bytes, no decode."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def _image_checks(rec, rows: list[int], quick: bool) -> tuple[list, list[Problem]]:
    """Every image's header (size, 4:3, one size per drive), and a decode of every frame
    (of a sample of about 50 with `quick`): training decodes them all and would fail there."""
    import cv2

    unreadable, sizes = [], {}
    for i in rows:
        path = rec.image_path(i)
        size = _png_size(path) if path.suffix.lower() == ".png" else None
        if size is None:  # not a PNG (or a broken header): the decoder decides
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                unreadable.append(i)
                continue
            size = (img.shape[1], img.shape[0])
        sizes.setdefault(size, []).append(i)
    step = max(1, len(rows) // 50) if quick else 1
    bad = set(unreadable)
    to_decode = [i for i in rows[::step] if i not in bad]
    # a reduced decode still inflates the whole stream: truncation and corruption show
    decoded = thread_map(lambda i: cv2.imread(str(rec.image_path(i)),
                                              cv2.IMREAD_REDUCED_GRAYSCALE_8) is not None,
                         to_decode)
    unreadable += [i for i, ok in zip(to_decode, decoded, strict=True) if not ok]
    problems = _listed([_p("unreadable image", f"{rec.image_names[i]} cannot be decoded", i,
                           True) for i in sorted(unreadable)], "unreadable image")
    common = max(sizes, key=lambda s: len(sizes[s])) if sizes else None
    odd = sorted((i, s) for s, idx in sizes.items() if s != common for i in idx)
    problems += _listed([_p("frame size", f"{rec.image_names[i]} is {s[0]}x{s[1]}, the "
                            f"drive's other frames {common[0]}x{common[1]}", i, True)
                         for i, s in odd], "frame size")
    if common is not None and common[0] * 3 != common[1] * 4:
        problems.append(_p("frame size", f"frames are {common[0]}x{common[1]}, not 4:3 (the "
                           "paper's camera is 800x600)", None, True))
    return sorted(sizes, key=lambda s: -len(sizes[s])), problems


def _long_standstills(rec, usable_rows) -> list[Problem]:
    """Stands longer than LONG_STANDSTILL_S with no pedestrian or stop reason tagged: a jam
    the ego cannot leave makes a drive of one still frame."""
    t, xy = rec.t[usable_rows], rec.map_xy[usable_rows]
    rows = np.flatnonzero(usable_rows)
    if len(t) < 2:
        return []
    with np.errstate(invalid="ignore", divide="ignore"):
        standing = np.hypot(*np.diff(xy, axis=0).T) / np.diff(t) < STOPPED_MS
    out, start = [], None
    for k, s in enumerate(np.append(standing, False)):
        if s and start is None:
            start = k
        elif not s and start is not None:
            span = float(t[k] - t[start])
            reason = rec.tags is not None and any(
                "ped_on_crossing_ahead" in rec.tags[r] or "stopping_for_pedestrian" in rec.tags[r]
                for r in rows[start:k + 1])
            if span > LONG_STANDSTILL_S and not reason:
                out.append(_p("long standstill", f"the ego stands {span:.0f} s (rows "
                              f"{rows[start]}-{rows[k]}) with no pedestrian ahead", int(rows[start])))
            start = None
    return out


def _stats(a) -> dict:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if not len(a):
        return {"min": None, "median": None, "mean": None, "max": None}
    return {"min": float(a.min()), "median": float(np.median(a)), "mean": float(a.mean()),
            "max": float(a.max())}


def _tag_counts(tags) -> dict | None:
    if tags is None:
        return None
    c = Counter(t for frame_tags in tags for t in frame_tags)
    return {t: c.get(t, 0) for t in TAGS} | {t: n for t, n in c.items() if t not in TAGS}


def format_inspection(r: dict) -> str:
    def s(d, unit, prec=2):
        if d["min"] is None:
            return "n/a"
        return (f"min {d['min']:.{prec}f}  median {d['median']:.{prec}f}  "
                f"mean {d['mean']:.{prec}f}  max {d['max']:.{prec}f} {unit}")

    lines = [
        f"recording   {r['table']}",
        f"frames      {r['frames']}  over {r['duration_s']:.1f} s, path {r['path_length_m']:.1f} m",
        f"spacing     {s(r['spacing_s'], 's')}",
        f"speed       {s(r['speed_kmh'], 'km/h (speed_vehicle column)', 1)}",
        f"motion      {s(r['motion_speed_kmh'], 'km/h (from positions)', 1)}",
        f"stops       {r['stops']}",
        f"images      {r['images_present']} present, {r['images_missing']} missing",
        f"heading     {r['heading_source']}",
    ]
    if r["tags"] is not None:
        lines.append("tags        " + ", ".join(f"{k} {v}" for k, v in r["tags"].items()))
    lines.append(f"problems    {len(r['problems'])}" + (" (none)" if not r["problems"] else ""))
    lines += [f"  - {p}" for p in r["problems"][:50]]
    if len(r["problems"]) > 50:
        lines.append(f"  ... {len(r['problems']) - 50} more (use --json)")
    lines.append("usable      " + ("yes" if r["usable"] else "NO"))
    return "\n".join(lines)
