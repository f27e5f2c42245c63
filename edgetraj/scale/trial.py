"""One trial of a sweep (edgetraj.scale.sweep): check, train, judge on the device.

`run_trial(settings, drawn, trial_dir, report)` does, in `trial_dir`:
1. the cheap check: the untrained model's streaming pair (encoder + temporal step, what
   runs per frame on the device) as FP32 ONNX, counted, and judged as the best INT8 model it
   could become (`lower_bound`). A config that cannot fit even so is `pruned`: never trained.
2. training on the train split (`run/`), each epoch's val ADE `report`ed (ASHA stops the
   trial there when it falls behind: `stopped`);
3. at the end: val ADE and missed stops of the kept checkpoint on the val split, the INT8
   export (`export/`), and `budget` of the INT8 streaming pair on the device at the fps:
   `completed`, feasible or not. Any exception is `failed`, its first line kept in the row
   and its traceback in error.txt: a crashing trial never stops the sweep.

`report` receives dicts of the same keys every time (ROW_KEYS; Ray Tune's `tune.report` in a
sweep): Tune's scheduler and searcher require their metrics in every result. Nothing here
imports Ray, so a trial runs (and is tested) without it.
"""

from __future__ import annotations

import math
import shutil
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from edgetraj.atomic import temp_directory, write_text
from edgetraj.scale.space import Space

# The searcher minimises `objective`: the val ADE (m) of a model that fits, and for one that
# does not this times how far over its tightest limit it is (>= 1): worse than any fitting
# model, and less bad the closer it comes to fitting.
INFEASIBLE_OBJECTIVE_M = 1000.0
ROW_KEYS = ("status", "final", "started", "feasible", "objective", "epoch", "val_ade_m",
            "missed_stop_rate", "stopping_windows", "macs", "params", "est_device_time_ms",
            "device_time_ms", "weight_bytes", "peak_activation_bytes", "over_budget",
            "seconds", "error")


@dataclass(frozen=True)
class TrialSettings:
    """What every trial of a sweep shares (sent to the Ray workers: plain values)."""

    data: tuple[str, ...]   # absolute paths of the recordings or datasets
    space: Space
    device: str             # a shipped profile's name or an absolute path to a TOML
    fps: float
    calib_samples: int = 16
    threads: int = 1        # ONNX Runtime threads of the export's checks
    workers: int = 1        # training processes (> 1: DDP on Ray Train, scale/ddp_train.py)


def run_trial(settings: TrialSettings, drawn: dict, trial_dir: Path,
              report: Callable[[dict], None]) -> dict:
    """Run one trial (see the module docstring); returns its last report."""
    t0 = time.perf_counter()
    row: dict = dict.fromkeys(ROW_KEYS) | {"status": "running", "final": False,
                                            "started": time.time()}
    trial_dir.mkdir(parents=True, exist_ok=True)
    try:
        cfg = settings.space.config(drawn)
        row |= cheap_check(cfg, settings.device, settings.fps, trial_dir)
        if row["feasible"] is False:
            row["status"] = "pruned"
        else:
            _train(cfg, settings, trial_dir / "run", row, report)
            row |= split_metrics(trial_dir / "run", settings.data, "val")["row"]
            row |= _judge_int8(trial_dir, settings)
            row["status"] = "completed"
    except Exception as e:  # a trial's fault is its row, never the sweep's end
        from edgetraj.scale.session import describe_cause

        row |= {"status": "failed", "feasible": None, "error": describe_cause(e)}
        write_text(trial_dir / "error.txt", traceback.format_exc())
    row |= {"final": True, "seconds": time.perf_counter() - t0,
            "objective": objective(row) if row["status"] != "failed" else None}
    report(_reportable(row))
    return row


def objective(row: dict) -> float:
    if row["feasible"] is False:
        return INFEASIBLE_OBJECTIVE_M * max(1.0, row.get("overuse") or 1.0)
    return row["val_ade_m"]


def _reportable(row: dict) -> dict:
    """The row as Tune takes it: its keys only, and numbers for the scheduler's metrics
    (NaN stands for "none yet": a None there would break ASHA's comparison)."""
    out = {k: row.get(k) for k in ROW_KEYS}
    for key in ("epoch", "val_ade_m", "objective"):
        if out[key] is None:
            out[key] = 0 if key == "epoch" else math.nan
    return out


def _train(cfg, settings: TrialSettings, run_dir: Path, row: dict, report) -> None:
    from edgetraj.train.loop import train

    if (run_dir / "run.json").is_file():
        return  # trained before an interrupted sweep: only the judging is left
    resume = (run_dir / "state.json").is_file()
    if run_dir.exists() and not resume:
        shutil.rmtree(run_dir)  # an attempt killed before its first epoch

    def on_epoch(metrics: dict) -> None:
        row.update(epoch=metrics["epoch"], val_ade_m=metrics["val_ade_m"],
                   objective=metrics["val_ade_m"], status="training")
        if metrics["epoch"] < cfg.train.epochs:
            # the last epoch is judged in the final report: ASHA stopping the trial there
            # would end it before its export
            report(_reportable(row))

    if settings.workers > 1:  # on_epoch is called here, in the trial's thread, as below
        from edgetraj.scale.ddp_train import train_ddp

        train_ddp(list(settings.data), run_dir, cfg, workers=settings.workers, resume=resume,
                  log=lambda m: None, on_epoch=on_epoch)
        return
    train(list(settings.data), run_dir, cfg, resume=resume, progress=False,
          log=lambda m: None, on_epoch=on_epoch)


