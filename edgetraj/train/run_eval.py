"""`edgetraj evaluate` and `edgetraj report` on a trained run: load the torch checkpoint,
predict the split, then hand the arrays to the torch-free metrics (eval/)."""

from __future__ import annotations

from pathlib import Path

from edgetraj.data.dataset import load_dataset
from edgetraj.data.recording import load_recording
from edgetraj.eval.baselines import all_baselines
from edgetraj.eval.evaluate import evaluate_predictions
from edgetraj.eval.report import write_report
from edgetraj.runtime.batch_predict import onnx_predict
from edgetraj.train.loop import load_run, predict


def evaluate_run(run: str | Path, data_paths, split: str = "test", plot: Path | None = None,
                 progress: bool = False) -> dict:
    model, cfg, _ = load_run(run)
    ds = load_dataset(data_paths, cfg.data, progress=progress)
    w = ds.split(split)
    pred = predict(model, ds, w)
    out = {"run": str(run), "split": split} | evaluate_predictions(pred, w)
    if plot is not None and len(w):
        from edgetraj.eval.viz import paths_figure

        paths_figure(ds, w, pred, plot, baselines=all_baselines(w))
        out["plot"] = str(plot)
    return out


def make_report(run: Path, data, out: Path, int8_model: Path | None = None) -> dict:
    model, cfg, _ = load_run(run)
    ds = load_dataset(list(data), cfg.data)
    w = ds.split("test")
    pred = predict(model, ds, w)
    p8 = onnx_predict(Path(int8_model), ds, w) if int8_model is not None else None
    header = {"run": str(run), "data": [str(d) for d in data]}
    return write_report(ds, w, pred, load_recording(data[0]), out, header, int8_pred=p8)
