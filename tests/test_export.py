"""edgetraj export: real torch export, real quantization, real ONNX Runtime sessions."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from edgetraj.errors import EdgetrajError

MODELS = ("model", "encoder", "temporal", "step")


def _session(path):
    from edgetraj.runtime.session import make_session

    return make_session(path, threads=1)


def _test_windows(run):
    from edgetraj.data.dataset import load_dataset
    from edgetraj.train.loop import load_run

    model, cfg, meta = load_run(run)
    ds = load_dataset([meta["sources"][0]["table"]], cfg.data)
    return model, cfg, ds, ds.split("test")


def _report(exported_dir) -> dict:
    return json.loads((exported_dir / "export.json").read_text())


def test_every_file_is_written_and_recorded(exported_dir):
    """Each model file is there, and export.json's entry is that file: its size, its
    SHA-256, its kind and precision."""
    import hashlib

    r = _report(exported_dir)
    assert r["status"] == "ok" and r["failure"] is None
    names = [f"{m}.{p}.onnx" for m in MODELS for p in ("fp32", "int8")]
    assert sorted(r["files"]) == sorted(names)
    assert sorted(p.name for p in exported_dir.iterdir()) == sorted(names + ["export.json"])
    for m, kind in zip(MODELS, ("window", "encoder", "temporal", "step"), strict=True):
        for p in ("fp32", "int8"):
            path, entry = exported_dir / f"{m}.{p}.onnx", r["files"][f"{m}.{p}.onnx"]
            assert entry["bytes"] == path.stat().st_size
            assert entry["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
            assert (entry["kind"], entry["precision"]) == (kind, p)


def test_report_records_versions_opset_and_the_recipe(exported_dir):
    import onnx
    import onnxruntime

    import edgetraj

    r = _report(exported_dir)
    model = onnx.load(str(exported_dir / "model.fp32.onnx"))
    assert r["opset"] == next(o.version for o in model.opset_import if o.domain in ("", "ai.onnx"))
    assert r["versions"]["onnxruntime"] == onnxruntime.__version__
    assert r["versions"]["edgetraj"] == r["edgetraj_version"] == edgetraj.__version__
    q = r["quantization"]
    assert (q["activation_type"], q["weight_type"]) == ("uint8", "int8")
    assert set(r["cpu"]["flags"]) <= set(open("/proc/cpuinfo").read().split())
    assert q["lstm"]["precision"] == "int8-dynamic" and q["fc"]["precision"] == "int8-dynamic"
    assert q["calib_samples"] == 16 and q["calib_split"] == "train"
    # the reasons state the recipe and point to the docs, not figures measured elsewhere
    for why in (q["why"], q["lstm"]["why"], q["fc"]["why"]):
        assert "docs/export.md" in why and "Level" not in why and "%" not in why


def test_lstm_and_fc_layers_are_dynamic_int8(exported_dir, trained_run):
    """--lstm dynamic / --fc dynamic (the defaults): every LSTM layer a DynamicQuantizeLSTM;
    in ORT's optimized INT8 graphs no float matmul is left but the trajectory layer."""
    from edgetraj.train.loop import load_run

    _, cfg, _ = load_run(trained_run)
    r = _report(exported_dir)
    for m in ("model", "temporal"):
        nodes = r["files"][f"{m}.int8.onnx"]["nodes"]
        assert nodes["com.microsoft.DynamicQuantizeLSTM"] == cfg.model.lstm_layers
        assert "LSTM" not in nodes
    og = r["optimized_graph"]
    assert og["encoder.int8.onnx"]["float_compute_ops"] == []  # both FC layers int8
    for m in ("model", "temporal", "step"):  # the step's LSTM cells are int8 too
        (only,) = og[f"{m}.int8.onnx"]["float_compute_ops"]
        assert "head" in only and "lstm_cells" not in only, only


def test_runtime_openvino_makes_every_int8_layer_static(openvino_exported_dir, exported_dir):
    """--runtime openvino: no DynamicQuantize* contrib op (OpenVINO runs them in f32 or on
    reference kernels); the FC layers are static QDQ, the LSTM float; export.json says which
    runtime the files are for. The FP32 files are the ones --runtime ort writes."""
    r = _report(openvino_exported_dir)
    assert r["status"] == "ok", r["failure"]
    assert r["quantization"]["runtime"] == {**r["quantization"]["runtime"], "name": "openvino",
                                            "recipe_as_is": True}
    assert r["quantization"]["fc"]["precision"] == "int8-static"
    assert r["quantization"]["lstm"]["precision"] == "fp32"
    for name in ("model.int8.onnx", "encoder.int8.onnx", "temporal.int8.onnx",
                 "step.int8.onnx"):
        nodes = r["files"][name]["nodes"]
        assert not [op for op in nodes if "Dynamic" in op], (name, nodes)
    assert r["files"]["model.int8.onnx"]["nodes"]["LSTM"] >= 1
    assert r["optimized_graph"]["encoder.int8.onnx"]["float_compute_ops"] == []
    ort = _report(exported_dir)
    assert ort["quantization"]["runtime"]["name"] == "ort"
    for name in ("model.fp32.onnx", "step.fp32.onnx"):
        assert r["files"][name]["sha256"] == ort["files"][name]["sha256"]


