"""`edgetraj inspect`: what a recording holds and everything wrong with it, row by row."""

from __future__ import annotations

from collections import Counter

import numpy as np

from edgetraj.data.recording import TAGS, Problem, load_recording

STOPPED_MS = 0.1  # below this speed (m/s) the ego counts as standing


def inspect_recording(path) -> dict:
    rec = load_recording(path, strict=False)
    problems = list(rec.problems)
    usable_rows = np.isfinite(rec.t) & np.isfinite(rec.x) & np.isfinite(rec.y)
    missing = rec.missing_images()
    present = len(rec) - len(missing)
    unreadable = []
    if present:
        import cv2  # only decode headers of a sample: a full decode is train's job

        missing_set = set(missing)
        present_rows = [i for i in range(len(rec)) if i not in missing_set]
        for i in present_rows[:: max(1, present // 50)]:
            if cv2.imread(str(rec.image_path(i)), cv2.IMREAD_REDUCED_GRAYSCALE_8) is None:
                unreadable.append(i)
    if missing and not present:
        problems.append(_p("missing images", f"none of the {len(rec)} ImageName files exist "
                           "(an annotation table without frames: fine to inspect, not to train)",
                           None))
    else:
        for i in missing[:20]:
            problems.append(_p("missing image", f"{rec.image_names[i]} not found", i))
        if len(missing) > 20:
            problems.append(_p("missing image", f"... and {len(missing) - 20} more", None))
    for i in unreadable:
        problems.append(_p("unreadable image", f"{rec.image_names[i]} cannot be decoded", i))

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
        "images_missing": len(missing),
        "heading_source": "yaw_deg column" if rec.yaw_deg is not None else "derived from motion",
        "tags": _tag_counts(rec.tags),
        "problems": [str(p) for p in problems],
        "fatal": fatal,
        "usable": not fatal,
    }
    return report


def _p(kind, message, row):
    return Problem(kind, message, row, fatal=False)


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


def format_report(r: dict) -> str:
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
