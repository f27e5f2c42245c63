"""The peers in `edgetraj bench` (issues 23, 24): the Predictor end to end beside the model
alone, OpenVINO measured the way its own benchmark_app measures it (static shapes, shared
input tensors) with outputs equal to ORT's, ORT's IO binding, the fastest runtime per model,
and the NNCF quantization peer of benchmarks/bench_quant_peer.py.

OpenVINO and NNCF come with the `bench` extra (`make bench`); without them those tests skip
with the reason. No test judges how fast anything is (benchmarks/ does)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from edgetraj.bench.e2e import E2E_GOAL_RATIO, e2e_runner
from edgetraj.bench.harness import format_table, run_bench
from edgetraj.bench.inputs import InputPool
from edgetraj.bench.runners import BoundSession, window_runner
from edgetraj.bench.summary import fastest_runtimes
from edgetraj.errors import EdgetrajError

FAST = {"warmup": 2, "runs": 8}
needs_openvino = pytest.mark.skipif(importlib.util.find_spec("openvino") is None,
                                    reason="openvino is not installed (make bench)")
needs_nncf = pytest.mark.skipif(importlib.util.find_spec("nncf") is None or
                                importlib.util.find_spec("openvino") is None,
                                reason="nncf/openvino are not installed (make bench)")


@pytest.fixture(scope="module")
def models(exported_dir) -> dict[str, Path]:
    d = Path(exported_dir)
    return {f"{k}.{p}": d / f"{k}.{p}.onnx" for k in ("model", "step") for p in ("fp32", "int8")}


def _save(nodes, name, inputs, outputs, path: Path, kind: str) -> Path:
    import onnx
    from onnx import helper

    m = helper.make_model(helper.make_graph(nodes, name, inputs, outputs),
                          opset_imports=[helper.make_opsetid("", 17)])
    helper.set_model_props(m, {"edgetraj.kind": kind})
    onnx.checker.check_model(m)
    onnx.save(m, path)
    return path


@pytest.fixture(scope="module")
def sensitive_models(tmp_path_factory) -> dict[str, Path]:
    """Hand-built window and step graphs whose outputs move with every pixel and, for the
    step model, with the state fed back (the briefly trained models answer nearly the same
    trajectory whatever they see, so a parity check on them alone would prove little)."""
    from onnx import TensorProto, helper

    d = tmp_path_factory.mktemp("sensitive")
    u8, f32 = TensorProto.UINT8, TensorProto.FLOAT
    window = _save(
        [helper.make_node("Cast", ["frames"], ["f"], to=f32),
         helper.make_node("ReduceMean", ["f"], ["trajectory"], axes=[2, 3, 4], keepdims=0)],
        "window", [helper.make_tensor_value_info("frames", u8, ["b", 3, 8, 8, 3])],
        [helper.make_tensor_value_info("trajectory", f32, ["b", 3])], d / "window.onnx",
        "window")
    half = helper.make_tensor("half", f32, [], [0.5])
    step = _save(
        [helper.make_node("Constant", [], ["half"], value=half),
         helper.make_node("Cast", ["frame"], ["f"], to=f32),
         helper.make_node("ReduceMean", ["f"], ["pixel"], axes=[1, 2, 3], keepdims=0),
         helper.make_node("Mul", ["state_h", "half"], ["h_half"]),
         helper.make_node("Add", ["h_half", "pixel"], ["state_h_out"]),
         helper.make_node("Add", ["state_c", "state_h_out"], ["state_c_out"]),
         helper.make_node("ReduceMean", ["state_c_out"], ["trajectory"], axes=[0], keepdims=0)],
        "step", [helper.make_tensor_value_info("frame", u8, [1, 8, 8, 3]),
                 helper.make_tensor_value_info("state_h", f32, [1, 2, 4]),
                 helper.make_tensor_value_info("state_c", f32, [1, 2, 4])],
        [helper.make_tensor_value_info("trajectory", f32, [2, 4]),
         helper.make_tensor_value_info("state_h_out", f32, [1, 2, 4]),
         helper.make_tensor_value_info("state_c_out", f32, [1, 2, 4])], d / "step.onnx", "step")
    return {"window": window, "step": step}


class CountingSession:
    """Delegates to a Predictor's bound model (or an ORT session) and counts its runs."""

    def __init__(self, sess):
        self.sess, self.runs = sess, 0

    def run(self, *args, **kwargs):
        self.runs += 1
        return self.sess.run(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.sess, name)