def test_fc_and_lstm_override_the_runtime_recipe(trained_run, tmp_path):
    from edgetraj.export.pipeline import export_run

    r = export_run(trained_run, tmp_path / "e", calib_samples=4, streaming=False,
                   runtime="openvino", fc="dynamic")
    assert r["quantization"]["fc"]["precision"] == "int8-dynamic"
    assert r["quantization"]["lstm"]["precision"] == "fp32"  # from the recipe
    assert r["quantization"]["runtime"]["recipe_as_is"] is False
    with pytest.raises(EdgetrajError, match="--runtime: unknown runtime 'tvm'"):
        export_run(trained_run, tmp_path / "f", runtime="tvm")
    assert not (tmp_path / "f").exists()


def test_every_conv_runs_as_an_int8_kernel(exported_dir):
    """What ORT runs (graph optimisation ALL): every conv of the FP32 file is a fused int8
    conv in the INT8 file, none is left on a generic float kernel, and the stem reads the
    uint8 frame (no float Cast of the pixels)."""
    r = _report(exported_dir)
    og = r["optimized_graph"]
    for m in ("model", "encoder", "step"):
        convs = r["files"][f"{m}.fp32.onnx"]["nodes"]["Conv"]
        info = og[f"{m}.int8.onnx"]
        assert info["int8_convs"] == convs and info["float_convs"] == 0
        assert info["all_convs_int8"] and info["generic_int8_ops"] == []
    assert "QuantizeLinear" not in r["files"]["model.fp32.onnx"]["nodes"]
    assert "Cast" not in og["encoder.int8.onnx"]["nodes"]
    assert "Cast" in og["encoder.fp32.onnx"]["nodes"]
    assert r["warnings"] == []


def test_parity_and_accuracy_are_recorded(exported_dir, trained_run):
    _, _, _, w = _test_windows(trained_run)
    r = _report(exported_dir)
    p = r["parity"]
    assert p["torch_vs_fp32_batch1_max_abs_m"] < 1e-4
    assert p["torch_vs_fp32_batch3_max_abs_m"] < 1e-4
    assert p["streaming_vs_window_fp32_max_abs_m"] < 1e-5
    assert p["step_vs_window_fp32_max_abs_m"] < 1e-5
    assert 0 < p["int8_vs_fp32_mean_abs_m"] <= p["int8_vs_fp32_max_abs_m"] < 0.5
    acc = r["accuracy"]
    assert acc["windows"] == len(w) and acc["passed"]
    for k in ("fp32", "int8", "int8_streaming", "int8_step"):
        assert acc[k]["windows"] == len(w) and acc[k]["ade_m"] > 0
    assert acc["ade_increase_rel"] == pytest.approx(
        (acc["int8"]["ade_m"] - acc["fp32"]["ade_m"]) / acc["fp32"]["ade_m"])
    assert r["size_ratio_int8_fp32"] == pytest.approx(
        (exported_dir / "model.int8.onnx").stat().st_size /
        (exported_dir / "model.fp32.onnx").stat().st_size)


def test_step_model_has_no_onnx_lstm_and_default_convs_keep_zero_points(exported_dir):
    """The step's cells are Gemms (no ONNX LSTM); the AMX-INT8 conv rewrite is opt-in, so
    by default every conv weight keeps zero point 0."""
    import onnx
    from onnx import numpy_helper

    r = _report(exported_dir)
    assert "LSTM" not in r["files"]["step.fp32.onnx"]["nodes"]
    assert r["quantization"]["gemm_path_convs"]["applied"] is False
    for m in ("model", "step"):
        g = onnx.load(str(exported_dir / f"{m}.int8.onnx")).graph
        inits = {t.name: numpy_helper.to_array(t) for t in g.initializer}
        conv_w = {n.input[1] for n in g.node if n.op_type == "Conv"}
        zps = [inits[n.input[2]] for n in g.node if n.op_type == "DequantizeLinear"
               and n.output[0] in conv_w]
        assert len(zps) == 5 and all(not z.any() for z in zps)


