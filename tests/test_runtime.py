"""The torch-free Predictor: metadata, preprocessing, window vs streaming, bad input, no torch.

Two kinds of model are used, both real ONNX Runtime sessions:
- small hand-built graphs whose output is a known function of the pixels (the mean red and
  blue of each input frame), so a test sees exactly which pixels, in which order and colour
  order, reached the model;
- the real exported models of the tiny trained run (`exported_dir`), checked against torch.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from edgetraj.data.frames import preprocess_frame
from edgetraj.errors import EdgetrajError

N, W, H = 3, 64, 48  # n_past = horizon = N for the hand-built graphs


def _config(n=N, horizon=N, width=W, height=H, odometry=False) -> dict:
    return {"data": {"n_past": n, "horizon": horizon, "dt": 0.5, "image_width": width,
                     "image_height": height},
            "model": {"odometry": odometry}, "train": {}}


def _save(graph, path: Path, kind: str, cfg: dict, feature_size: int = 3, meta: bool = True):
    import onnx
    from onnx import helper

    from edgetraj.runtime.model_spec import ModelSpec

    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if meta:
        ModelSpec.for_export(cfg, kind, "fp32", feature_size, "test", [0.5] * 3,
                             [0.25] * 3).write_to(model)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _pick_rb_flatten(nodes, src: str, n: int, horizon: int, out: str = "traj_img"):
    """(B, n, 3) channel means -> (B, 2n): x_k = mean red, y_k = mean blue of frame k."""
    from onnx import TensorProto, helper

    assert n == horizon
    nodes += [
        helper.make_node("Constant", [], ["rb"], value=helper.make_tensor(
            "rb", TensorProto.INT64, [2], [0, 2])),
        helper.make_node("Gather", [src, "rb"], ["picked"], axis=2),
        helper.make_node("Constant", [], ["shape"], value=helper.make_tensor(
            "shape", TensorProto.INT64, [2], [-1, 2 * n])),
        helper.make_node("Reshape", ["picked", "shape"], [out]),
    ]


def _odometry_tail(nodes, inputs, n: int, odometry: bool, out="trajectory", src="traj_img"):
    from onnx import TensorProto, helper

    if not odometry:
        nodes.append(helper.make_node("Identity", [src], [out]))
        return
    inputs.append(helper.make_tensor_value_info("odometry", TensorProto.FLOAT, ["B", n, 2]))
    nodes += [
        helper.make_node("Constant", [], ["oshape"], value=helper.make_tensor(
            "oshape", TensorProto.INT64, [2], [-1, 2 * n])),
        helper.make_node("Reshape", ["odometry", "oshape"], ["odo_flat"]),
        helper.make_node("Add", [src, "odo_flat"], [out]),
    ]


def make_window_model(path: Path, n=N, odometry=False, meta=True, cfg=None,
                      input_name="frames") -> Path:
    from onnx import TensorProto, helper

    inputs = [helper.make_tensor_value_info(input_name, TensorProto.UINT8, ["B", n, H, W, 3])]
    nodes = [helper.make_node("Cast", [input_name], ["f"], to=TensorProto.FLOAT),
             helper.make_node("ReduceMean", ["f"], ["means"], axes=[2, 3], keepdims=0)]
    _pick_rb_flatten(nodes, "means", n, n)
    _odometry_tail(nodes, inputs, n, odometry)
    out = [helper.make_tensor_value_info("trajectory", TensorProto.FLOAT, ["B", 2 * n])]
    g = helper.make_graph(nodes, "window", inputs, out)
    return _save(g, path, "window", cfg or _config(n, n, odometry=odometry), meta=meta)


def make_streaming_pair(folder: Path, n=N, odometry=False, cfg=None) -> tuple[Path, Path]:
    from onnx import TensorProto, helper

    cfg = cfg or _config(n, n, odometry=odometry)
    enc_in = [helper.make_tensor_value_info("frame", TensorProto.UINT8, ["B", H, W, 3])]
    enc_nodes = [helper.make_node("Cast", ["frame"], ["f"], to=TensorProto.FLOAT),
                 helper.make_node("ReduceMean", ["f"], ["feature"], axes=[1, 2], keepdims=0)]
    enc_out = [helper.make_tensor_value_info("feature", TensorProto.FLOAT, ["B", 3])]
    enc = _save(helper.make_graph(enc_nodes, "encoder", enc_in, enc_out),
                folder / "encoder.onnx", "encoder", cfg)
    t_in = [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["B", n, 3])]
    t_nodes: list = []
    _pick_rb_flatten(t_nodes, "features", n, n)
    _odometry_tail(t_nodes, t_in, n, odometry)
    t_out = [helper.make_tensor_value_info("trajectory", TensorProto.FLOAT, ["B", 2 * n])]
    temporal = _save(helper.make_graph(t_nodes, "temporal", t_in, t_out),
                     folder / "temporal.onnx", "temporal", cfg)
    return enc, temporal


def expected_rb(frames_bgr) -> np.ndarray:
    """What the hand-built graphs must return: per frame, mean R and mean B of the model input
    (their config has no data.resize: the Predictor resizes them as older files, by halvings)."""
    rgb = [preprocess_frame(f, W, H, resize="halvings").astype(np.float64) for f in frames_bgr]
    return np.array([[im[..., 0].mean(), im[..., 2].mean()] for im in rgb])


def random_frames(k: int, seed: int = 0, size=(600, 800)) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(k):
        f = rng.integers(0, 256, (*size, 3), dtype=np.uint8)
        f[:, :, 0] = (f[:, :, 0] // 4) + 20 * i   # distinct per frame and per channel
        f[:, :, 2] = 255 - f[:, :, 2] // 3
        frames.append(f)
    return frames


@pytest.fixture(scope="module")
def handmade(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("handmade")
    (d / "odo").mkdir()
    return {"window": make_window_model(d / "window.onnx"),
            "pair": make_streaming_pair(d),
            "window_odo": make_window_model(d / "window_odo.onnx", odometry=True),
            "pair_odo": make_streaming_pair(d / "odo", odometry=True),
            "no_meta": make_window_model(d / "plain.onnx", meta=False),
            "dir": d}


# -- the hand-built graphs: exactly which pixels reach the model ----------------------------


def test_window_model_sees_preprocessed_rgb_in_order(handmade):
    from edgetraj.runtime.predictor import Predictor

    p = Predictor(handmade["window"])
    assert (p.kind, p.n_past, p.horizon, p.width, p.height) == ("window", N, N, W, H)
    assert p.offsets_s.tolist() == [0.5, 1.0, 1.5]
    frames = random_frames(N)
    got = p.predict_window(frames)
    assert got.shape == (N, 2)
    np.testing.assert_allclose(got, expected_rb(frames), rtol=1e-5)
    # BGR in, RGB to the model: feeding the frames as RGB would swap x and y here
    assert not np.allclose(got, expected_rb([f[:, :, ::-1].copy() for f in frames]), rtol=1e-3)


def test_streaming_pair_equals_window_and_push_keeps_the_last_n(handmade):
    from edgetraj.runtime.predictor import Predictor

    win, pair = Predictor(handmade["window"]), Predictor(handmade["pair"])
    assert pair.kind == "streaming"
    frames = random_frames(N + 3, seed=1)
    np.testing.assert_allclose(pair.predict_window(frames[:N]), win.predict_window(frames[:N]),
                               rtol=1e-6)
    for p in (win, pair):
        outs = [p.push(f, timestamp=0.5 * i) for i, f in enumerate(frames)]
        assert all(o is None for o in outs[:N - 1])
        for i in range(N - 1, len(frames)):
            np.testing.assert_allclose(outs[i], expected_rb(frames[i - N + 1:i + 1]), rtol=1e-5)


def test_odometry_is_fed_when_the_model_uses_it(handmade):
    from edgetraj.runtime.predictor import Predictor

    frames = random_frames(N, seed=2)
    odo = np.array([[8.0, 0.1], [7.5, 0.0], [7.0, -0.1]], np.float32)
    for model in (handmade["window_odo"], handmade["pair_odo"]):
        p = Predictor(model)
        assert p.uses_odometry
        np.testing.assert_allclose(p.predict_window(frames, odometry=odo),
                                   expected_rb(frames) + odo, rtol=1e-5)
        with pytest.raises(EdgetrajError, match="uses odometry"):
            p.predict_window(frames)
        for f, o in zip(frames[:-1], odo[:-1], strict=True):
            assert p.push(f, odometry=o) is None
        np.testing.assert_allclose(p.push(frames[-1], odometry=odo[-1]),
                                   expected_rb(frames) + odo, rtol=1e-5)


# -- bad input: one clear error, nothing silently wrong -------------------------------------


def test_wrong_frame_size_channels_dtype_count(handmade):
    from edgetraj.runtime.predictor import Predictor

    p = Predictor(handmade["window"])
    good = random_frames(N)
    with pytest.raises(EdgetrajError, match=r"frame 1: frame is 640x480, the camera's frames are 800x600"):
        p.predict_window([good[0], np.zeros((480, 640, 3), np.uint8), good[2]])
    with pytest.raises(EdgetrajError, match=r"expected a BGR image .* shape \(600, 800\)"):
        p.push(np.zeros((600, 800), np.uint8))
    with pytest.raises(EdgetrajError, match=r"shape \(600, 800, 4\)"):
        p.push(np.zeros((600, 800, 4), np.uint8))
    with pytest.raises(EdgetrajError, match="uint8"):
        p.push(np.zeros((600, 800, 3), np.float32))
    with pytest.raises(EdgetrajError, match="takes 3 past frames, got 2"):
        p.predict_window(good[:2])
    # a refused frame leaves the stream as it was
    assert p.push(good[0]) is None and p.push(good[1]) is None
    np.testing.assert_allclose(p.push(good[2]), expected_rb(good), rtol=1e-5)
    # source_size=None: any 4:3 frame is resized as the training cache does
    loose = Predictor(handmade["window"], source_size=None)
    small = [f[::2, ::2].copy() for f in good]
    np.testing.assert_allclose(loose.predict_window(small), expected_rb(small), rtol=1e-5)


def test_frames_out_of_order(handmade):
    from edgetraj.runtime.predictor import Predictor

    p = Predictor(handmade["pair"])
    f = random_frames(N)
    p.push(f[0], 10.0)
    p.push(f[1], 10.5)
    with pytest.raises(EdgetrajError, match=r"push 2: timestamp 10.2 is not after .* 10.5 .*out of order"):
        p.push(f[2], 10.2)
    with pytest.raises(EdgetrajError, match="not after"):
        p.push(f[2], 10.5)
    with pytest.raises(EdgetrajError, match="every push or on none"):
        p.push(f[2])
    assert p.push(f[2], 11.0) is not None  # the refused frames did not enter the cache
    with pytest.raises(EdgetrajError, match="frame 2: timestamp 1.0 is not after"):
        p.predict_window(f, timestamps=[0.0, 1.0, 1.0])
    p.reset()
    assert p.push(f[0], 0.0) is None  # a new stream may start earlier


def test_model_without_metadata_or_mismatched(handmade, tmp_path):
    from edgetraj.runtime.predictor import Predictor

    with pytest.raises(EdgetrajError, match="no edgetraj metadata"):
        Predictor(handmade["no_meta"])
    enc, temporal = handmade["pair"]
    with pytest.raises(EdgetrajError, match="edgetraj.kind is 'encoder', expected 'window'.*pair"):
        Predictor(enc)
    with pytest.raises(EdgetrajError, match="edgetraj.kind is 'temporal', expected 'encoder'"):
        Predictor((temporal, enc))
    _, other = make_streaming_pair(tmp_path, cfg=_config(odometry=False) | {"train": {"seed": 9}})
    with pytest.raises(EdgetrajError, match="another run"):
        Predictor((enc, other))
    with pytest.raises(EdgetrajError, match="model file not found"):
        Predictor(tmp_path / "missing.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(EdgetrajError, match="junk.onnx"):
        Predictor(junk)


# -- the model contract (ModelSpec) ------------------------------------------------------


def _spec_props(kind="window", **cfg) -> dict:
    from edgetraj.runtime.model_spec import ModelSpec

    return ModelSpec.for_export(_config(**cfg), kind, "fp32", 3, "test", [0.5] * 3,
                                [0.25] * 3).to_props()


def test_model_spec_round_trip_and_older_files():
    from edgetraj.runtime.model_spec import ModelSpec

    spec = ModelSpec.for_export(_config(odometry=True), "temporal", "int8", 3, "1.2.3",
                                [0.5] * 3, [0.25] * 3, camera_ahead_m=8.0)
    props = spec.to_props()
    assert props["edgetraj.offsets_s"] == "[0.5, 1.0, 1.5]"
    assert props["edgetraj.odometry"] == "true" and props["edgetraj.camera_ahead_m"] == "8.0"
    assert props["edgetraj.feature_size"] == "3" and props["edgetraj.precision"] == "int8"
    back = ModelSpec.from_props(props, "t.onnx")
    assert back == spec and back.to_props() == props
    assert back.inputs == ["features", "odometry"] and back.outputs == ["trajectory"]
    assert back.input_shapes == {"features": ("batch", N, 3), "odometry": ("batch", N, 2)}
    # a file exported before camera_ahead_m existed: the paper's camera
    old = {k: v for k, v in props.items() if k != "edgetraj.camera_ahead_m"}
    assert ModelSpec.from_props(old).camera_ahead_m == 0.0
    # a newer export's extra key is kept, not refused; a window file has no feature size
    newer = ModelSpec.from_props(props | {"edgetraj.colour": "rgb", "other": "x"})
    assert newer.extra == {"edgetraj.colour": "rgb"}
    assert newer.to_props()["edgetraj.colour"] == "rgb"
    assert "edgetraj.feature_size" not in _spec_props("window")


def test_model_spec_refuses_bad_metadata_in_one_line():
    from edgetraj.runtime.model_spec import ModelSpec

    props = _spec_props()
    with pytest.raises(EdgetrajError, match=r"^m.onnx: metadata edgetraj.n_past: cannot parse "
                                            r"'three'$"):
        ModelSpec.from_props(props | {"edgetraj.n_past": "three"}, "m.onnx")
    with pytest.raises(EdgetrajError, match="m.onnx: metadata lacks edgetraj.horizon"):
        ModelSpec.from_props({k: v for k, v in props.items() if k != "edgetraj.horizon"},
                             "m.onnx")
    with pytest.raises(EdgetrajError, match="m.onnx: edgetraj.kind is 'tflite', not one of"):
        ModelSpec.from_props(props | {"edgetraj.kind": "tflite"}, "m.onnx")
    with pytest.raises(EdgetrajError, match="m.onnx: no edgetraj metadata"):
        ModelSpec.from_props({"producer": "someone"}, "m.onnx")
    with pytest.raises(EdgetrajError, match="offsets_s has 2 entries, horizon is 3"):
        ModelSpec.from_props(props | {"edgetraj.offsets_s": "[0.5, 1.0]"}, "m.onnx")


def test_model_spec_of_a_step_model():
    """A step model's contract: its state from the run's config, [previous, new] odometry
    with the cca prior."""
    from edgetraj.runtime.model_spec import ModelSpec

    cfg = _config(odometry=True)
    cfg["model"] |= {"lstm_layers": 2, "lstm_hidden": 8, "prior": "cca"}
    spec = ModelSpec.for_export(cfg, "step", "int8", 3, "t", [0.5] * 3, [0.25] * 3)
    assert spec.inputs == ["frame", "state_h", "state_c", "odometry"]
    assert spec.outputs == ["trajectory", "state_h_out", "state_c_out"]
    assert spec.state_shape == (2, N - 1, 8)
    assert spec.input_shapes["odometry"] == (1, 2, 2) and spec.step_odometry_frames == 2
    cfg["model"]["prior"] = "ctrv"
    ctrv = ModelSpec.for_export(cfg, "step", "int8", 3, "t", [0.5] * 3, [0.25] * 3)
    assert ctrv.input_shapes["odometry"] == (1, 2)


def test_model_spec_from_session(handmade):
    from edgetraj.runtime.model_spec import ModelSpec
    from edgetraj.runtime.session import make_session

    spec = ModelSpec.from_session(make_session(handmade["window"]), "w.onnx")
    assert (spec.kind, spec.n_past, spec.image_width, spec.source) == ("window", N, W, "w.onnx")
    plain = make_session(handmade["no_meta"])
    assert ModelSpec.from_session(plain, missing_ok=True) is None  # a foreign file: bench
    with pytest.raises(EdgetrajError, match="plain.onnx: no edgetraj metadata"):
        ModelSpec.from_session(plain, "plain.onnx")


def test_a_graph_that_disagrees_with_its_spec_is_refused(tmp_path):
    from edgetraj.runtime.predictor import Predictor

    renamed = make_window_model(tmp_path / "renamed.onnx", input_name="images")
    with pytest.raises(EdgetrajError, match=r"renamed.onnx: graph inputs \['images'\] do not "
                                            r"match the metadata \(expected \['frames'\]\)"):
        Predictor(renamed)
    longer = make_window_model(tmp_path / "longer.onnx", n=4, cfg=_config(n=N, horizon=N))
    with pytest.raises(EdgetrajError, match=r"longer.onnx: input 'frames' has shape \['B', 4, "
                                            r"48, 64, 3\], the metadata says \(batch, 3, 48, "
                                            r"64, 3\)"):
        Predictor(longer)


# -- the real exported models ---------------------------------------------------------------


def _window_frames(rec_dir: Path, rows) -> list[np.ndarray]:
    import cv2

    from edgetraj.data.recording import load_recording

    rec = load_recording(rec_dir)
    return [cv2.imread(str(rec.image_path(int(i))), cv2.IMREAD_COLOR) for i in rows]


def test_exported_models_match_torch_on_raw_frames(exported_dir, trained_run, synthetic_recording):
    """Raw PNGs through the Predictor == the trained torch model on the training pipeline's
    frames: the runtime preprocesses exactly as training did."""
    import torch

    from edgetraj.data.dataset import load_dataset
    from edgetraj.runtime.predictor import Predictor
    from edgetraj.train.loop import load_run

    model, cfg, _ = load_run(trained_run)
    ds = load_dataset([synthetic_recording], cfg.data)
    w = ds.split("test")
    rows = w.frame_idx[[0, len(w) // 2, len(w) - 1]]
    with torch.no_grad():
        ref = model(torch.from_numpy(ds.frames[rows]), None).numpy().reshape(len(rows), -1, 2)
    win = Predictor(exported_dir / "model.fp32.onnx")
    pair = Predictor((exported_dir / "encoder.fp32.onnx", exported_dir / "temporal.fp32.onnx"))
    step = Predictor(exported_dir / "step.fp32.onnx")
    assert win.n_past == cfg.data.n_past and win.horizon == cfg.data.horizon
    assert step.kind == "step" and step.n_past == cfg.data.n_past
    for k, r in enumerate(rows):
        frames = _window_frames(synthetic_recording, r)
        np.testing.assert_allclose(win.predict_window(frames), ref[k], atol=1e-3)
        np.testing.assert_allclose(pair.predict_window(frames), ref[k], atol=1e-3)
        np.testing.assert_allclose(step.predict_window(frames), ref[k], atol=1e-3)
    # INT8: same shape, close to FP32 (metres), and streaming == window on the int8 files too
    q = Predictor(exported_dir / "model.int8.onnx")
    assert q.precision == "int8"
    frames = _window_frames(synthetic_recording, rows[1])
    assert np.max(np.abs(q.predict_window(frames) - ref[1])) < 0.5 + 0.1 * np.abs(ref[1]).max()


def test_step_model_push_equals_window_push(exported_dir, synthetic_recording):
    """Streaming with the step model (one session run per frame, state carried) gives the
    window model's trajectories push for push; predict_window leaves the stream alone and
    reset() starts a new one."""
    import cv2

    from edgetraj.data.recording import load_recording
    from edgetraj.runtime.predictor import Predictor

    rec = load_recording(synthetic_recording)
    frames = [cv2.imread(str(rec.image_path(i))) for i in range(8)]
    win = Predictor(exported_dir / "model.fp32.onnx")
    step = Predictor(exported_dir / "step.fp32.onnx")
    a = [win.push(f, float(rec.t[i])) for i, f in enumerate(frames)]
    b = []
    for i, f in enumerate(frames):
        b.append(step.push(f, float(rec.t[i])))
        if i == 4:  # a stateless call in the middle of the stream changes nothing
            step.predict_window(frames[:3])
    assert [x is None for x in a] == [x is None for x in b] == [True, True] + [False] * 6
    for x, y in zip(a[2:], b[2:], strict=True):
        np.testing.assert_allclose(y, x, atol=1e-4)
    step.reset()
    assert step.push(frames[5]) is None and step.push(frames[6]) is None
    np.testing.assert_allclose(step.push(frames[7]), a[7], atol=1e-4)
    q = Predictor(exported_dir / "step.int8.onnx")
    assert q.push(frames[0], 1.0) is None
    with pytest.raises(EdgetrajError, match="not after the previous"):
        q.push(frames[1], 1.0)


TORCH_BLOCKER = """
import importlib.abc, sys