class RecordingRequest:
    """Delegates to an OpenVINO infer request and records how it was run."""

    def __init__(self, request):
        self.request, self.calls = request, []

    def infer(self, *args, **kwargs):
        self.calls.append(("infer", args, kwargs))
        return self.request.infer(*args, **kwargs)

    def start_async(self, *args, **kwargs):
        self.calls.append(("start_async", args, kwargs))
        return self.request.start_async(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.request, name)


def _outputs_of(runner, n: int = 8) -> np.ndarray:
    """The first output of n successive runs on pool entries 0..n-1 (state fed back)."""
    out = []
    for i in range(n):
        y = runner.step(i)
        out.append(np.asarray(y[0] if isinstance(y, list) else y).ravel().copy())
    return np.array(out)


# --------------------------------------------------------------------------- end to end


@pytest.mark.parametrize("kind", ["step", "model"])
def test_every_push_runs_the_model_once_on_camera_frames(models, kind):
    """Primed with n_past frames, each timed push preprocesses a camera frame and runs the
    model once (a window predictor that was not primed would run nothing)."""
    pool = InputPool(1)
    runner = e2e_runner(models[f"{kind}.int8"], 1, pool, spinning=False)
    predictor = runner.handle
    counting = CountingSession(predictor.models[0])
    predictor.models[0] = counting
    for i in range(5):
        y = runner.step(i)
        assert y is not None and y.shape == (predictor.horizon, 2)
    assert counting.runs == 5
    assert runner.info["camera_frame_shape"] == [600, 800, 3]
    assert pool.camera_frames(600, 800)[0].shape == (600, 800, 3)


def test_e2e_result_keys_and_push_costs_more_than_the_model_alone(models, synthetic_recording):
    r = run_bench([], e2e=[models["step.int8"]], threads=1, data=synthetic_recording, **FAST)
    kinds = [m["kind"] for m in r["models"]]
    assert kinds == ["step", "e2e", "preprocess"]  # the model alone, the push, the resize
    (e,) = r["e2e"]
    assert set(e) == {"push", "model", "preprocess", "push_p50_ms", "model_p50_ms",
                      "preprocess_p50_ms", "rest_p50_ms", "ratio_p50",
                      "ratio_per_round_median", "preprocess_to_model_p50", "goal_ratio", "met"}
    push, model, pre = r["models"][1], r["models"][0], r["models"][2]
    assert (e["push"], e["model"], e["preprocess"]) == (push["name"], model["name"], pre["name"])
    # a push holds a model run: in the same rounds it takes longer
    assert e["ratio_per_round_median"] > 1 and push["min_ms"] >= model["min_ms"]
    assert e["ratio_p50"] == pytest.approx(push["p50_ms"] / model["p50_ms"])
    assert e["met"] == (e["ratio_p50"] <= E2E_GOAL_RATIO)
    assert "end to end: e2e push step.int8.onnx" in format_table(r)


def test_e2e_reuses_the_model_timed_alone_and_refuses_a_batch(models):
    r = run_bench([models["step.int8"]], e2e=[models["step.int8"]], threads=1, **FAST)
    assert [m["kind"] for m in r["models"]] == ["step", "e2e", "preprocess"]
    with pytest.raises(EdgetrajError, match="--batch 1"):
        run_bench([], e2e=[models["model.int8"]], batch=2, **FAST)


# --------------------------------------------------------------------------- ORT IO binding


@pytest.mark.parametrize("name", ["window", "step"])
def test_io_binding_gives_the_same_outputs_as_run(sensitive_models, name):
    pool = InputPool(1)
    plain = window_runner(sensitive_models[name], 1, 1, pool, False)
    bound = window_runner(sensitive_models[name], 1, 1, pool, False, io_binding=True)
    assert "io binding" in bound.info["feed"] and bound.name.endswith("(io binding)")
    want = _outputs_of(plain)  # the step model's state is fed back in both
    np.testing.assert_array_equal(_outputs_of(bound), want)
    assert np.ptp(want, axis=0).min() > 1.0


