"""`edgetraj report`: safety metrics per scenario tag and the figures of docs/results.md, for
one trained run (and its INT8 export) on one recording's test split.

Figures (matplotlib: a plotting library does axes, legends and histograms far better than
code we would write; it is only in the `report` extra, never on the runtime path):
- paths.png: truth vs predicted paths for a bend, an overtaking and a pedestrian stop;
- speed_profile.png: the speed approaching a zebra with a pedestrian (the paper's Fig. 3b)
  with the speed the prediction implies (first offset's displacement / dt);
- int8_error.png: the distribution of per-window ADE for FP32 and INT8 and their difference.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from edgetraj.atomic import atomic_path, write_json, write_text
from edgetraj.data.stops import stopping_windows
from edgetraj.errors import EdgetrajError
from edgetraj.eval.baselines import all_baselines
from edgetraj.eval.safety import safety_report


def save_figure(fig, path: Path) -> None:
    """A matplotlib figure as a PNG, written atomically."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")


def _pick(w, tag: str):
    idx = [i for i, t in enumerate(w.tags) if tag in t]
    if not idx:
        return None
    # the most telling example: where the truth moves the most laterally (bend, overtake)
    # or stops (pedestrian); ties broken by index for determinism
    if tag == "stopping_for_pedestrian":
        stops, _ = stopping_windows(w)
        cand = [i for i in idx if stops[i]] or idx
        return cand[len(cand) // 2]
    lat = np.abs(w.target[idx, -1, 1])
    return idx[int(np.argmax(lat))]


def tagged_paths_figure(ds, w, preds: dict[str, np.ndarray], path: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from edgetraj.data.camera import PX_PER_M

    tags = ["bend", "overtaking", "overtaken", "stopping_for_pedestrian"]
    chosen = []
    for tag in tags:
        i = _pick(w, tag)
        if i is not None and i not in [c[1] for c in chosen]:
            chosen.append((tag, i))
    chosen = [c for c in chosen if c[0] != "overtaken" or not any(t == "overtaking" for t, _ in chosen)][:3]
    if not chosen:  # a recording without scenario tags (the paper's own data): spread picks
        chosen = [("window", int(i)) for i in np.linspace(0, len(w) - 1, min(3, len(w))).round()]
    fig, axes = plt.subplots(1, len(chosen), figsize=(5.2 * len(chosen), 4.2), squeeze=False)
    styles = {"truth": dict(color="tab:blue", marker="o", lw=2.5), "CNN-LSTM": dict(
        color="tab:red", marker="s", lw=2), "CNN-LSTM INT8": dict(color="tab:orange", ls="--", lw=1.5),
        "constant_velocity": dict(color="grey", ls=":", lw=1.5),
        "constant_turn_rate": dict(color="black", ls="-.", lw=1),
        "constant_turn_rate_odometry": dict(color="tab:green", ls="-.", lw=1),
        "constant_curvature_acceleration_odometry": dict(color="tab:purple", ls="--", lw=1)}
    for ax, (tag, i) in zip(axes[0], chosen, strict=True):
        frame = ds.frames[w.frame_idx[i, -1]]
        h, wd = frame.shape[:2]
        s = PX_PER_M * wd / 800.0
        a = ds.camera_ahead_m  # the frame's centre, metres ahead of the ego
        ax.imshow(frame, extent=(a - wd / 2 / s, a + wd / 2 / s, -h / 2 / s, h / 2 / s),
                  alpha=0.85)
        series = {"truth": w.target[i]} | {k: v[i] for k, v in preds.items()}
        for name, p in series.items():
            xy = np.vstack([[0, 0], p])
            ax.plot(xy[:, 0], xy[:, 1], label=name, **styles.get(name, {}))
        ax.set_xlim(-8, 26)
        ax.set_ylim(-9, 9)
        ax.set_aspect("equal")
        ade = float(np.mean(np.linalg.norm(preds["CNN-LSTM"][i] - w.target[i], axis=-1)))
        ax.set_title(f"{tag.replace('_', ' ')} (window {i}, ADE {ade:.2f} m)", fontsize=10)
        ax.set_xlabel("x forward (m)")
        ax.set_ylabel("y left (m)")
    axes[0][0].legend(fontsize=8, loc="lower left")
    fig.suptitle("Test split: ground truth vs predicted future positions (ego frame, +0.5 s steps)")
    save_figure(fig, path)
    plt.close(fig)
    return [t for t, _ in chosen]


def speed_profile_figure(rec_t, rec_speed_kmh, w, preds: dict[str, np.ndarray], path: Path,
                         t0: float) -> dict | None:
    """Speed around the test split's first stop for a pedestrian (else its first stop)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stops, _ = stopping_windows(w)
    ped = np.array(["stopping_for_pedestrian" in t or "ped_on_crossing_ahead" in t for t in w.tags])
    cand = np.flatnonzero(stops & ped)
    if not len(cand):
        cand = np.flatnonzero(stops)
    if not len(cand):
        return None
    centre = w.t_last[cand[0]]
    sel = np.flatnonzero(np.abs(w.t_last - centre) < 15.0)
    t_rel = w.t_last[sel] - t0
    fig, ax = plt.subplots(figsize=(8, 3.8))
    m = np.abs(rec_t - centre) < 15.0
    ax.plot(rec_t[m] - t0, rec_speed_kmh[m], color="tab:blue", lw=2.5, label="ego speed (recorded)")
    dt0 = w.offsets[0]
    true_v = np.linalg.norm(w.target[sel, 0], axis=-1) / dt0 * 3.6
    ax.plot(t_rel + dt0 / 2, true_v, color="tab:blue", ls=":", lw=1,
            label="true speed over the next 0.5 s")
    for name, p in preds.items():
        v = np.linalg.norm(p[sel, 0], axis=-1) / dt0 * 3.6
        ax.plot(t_rel + dt0 / 2, v, marker=".", lw=1.5, label=f"{name}: implied speed, next 0.5 s")
    ped_t = [w.t_last[i] - t0 for i in sel if "ped_on_crossing_ahead" in w.tags[i]]
    if ped_t:
        ax.axvspan(min(ped_t), max(ped_t), color="orange", alpha=0.15,
                   label="pedestrian on the crossing ahead")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("speed (km/h)")
    ax.set_ylim(bottom=-1)
    ax.legend(fontsize=8)
    ax.set_title("Approaching a zebra crossing with a pedestrian (test split)")
    save_figure(fig, path)
    plt.close(fig)
    return {"t_s": float(centre - t0), "windows": int(len(sel))}


def int8_error_figure(w, fp32: np.ndarray, int8: np.ndarray, path: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = np.linalg.norm(fp32 - w.target, axis=-1).mean(1)
    b = np.linalg.norm(int8 - w.target, axis=-1).mean(1)
    d = np.linalg.norm(int8 - fp32, axis=-1).max(1)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    bins = np.linspace(0, max(a.max(), b.max()) * 1.02 + 1e-6, 30)
    ax1.hist(a, bins, alpha=0.6, label=f"FP32 (mean {a.mean():.3f} m)")
    ax1.hist(b, bins, alpha=0.6, label=f"INT8 (mean {b.mean():.3f} m)")
    ax1.set_xlabel("per-window ADE (m)")
    ax1.set_ylabel("windows")
    ax1.legend(fontsize=8)
    ax2.hist(d * 100, 30, color="tab:purple")
    ax2.set_xlabel("max |INT8 - FP32| over the horizon (cm)")
    ax2.set_title(f"median {np.median(d) * 100:.1f} cm, max {d.max() * 100:.1f} cm", fontsize=9)
    fig.suptitle("INT8 vs FP32 on the test split")
    save_figure(fig, path)
    plt.close(fig)
    return {"fp32_ade_m": float(a.mean()), "int8_ade_m": float(b.mean()),
            "int8_minus_fp32_max_m": {"median": float(np.median(d)), "max": float(d.max())}}


def write_report(ds, w, pred: np.ndarray, rec, out: Path, header: dict,
                 int8_pred: np.ndarray | None = None) -> dict:
    """Safety metrics and figures of predictions `pred` (and `int8_pred`) on windows `w` of
    dataset `ds`; `rec` is the first recording (its speed trace); `header` ({"run", "data"})
    opens the report. Writes safety.json/.md and the figures into `out`."""
    out = Path(out)  # created by the first (atomic) write, after every input has loaded
    if out.exists() and not out.is_dir():
        raise EdgetrajError(f"{out}: exists and is not a folder (choose another --out)")
    created = not out.exists()
    try:
        return _write_report(ds, w, pred, rec, out, header, int8_pred)
    except BaseException:
        if created:  # a report that could not be finished leaves no half of itself
            shutil.rmtree(out, ignore_errors=True)
        raise


def _write_report(ds, w, pred, rec, out: Path, header: dict, int8_pred) -> dict:
    base = all_baselines(w)
    rep = header | {"test_windows": len(w),
           "fp32": safety_report(pred, w, base)}
    preds = {"CNN-LSTM": pred}
    if int8_pred is not None:
        rep["int8"] = safety_report(int8_pred, w)
        rep["int8_vs_fp32"] = int8_error_figure(w, pred, int8_pred, out / "int8_error.png")
        preds["CNN-LSTM INT8"] = int8_pred
    rep["paths_figure_tags"] = tagged_paths_figure(ds, w, preds | base, out / "paths.png")
    # the speed trace is the first recording's; its windows come first in `w`
    rep["speed_profile"] = speed_profile_figure(
        rec.t, rec.speed_kmh, w, {"CNN-LSTM": pred, "constant_velocity": base["constant_velocity"]},
        out / "speed_profile.png", rec.t[0])
    write_json(out / "safety.json", rep)
    write_text(out / "safety.md", format_safety(rep))
    return rep


def format_safety(rep: dict) -> str:
    def row(name, r):
        o, s = r["overall"], r["stops"]
        f = lambda v, p=3: "n/a" if v is None else f"{v:.{p}f}"  # noqa: E731
        return (f"| {name} | {f(o['ade_m'])} | {f(o['fde_m'])} | {s['stopping_windows']} | "
                f"{f(s['stop_position_error_m'])} | {f(s['missed_stop_rate'], 2)} | "
                f"{f(s['false_stop_rate'])} | {f(s['cut_short_rate'])} |")

    lines = [f"Test split: {rep['test_windows']} windows ({', '.join(rep['data'])}).", "",
             "| model | ADE m | FDE m | stopping windows | stop-position error m | missed-stop rate | "
             "false-stop rate | cut-short rate |", "|---|---|---|---|---|---|---|---|", row("CNN-LSTM (FP32)", rep["fp32"])]
    if "int8" in rep:
        lines.append(row("CNN-LSTM (INT8)", rep["int8"]))
    for name, b in rep["fp32"].get("baselines", {}).items():
        lines.append(row(name, b))
    lines += ["", "Per scenario tag (tag at the last past frame), ADE / FDE in metres:", "",
              "| tag | windows | CNN-LSTM | " + " | ".join(
                  n.replace("_", " ") for n in rep["fp32"].get("baselines", {})) + " |",
              "|---|---|---|" + "---|" * len(rep["fp32"].get("baselines", {}))]
    bl = rep["fp32"].get("baselines", {})
    for tag, m in rep["fp32"]["per_tag"].items():
        if not m["windows"]:
            lines.append(f"| {tag} | 0 | |" + " |" * len(bl))
            continue

        def cell(x):
            return f"{x['ade_m']:.2f} / {x['fde_m']:.2f}"

        lines.append(f"| {tag} | {m['windows']} | {cell(m)} | "
                     + " | ".join(cell(b["per_tag"][tag]) for b in bl.values()) + " |")
    return "\n".join(lines) + "\n"