class _NoTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError(f"torch is blocked in this test (import of {name})")
        return None

sys.meta_path.insert(0, _NoTorch())
"""


def run_without_torch(code: str, tmp_path: Path, cwd: Path | None = None):
    """Run `code` in a fresh interpreter where any torch import raises ImportError (via a
    sitecustomize on PYTHONPATH, which Python imports at start-up)."""
    import os

    site = tmp_path / "no_torch_site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(TORCH_BLOCKER)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site), str(Path(__file__).resolve().parents[1])])
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, env=env, cwd=cwd or tmp_path, timeout=120)


def test_the_blocker_really_blocks_torch(tmp_path):
    r = run_without_torch("import torch", tmp_path)
    assert r.returncode != 0 and "torch is blocked" in r.stderr


def test_predictor_and_predict_work_where_torch_cannot_be_imported(
        exported_dir, synthetic_recording, tmp_path):
    out = tmp_path / "pred"
    code = f"""
        import json, sys
        import cv2
        from edgetraj.data.recording import load_recording
        from edgetraj.runtime.predictor import Predictor
        rec = load_recording({str(synthetic_recording)!r})
        frames = [cv2.imread(str(rec.image_path(i))) for i in range(6)]
        res = {{}}
        for name, model in (("window", {str(exported_dir / "model.int8.onnx")!r}),
                            ("step", {str(exported_dir / "step.int8.onnx")!r}),
                            ("pair", ({str(exported_dir / "encoder.int8.onnx")!r},
                                      {str(exported_dir / "temporal.int8.onnx")!r}))):
            p = Predictor(model)
            outs = [p.push(f, float(rec.t[i])) for i, f in enumerate(frames)]
            res[name] = [o.tolist() for o in outs if o is not None]
        from edgetraj.cli import main
        sys.argv = ["edgetraj", "predict", "--model", {str(exported_dir / "model.int8.onnx")!r},
                    "--data", {str(synthetic_recording)!r}, "--out", {str(out)!r}]
        try:
            main()
        except SystemExit as e:
            assert e.code in (0, None), e.code
        assert "torch" not in sys.modules
        print(json.dumps(res))
    """
    r = run_without_torch(code, tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert len(res["window"]) == len(res["pair"]) == len(res["step"]) == 6 - 2  # n_past = 3
    assert np.all(np.isfinite(res["window"]))
    assert (out / "predictions.json").is_file() and (out / "predictions.csv").is_file()


def test_runtime_modules_do_not_import_torch(tmp_path):
    code = """
        import sys
        import edgetraj, edgetraj.runtime.predictor, edgetraj.runtime.session
        import edgetraj.runtime.model_spec, edgetraj.runtime.onnx_metadata, edgetraj.data.frames, edgetraj.data.camera, edgetraj.eval.viz
        import edgetraj.runtime.overlay, edgetraj.runtime.predict, edgetraj.data.windows, edgetraj.eval.metrics
        assert "torch" not in sys.modules
    """
    r = run_without_torch(code, tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]


# --------------------------------------------------------------------------- issue 23/24


def _reference_preprocess(bgr, width, height):
    """The definition training's frames were made with (area halvings, one bilinear step,
    BGR -> RGB), written out here so a change to the shared code cannot pass unnoticed."""
    import cv2

    while bgr.shape[1] >= 2 * width and bgr.shape[0] >= 2 * height:
        bgr = cv2.resize(bgr, (bgr.shape[1] // 2, bgr.shape[0] // 2),
                         interpolation=cv2.INTER_AREA)
    if bgr.shape[:2] != (height, width):
        bgr = cv2.resize(bgr, (width, height), interpolation=cv2.INTER_LINEAR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


@pytest.mark.parametrize("size", [(800, 600), (640, 480), (1000, 750), (804, 603), (128, 96)])
def test_frame_preprocessor_gives_preprocess_frames_bytes_into_its_buffers(size):
    from edgetraj.data.frames import FramePreprocessor

    pre = FramePreprocessor(128, 96, "halvings")
    out = np.zeros((96, 128, 3), np.uint8)
    for k, frame in enumerate(random_frames(3, seed=7, size=size[::-1])):
        want = _reference_preprocess(frame, 128, 96)
        np.testing.assert_array_equal(preprocess_frame(frame, 128, 96, resize="halvings"), want)
        got = pre(frame, out=out) if k % 2 else pre(frame)
        np.testing.assert_array_equal(got, want)
        if k % 2:
            assert got is out  # written in place, not into a new array
    with pytest.raises(EdgetrajError, match="not 4:3"):
        pre(np.zeros((100, 100, 3), np.uint8), "cam 3")


def test_bilinear_resize_is_one_linear_step_and_a_model_trained_so_gets_it(tmp_path):
    """data.resize = "bilinear": one INTER_LINEAR step; a file whose config says so is fed
    those bytes by the Predictor (not the default halvings'), and files exported before the
    option (no data.resize) keep the halvings."""
    import cv2

    from edgetraj.runtime.predictor import Predictor

    frames = random_frames(N, seed=11)
    lin = [preprocess_frame(f, W, H, resize="bilinear") for f in frames]
    want = cv2.cvtColor(cv2.resize(frames[0], (W, H), interpolation=cv2.INTER_LINEAR),
                        cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(lin[0], want)
    assert not np.array_equal(lin[0], preprocess_frame(frames[0], W, H, resize="halvings"))
    cfg = _config()
    cfg["data"]["resize"] = "bilinear"
    p = Predictor(make_window_model(tmp_path / "bilinear.onnx", cfg=cfg))
    assert p.resize == "bilinear"
    for i, f in enumerate(frames):
        p.push(f, 0.5 * i)
    np.testing.assert_array_equal(p.models[0].inputs["frames"][0], np.stack(lin))
    assert Predictor(make_window_model(tmp_path / "old.onnx")).resize == "halvings"
    cfg["data"]["resize"] = "nearest"  # a file from a newer version, or edited
    with pytest.raises(EdgetrajError, match="nearest.onnx: edgetraj.config data.resize: "
                       "unknown resize 'nearest'"):
        Predictor(make_window_model(tmp_path / "nearest.onnx", cfg=cfg))


def test_step_push_on_bound_buffers_equals_plain_session_runs(exported_dir):
    """The Predictor's step model on bound buffers (frame preprocessed into the model's
    input, next state copied back) gives exactly what `sess.run` with the state fed back
    gives on preprocess_frame's frames; a result stays valid after the next push, and a
    predict_window in between leaves the stream where it was."""
    import onnxruntime as ort

    from edgetraj.runtime.predictor import Predictor

    path = exported_dir / "step.int8.onnx"
    p = Predictor(path)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    shape = next(i.shape for i in sess.get_inputs() if i.name == "state_h")
    h = c = np.zeros(shape, np.float32)
    frames = random_frames(7, seed=3)
    got, want = [], []
    for i, f in enumerate(frames):
        image = preprocess_frame(f, p.width, p.height)
        y, h, c = sess.run(None, {"frame": image[None], "state_h": h, "state_c": c})
        out = p.push(f, float(i))
        np.testing.assert_array_equal(p.models[0].inputs["frame"][0], image)  # what it saw
        if i == 3:
            p.predict_window(frames[:p.n_past])
        if out is not None:
            got.append(out)
            want.append(y.reshape(p.horizon, 2))
    assert len(got) == len(frames) - p.n_past + 1
    np.testing.assert_array_equal(np.array(got), np.array(want))  # kept results untouched
    assert np.ptp(np.array(want), axis=0).max() > 0  # the frames move the output


BLOCK_OPENVINO = """
import importlib.abc, sys