def test_bound_session_reads_its_buffers_at_run_time(sensitive_models):
    from edgetraj.runtime.session import make_session

    sess = make_session(sensitive_models["window"], threads=1)
    pool = InputPool(1)
    a, b = pool.windows((1, *sess.get_inputs()[0].shape[1:]))[:2]
    bound = BoundSession(sess, {"frames": a}, batch=1)
    ya = bound.run({"frames": a})[0].copy()
    yb = bound.run({"frames": b})[0]
    np.testing.assert_allclose(yb, sess.run(None, {"frames": b})[0], rtol=1e-6)
    assert not np.array_equal(ya, yb)  # the new data was seen, not the first buffer's


# --------------------------------------------------------------------------- OpenVINO


@needs_openvino
def test_openvino_compiles_static_shapes_and_infers_on_shared_tensors(models):
    from edgetraj.bench.ov_runner import openvino_runner

    pool = InputPool(1)
    runner = openvino_runner(models["model.int8"], 1, 1, pool)
    req = runner.handle
    for inp in req.compiled.inputs:
        assert inp.get_partial_shape().is_static, inp
    assert runner.info["input_shapes"]["frames"][0] == 1
    recording = RecordingRequest(req.request)
    req.request = recording
    y = runner.step(3)
    # run on the tensors set once: no inputs passed, so no dict converted per call; a
    # synchronous infer() as benchmark_app -api sync (docs/bench.md, "The cross-check")
    assert recording.calls == [("infer", (), {"share_outputs": True, "decode_strings": False})]
    tensor = req.request.get_tensor("frames").data
    assert np.shares_memory(tensor, req.inputs["frames"])
    np.testing.assert_array_equal(tensor, pool.windows(tuple(tensor.shape))[3])
    out = req.request.get_tensor("trajectory").data  # the output lands in our buffer too
    assert np.shares_memory(out, req.outputs["trajectory"]) and y is req.outputs["trajectory"]
    assert runner.info["hint"] in ("latency", "none") and runner.info["hint_choice"]
    assert runner.info["enable_cpu_pinning"] == "True" and runner.info["num_streams"] == "1"


@needs_openvino
def test_openvino_rows_carry_the_runtimes_own_time_of_each_call(models):
    """bench's OpenVINO row also gives request.latency's p50 (what benchmark_app reports:
    the time inside OpenVINO), one value per call, and the Python call's share beside it."""
    r = run_bench([], threads=1, openvino=[models["step.int8"]], **FAST)
    (row,) = r["models"]
    assert 0 < row["runtime_own_p50_ms"] < row["p50_ms"]
    assert row["call_overhead_p50_ms"] == pytest.approx(row["p50_ms"] - row["runtime_own_p50_ms"])
    from edgetraj.bench.ov_runner import openvino_runner

    runner = openvino_runner(models["model.int8"], 1, 1, InputPool(1))
    for i in range(3):
        runner.step(i)
    assert len(runner.own_ms) == 3 and all(v > 0 for v in runner.own_ms)
    ort = run_bench([models["step.int8"]], threads=1, **FAST)["models"][0]
    assert "runtime_own_p50_ms" not in ort  # ORT reports no time of its own


@needs_openvino
@pytest.mark.parametrize("name", ["window", "step"])
def test_openvino_feeds_every_input_and_the_state_back_like_ort(sensitive_models, name):
    """On graphs whose outputs move with each input and state, OpenVINO's outputs over
    successive runs equal ORT's: every run sees its own pool entry, and the step model's
    next state is fed back (a state left at zero would drift away from ORT's at once)."""
    from edgetraj.bench.ov_runner import openvino_runner

    pool = InputPool(1)
    path = sensitive_models[name]
    want = _outputs_of(window_runner(path, 1, 1, pool, False))
    got = _outputs_of(openvino_runner(path, 1, 1, pool))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
    assert np.ptp(want, axis=0).min() > 1.0  # the comparison means something


@needs_openvino
@pytest.mark.parametrize("name, atol", [("model.fp32", 1e-4), ("model.int8", 0.05),
                                        ("step.fp32", 1e-4), ("step.int8", 0.05)])
def test_openvino_outputs_equal_ort_for_the_exported_models(models, name, atol):
    """The real files, INT8 too (its int8 kernels differ between the runtimes: a few cm)."""
    from edgetraj.bench.ov_runner import openvino_runner

    pool = InputPool(1)
    ov = openvino_runner(models[name], 1, 1, pool)
    np.testing.assert_allclose(_outputs_of(ov), _outputs_of(window_runner(models[name], 1, 1,
                                                                          pool, False)),
                               atol=atol, rtol=1e-3)
    assert ov.info["model_kind"] == ("step" if name.startswith("step") else "window")


