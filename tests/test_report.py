import json

import numpy as np
from click.testing import CliRunner

from edgetraj.cli import cli
from edgetraj.runtime.batch_predict import onnx_predict


def test_report_tables_and_figures(trained_run, exported_dir, synthetic_recording, tmp_path):
    out = tmp_path / "report"
    r = CliRunner().invoke(cli, ["report", "--run", str(trained_run), "--data",
                                 str(synthetic_recording), "--int8-model",
                                 str(exported_dir / "model.int8.onnx"), "--out", str(out)])
    assert r.exit_code == 0, r.output
    rep = json.loads((out / "safety.json").read_text())
    assert rep["test_windows"] > 0
    for key in ("overall", "stops", "per_tag", "baselines"):
        assert key in rep["fp32"]
    assert set(rep["fp32"]["baselines"]) == {"constant_velocity", "constant_turn_rate", "constant_turn_rate_odometry",
                                 "constant_curvature_acceleration_odometry"}
    assert rep["int8_vs_fp32"]["int8_minus_fp32_max_m"]["max"] >= 0
    assert "missed-stop rate" in (out / "safety.md").read_text()
    for png in ("int8_error.png", "paths.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG", png


def test_onnx_predict_matches_torch_in_fp32(trained_run, exported_dir, synthetic_recording):
    from edgetraj.data.dataset import load_dataset
    from edgetraj.train.loop import load_run, predict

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