class _NoOpenVINO(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "openvino" or name.startswith("openvino."):
            raise ImportError(f"openvino is blocked in this test (import of {name})")
        return None

sys.meta_path.insert(0, _NoOpenVINO())
"""


def test_runtime_openvino_without_openvino_is_one_line_exit_2(exported_dir, synthetic_recording,
                                                             tmp_path):
    import os

    site = tmp_path / "no_openvino_site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(BLOCK_OPENVINO)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(site), str(Path(__file__).resolve().parents[1])]))
    model = str(exported_dir / "step.int8.onnx")
    for args in (["predict", "--model", model, "--data", str(synthetic_recording), "--out",
                  str(tmp_path / "p"), "--runtime", "openvino"],
                 ["bench", "--e2e", model, "--runtime", "openvino"]):
        r = subprocess.run([sys.executable, "-m", "edgetraj.cli", *args], capture_output=True,
                           text=True, env=env, timeout=120)
        assert r.returncode == 2, r.stderr[-2000:]
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "pip install 'edgetraj[bench]'" in lines[0], r.stderr
    assert not (tmp_path / "p").exists()
    from edgetraj.runtime.predictor import Predictor

    with pytest.raises(EdgetrajError, match="runtime: 'tensorrt' is not one of ort, openvino"):
        Predictor(model, runtime="tensorrt")
