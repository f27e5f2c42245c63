"""The pair stem (model.stem = "pair", issue 22): the encoder reads each frame with the one
before it, so a window of n features reads n + 1 frames. Training's windows, the exported
window / encoder + temporal / step models and the Predictor must agree on that, and the
default single stem must stay what it was."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import tiny_config, train_tiny

from edgetraj.errors import EdgetrajError

PAIR = "model.stem=pair"


@pytest.fixture(scope="module")
def pair_run(synthetic_recording, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pair") / "run"
    # 10 epochs: enough for the outputs to vary from window to window by more than the
    # parity tolerance (after 3 they are nearly constant), so that a misfed frame shows
    train_tiny(synthetic_recording, out, PAIR, "train.epochs=10")
    return out


@pytest.fixture(scope="module")
def pair_export(pair_run, tmp_path_factory) -> tuple[Path, dict]:
    from edgetraj.export.pipeline import export_run

    out = tmp_path_factory.mktemp("pair_export") / "export"
    return out, export_run(pair_run, out, int8=True, streaming=True, calib_samples=16)


def test_single_stem_is_the_default_and_unchanged():
    from edgetraj.runtime.model_spec import input_names
    from edgetraj.train.model import build_model

    cfg = tiny_config()
    assert cfg.model.stem == "single"
    single, pair = build_model(cfg), build_model(tiny_config(PAIR))
    assert single.encoder.stem.weight.shape == (16, 3, 4, 4)
    assert single.encoder.in_shift.shape == (1, 3, 1, 1) and single.window_frames == 3
    assert pair.encoder.stem.weight.shape == (16, 6, 4, 4) and pair.window_frames == 4
    # the same names and shapes otherwise: only the stem's input channels differ
    s, p = single.state_dict(), pair.state_dict()
    assert s.keys() == p.keys()
    assert [k for k in s if s[k].shape != p[k].shape] == ["encoder.in_scale", "encoder.in_shift",
                                                          "encoder.stem.weight"]
    assert input_names("step", False) == ["frame", "state_h", "state_c"]
    assert input_names("step", False, 2) == ["frame", "previous_frame", "state_h", "state_c"]
    with pytest.raises(EdgetrajError, match="model.stem must be single or pair"):
        tiny_config("model.stem=diff")


def test_previous_frame_is_the_row_before_within_each_recording(synthetic_recording):
    from edgetraj.data.dataset import Dataset, load_dataset

    cfg = tiny_config(PAIR)
    ds = load_dataset([synthetic_recording, synthetic_recording], cfg.data)
    n = ds.sources[0]["frames"]
    assert ds.previous(np.array([0, 1, 5, n, n + 1])).tolist() == [0, 0, 4, n, n]
    w = ds.windows
    rows = ds.window_rows(w, np.arange(len(w)), 2)
    assert rows.shape == (len(w), cfg.data.n_past + 1)
    np.testing.assert_array_equal(rows[:, 1:], w.frame_idx)
    np.testing.assert_array_equal(rows[:, 0], ds.previous(w.frame_idx[:, 0]))
    np.testing.assert_array_equal(ds.window_rows(w, np.arange(3)), w.frame_idx[:3])
    mined = Dataset(ds.frames, w, [{"frames": 10, "mined": True}])
    with pytest.raises(EdgetrajError, match="model.stem = pair cannot mine"):
        mined.previous(np.array([3]))


def test_training_path_equals_the_window_definition(pair_run, synthetic_recording):
    """predict() (the shared-frames path training uses, each frame with its predecessor on
    the channels) == the model on the n + 1 frames of each window; and the encoder does
    use the previous frame."""
    from edgetraj.data.dataset import load_dataset
    from edgetraj.train.loop import load_run, predict

    model, cfg, _ = load_run(pair_run)
    ds = load_dataset([synthetic_recording], cfg.data)
    w = ds.windows
    got = predict(model, ds, w)
    with torch.no_grad():
        ref = model(torch.from_numpy(ds.frames[ds.window_rows(w, np.arange(len(w)), 2)]))
    np.testing.assert_allclose(got.reshape(len(w), -1), ref.numpy(), atol=1e-5)
    f = torch.from_numpy(ds.frames[[10]])
    with torch.no_grad():
        still, moved = model.encoder(f, f), model.encoder(f, torch.from_numpy(ds.frames[[9]]))
    assert torch.max(torch.abs(still - moved)) > 1e-3


def test_pair_export_parity_int8_and_contract(pair_export):
    from edgetraj.runtime.model_spec import ModelSpec

    out, r = pair_export
    p = r["parity"]
    assert p["torch_vs_fp32_batch1_max_abs_m"] < 1e-4
    assert p["torch_vs_fp32_batch3_max_abs_m"] < 1e-4
    assert p["streaming_vs_window_fp32_max_abs_m"] < 1e-5
    assert p["step_vs_window_fp32_max_abs_m"] < 1e-5
    assert r["accuracy"]["passed"] and r["accuracy"]["int8"]["ade_m"] > 0
    og = r["optimized_graph"]
    for m in ("model", "encoder", "step"):  # the 6-channel stem is an int8 conv on uint8
        assert og[f"{m}.int8.onnx"]["all_convs_int8"]
        assert og[f"{m}.int8.onnx"]["float_convs"] == 0
    assert "Cast" not in og["encoder.int8.onnx"]["nodes"]
    spec = ModelSpec.from_path(out / "step.int8.onnx")
    assert spec.stem_frames == 2 and "previous_frame" in spec.inputs
    assert ModelSpec.from_path(out / "model.fp32.onnx").input_shapes["frames"][1] == 4


def test_predictor_window_streaming_and_step_agree(pair_export, pair_run, synthetic_recording):
    """A stream pushed through the window model, the encoder + temporal pair and the step
    model gives the same trajectories; the first push pairs the frame with itself, as the
    recording's first row is in training; predict_window takes n + 1 frames."""
    import cv2

    from edgetraj.data.dataset import load_dataset
    from edgetraj.data.recording import load_recording
    from edgetraj.runtime.predictor import Predictor
    from edgetraj.train.loop import load_run

    out, _ = pair_export
    rec = load_recording(synthetic_recording)
    frames = [cv2.imread(str(rec.image_path(i))) for i in range(8)]
    win = Predictor(out / "model.fp32.onnx")
    pair = Predictor((out / "encoder.fp32.onnx", out / "temporal.fp32.onnx"))
    step = Predictor(out / "step.fp32.onnx")
    assert win.window_frames == 4 and step.pair and pair.pair
    a, b, c = ([p.push(f, float(rec.t[i])) for i, f in enumerate(frames)]
               for p in (win, pair, step))
    assert [x is None for x in a] == [x is None for x in c] == [True, True] + [False] * 6
    for x, y, z in zip(a[2:], b[2:], c[2:], strict=True):  # the export's parity tolerance
        np.testing.assert_allclose(y, x, atol=1e-5)
        np.testing.assert_allclose(z, x, atol=1e-5)
    # the outputs change along the stream by far more than that
    assert max(np.max(np.abs(x - y)) for x, y in zip(a[2:-1], a[3:], strict=True)) > 1e-4
    # push k == the torch model on the recording's window ending at row k
    model, cfg, _ = load_run(pair_run)
    ds = load_dataset([synthetic_recording], cfg.data)
    rows = np.array([[0, 0, 1, 2], [3, 4, 5, 6]])
    with torch.no_grad():
        ref = model(torch.from_numpy(ds.frames[rows])).numpy().reshape(2, -1, 2)
    np.testing.assert_allclose(a[2], ref[0], atol=1e-5)
    np.testing.assert_allclose(a[6], ref[1], atol=1e-5)
    for p in (win, pair, step):
        np.testing.assert_allclose(p.predict_window(frames[3:7]), ref[1], atol=1e-5)
        with pytest.raises(EdgetrajError, match="takes 4 past frames, got 3"):
            p.predict_window(frames[4:7])
    # predict_window mid-stream leaves the stream (state, previous frame) as it was
    for p, pushed in ((pair, b), (step, c)):
        p.reset()
        for f in frames[:5]:
            p.push(f)
        p.predict_window(frames[0:4])
        for k in range(5, 8):
            np.testing.assert_allclose(p.push(frames[k]), pushed[k], atol=1e-5)
    step.reset()  # a new stream: its first frame is its own predecessor again
    assert step.push(frames[0]) is None and step.push(frames[1]) is None
    np.testing.assert_allclose(step.push(frames[2]), a[2], atol=1e-5)
    q = Predictor(out / "step.int8.onnx")
    got = [q.push(f) for f in frames][-1]
    assert np.max(np.abs(got - a[-1])) < 0.5 + 0.1 * np.abs(a[-1]).max()