@needs_openvino
@pytest.mark.parametrize("name", ["model.int8", "step.int8"])
def test_openvino_recipe_files_give_ort_outputs_on_openvino(openvino_exported_dir, name):
    """`export --runtime openvino`'s INT8 files (static FC, float LSTM) on OpenVINO give the
    same files' ORT outputs, and OpenVINO quantizes nothing at run time (the ORT recipe's
    DynamicQuantizeMatMul becomes Convert nodes and an f32 FullyConnected there)."""
    from edgetraj.bench.ov_runner import openvino_runner

    path, pool = Path(openvino_exported_dir) / f"{name}.onnx", InputPool(1)
    ov = openvino_runner(path, 1, 1, pool)
    np.testing.assert_allclose(_outputs_of(ov), _outputs_of(window_runner(path, 1, 1, pool,
                                                                          False)),
                               atol=0.05, rtol=1e-3)
    kernels = [(n.get_rt_info()["layerType"].astype(str),
                n.get_rt_info()["primitiveType"].astype(str))
               for n in ov.handle.compiled.get_runtime_model().get_ops()]
    assert not [k for k in kernels if k[0] == "Convert"], kernels


@needs_openvino
@pytest.mark.parametrize("name", ["model.fp32", "model.int8", "step.fp32", "step.int8"])
def test_predictor_on_openvino_gives_ort_outputs_over_a_stream(models, name):
    """Predictor(..., runtime="openvino") pushes give the ORT Predictor's trajectories within
    export's parity tolerance (FP32; INT8 within the few cm its int8 kernels differ by, as
    bench's runner above), push after push: the step model's state is fed back on OpenVINO
    too (a state left at zero would give each push the first windows' output). Static
    shapes at batch 1, the hint chosen and recorded; predict_window agrees as well."""
    from edgetraj.export.pipeline import PARITY_TOLERANCE_M
    from edgetraj.runtime.predictor import Predictor

    atol = PARITY_TOLERANCE_M if name.endswith("fp32") else 0.05
    ort_p, ov_p = Predictor(models[name]), Predictor(models[name], runtime="openvino")
    assert (ort_p.runtime, ov_p.runtime, ov_p.sessions) == ("ort", "openvino", [])
    req = ov_p.models[0]
    assert all(i.get_partial_shape().is_static for i in req.compiled.inputs)
    assert req.hint in ("latency", "none") and req.hint_choice
    frames = [InputPool(1).camera_frames(600, 800)[i % 8] for i in range(9)]
    a = [ort_p.push(f, 0.5 * i) for i, f in enumerate(frames)]
    b = [ov_p.push(f, 0.5 * i) for i, f in enumerate(frames)]
    assert [x is None for x in a] == [x is None for x in b]
    a, b = np.array([x for x in a if x is not None]), np.array([x for x in b if x is not None])
    np.testing.assert_allclose(b, a, atol=atol, rtol=0)
    np.testing.assert_allclose(ov_p.predict_window(frames[:3]), ort_p.predict_window(frames[:3]),
                               atol=atol, rtol=0)
    assert len(a) == 7


def _spec_model(nodes, inputs, outputs, path: Path, kind: str) -> Path:
    """A hand-built graph with the full edgetraj metadata, so the Predictor loads it."""
    import onnx
    from onnx import helper

    from edgetraj.runtime.model_spec import ModelSpec

    config = {"data": {"n_past": 4, "horizon": 2, "dt": 0.5, "image_width": 64,
                       "image_height": 48},
              "model": {"odometry": False, "lstm_layers": 1, "lstm_hidden": 4}}
    m = helper.make_model(helper.make_graph(nodes, kind, inputs, outputs),
                          opset_imports=[helper.make_opsetid("", 17)])
    ModelSpec.for_export(config, kind, "fp32", None if kind == "window" else 4, "test",
                         [0.0] * 3, [1.0] * 3).write_to(m)
    onnx.checker.check_model(m)
    onnx.save(m, path)
    return path


