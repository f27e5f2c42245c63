"""What a finished sweep writes (edgetraj.scale.sweep; docs/sweep.md):

    trials.csv, trials.json   one row per trial: its parameters, val ADE, missed stops, MACs,
                              device time, memory, feasible, status, error
    pareto.png                val ADE against device time, the feasible front marked
    best.toml                 the best feasible trial's whole config (`edgetraj train --config`)
    test.json                 that config's run on the test split: the only test numbers, and
                              they never reach the search

Rows come from the trials' last reports (edgetraj.scale.trial.ROW_KEYS). All files atomic.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

from edgetraj.atomic import write_json, write_text
from edgetraj.scale.space import Space, config_toml
from edgetraj.scale.trial import ROW_KEYS, split_metrics

# trials.csv columns after the trial id; the searched parameters follow
TABLE_COLUMNS = ("status", "feasible", "val_ade_m", "missed_stop_rate", "stopping_windows",
                 "macs", "params", "device_time_ms", "est_device_time_ms", "weight_bytes",
                 "peak_activation_bytes", "epoch", "seconds", "over_budget", "error")


def trial_row(trial_id: str, drawn: dict, metrics: dict | None, error: str | None,
              space: Space) -> dict:
    """A table row from a trial's last report: `stopped` when it ended without its final
    report (ASHA stopped it), `failed` when Ray lost it (`error`)."""
    m = {k: v for k, v in (metrics or {}).items() if k in ROW_KEYS}
    row = dict.fromkeys(ROW_KEYS) | m
    row = {k: None if isinstance(v, float) and not math.isfinite(v) else v
           for k, v in row.items()}
    if error is not None:
        row |= {"status": "failed", "feasible": None, "error": row["error"] or error}
    elif not row["final"]:
        row["status"] = "stopped" if metrics else "not run"
    if row["epoch"] == 0:  # reported as 0 before training (ASHA needs a number)
        row["epoch"] = None
    try:
        config = space.config(drawn).to_dict()
    except Exception:  # an invalid combination: its row already says so (failed)
        config = None
    return {"trial": trial_id} | row | {"searched": dict(drawn), "config": config}


def best_trial(rows: list[dict]) -> dict | None:
    """The completed, feasible trial of the lowest val ADE (None when there is none); a tie
    goes to the faster model, then to the earlier trial."""
    ok = [r for r in rows if r["status"] == "completed" and r["feasible"]
          and r["val_ade_m"] is not None]
    return min(ok, key=lambda r: (r["val_ade_m"], r["device_time_ms"], r["started"] or 0,
                                  r["trial"])) if ok else None


def write_table(out: Path, rows: list[dict], space: Space) -> None:
    names = [p.name for p in space.params]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(("trial",) + TABLE_COLUMNS + tuple(names))
    for r in rows:
        w.writerow([r["trial"]] + [_cell(r[c]) for c in TABLE_COLUMNS]
                   + [_cell(r["searched"].get(n)) for n in names])
    write_text(out / "trials.csv", buf.getvalue())
    write_json(out / "trials.json", [{k: v for k, v in r.items() if k != "final"}
                                     for r in rows])


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return json.dumps(v) if isinstance(v, list | dict) else str(v)


def write_best(out: Path, best: dict, device: str, fps: float) -> Path:
    path = out / "best.toml"
    header = (f"edgetraj sweep: best feasible trial {best['trial']} of {out}\n"
              f"val ADE {best['val_ade_m']:.4f} m, {best['device_time_ms']:.4g} ms per frame "
              f"on {device} at {fps:g} fps\n"
              f"train it: edgetraj train --data REC --config {path.name} --out RUN")
    from edgetraj.config import Config

    write_text(path, config_toml(Config.from_dict(best["config"]), header))
    return path


def evaluate_best(out: Path, best: dict, data) -> dict:
    """The best trial's run on the test split (FP32 checkpoint, and its INT8 export's own
    test figures): test.json. Reused when it is there for the same trial (a resume)."""
    path = out / "test.json"
    if path.is_file():
        previous = json.loads(path.read_text())
        if previous.get("trial") == best["trial"]:
            return previous
    trial_dir = out / "trials" / best["trial"]
    m = split_metrics(trial_dir / "run", data, "test")
    export = json.loads((trial_dir / "export" / "export.json").read_text())
    result = {"trial": best["trial"], "split": "test", "windows": m["windows"],
              "fp32": m["summary"], "stops": m["stops"],
              "int8": export["accuracy"].get("int8"),
              "int8_streaming": export["accuracy"].get("int8_streaming")}
    write_json(path, result)
    return result


def pareto_front(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The points no other point beats on both (lower device time and lower ADE), by time."""
    front, best = [], math.inf
    for t, ade in sorted(points):
        if ade < best:
            front.append((t, ade))
            best = ade
    return front


def pareto_plot(path: Path, rows: list[dict], device: str, fps: float) -> None:
    """val ADE against device time per frame: every trial judged on the device, the feasible
    ones filled and their front drawn, the frame budget as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from edgetraj.eval.report import save_figure

    judged = [r for r in rows if r["status"] == "completed" and r["device_time_ms"]]
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for feasible, style in ((True, dict(c="tab:blue", label="feasible")),
                            (False, dict(facecolors="none", edgecolors="tab:red",
                                         label="over budget"))):
        pts = [(r["device_time_ms"], r["val_ade_m"]) for r in judged
               if bool(r["feasible"]) == feasible]
        if pts:
            ax.scatter(*zip(*pts, strict=True), s=36, **style)
    front = pareto_front([(r["device_time_ms"], r["val_ade_m"]) for r in judged
                          if r["feasible"]])
    if front:
        ax.step(*zip(*front, strict=True), where="post", c="tab:blue", lw=1.2)
        ax.scatter(*zip(*front, strict=True), s=110, facecolors="none", edgecolors="tab:blue",
                   lw=1.2, label="feasible front")
    ax.axvline(1000.0 / fps, c="grey", ls="--", lw=1, label=f"frame budget at {fps:g} fps")
    ax.set_xscale("log")
    ax.set_xlabel(f"device time per frame (ms), INT8 streaming, {device}")
    ax.set_ylabel("val ADE (m)")
    others = len(rows) - len(judged)
    ax.set_title(f"{len(judged)} trials judged on the device"
                 + (f" ({others} pruned, stopped or failed)" if others else ""), fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, path)
    plt.close(fig)