def test_fp32_matches_torch_at_batch_1_and_3(exported_dir, trained_run):
    import torch

    model, cfg, ds, w = _test_windows(trained_run)
    sess = _session(exported_dir / "model.fp32.onnx")
    (inp,) = sess.get_inputs()
    assert inp.name == "frames" and inp.type == "tensor(uint8)"
    assert inp.shape[1:] == [cfg.data.n_past, cfg.data.image_height, cfg.data.image_width, 3]
    for b in (1, 3):
        frames = ds.frames[w.frame_idx[:b]]
        got = sess.run(None, {"frames": frames})[0]
        with torch.no_grad():
            ref = model(torch.from_numpy(frames), None).numpy()
        assert got.shape == (b, 2 * cfg.data.horizon)
        np.testing.assert_allclose(got, ref, atol=1e-4)
    # int8 runs at batch 1 and 3 too, close to fp32
    q = _session(exported_dir / "model.int8.onnx")
    for b in (1, 3):
        frames = ds.frames[w.frame_idx[:b]]
        a, c = q.run(None, {"frames": frames})[0], sess.run(None, {"frames": frames})[0]
        assert a.shape == c.shape and np.abs(a - c).max() < 0.5


def test_streaming_chain_equals_window_fp32(exported_dir, trained_run):
    _, cfg, ds, w = _test_windows(trained_run)
    win = _session(exported_dir / "model.fp32.onnx")
    enc = _session(exported_dir / "encoder.fp32.onnx")
    tmp = _session(exported_dir / "temporal.fp32.onnx")
    # streaming: the encoder runs once per frame, features are cached and reused
    cache = {}
    for i in np.unique(w.frame_idx):
        cache[i] = enc.run(None, {"frame": ds.frames[i:i + 1]})[0][0]
    for k in range(len(w)):
        feats = np.stack([cache[i] for i in w.frame_idx[k]])[None]
        chain = tmp.run(None, {"features": feats})[0]
        window = win.run(None, {"frames": ds.frames[w.frame_idx[k]][None]})[0]
        np.testing.assert_allclose(chain, window, atol=1e-5)


def test_step_model_equals_window_fp32_on_a_stream(exported_dir, trained_run):
    """The step model pushed frame by frame along the recording, state fed back: from the
    n-th frame on, each output is the window model's on the last n frames."""
    _, cfg, ds, _ = _test_windows(trained_run)
    n = cfg.data.n_past
    win = _session(exported_dir / "model.fp32.onnx")
    step = _session(exported_dir / "step.fp32.onnx")
    assert [i.name for i in step.get_inputs()] == ["frame", "state_h", "state_c"]
    shape = step.get_inputs()[1].shape
    assert shape == [cfg.model.lstm_layers, n - 1, cfg.model.lstm_hidden]
    h = c = np.full(shape, 7.0, np.float32)  # whatever the state before the stream: unused
    frames = ds.frames[:n + 6]
    for t in range(len(frames)):
        y, h, c = step.run(None, {"frame": frames[t:t + 1], "state_h": h, "state_c": c})
        if t >= n - 1:
            ref = win.run(None, {"frames": frames[None, t - n + 1:t + 1]})[0]
            np.testing.assert_allclose(y, ref, atol=1e-5)
    # the INT8 step stays close to the INT8 window on the same stream
    q_win, q_step = _session(exported_dir / "model.int8.onnx"), _session(exported_dir /
                                                                        "step.int8.onnx")
    h = c = np.zeros(shape, np.float32)
    for t in range(len(frames)):
        y, h, c = q_step.run(None, {"frame": frames[t:t + 1], "state_h": h, "state_c": c})
    ref = q_win.run(None, {"frames": frames[None, -n:]})[0]
    assert np.abs(y - ref).max() < 0.05


def test_every_file_carries_its_model_spec(exported_dir, trained_run):
    """Each file's ModelSpec: the run's values, and the I/O names and sizes of the graph
    ORT loads (the contract the runtime relies on)."""
    import edgetraj
    from edgetraj.runtime.model_spec import ModelSpec
    from edgetraj.train.loop import load_run
    from edgetraj.train.model import RGB_MEAN

    _, cfg, _ = load_run(trained_run)
    for m, kind in zip(MODELS, ("window", "encoder", "temporal", "step"), strict=True):
        for p in ("fp32", "int8"):
            path = exported_dir / f"{m}.{p}.onnx"
            spec = ModelSpec.from_path(path)
            assert (spec.kind, spec.precision) == (kind, p)
            assert (spec.n_past, spec.horizon, spec.dt) == (3, 3, 0.5)
            assert (spec.image_width, spec.image_height) == (64, 48)
            assert spec.offsets_s == pytest.approx((0.5, 1.0, 1.5))
            assert spec.odometry is False and spec.camera_ahead_m == 0.0
            assert spec.config == json.loads(json.dumps(cfg.to_dict()))
            assert spec.normalisation["mean"] == list(RGB_MEAN)
            assert spec.normalisation["input_scale"] == "1/255"
            assert spec.version == edgetraj.__version__ and spec.units.startswith("metres")
            assert spec.feature_size == (None if kind == "window" else cfg.model.enc_fc2)
            sess = _session(path)
            assert [i.name for i in sess.get_inputs()] == spec.inputs
            assert [o.name for o in sess.get_outputs()] == spec.outputs
            for i in sess.get_inputs():
                want = spec.input_shapes[i.name]
                assert [d if isinstance(d, int) else "batch" for d in i.shape] == list(want)
    step = ModelSpec.from_path(exported_dir / "step.int8.onnx")
    assert step.state_shape == (cfg.model.lstm_layers, 2, cfg.model.lstm_hidden)
    assert ModelSpec.from_path(exported_dir / "model.int8.onnx").input_layout == \
        "NTHWC uint8 RGB"