@pytest.fixture(scope="module")
def sensitive_predictor_models(tmp_path_factory) -> dict[str, Path]:
    """Window and step graphs (n_past 4, horizon 2) whose trajectory moves with every frame
    and, for the step model, with the state fed back: 0.5 h + mean pixel, c + h."""
    from onnx import TensorProto, helper

    d = tmp_path_factory.mktemp("sensitive-predictor")
    u8, f32 = TensorProto.UINT8, TensorProto.FLOAT
    window = _spec_model(
        [helper.make_node("Cast", ["frames"], ["f"], to=f32),
         helper.make_node("ReduceMean", ["f"], ["trajectory"], axes=[2, 3, 4], keepdims=0)],
        [helper.make_tensor_value_info("frames", u8, ["batch", 4, 48, 64, 3])],
        [helper.make_tensor_value_info("trajectory", f32, ["batch", 4])], d / "w.onnx", "window")
    consts = [helper.make_node("Constant", [], ["half"],
                               value=helper.make_tensor("half", f32, [], [0.5])),
              helper.make_node("Constant", [], ["shape"],
                               value=helper.make_tensor("shape", TensorProto.INT64, [2], [1, 4]))]
    step = _spec_model(
        consts + [helper.make_node("Cast", ["frame"], ["f"], to=f32),
                  helper.make_node("ReduceMean", ["f"], ["pixel"], axes=[1, 2, 3], keepdims=0),
                  helper.make_node("Mul", ["state_h", "half"], ["h_half"]),
                  helper.make_node("Add", ["h_half", "pixel"], ["state_h_out"]),
                  helper.make_node("Add", ["state_c", "state_h_out"], ["state_c_out"]),
                  helper.make_node("ReduceMean", ["state_c_out"], ["m"], axes=[0, 1]),
                  helper.make_node("Reshape", ["m", "shape"], ["trajectory"])],
        [helper.make_tensor_value_info("frame", u8, [1, 48, 64, 3]),
         helper.make_tensor_value_info("state_h", f32, [1, 3, 4]),
         helper.make_tensor_value_info("state_c", f32, [1, 3, 4])],
        [helper.make_tensor_value_info("trajectory", f32, [1, 4]),
         helper.make_tensor_value_info("state_h_out", f32, [1, 3, 4]),
         helper.make_tensor_value_info("state_c_out", f32, [1, 3, 4])], d / "s.onnx", "step")
    return {"window": window, "step": step}


@needs_openvino
@pytest.mark.parametrize("name", ["window", "step"])
def test_predictor_on_openvino_feeds_each_frame_and_the_state_back(sensitive_predictor_models,
                                                                  name):
    """On graphs whose output moves with each frame and with the state, the OpenVINO
    Predictor's pushes equal the ORT Predictor's: each push sees its own frame, the step
    model's state is fed back (left at zero, the outputs would part at the second push)."""
    from edgetraj.runtime.predictor import Predictor

    path = sensitive_predictor_models[name]
    ort_p, ov_p = Predictor(path), Predictor(path, runtime="openvino")
    noise = InputPool(1).camera_frames(600, 800)
    frames = [noise[i] // 4 + np.uint8(25 * i) for i in range(8)]  # means 32 + 25 i
    a = np.array([ort_p.push(f) for f in frames][3:])
    b = np.array([ov_p.push(f) for f in frames][3:])
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-4)
    assert np.ptp(a, axis=0).min() > 0.5  # the comparison means something


@needs_openvino
def test_bench_runtime_openvino_times_the_predictor_on_openvino(models):
    r = run_bench([models["step.int8"]], e2e=[models["step.int8"]], threads=1,
                  runtime="openvino", **FAST)
    assert [m["kind"] for m in r["models"]] == ["openvino", "e2e", "preprocess"]
    push = r["models"][1]
    assert push["runtime"] == "openvino (Predictor.push)" and push["name"].endswith("(openvino)")
    assert r["e2e"][0]["model"] == r["models"][0]["name"] and r["settings"]["runtime"] == "openvino"
    assert r["fastest_runtime"][str(models["step.int8"])]["runtime"] == "openvino"


