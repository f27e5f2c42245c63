import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import tiny_config

from edgetraj.cli import cli
from edgetraj.data.dataset import load_dataset
from edgetraj.data.stops import stopping_windows
from edgetraj.eval import baselines
from edgetraj.runtime.batch_predict import onnx_predict
from edgetraj.train.loop import load_run, predict


def test_report_tables_and_figures(trained_run, exported_dir, synthetic_recording, tmp_path):
    int8_model = exported_dir / "model.int8.onnx"
    out = tmp_path / "report"
    r = CliRunner().invoke(cli, ["report", "--run", str(trained_run), "--data",
                                 str(synthetic_recording), "--int8-model", str(int8_model),
                                 "--out", str(out)])
    assert r.exit_code == 0, r.output
    rep = json.loads((out / "safety.json").read_text())

    # the test windows and both models' predictions on them, computed here, and the errors
    # by their definition (docs/metrics.md) rather than through eval.metrics
    model, cfg, _ = load_run(trained_run)
    ds = load_dataset([synthetic_recording], cfg.data)
    w = ds.split("test")
    fp32, int8 = predict(model, ds, w), onnx_predict(int8_model, ds, w)
    truth = w.target.astype(np.float64)

    def ade(pred):
        return float(np.mean(np.linalg.norm(pred - truth, axis=-1)))

    def fde(pred):
        return float(np.mean(np.linalg.norm(pred[:, -1] - truth[:, -1], axis=-1)))

    assert rep["test_windows"] == len(w) > 0
    assert rep["fp32"]["overall"]["ade_m"] == pytest.approx(ade(fp32))
    assert rep["fp32"]["overall"]["fde_m"] == pytest.approx(fde(fp32))
    assert rep["int8"]["overall"]["ade_m"] == pytest.approx(ade(int8))
    assert rep["fp32"]["stops"]["stopping_windows"] == int(stopping_windows(w)[0].sum())

    gap = np.linalg.norm(int8 - fp32, axis=-1).max(axis=1)  # per window, over the horizon
    assert gap.max() > 0  # INT8 is not FP32 under another name
    vs = rep["int8_vs_fp32"]
    assert (vs["fp32_ade_m"], vs["int8_ade_m"]) == pytest.approx((ade(fp32), ade(int8)))
    assert vs["int8_minus_fp32_max_m"] == pytest.approx(
        {"median": float(np.median(gap)), "max": float(gap.max())})

    past = w.past.astype(np.float64)
    want = {
        "constant_velocity": baselines.constant_velocity(past, w.t_past, w.offsets),
        "constant_turn_rate": baselines.constant_turn_rate(past, w.t_past, w.offsets),
        "constant_turn_rate_odometry": baselines.constant_turn_rate_odometry(w.odometry, w.offsets),
        "constant_curvature_acceleration_odometry":
            baselines.constant_curvature_acceleration_odometry(w.odometry, w.offsets, w.t_past),
    }
    assert set(rep["fp32"]["baselines"]) == set(want)
    for name, pred in want.items():
        got = rep["fp32"]["baselines"][name]["overall"]
        assert (got["ade_m"], got["fde_m"]) == pytest.approx((ade(pred), fde(pred))), name

    # the table shows those numbers, and the figures are images
    md = (out / "safety.md").read_text()
    assert f"| CNN-LSTM (FP32) | {ade(fp32):.3f} | {fde(fp32):.3f} | " in md
    assert f"| CNN-LSTM (INT8) | {ade(int8):.3f} | {fde(int8):.3f} | " in md
    assert "missed-stop rate" in md
    for png in ("int8_error.png", "paths.png"):
        img = cv2.imread(str(out / png))
        assert img is not None and min(img.shape[:2]) > 100, png


def test_report_pairs_each_prediction_with_its_window(synthetic_recording, tmp_path):
    """Predictions off the truth by 0.1 m x the window's index (INT8 a further 5 cm to the
    left): the report's errors, overall and per tag, are those offsets. The tiny trained run
    predicts nearly one path for every window, so only made-up predictions show a
    prediction scored against another window's truth."""
    from edgetraj.data.recording import load_recording
    from edgetraj.eval.report import write_report

    ds = load_dataset([synthetic_recording], tiny_config().data)
    w = ds.split("test")
    off = 0.1 * np.arange(len(w))
    pred = w.target + np.stack([off, np.zeros_like(off)], axis=-1)[:, None, :]
    int8 = pred + np.array([0.0, 0.05])
    w.tags = [frozenset({"bend"}) if i < 4 else frozenset() for i in range(len(w))]
    rep = write_report(ds, w, pred, load_recording(synthetic_recording), tmp_path / "report",
                       {"run": "run", "data": [str(synthetic_recording)]}, int8_pred=int8)
    fp32 = rep["fp32"]
    assert (fp32["overall"]["ade_m"], fp32["overall"]["fde_m"]) == pytest.approx((off.mean(),) * 2)
    assert fp32["per_tag"]["bend"]["windows"] == 4
    assert fp32["per_tag"]["bend"]["ade_m"] == pytest.approx(off[:4].mean())
    assert rep["int8"]["overall"]["ade_m"] == pytest.approx(np.hypot(off, 0.05).mean())
    assert rep["int8_vs_fp32"]["int8_minus_fp32_max_m"] == pytest.approx(
        {"median": 0.05, "max": 0.05})


def test_onnx_predict_matches_torch_in_fp32(trained_run, exported_dir, synthetic_recording):
    model, cfg, _ = load_run(trained_run)
    ds = load_dataset([synthetic_recording], cfg.data)
    w = ds.split("test")
    np.testing.assert_allclose(onnx_predict(exported_dir / "model.fp32.onnx", ds, w),
                               predict(model, ds, w), atol=1e-3)


def test_bad_int8_model_is_one_line_and_writes_nothing(trained_run, synthetic_recording,
                                                       tmp_path):
    bad = tmp_path / "model.int8.onnx"
    bad.write_text("not a model")
    out = tmp_path / "report"
    r = CliRunner().invoke(cli, ["report", "--run", str(trained_run), "--data",
                                 str(synthetic_recording), "--int8-model", str(bad),
                                 "--out", str(out)])
    assert r.exit_code == 2 and "model.int8.onnx" in r.output
    assert not out.exists()