def split_metrics(run: Path, data, split: str) -> dict:
    """ADE/FDE and the stop metrics of a run's kept checkpoint on a split of `data`:
    {"windows", "summary", "stops", "row": the table's val_ade_m, missed stops}."""
    from edgetraj.data.dataset import load_dataset
    from edgetraj.eval import metrics
    from edgetraj.eval.safety import stop_metrics
    from edgetraj.train.loop import load_run, predict

    model, cfg, _ = load_run(run)
    ds = load_dataset(list(data), cfg.data)
    w = ds.split(split)
    pred = predict(model, ds, w)
    summary, stops = metrics.summary(pred, w.target), stop_metrics(pred, w)
    return {"windows": len(w), "summary": summary, "stops": stops,
            "row": {"val_ade_m": summary["ade_m"],
                    "missed_stop_rate": stops["missed_stop_rate"],
                    "stopping_windows": stops["stopping_windows"]}}


# ---- the device --------------------------------------------------------------------------

def cheap_check(cfg, device: str, fps: float, trial_dir: Path) -> dict:
    """The untrained model's per-frame cost (`lower_bound` of its FP32 streaming pair):
    MACs, parameters, the bound on its device time, and feasible False when even that bound
    is over budget (None: it may fit; the INT8 model decides)."""
    from edgetraj.budget import combine, count_model, load_device

    with temp_directory(trial_dir / "cheap_check") as work:
        params = _export_fp32_pair(cfg, work)
        pair = combine([count_model(work / "encoder.onnx"), count_model(work / "temporal.onnx")],
                       "per-frame (encoder + temporal step)")
    bound = lower_bound(pair, load_device(device), fps)
    fits = bound["within_budget"]
    return {"macs": pair.total_macs, "params": params,
            "est_device_time_ms": bound["time_per_inference_s"] * 1e3,
            "feasible": None if fits else False, "overuse": _overuse(bound),
            "over_budget": None if fits else "lower bound: " + "; ".join(bound["over_budget"])}


def lower_bound(count, device, fps: float) -> dict:
    """verdict() of an FP32 count as the best INT8 model it can become: every node INT8
    (so on the accelerator wherever the device runs its op) and its MACs only (the
    quantizer fuses activations into convs, so elementwise work may shrink), a quarter of
    the weight and activation bytes, the host CPU at the faster of its rates. The INT8
    export keeps its MACs, adds Q/DQ work and keeps some float parts: it never does better."""
    from edgetraj.budget import verdict

    best = replace(count, nodes=[replace(n, precision="int8", elementwise=0)
                                 for n in count.nodes],
                   weight_bytes=count.weight_bytes // 4,
                   peak_activation_bytes=count.peak_activation_bytes // 4)
    fast = max(device.cpu_gops, device.cpu_gops_int8)
    return verdict(best, replace(device, cpu_gops=fast, cpu_gops_int8=fast), fps)


def _overuse(v: dict) -> float:
    """How far over its tightest limit a verdict is (1 = at the limit)."""
    return max(v["time_per_inference_s"] / v["frame_budget_s"],
               v["weight_bytes"] / v["flash_bytes"],
               v["peak_activation_bytes"] / v["sram_bytes"])


def _export_fp32_pair(cfg, work: Path) -> int:
    """encoder.onnx and temporal.onnx of an untrained model of `cfg` in `work` (their
    graphs, hence their cost, do not depend on the weights); returns its parameters."""
    import torch

    from edgetraj.export.torch_wrappers import export_modules, torch_export
    from edgetraj.runtime.model_spec import input_names, output_names
    from edgetraj.train.model import build_model, count_parameters

    net = build_model(cfg).eval()
    modules = export_modules(net, cfg)
    n, odometry = cfg.data.n_past, cfg.model.odometry
    frames = torch.zeros((n, cfg.data.image_height, cfg.data.image_width, 3), dtype=torch.uint8)
    with torch.no_grad():
        features = modules.encoder(frames).reshape(1, n, -1)
    torch_export(modules.encoder, (frames,), work / "encoder.onnx",
                 input_names("encoder", odometry), output_names("encoder"))
    temporal_args = (features,) + ((torch.zeros((1, n, 2)),) if odometry else ())
    torch_export(modules.temporal, temporal_args, work / "temporal.onnx",
                 input_names("temporal", odometry), output_names("temporal"))
    return count_parameters(net)


def _judge_int8(trial_dir: Path, settings: TrialSettings) -> dict:
    """Export the kept checkpoint to INT8 and judge its streaming pair on the device."""
    from edgetraj.budget import budget
    from edgetraj.export.pipeline import export_run

    exp = trial_dir / "export"
    if exp.exists():
        shutil.rmtree(exp)  # an interrupted attempt's (export_run wants a fresh folder)
    export_run(trial_dir / "run", exp, calib_samples=settings.calib_samples,
               threads=settings.threads)
    b = budget(exp / "model.int8.onnx", settings.device, settings.fps,
               streaming=(exp / "encoder.int8.onnx", exp / "temporal.int8.onnx"))
    frame = b["streaming"]
    return {"feasible": bool(b["within_budget_overall"]),
            "device_time_ms": frame["time_per_inference_s"] * 1e3,
            "weight_bytes": frame["weight_bytes"],
            "peak_activation_bytes": frame["peak_activation_bytes"],
            "over_budget": "; ".join(frame["over_budget"]) or None,
            "overuse": _overuse(frame)}
