"""Issue 22's measurement, per trained run: test ADE and the speed error (RMS of the speed
implied by the first predicted step, eval.metrics.speed_rmse) of the model and of the
kinematic baselines on the same test windows, the stopping windows' ADE and missed stops
(eval.safety); with --int8,
the run is exported (FP32 + INT8 window, edgetraj.export) and the INT8 ADE is added.
One JSON line per run on stdout; the table in docs/results.md ("A motion-aware stem").

    python scripts/stem_eval.py RUN [RUN ...] [--int8 EXPORT_ROOT]
    python scripts/stem_eval.py --table RESULTS.jsonl     # mean ± std per drive and stem
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from edgetraj.data.dataset import load_dataset, run_recordings
from edgetraj.eval import metrics
from edgetraj.eval.baselines import all_baselines
from edgetraj.eval.safety import stop_metrics
from edgetraj.train.loop import load_run, predict


def measure(run: Path, int8_root: Path | None = None) -> dict:
    model, cfg, meta = load_run(run)
    data, _ = run_recordings(run, meta)
    ds = load_dataset(data, cfg.data)
    w = ds.split("test")
    dt = float(w.offsets[0])
    pred = predict(model, ds, w)
    base = all_baselines(w)
    sim = json.loads((Path(data[0]).parent / "simulation.json").read_text())
    out = {"run": str(run), "stem": cfg.model.stem, "seed": cfg.train.seed,
           "level": sim["level"], "road": "flat" if sim["road_texture"] is None else "textured",
           "data": [str(p) for p in data], "test_windows": len(w),
           "best_epoch": meta.get("best_epoch"),
           "ade_m": metrics.ade(pred, w.target), "speed_rmse_ms": metrics.speed_rmse(pred, w.target, dt)}
    stops = stop_metrics(pred, w)
    out |= {"resize": cfg.data.resize, "prior": cfg.model.prior, "fde_m": metrics.fde(pred, w.target),
            "stopping_ade_m": stops["ade_m"], "missed_stop_rate": stops["missed_stop_rate"]}
    for name, key in (("constant_velocity", "cv"), ("constant_turn_rate", "ctrv"),
                      ("constant_turn_rate_odometry", "ctrv_odo"),
                      ("constant_curvature_acceleration_odometry", "cca_odo")):
        if name not in base:
            continue
        out[f"{key}_ade_m"] = metrics.ade(base[name], w.target)
        out[f"{key}_speed_rmse_ms"] = metrics.speed_rmse(base[name], w.target, dt)
        out[f"{key}_stopping_ade_m"] = stop_metrics(base[name], w)["ade_m"]
    if int8_root is not None:
        from edgetraj.export.pipeline import export_run

        r = export_run(run, int8_root / run.name, int8=True, streaming=True, threads=1)
        acc = r["accuracy"]
        out |= {"fp32_onnx_ade_m": acc["fp32"]["ade_m"], "int8_ade_m": acc["int8"]["ade_m"],
                "int8_step_ade_m": acc["int8_step"]["ade_m"],
                "int8_ade_increase_rel": acc["ade_increase_rel"],
                "parity": r["parity"]}
    return out


def table(path: Path) -> str:
    """Markdown rows, mean ± std over the seeds of each (level, road, stem)."""
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["level"], r["road"], r["stem"]), []).append(r)

    def ms(rs, key):
        v = np.array([r[key] for r in rs if r.get(key) is not None])
        if not len(v):
            return "—"
        return f"{v.mean():.3f}" + (f" ± {v.std(ddof=1):.3f}" if len(v) > 1 else "")

    lines = ["| level | road | stem | seeds | test ADE m | speed RMS m/s | INT8 ADE m | INT8 ΔADE "
             "| CV ADE / speed | CTRV ADE / speed |", "|" + " --- |" * 10]
    for (level, road, stem), rs in sorted(groups.items()):
        inc = [r["int8_ade_increase_rel"] for r in rs if "int8_ade_increase_rel" in r]
        lines.append(
            f"| {level} | {road} | {stem} | {','.join(str(r['seed']) for r in rs)} "
            f"| {ms(rs, 'ade_m')} | {ms(rs, 'speed_rmse_ms')} | {ms(rs, 'int8_ade_m')} "
            f"| {'—' if not inc else ', '.join(f'{100 * v:+.2f} %' for v in inc)} "
            f"| {rs[0]['cv_ade_m']:.3f} / {rs[0]['cv_speed_rmse_ms']:.3f} "
            f"| {rs[0]['ctrv_ade_m']:.3f} / {rs[0]['ctrv_speed_rmse_ms']:.3f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", type=Path)
    ap.add_argument("--int8", type=Path, default=None, help="export each run under this folder")
    ap.add_argument("--table", type=Path, default=None, help="print the table of a JSONL file")
    args = ap.parse_args()
    if args.table is not None:
        print(table(args.table))
        return
    for run in args.runs:
        print(json.dumps(measure(run, args.int8)), flush=True)


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