@needs_openvino
def test_openvino_bad_hint_is_one_line(models):
    from edgetraj.bench.ov_runner import compile_config, openvino_runner

    assert "PERFORMANCE_HINT" not in compile_config(2, "none")
    assert compile_config(2, "latency")["PERFORMANCE_HINT"] == "LATENCY"
    with pytest.raises(EdgetrajError, match="unknown 'fast'"):
        openvino_runner(models["model.int8"], 1, 1, InputPool(1), hint="fast")
    with pytest.raises(EdgetrajError, match="--openvino-hint fast: one of auto"):
        run_bench([models["model.int8"]], openvino_hint="fast", **FAST)  # even without OV


# --------------------------------------------------------------------------- fastest runtime


def test_fastest_runtime_picks_the_minimum_p50_per_model_file():
    results = [
        {"name": "a.onnx", "kind": "onnxruntime", "path": "/x/a.onnx", "runtime": "onnxruntime",
         "p50_ms": 2.0},
        {"name": "openvino a.onnx", "kind": "openvino", "path": "/x/a.onnx",
         "runtime": "openvino", "p50_ms": 1.5},
        {"name": "step s.onnx", "kind": "step", "path": "/x/s.onnx", "runtime": "onnxruntime",
         "p50_ms": 0.5},
        {"name": "e2e push s.onnx", "kind": "e2e", "path": "/x/s.onnx", "p50_ms": 0.1},
    ]
    f = fastest_runtimes(results)
    assert f["/x/a.onnx"]["runner"] == "openvino a.onnx" and f["/x/a.onnx"]["runtime"] == "openvino"
    assert f["/x/a.onnx"]["runner_up_ratio_p50"] == pytest.approx(2.0 / 1.5)
    assert f["/x/s.onnx"]["runner"] == "step s.onnx"  # an e2e push is not a runtime
    assert f["/x/s.onnx"]["runner_up_ratio_p50"] is None


@needs_openvino
def test_fastest_runtime_key_names_an_existing_runner_with_the_minimum_p50(models):
    r = run_bench([models["model.int8"], models["step.int8"]], threads=1,
                  openvino=[models["model.int8"], models["step.int8"]], **FAST)
    assert set(r["fastest_runtime"]) == {str(models["model.int8"]), str(models["step.int8"])}
    by_name = {m["name"]: m for m in r["models"]}
    for path, f in r["fastest_runtime"].items():
        same_file = [m for m in r["models"] if m.get("path") == path]
        assert len(same_file) == 2 and f["runner"] in by_name
        assert f["p50_ms"] == min(m["p50_ms"] for m in same_file)
    assert "fastest runtime on this host for model.int8.onnx" in format_table(r)


# --------------------------------------------------------------------------- quantization peer


@needs_nncf
def test_nncf_quantizes_on_our_calibration_feeds_and_runs_on_both_runtimes(trained_run,
                                                                           tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_quant_peer

    exp = bench_quant_peer.export_capturing_calibration(trained_run, tmp_path / "export")
    assert exp["calibration"]["sha256"] == exp["report"]["quantization"]["calib_data_sha256"]
    out = bench_quant_peer.nncf_models(tmp_path / "export" / "model.fp32.onnx",
                                       exp["calibration"]["feeds"], tmp_path / "nncf")
    import onnx

    ops = {n.op_type for n in onnx.load(out["nncf_onnx"]).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    assert Path(out["nncf_ov_xml"]).is_file()


@needs_openvino
def test_predict_runtime_openvino_predicts_what_ort_predicts(models, synthetic_recording,
                                                            tmp_path):
    """`edgetraj predict --runtime openvino` through the CLI: the same frames predicted, the
    trajectories ORT's within the INT8 tolerance above, the runtime recorded."""
    import json

    from click.testing import CliRunner

    from edgetraj.cli import cli

    got = {}
    for runtime in ("ort", "openvino"):
        out = tmp_path / runtime
        r = CliRunner().invoke(cli, ["predict", "--model", str(models["step.int8"]), "--data",
                                     str(synthetic_recording), "--out", str(out), "--every", "0",
                                     "--runtime", runtime])
        assert r.exit_code == 0, r.output
        got[runtime] = json.loads((out / "predictions.json").read_text())
    a, b = got["ort"], got["openvino"]
    assert (a["runtime"], b["runtime"]) == ("ort", "openvino")
    assert [f["row"] for f in a["per_frame"]] == [f["row"] for f in b["per_frame"]]
    np.testing.assert_allclose([f["pred"] for f in b["per_frame"]],
                               [f["pred"] for f in a["per_frame"]], atol=0.05, rtol=0)