def test_speed_rmse_is_the_first_steps_implied_speed():
    from edgetraj.eval.metrics import speed_rmse

    true = np.zeros((2, 3, 2))
    true[:, 0, 0] = [4.0, 2.0]  # 8 and 4 m/s over the first 0.5 s
    pred = true.copy()
    pred[0, 0] = [0.0, 3.0]     # 3 m sideways: 6 m/s, 2 m/s too slow
    pred[1, 1:] = 50.0          # later steps do not count
    assert speed_rmse(pred, true, 0.5) == pytest.approx(np.sqrt((2.0 ** 2 + 0) / 2))


NPU_EXTRA = all(importlib.util.find_spec(m) for m in ("litert_torch", "ai_edge_litert", "ethosu"))


@pytest.mark.skipif(not NPU_EXTRA, reason="needs the npu extra (make test-npu)")
def test_pair_stem_fits_the_ethos_u_rules(pair_run, tmp_path):
    """The Ethos-U export of a pair-stem run: every op on the NPU (the frames' CONCATENATION
    included), both frame inputs int8 pixel - 128, the accuracy gate passed."""
    from edgetraj.export.pipeline import export_run

    r = export_run(pair_run, tmp_path / "npu", calib_samples=16, target="ethos-u55-256")
    assert r["status"] == "ok" and r["accuracy"]["passed"]
    for stem in ("model", "encoder", "step"):
        v = r["vela"][f"{stem}.int8.tflite"]
        assert v["cpu_ops"] == 0 and v["cpu_fallbacks"] == [] and v["npu_ops"] > 0
    for stem in ("encoder", "step"):
        io = r["files"][f"{stem}.int8.tflite"]["io"]
        for name in ("frame", "previous_frame"):
            assert io[name]["dtype"] == "int8" and io[name]["shape"][1:] == [48, 64, 3]
            assert io[name]["scale"] == 1.0 and io[name]["zero_point"] == -128
