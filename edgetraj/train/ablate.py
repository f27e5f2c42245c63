"""`edgetraj ablate`: the paper's Table 3 (CNN-LSTM with 1-4 LSTM layers on Level 1 and 2),
with several seeds, ADE/FDE in metres, the kinematic baselines, INT8 and the model's cost.

Each variant is trained from scratch on each level's train split, evaluated on its test
split in FP32 (torch) and, with `int8`, exported and evaluated in INT8 through ONNX Runtime.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from edgetraj.atomic import write_json, write_text
from edgetraj.config import Config, apply_overrides, validate
from edgetraj.data.dataset import load_dataset
from edgetraj.eval.baselines import SHORT_NAMES, all_baselines
from edgetraj.eval.safety import stop_metrics

METRIC_KEYS = ("armse", "amape", "aed", "ade_m", "fde_m")
# CI-sized: two epochs, one seed, depths 1 and 2; the full run uses the config's epochs.
QUICK = {"lstm_layers": (1, 2), "seeds": 1, "overrides": ["train.epochs=2"]}


def _mean_std(values):
    a = np.array([v for v in values if v is not None], dtype=float)
    if not len(a):
        return None, None
    return float(a.mean()), float(a.std(ddof=0))


def run_ablation(levels: dict[str, list], out: str | Path, lstm_layers=(1, 2, 3, 4),
                 seeds: int = 3, overrides: list[str] | None = None, int8: bool = True,
                 progress: bool = True, log=print) -> dict:
    from edgetraj.eval import metrics
    from edgetraj.train.loop import load_run, predict, train

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    base = Config()
    apply_overrides(base, list(overrides or []))
    validate(base)
    grid = [(lv, d, s) for lv in levels for d in lstm_layers for s in range(seeds)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(grid), desc="ablate", unit="run")
    t0 = time.perf_counter()
    results: dict = {"levels": {}, "lstm_layers": list(lstm_layers), "seeds": seeds,
                     "overrides": list(overrides or [])}
    for level, paths in levels.items():
        ds = load_dataset(paths, base.data)
        w = ds.split("test")
        base_preds = all_baselines(w)
        lv = {"test_windows": len(w),
              "baselines": {n: metrics.summary(p, w.target) | {"stops": stop_metrics(p, w)}
                            for n, p in base_preds.items()},
              "variants": {}}
        for depth in lstm_layers:
            runs = []
            for seed in range(seeds):
                run_dir = out / "runs" / f"{level}-lstm{depth}-seed{seed}"
                cfg = Config.from_dict(base.to_dict())
                cfg.model.lstm_layers = depth
                cfg.train.seed = seed
                if not (run_dir / "run.json").is_file():
                    if run_dir.exists():
                        shutil.rmtree(run_dir)  # an interrupted earlier attempt
                    train(paths, run_dir, cfg, progress=False, log=lambda m: None)
                model, _, meta = load_run(run_dir)
                pred = predict(model, ds, w)
                r = metrics.summary(pred, w.target) | {"stops": stop_metrics(pred, w),
                                                       "parameters": meta.get("parameters")}
                if int8:
                    r["int8"] = _int8_metrics(run_dir, out / "exports" / run_dir.name, ds, w)
                runs.append(r)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(level=level, lstm=depth, seed=seed, ade=f"{r['ade_m']:.2f}")
            lv["variants"][str(depth)] = _aggregate(runs)
        results["levels"][level] = lv
    if bar is not None:
        bar.close()
    results["wall_time_s"] = time.perf_counter() - t0
    write_json(out / "ablation.json", results)
    write_text(out / "ablation.md", format_markdown(results))
    bar_chart(results, out / "ablation.png")
    return results


def _int8_metrics(run_dir: Path, export_dir: Path, ds, w) -> dict:
    """Export the run (FP32 + INT8 window model) and evaluate INT8 through ONNX Runtime."""
    from edgetraj.eval import metrics
    from edgetraj.export.pipeline import export_run
    from edgetraj.runtime.batch_predict import onnx_predict

    info = export_run(run_dir, export_dir, int8=True, streaming=False, max_ade_increase=1e9)
    pred = onnx_predict(export_dir / "model.int8.onnx", ds, w)
    from edgetraj.budget import count_model

    macs = int(count_model(export_dir / "model.fp32.onnx").total_macs)
    return metrics.summary(pred, w.target) | {"stops": stop_metrics(pred, w), "window_macs": macs,
                                              "export_ok": info.get("accuracy", {}).get("passed")}


def _aggregate(runs: list[dict]) -> dict:
    agg = {"seeds": len(runs), "parameters": runs[0].get("parameters"),
           # per seed too: with a few seeds, the spread says more than mean +- std
           "per_seed": [{"ade_m": r["ade_m"], "fde_m": r["fde_m"],
                         "missed_stop_rate": r["stops"]["missed_stop_rate"],
                         "false_stop_rate": r["stops"]["false_stop_rate"],
                         "cut_short_rate": r["stops"].get("cut_short_rate"),
                         "stopping_ade_m": r["stops"]["ade_m"]} for r in runs]}
    for k in METRIC_KEYS:
        agg[k], agg[k + "_std"] = _mean_std([r[k] for r in runs])
    for k in ("missed_stop_rate", "false_stop_rate", "stop_position_error_m"):
        agg[k], agg[k + "_std"] = _mean_std([r["stops"][k] for r in runs])
    # ADE over the windows in which the ego comes to a stop (the second target)
    agg["stopping_ade_m"], agg["stopping_ade_m_std"] = _mean_std([r["stops"]["ade_m"]
                                                                  for r in runs])
    if "int8" in runs[0]:
        agg["int8_ade_m"], agg["int8_ade_m_std"] = _mean_std([r["int8"]["ade_m"] for r in runs])
        agg["window_macs"] = runs[0]["int8"].get("window_macs")
    return agg


def _fmt(mean, std, prec=3):
    if mean is None:
        return "n/a"
    return f"{mean:.{prec}f} ± {std:.{prec}f}" if std else f"{mean:.{prec}f}"


def format_markdown(r: dict) -> str:
    lines = [f"Seeds per variant: {r['seeds']}; wall time {r['wall_time_s'] / 60:.1f} min; "
             f"overrides: {' '.join(r['overrides']) or 'none'}.", ""]
    head = ("| level | model | ARMSE m | AMAPE % | AED m | ADE m | FDE m | missed stops | "
            "false stops | stopping ADE m | INT8 ADE m | params | MACs/window |")
    for level, lv in r["levels"].items():
        lines += [f"### {level} ({lv['test_windows']} test windows)", "", head,
                  "|" + "---|" * (head.count("|") - 1)]
        for depth, a in lv["variants"].items():
            macs = f"{a['window_macs']:,}" if a.get("window_macs") else "n/a"
            params = f"{a['parameters']:,}" if a.get("parameters") else "n/a"
            lines.append(
                f"| {level} | CNN-LSTM, {depth} LSTM layer{'s' if depth != '1' else ''} | "
                f"{_fmt(a['armse'], a['armse_std'])} | {_fmt(a['amape'], a['amape_std'], 1)} | "
                f"{_fmt(a['aed'], a['aed_std'])} | {_fmt(a['ade_m'], a['ade_m_std'])} | "
                f"{_fmt(a['fde_m'], a['fde_m_std'])} | "
                f"{_fmt(a['missed_stop_rate'], a['missed_stop_rate_std'], 2)} | "
                f"{_fmt(a['false_stop_rate'], a['false_stop_rate_std'], 3)} | "
                f"{_fmt(a.get('stopping_ade_m'), a.get('stopping_ade_m_std'))} | "
                f"{_fmt(a.get('int8_ade_m'), a.get('int8_ade_m_std'))} | {params} | {macs} |")
        for name, b in lv["baselines"].items():
            lines.append(f"| {level} | {name} | {b['armse']:.3f} | {b['amape']:.1f} | "
                         f"{b['aed']:.3f} | {b['ade_m']:.3f} | {b['fde_m']:.3f} | "
                         f"{_fmt(b['stops']['missed_stop_rate'], 0, 2)} | "
                         f"{_fmt(b['stops']['false_stop_rate'], 0, 3)} | "
                         f"{_fmt(b['stops']['ade_m'], 0)} | | | |")
        lines.append("")
    return "\n".join(lines)


def bar_chart(r: dict, path: Path) -> None:
    """ADE per level and LSTM depth (with seed std), baselines as lines (OpenCV drawing)."""
    import cv2

    from edgetraj.atomic import atomic_path

    levels = list(r["levels"])
    depths = [str(d) for d in r["lstm_layers"]]
    W, H, pad = 260 * len(levels) + 80, 360, 50
    img = np.full((H, W, 3), 255, np.uint8)
    vmax = max([a["ade_m"] + (a["ade_m_std"] or 0) for lv in r["levels"].values()
                for a in lv["variants"].values()] +
               [b["ade_m"] for lv in r["levels"].values() for b in lv["baselines"].values()])
    vmax = vmax * 1.15 or 1.0
    y_of = lambda v: int(H - pad - (H - 2 * pad) * v / vmax)  # noqa: E731
    cv2.line(img, (60, H - pad), (W - 10, H - pad), (0, 0, 0), 1)
    cv2.line(img, (60, pad), (60, H - pad), (0, 0, 0), 1)
    step = max(0.1, round(vmax / 5, 1))
    for k in range(int(vmax / step) + 1):  # y ticks: the chart must be readable on its own
        y = y_of(k * step)
        cv2.line(img, (56, y), (60, y), (0, 0, 0), 1)
        cv2.putText(img, f"{k * step:.1f}", (14, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1)
    cv2.putText(img, "ADE (m), test split", (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    for li, level in enumerate(levels):
        lv = r["levels"][level]
        x0 = 70 + li * 260
        for di, d in enumerate(depths):
            a = lv["variants"][d]
            x = x0 + di * 50
            cv2.rectangle(img, (x, y_of(a["ade_m"])), (x + 36, H - pad), (200, 120, 40), -1)
            if a["ade_m_std"]:
                yt, yb = y_of(a["ade_m"] + a["ade_m_std"]), y_of(a["ade_m"] - a["ade_m_std"])
                cv2.line(img, (x + 18, yt), (x + 18, yb), (0, 0, 0), 1)
            cv2.putText(img, f"L{d}", (x + 6, H - pad + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (0, 0, 0), 1)
        for bi, (name, b) in enumerate(lv["baselines"].items()):
            colour = [(0, 0, 220), (0, 150, 0), (160, 0, 160), (0, 140, 220)][bi % 4]
            y = y_of(b["ade_m"])
            cv2.line(img, (x0 - 5, y), (x0 + 50 * len(depths), y), colour, 2)
            cv2.putText(img, SHORT_NAMES.get(name, name),
                        (x0 + 50 * len(depths) - 40 - 60 * bi, y - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1)
        cv2.putText(img, level, (x0, H - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    ok, buf = cv2.imencode(".png", img)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())