def test_read_metadata_alias_gives_the_typed_keys(exported_dir, trained_run):
    from edgetraj.runtime.onnx_metadata import read_metadata
    from edgetraj.train.loop import load_run

    _, cfg, _ = load_run(trained_run)
    meta = read_metadata(exported_dir / "temporal.int8.onnx")
    assert meta["edgetraj.kind"] == "temporal" and meta["edgetraj.n_past"] == 3
    assert meta["edgetraj.offsets_s"] == [0.5, 1.0, 1.5] and meta["edgetraj.dt"] == 0.5
    assert meta["edgetraj.odometry"] is False
    assert meta["edgetraj.feature_size"] == cfg.model.enc_fc2
    assert meta["edgetraj.config"] == json.loads(json.dumps(cfg.to_dict()))


def test_model_spec_is_torch_free(exported_dir):
    code = ("import sys; from edgetraj.runtime.model_spec import ModelSpec; "
            f"s = ModelSpec.from_path({str(exported_dir / 'model.int8.onnx')!r}); "
            "assert s.n_past == 3; assert 'torch' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_model_spec_file_errors(tmp_path):
    from edgetraj.runtime.model_spec import ModelSpec

    with pytest.raises(EdgetrajError, match="nope.onnx: model file not found"):
        ModelSpec.from_path(tmp_path / "nope.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(EdgetrajError, match="bad.onnx: not a readable ONNX file"):
        ModelSpec.from_path(bad)


def _cli(*args):
    from click.testing import CliRunner

    from edgetraj.cli import cli

    return CliRunner().invoke(cli, list(args))


def test_gate_fails_keeps_files_and_exits_3(trained_run, tmp_path, monkeypatch):
    from edgetraj.export import quantize

    # a CPU with AMX-INT8: --gemm-convs must reach the recipe and be applied
    amx = {"model_name": "test", "machine": "x86_64", "flags": ["avx2", "avx512_vnni",
                                                                  "amx_int8"], "all_flags": ""}
    monkeypatch.setattr(quantize, "cpu_info", lambda: amx)
    out = tmp_path / "exp"
    res = _cli("export", "--run", str(trained_run), "--out", str(out), "--int8",
               "--no-streaming-models", "--calib-samples", "8", "--max-ade-increase", "-1",
               "--gemm-convs", "--json")
    assert res.exit_code == 3, res.output
    # stdout is the report as JSON (nothing else on it); the verdict line is on stderr
    assert json.loads(res.stdout)["status"] == "failed"
    (line,) = [ln for ln in res.stderr.splitlines() if ln.startswith("edgetraj: error:")]
    assert "INT8 ADE" in line and "FP32" in line and "files kept" in line
    r = json.loads((out / "export.json").read_text())
    assert r["status"] == "failed" and not r["accuracy"]["passed"]
    assert r["accuracy"]["max_ade_increase_rel"] == -1
    assert r["cpu"]["flags"] == amx["flags"]
    assert r["quantization"]["gemm_path_convs"]["applied"] is True
    assert r["quantization"]["reduce_range"] is False  # VNNI: full 8-bit weights
    assert r["accuracy"]["int8"]["ade_m"] > 0 and r["accuracy"]["fp32"]["ade_m"] > 0
    assert (out / "model.int8.onnx").is_file() and (out / "model.fp32.onnx").is_file()
    assert not (out / "encoder.fp32.onnx").exists()


def test_interrupted_export_leaves_previous_artefacts(trained_run, tmp_path, monkeypatch):
    from edgetraj.export import quantize
    from edgetraj.export.pipeline import export_run

    out = tmp_path / "exp"
    export_run(trained_run, out, int8=False, streaming=True)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert set(before) == {"model.fp32.onnx", "encoder.fp32.onnx", "temporal.fp32.onnx",
                           "step.fp32.onnx", "export.json"}

    def boom(*a, **k):
        raise KeyboardInterrupt  # the user hits ctrl-C while the INT8 model is built

    monkeypatch.setattr(quantize, "quantize_model", boom)
    with pytest.raises(KeyboardInterrupt):
        export_run(trained_run, out, int8=True, streaming=True, calib_samples=4)
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    assert after == before  # same files, same bytes, no temporary folder left behind


def test_bad_run_folders_exit_2(trained_run, tmp_path):
    from edgetraj.export.pipeline import export_run

    broken = tmp_path / "run"
    shutil.copytree(trained_run, broken)
    (broken / "model.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(EdgetrajError, match="corrupt checkpoint"):
        export_run(broken, tmp_path / "o1")
    (broken / "model.safetensors").unlink()
    res = _cli("export", "--run", str(broken), "--out", str(tmp_path / "o2"))
    assert res.exit_code == 2 and "model.safetensors: missing" in res.output
    assert len(res.output.strip().splitlines()) == 1
    shutil.copy(trained_run / "model.safetensors", broken / "model.safetensors")
    cfg = json.loads((broken / "config.json").read_text())
    cfg["model"]["wings"] = 2
    (broken / "config.json").write_text(json.dumps(cfg))
    res = _cli("export", "--run", str(broken), "--out", str(tmp_path / "o3"))
    assert res.exit_code == 2 and "unknown field model.wings" in res.output
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o3").exists()


def test_calibration_frames_of_wrong_size_exit_2(trained_run, tmp_path):
    from conftest import write_synthetic_recording

    # any 4:3 size is a camera frame (docs/format.md); 640x400 is not one
    rec = write_synthetic_recording(tmp_path / "small", n_frames=12, image_size=(640, 400))
    res = _cli("export", "--run", str(trained_run), "--out", str(tmp_path / "o"), "--int8",
               "--calib-data", str(rec))
    assert res.exit_code == 2, res.output
    assert "640x400 is not 4:3" in res.output and "(row 0)" in res.output
    assert not (tmp_path / "o").exists()


def test_odometry_models_take_a_second_input(synthetic_recording, tmp_path):
    """model.odometry = true: window and temporal take `odometry` (batch, n, 2) too."""
    from conftest import tiny_config

    from edgetraj.export.pipeline import export_run
    from edgetraj.runtime.onnx_metadata import read_metadata
    from edgetraj.train.loop import train

    run = tmp_path / "run"
    train([synthetic_recording], run, tiny_config("model.odometry=true", "train.epochs=1"),
          progress=False, log=lambda m: None)
    out = tmp_path / "exp"
    r = export_run(run, out, int8=True, streaming=True, calib_samples=4, lstm="fp32",
                   fc="static")
    assert r["status"] == "ok", r["failure"]
    assert r["parity"]["torch_vs_fp32_batch3_max_abs_m"] < 1e-4
    assert r["parity"]["streaming_vs_window_fp32_max_abs_m"] < 1e-5
    assert r["parity"]["step_vs_window_fp32_max_abs_m"] < 1e-5
    assert [i.name for i in _session(out / "step.int8.onnx").get_inputs()][3] == "odometry"
    assert "com.microsoft.DynamicQuantizeMatMul" not in r["files"]["step.int8.onnx"]["nodes"]
    assert r["quantization"]["lstm"]["precision"] == "fp32"
    assert r["files"]["temporal.int8.onnx"]["nodes"]["LSTM"] == 2
    # --fc static, --lstm fp32: nothing is quantized dynamically; the encoder's FC layers
    # run as int8 kernels, the step's LSTM cells stay float (like the LSTM)
    for name in ("model.int8.onnx", "encoder.int8.onnx", "step.int8.onnx"):
        assert "DynamicQuantizeLinear" not in r["files"][name]["nodes"], name
    assert r["optimized_graph"]["encoder.int8.onnx"]["float_compute_ops"] == []
    cells = [op for op in r["optimized_graph"]["step.int8.onnx"]["float_compute_ops"]
             if "lstm_cells" in op]
    assert len(cells) == 2  # tiny_config: 2 LSTM layers
    for name in ("model.int8.onnx", "temporal.fp32.onnx"):
        s = _session(out / name)
        assert [i.name for i in s.get_inputs()][1] == "odometry"
        assert s.get_inputs()[1].shape[1:] == [3, 2]
        assert read_metadata(out / name)["edgetraj.odometry"] is True
    assert [i.name for i in _session(out / "encoder.int8.onnx").get_inputs()] == ["frame"]
    # the Predictor streams the step model with odometry like the window model
    import cv2

    from edgetraj.data.recording import load_recording
    from edgetraj.runtime.predictor import Predictor

    rec = load_recording(synthetic_recording)
    win, step = Predictor(out / "model.fp32.onnx"), Predictor(out / "step.fp32.onnx")
    for i in range(5):
        img, odo = cv2.imread(str(rec.image_path(i))), [1.0 + i, 0.1 * i]
        a, b = win.push(img, odometry=odo), step.push(img, odometry=odo)
        assert (a is None) == (b is None) == (i < 2)
        if a is not None:
            np.testing.assert_allclose(b, a, atol=1e-4)
    # a later FP32-only export into the same folder removes the stale INT8 files
    export_run(run, out, int8=False, streaming=False)
    assert sorted(p.name for p in out.iterdir()) == ["export.json", "model.fp32.onnx"]


@pytest.mark.parametrize("prior,standstill", [("ctrv", "0"), ("ctrv", "0.5"), ("cca", "0.5")])
def test_kinematic_prior_models_export_with_parity(synthetic_recording, tmp_path, prior,
                                                   standstill):
    """model.prior = ctrv adds the CTRV extrapolation (Sin/Cos/Where on the odometry) after
    the folded de-normalisation, optionally switched to the bare prior at standstill: the
    ONNX models (window, streaming, step) still match torch and each other. cca also reads
    the previous frame's speed: its step model takes [previous, new] odometry, and the
    runtime's pushes give the window model's trajectories."""
    from conftest import tiny_config

    from edgetraj.export.pipeline import export_run
    from edgetraj.train.loop import train

    run = tmp_path / "run"
    train([synthetic_recording], run,
          tiny_config("model.odometry=true", f"model.prior={prior}", "train.epochs=1",
                      f"model.standstill_speed={standstill}"),
          progress=False, log=lambda m: None)
    r = export_run(run, tmp_path / "exp", int8=True, streaming=True, calib_samples=4)
    assert r["status"] == "ok", r["failure"]
    assert r["parity"]["torch_vs_fp32_batch3_max_abs_m"] < 1e-4
    assert r["parity"]["streaming_vs_window_fp32_max_abs_m"] < 1e-5
    assert r["parity"]["step_vs_window_fp32_max_abs_m"] < 1e-5
    nodes = r["files"]["model.fp32.onnx"]["nodes"]
    if prior == "ctrv":
        assert nodes["Sin"] == 1 and nodes["Pow"] == 1 and "Cos" not in nodes  # _short_prior_
    else:
        import cv2
        import numpy as np

        from edgetraj.data.recording import load_recording
        from edgetraj.runtime.predictor import Predictor

        step = _session(tmp_path / "exp" / "step.fp32.onnx")
        assert [i.shape for i in step.get_inputs() if i.name == "odometry"] == [[1, 2, 2]]
        rec = load_recording(synthetic_recording)
        frames = [cv2.imread(str(rec.image_path(i))) for i in range(7)]
        odo = [[4.0 - 0.6 * i, 0.05] for i in range(7)]  # braking: the acceleration matters
        for name in ("step.fp32.onnx", "step.int8.onnx"):
            win = Predictor(tmp_path / "exp" / name.replace("step", "model"))
            stream = Predictor(tmp_path / "exp" / name)
            a = [win.push(f, odometry=o) for f, o in zip(frames, odo, strict=True)]
            b = [stream.push(f, odometry=o) for f, o in zip(frames, odo, strict=True)]
            tol = 1e-4 if "fp32" in name else 0.3
            for x, y in zip(a, b, strict=True):
                assert (x is None) == (y is None)
                if x is not None:
                    np.testing.assert_allclose(y, x, atol=tol)
            n = win.n_past
            np.testing.assert_allclose(stream.predict_window(frames[:n], odo[:n]), a[n - 1],
                                       atol=tol)
    if standstill != "0":  # the gate is in the graph: a standing car gets exactly no motion
        import numpy as np

        for name in ("model.fp32.onnx", "model.int8.onnx"):
            sess = _session(tmp_path / "exp" / name)
            shape = sess.get_inputs()[0].shape
            frames = np.random.default_rng(0).integers(0, 255, (2, *shape[1:]), dtype=np.uint8)
            odo = np.zeros((2, shape[1], 2), np.float32)
            odo[1, :, 0] = 3.0
            y = sess.run(None, {sess.get_inputs()[0].name: frames, "odometry": odo})[0]
            assert np.abs(y[0]).max() == 0, name
            assert np.abs(y[1]).max() > 0.1, name


def test_types_follow_cpu_flags_and_reduce_range_applies(exported_dir, trained_run, tmp_path):
    import onnx
    from onnx import numpy_helper

    from edgetraj.export import quantize

    vnni = quantize.choose_types({"machine": "x86_64", "flags": ["avx2", "avx512_vnni"]})
    old = quantize.choose_types({"machine": "x86_64", "flags": ["avx2"]})
    assert (vnni["activation_type"], vnni["weight_type"]) == ("uint8", "int8")
    assert vnni["reduce_range"] is False and old["reduce_range"] is True
    amx = {"machine": "x86_64", "flags": ["avx2", "avx512_vnni", "amx_int8"]}
    assert quantize.choose_types(amx)["gemm_convs"] is False  # opt-in only
    assert quantize.choose_types(amx, gemm_convs=True)["gemm_convs"] is True
    no_amx = {"machine": "x86_64", "flags": ["avx2", "avx512_vnni"]}
    assert quantize.choose_types(no_amx, gemm_convs=True)["gemm_convs"] is False
    def max_int8_weight(path) -> int:
        """Largest |value| over the model's int8 weight initializers (0 if it has none)."""
        return max((int(np.abs(numpy_helper.to_array(t).astype(np.int32)).max())
                    for t in onnx.load(str(path)).graph.initializer
                    if t.data_type == onnx.TensorProto.INT8 and t.dims), default=0)

    # the no-VNNI recipe really produces 7-bit weights
    _, _, ds, w = _test_windows(trained_run)
    frames = ds.frames[w.frame_idx[:4].ravel()]
    out = tmp_path / "enc.int8.onnx"
    quantize.quantize_model(exported_dir / "encoder.fp32.onnx", out, {"frame": frames},
                            tmp_path / "q", reduce_range=True)
    assert 0 < max_int8_weight(out) <= 64
    # and the export follows this host's flags: full 8-bit weights only where it has VNNI
    host_reduces = quantize.choose_types(quantize.cpu_info())["reduce_range"]
    assert max_int8_weight(exported_dir / "encoder.int8.onnx") == (64 if host_reduces else 127)
    out = tmp_path / "enc.full.onnx"
    quantize.quantize_model(exported_dir / "encoder.fp32.onnx", out, {"frame": frames},
                            tmp_path / "q2", reduce_range=False)
    assert max_int8_weight(out) == 127


def test_same_run_same_bytes(trained_run, exported_dir, tmp_path):
    from edgetraj.export.pipeline import export_run

    a = export_run(trained_run, tmp_path / "a", int8=True, streaming=False, calib_samples=4)
    b = export_run(trained_run, tmp_path / "b", int8=True, streaming=False, calib_samples=4)
    assert {k: v["sha256"] for k, v in a["files"].items()} == \
        {k: v["sha256"] for k, v in b["files"].items()}
    assert a["quantization"]["calib_data_sha256"] == b["quantization"]["calib_data_sha256"]
    # the hash is of the calibration data: 16 windows (exported_dir) are other data than 4
    assert a["quantization"]["calib_data_sha256"] != \
        _report(exported_dir)["quantization"]["calib_data_sha256"]
    # the FP32 window model does not depend on calibration: the same file either way
    assert a["files"]["model.fp32.onnx"]["sha256"] == \
        _report(exported_dir)["files"]["model.fp32.onnx"]["sha256"]


def test_gemm_path_conv_rewrite_is_exact(tmp_path):
    """onnx_passes.gemm_path_convs: int8 weights q (zero point 0) -> q - 1 with zero point -1
    dequantizes to the same weights, so ORT gives the same output on its other conv path;
    small convs (K < min_k) and weights that use -128 are left alone."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from edgetraj.export.onnx_passes import gemm_path_convs

    rng = np.random.default_rng(0)

    def conv(name, cin, k, lo=-127):
        w = rng.integers(lo, 128, (8, cin, k, k)).astype(np.int8)
        inits = [numpy_helper.from_array(w, f"{name}_w"),
                 numpy_helper.from_array(rng.uniform(1e-3, 1e-2, 8).astype(np.float32),
                                         f"{name}_s"),
                 numpy_helper.from_array(np.zeros(8, np.int8), f"{name}_zp")]
        nodes = [helper.make_node("DequantizeLinear", [f"{name}_w", f"{name}_s", f"{name}_zp"],
                                  [f"{name}_wf"], axis=0),
                 helper.make_node("Conv", ["x", f"{name}_wf"], [name], pads=[1] * 4 if k == 3
                                  else [0] * 4)]
        return inits, nodes

    parts = [conv("big", 64, 3), conv("small", 64, 1), conv("full", 64, 3, lo=-128)]
    g = helper.make_graph([n for _, ns in parts for n in ns], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 64, 6, 6])],
                          [helper.make_tensor_value_info(k, TensorProto.FLOAT, None)
                           for k in ("big", "small", "full")],
                          [t for ts, _ in parts for t in ts])
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    before = onnx.load_from_string(model.SerializeToString())
    assert gemm_path_convs(model, min_k=512) == ["big_w"]  # 64*9 >= 512; 64*1 < 512; -128
    zps = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    assert (zps["big_zp"] == -1).all() and not zps["small_zp"].any()
    x = {"x": rng.normal(0, 1, (1, 64, 6, 6)).astype(np.float32)}
    a = _session_from(before).run(None, x)
    b = _session_from(model).run(None, x)
    for u, v in zip(a, b, strict=True):
        np.testing.assert_array_equal(u, v)


def _session_from(model):
    import onnxruntime as ort

    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])


def test_budget_counts_the_step_model_as_one_streaming_frame(exported_dir):
    """`edgetraj budget step.int8.onnx`: one frame = the encoder on it + one LSTM time step
    for each of the n windows in progress = the pair's encoder call + n-step temporal run."""
    from edgetraj.budget.counter import count_model

    step = count_model(exported_dir / "step.int8.onnx")
    enc = count_model(exported_dir / "encoder.int8.onnx")
    tmp = count_model(exported_dir / "temporal.int8.onnx")
    assert step.total_macs == enc.total_macs + tmp.total_macs
    assert step.macs_by_precision["int8"] >= enc.macs_by_precision["int8"]  # cells int8 too


@pytest.mark.parametrize("standstill", [0.0, 0.5])
def test_short_prior_matches_the_model(standstill):
    """torch_wrappers.short_prior_ rewrites TemporalHead.output (CTRV prior + standstill switch) in
    fewer ops: the model's values on a grid of speeds and yaw rates, straight driving
    (w = 0), tiny and small rates (the model's series branch) included. Checked against the
    model evaluated in float64: in float32 the model's (1 - cos a) / a loses digits just
    above its series threshold (up to ~1.3 mm at 30 m/s), the rewrite's 2 sin^2(a/2) / a
    does not."""
    import copy

    import torch

    from edgetraj.config import Config
    from edgetraj.export.torch_wrappers import short_prior_ as _short_prior_
    from edgetraj.train.model import TemporalHead

    cfg = Config()
    cfg.model.odometry, cfg.model.prior, cfg.model.standstill_speed = True, "ctrv", standstill
    torch.manual_seed(0)
    head = TemporalHead(cfg.model, 16, cfg.data.horizon, cfg.data.dt).eval()
    with torch.no_grad():
        head.prior_scale.uniform_(0.5, 2.0)
        if standstill:
            head.mean_scaled.uniform_(-1.0, 1.0)
    short = copy.deepcopy(head)
    _short_prior_(short)
    v = torch.tensor([0.0, 0.05, 0.5, 3.0, 12.0, 30.0])
    w = torch.tensor([0.0, 1e-13, -1e-9, 1e-6, -2e-4, 9e-4, 1e-3, 0.05, -0.3, 1.5])
    vv, ww = torch.meshgrid(v, w, indexing="ij")
    odo = torch.zeros(vv.numel(), 5, 2)
    odo[:, -1, 0], odo[:, -1, 1] = vv.flatten(), ww.flatten()
    odo[:, :-1] = torch.randn(vv.numel(), 4, 2)  # only the last sample counts
    hidden = torch.randn(vv.numel(), head.lstm.hidden_size)
    with torch.no_grad():
        want, got = head.output(hidden, odo), short.output(hidden, odo)
        exact = copy.deepcopy(head).double().output(hidden.double(), odo.double())
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got.double(), exact, atol=2e-5, rtol=1e-6)
    torch.testing.assert_close(want, got, atol=2e-3, rtol=0)  # the model's own float32 error
    assert not torch.equal(short.output(hidden, odo * 1.1), got)  # it does read the odometry


def test_histogram_calibration_reads_equal_batches():
    """ORT's entropy and percentile calibrators stack the batches: 4 calibration windows of
    3 frames give the encoder 12 frames, which must come as equal batches (8 + 4 crashed
    them); MinMax keeps batches of 8."""
    from edgetraj.export.quantize import _reader

    def sizes(reader) -> list[int]:
        out = []
        while (b := reader.get_next()) is not None:
            out.append(len(b["frame"]))
        return out

    frames = {"frame": np.zeros((12, 2), np.uint8)}
    assert sizes(_reader(frames, "entropy")) == sizes(_reader(frames, "percentile")) == [6, 6]
    assert sizes(_reader(frames, "minmax")) == [8, 4]
    assert sizes(_reader({"frame": np.zeros((640, 1))}, "entropy")) == [8] * 80
