"""edgetraj bench: statistics, interleaving, pinning, bad input, JSON keys, RSS soak.

Everything runs real ONNX Runtime sessions on real exported models; no test looks at how
fast anything is (speed goals live in benchmarks/)."""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import re
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import onnx
import pytest
from click.testing import CliRunner
from onnx import TensorProto, helper

from edgetraj.bench.harness import format_markdown, format_table, run_bench
from edgetraj.bench.inputs import InputPool
from edgetraj.bench.pinning import pin_cores
from edgetraj.bench.stats import latency_stats, per_round_ratio_median
from edgetraj.bench.timing import Runner, interleave
from edgetraj.cli import cli
from edgetraj.errors import EdgetrajError

FAST = {"warmup": 2, "runs": 6}


@pytest.fixture(scope="module")
def models(exported_dir) -> dict[str, Path]:
    """The export stage's real files: window, encoder and temporal models, FP32 and INT8."""
    d = Path(exported_dir)
    return {f"{k}.{p}": d / f"{k}.{p}.onnx" for k in ("model", "encoder", "temporal", "step")
            for p in ("fp32", "int8")}


def _save(graph, path: Path) -> Path:
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(m)
    onnx.save(m, path)
    return path


@pytest.fixture(scope="module")
def odd_models(tmp_path_factory) -> dict[str, Path]:
    """Small hand-built graphs that are not what bench expects."""
    d = tmp_path_factory.mktemp("odd")
    out = {}
    # float input: not an image sequence
    g = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "float_in",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["b", 3, 4])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["b", 3, 4])])
    out["float_input"] = _save(g, d / "float_input.onnx")
    # a temporal head whose feature size (7) matches no encoder here
    g = helper.make_graph(
        [helper.make_node("ReduceMean", ["features"], ["trajectory"], axes=[1], keepdims=0)],
        "temporal7", [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["b", 3, 7])],
        [helper.make_tensor_value_info("trajectory", TensorProto.FLOAT, ["b", 7])])
    out["temporal7"] = _save(g, d / "temporal7.onnx")
    # uint8 window with a batch fixed at 1
    g = helper.make_graph(
        [helper.make_node("Cast", ["frames"], ["f"], to=TensorProto.FLOAT),
         helper.make_node("ReduceMean", ["f"], ["trajectory"], axes=[1, 2, 3], keepdims=0)],
        "fixed1", [helper.make_tensor_value_info("frames", TensorProto.UINT8, [1, 3, 48, 64, 3])],
        [helper.make_tensor_value_info("trajectory", TensorProto.FLOAT, [1, 3])])
    out["fixed_batch"] = _save(g, d / "fixed_batch.onnx")
    # uint8 window whose H and W are symbolic and that carries no metadata to fix them
    g = helper.make_graph(
        [helper.make_node("Cast", ["frames"], ["f"], to=TensorProto.FLOAT),
         helper.make_node("ReduceMean", ["f"], ["trajectory"], axes=[1, 2, 3], keepdims=0)],
        "symbolic", [helper.make_tensor_value_info("frames", TensorProto.UINT8,
                                                   ["b", 3, "h", "w", 3])],
        [helper.make_tensor_value_info("trajectory", TensorProto.FLOAT, ["b", 3])])
    out["symbolic_hw"] = _save(g, d / "symbolic_hw.onnx")
    # a window model with the optional odometry input (batch, n, 2)
    g = helper.make_graph(
        [helper.make_node("Cast", ["frames"], ["f"], to=TensorProto.FLOAT),
         helper.make_node("ReduceMean", ["f"], ["m"], axes=[2, 3, 4], keepdims=0),
         helper.make_node("ReduceMean", ["odometry"], ["o"], axes=[2], keepdims=0),
         helper.make_node("Add", ["m", "o"], ["trajectory"])],
        "odometry", [helper.make_tensor_value_info("frames", TensorProto.UINT8,
                                                   ["b", 3, 48, 64, 3]),
                     helper.make_tensor_value_info("odometry", TensorProto.FLOAT, ["b", 3, 2])],
        [helper.make_tensor_value_info("trajectory", TensorProto.FLOAT, ["b", 3])])
    out["odometry"] = _save(g, d / "odometry.onnx")
    return out


# --------------------------------------------------------------------------- statistics


def test_latency_stats_by_hand():
    t_ns = np.arange(1, 101) * 1e6  # 1..100 ms
    s = latency_stats(t_ns, batch=2)
    assert s["p50_ms"] == pytest.approx(50.5)
    assert s["p90_ms"] == pytest.approx(90.1)
    assert s["p99_ms"] == pytest.approx(99.01)
    assert s["mean_ms"] == pytest.approx(50.5)
    assert s["std_ms"] == pytest.approx(np.std(np.arange(1, 101)))
    assert (s["min_ms"], s["max_ms"], s["runs"]) == (1.0, 100.0, 100)
    assert s["throughput_per_s"] == pytest.approx(2 * 1000 / 50.5)
    with pytest.raises(EdgetrajError):
        latency_stats([])


def test_median_of_round_ratios_ignores_drift():
    # B is always half of A in the same round, while the machine slows down 10x over time:
    # the per-round ratio sees 0.5 exactly, the ratio of p50s does not have to.
    a = np.concatenate([np.full(50, 1.0), np.full(50, 10.0)])
    b = a / 2
    b[-1] = 100.0  # one outlier does not move a median
    times = np.stack([a, b], axis=1)
    assert per_round_ratio_median(times, 1) == pytest.approx(0.5)
    assert per_round_ratio_median(times, 0) == 1.0


# --------------------------------------------------------------------------- interleaving


def test_interleave_runs_round_by_round_and_times_only_after_warmup():
    calls = []
    runners = [Runner(n, "test", lambda i, n=n: calls.append((n, i))) for n in "ABC"]
    times, memory = interleave(runners, warmup=3, runs=5, pool_size=2)
    assert [n for n, _ in calls] == list("ABC") * 8
    # every model of a round gets the same input, cycling the pool
    assert [i for _, i in calls[::3]] == [k % 2 for k in range(8)]
    assert times.shape == (5, 3) and (times > 0).all()
    assert memory["rss_after_warmup_mb"] > 0 and memory["peak_rss_mb"] > 0


def test_run_bench_interleaves_models_in_given_order(models):
    r = run_bench([models["model.fp32"], models["model.int8"], models["model.fp32"]], **FAST)
    names = [m["name"] for m in r["models"]]
    assert names == ["model.fp32.onnx", "model.int8.onnx", "model.fp32.onnx #2"]
    assert r["settings"]["order"].endswith(" ".join(names))
    assert r["reference"] == "model.fp32.onnx"
    assert r["models"][0]["ratio_p50"] == 1.0 and r["models"][0]["ratio_per_round_median"] == 1.0
    assert [m["precision"] for m in r["models"]] == ["fp32", "int8", "fp32"]


def test_step_model_is_timed_as_one_push_with_its_state_fed_back(models):
    """A step model given like a window model is timed as the Predictor runs it: one frame
    per run, the state it returns fed into the next run (so after n runs the state is a real
    one, not zeros)."""
    r = run_bench([models["model.int8"], models["step.int8"]], **FAST)
    s = r["models"][1]
    # fed through IO binding by default (runners.ORT_IO_BINDING), and named so
    assert s["kind"] == "step" and s["name"] == "step step.int8.onnx (io binding)"
    assert "io binding" in s["feed"]
    assert s["frame_shape"] == [1, 48, 64, 3] and s["state_shape"] == [2, 2, 32]
    assert s["runs"] == FAST["runs"] and s["precision"] == "int8"
    with pytest.raises(EdgetrajError, match="batch fixed at 1"):
        run_bench([models["step.int8"]], batch=2, **FAST)
    # the runner really feeds the state back: the trajectory changes with the frames' past
    from edgetraj.bench.runners import step_runner
    from edgetraj.runtime.session import make_session

    pool = InputPool(1)
    runner = step_runner(models["step.fp32"], make_session(models["step.fp32"], 1), 1, 1, pool,
                         False)
    first = [np.array(runner.step(0)) for _ in range(4)]  # a bound output buffer: copy it
    assert not np.allclose(first[0], first[3])  # same frame, different states
    np.testing.assert_allclose(first[2], first[3], atol=1e-6)  # n_past = 3: the state is full


# --------------------------------------------------------------------------- JSON keys


# docs/bench.md lists these: written out here, not imported, so a dropped flag shows
DOCUMENTED_CPU_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_tile",
                        "amx_int8", "amx_bf16")


def _proc_cpuinfo() -> dict:
    """The first CPU's 'model name' and 'flags' (as a set), parsed here on their own."""
    text = Path("/proc/cpuinfo").read_text()
    out: dict = {"flags": set()}
    model = re.search(r"^model name\s*:\s*(.*)$", text, re.M)
    if model:
        out["model name"] = model.group(1).strip()
    flags = re.search(r"^flags\s*:(.*)$", text, re.M)
    if flags:
        out["flags"] = set(flags.group(1).split())
    return out


STAT_KEYS = {"p50_ms", "p90_ms", "p99_ms", "mean_ms", "std_ms", "min_ms", "max_ms", "runs",
             "throughput_per_s", "ratio_p50", "ratio_per_round_median", "name", "kind"}


def test_result_keys_and_environment(models):
    r = run_bench([models["model.int8"]], threads=1, batch=2, **FAST,
                  streaming=(models["encoder.int8"], models["temporal.int8"]))
    assert set(r) == {"models", "reference", "skipped", "settings", "memory", "environment",
                      "e2e", "fastest_runtime"}
    assert r["e2e"] == []  # no --e2e asked for
    assert list(r["fastest_runtime"]) == [str(models["model.int8"])]  # streaming: no path
    for m in r["models"]:
        assert STAT_KEYS <= set(m) and m["runs"] == FAST["runs"]
        assert m["p50_ms"] <= m["p90_ms"] <= m["p99_ms"] and m["min_ms"] <= m["p50_ms"]
        assert m["session"]["intra_op_threads"] == 1
    assert r["models"][0]["input_shape"][0] == 2  # --batch fills the symbolic batch
    s = r["models"][1]
    assert s["kind"] == "streaming" and s["frame_shape"][0] == 2
    assert set(r["memory"]) >= {"peak_rss_mb", "rss_after_warmup_mb", "rss_end_mb",
                                "rss_growth_after_warmup_mb"}
    env = r["environment"]
    cpuinfo = _proc_cpuinfo()
    assert env["cpu"]["flags"] == {f: f in cpuinfo["flags"] for f in DOCUMENTED_CPU_FLAGS}
    if "model name" in cpuinfo:
        assert env["cpu"]["model"] == cpuinfo["model name"]
    assert env["cores_used"] == sorted(os.sched_getaffinity(0))[:1]
    assert env["machine_cores"] == os.cpu_count() and env["threads"] == 1
    import onnxruntime

    assert env["onnxruntime"] == onnxruntime.__version__
    assert env["python"] == platform.python_version() and env["numpy"] == np.__version__
    assert env["edgetraj"] == importlib.metadata.version("edgetraj")
    assert env["thread_env"] == {k: v for k, v in os.environ.items()
                                 if k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS",
                                          "OMP_WAIT_POLICY")}
    assert isinstance(env["load_average_1m"], float) and env["load_average_1m"] >= 0
    assert r["settings"]["batch"] == 2 and r["settings"]["threads"] == 1
    json.dumps(r)  # JSON-ready as returned
    table, md = format_table(r), format_markdown(r)
    assert "model.int8.onnx" in table and "peak RSS" in table
    assert md.startswith("| model |") and "streaming encoder.int8.onnx" in md


def test_real_frames_from_a_recording(models, synthetic_recording):
    from edgetraj.data.frames import load_frames
    from edgetraj.data.recording import load_recording

    pool = InputPool(batch=2, data=synthetic_recording)
    wins = pool.windows((2, 3, 48, 64, 3))
    frames = load_frames(load_recording(synthetic_recording), 64, 48)
    assert np.array_equal(wins[0][0], frames[0:3]) and np.array_equal(wins[0][1], frames[1:4])
    assert np.array_equal(wins[1][0], frames[2:5])
    big = InputPool(batch=100, data=synthetic_recording).windows((100, 3, 48, 64, 3))
    assert big[0].shape == (100, 3, 48, 64, 3)  # more windows than the recording has: wraps
    assert np.array_equal(big[0][78], frames[0:3])  # 80 frames -> 78 windows
    r = run_bench([models["model.fp32"]], data=synthetic_recording, **FAST)
    assert r["settings"]["inputs"].startswith("recording")


def test_window_model_with_odometry_input_gets_both_inputs(odd_models):
    r = run_bench([odd_models["odometry"]], batch=3, **FAST)
    assert r["models"][0]["input_shape"] == [3, 3, 48, 64, 3]
    pool = InputPool(batch=3)
    odo = pool.floats((3, 3, 2), 1)
    assert odo[0].dtype == np.float32 and odo[0].shape == (3, 3, 2)
    assert np.array_equal(odo[0], InputPool(batch=3).floats((3, 3, 2), 1)[0])  # fixed seed


# --------------------------------------------------------------------------- threads, pinning


def test_pinning_takes_first_allowed_cores_and_restores_affinity(models):
    before = os.sched_getaffinity(0)
    assert pin_cores(1) == sorted(before)[:1]
    assert pin_cores(len(before)) == sorted(before)
    # a thread that exists before the bench (like a torch or BLAS pool made earlier)
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, daemon=True)
    other.start()
    try:
        r = run_bench([models["model.fp32"], models["model.int8"]], threads=1, **FAST)
        assert os.sched_getaffinity(other.native_id) == before  # restored afterwards too
    finally:
        stop.set()
    env = r["environment"]
    assert env["cores_used"] == sorted(before)[:1]
    # every thread, the earlier one included, could run only on the chosen core while timing
    assert env["threads_pinned"] == env["process_threads"] >= 2
    assert os.sched_getaffinity(0) == before  # the caller's process is left as it was


@pytest.mark.parametrize("threads", [0, -1, "many"])
def test_threads_below_one_is_an_error(models, threads):
    with pytest.raises(EdgetrajError, match="--threads"):
        run_bench([models["model.fp32"]], threads=threads, **FAST)


def test_more_threads_than_cores_is_an_error(models):
    before = os.sched_getaffinity(0)
    with pytest.raises(EdgetrajError, match=f"only {len(before)} core"):
        run_bench([models["model.fp32"]], threads=len(before) + 1, **FAST)
    assert os.sched_getaffinity(0) == before


def test_affinity_is_restored_when_a_model_fails_after_pinning(models, odd_models):
    """The second model is refused after the process was pinned to one core: every thread,
    the caller and one made before the bench, gets its affinity back."""
    before = os.sched_getaffinity(0)
    if len(before) < 2:
        pytest.skip("pinning to one core changes nothing on a one-core process")
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, daemon=True)
    other.start()
    try:
        with pytest.raises(EdgetrajError, match="not a window model"):
            run_bench([models["model.fp32"], odd_models["float_input"]], threads=1, **FAST)
        assert os.sched_getaffinity(0) == before
        assert os.sched_getaffinity(other.native_id) == before
    finally:
        stop.set()


# --------------------------------------------------------------------------- bad input


@pytest.fixture
def model_path(models, odd_models, tmp_path):
    """A test model by name: an exported one ("model.fp32"), a hand-built odd one
    ("odd:float_input") or a file that does not exist ("missing")."""
    def path(name: str) -> Path:
        if name == "missing":
            return tmp_path / "missing.onnx"
        return odd_models[name[4:]] if name.startswith("odd:") else models[name]
    return path


@pytest.mark.parametrize("names, kw, msg", [
    (["odd:float_input"], {}, "not a window model"),
    (["encoder.fp32"], {}, "not a window model"),  # rank-4 frame model
    (["odd:fixed_batch"], {"batch": 2}, "fixed at 1; use --batch 1"),
    (["odd:symbolic_hw"], {}, "symbolic"),
    (["missing"], {}, "not found"),
    ([], {}, "nothing to benchmark"),
    (["model.fp32"], {"runs": 0}, "--runs"),
    (["model.fp32"], {"batch": 0}, "--batch"),
])
def test_bad_models(model_path, names, kw, msg):
    with pytest.raises(EdgetrajError, match=msg):
        run_bench([model_path(n) for n in names], **{**FAST, **kw})


@pytest.mark.parametrize("pair, msg", [
    (("encoder.fp32", "odd:temporal7"), "feature size mismatch"),
    (("temporal.fp32", "encoder.fp32"), "not a streaming encoder"),
    (("encoder.fp32", "encoder.fp32"), "not a temporal head"),
    (("model.fp32", "temporal.fp32"), "not a streaming encoder"),
    (("encoder.fp32",), "ENCODER TEMPORAL"),
])
def test_bad_streaming_pairs(model_path, pair, msg):
    with pytest.raises(EdgetrajError, match=msg):
        run_bench([], streaming=tuple(model_path(n) for n in pair), **FAST)


@pytest.mark.parametrize("args", [
    ["--model", "model.fp32", "--threads", "0"],
    ["--model", "model.fp32", "--threads", "99"],
    ["--model", "odd:float_input"],
    ["--streaming", "encoder.fp32", "odd:temporal7"],
])
def test_cli_bad_input_is_one_line_exit_2(model_path, args):
    args = ["bench"] + [a if a.startswith("-") or a.isdigit() else str(model_path(a))
                        for a in args]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2, (args, res.output)
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("edgetraj: error:"), res.output
    assert "Traceback" not in res.output


# --------------------------------------------------------------------------- CLI, torch


def test_cli_json_and_markdown(models, tmp_path):
    runner = CliRunner()
    args = ["bench", "--model", str(models["model.fp32"]), "--model", str(models["model.int8"]),
            "--warmup", "1",
            "--runs", "4", "--streaming", str(models["encoder.int8"]),
            str(models["temporal.int8"])]
    res = runner.invoke(cli, args + ["--json"])
    assert res.exit_code == 0, res.output
    r = json.loads(res.output)
    assert [m["kind"] for m in r["models"]] == ["onnxruntime", "onnxruntime", "streaming"]
    res = runner.invoke(cli, args + ["--markdown"])
    assert res.exit_code == 0 and res.output.startswith("| model |")
    res = runner.invoke(cli, args)
    assert res.exit_code == 0 and "p50 ms" in res.output.splitlines()[0]


def test_bench_never_imports_torch(models):
    code = ("import sys\nfrom edgetraj.cli import cli\n"
            f"try:\n    cli(['bench', '--model', {str(models['model.int8'])!r}, '--runs', '3', "
            "'--warmup', "
            "'1', '--json'], standalone_mode=False)\nfinally:\n"
            "    assert 'torch' not in sys.modules, 'bench imported torch'\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["models"][0]["name"] == "model.int8.onnx"


def test_torch_eager_baseline_runs_beside_onnx(models, trained_run):
    from edgetraj.train.torch_bench import torch_runner_for

    r = run_bench([models["model.fp32"]], extra=[torch_runner_for(trained_run)], threads=1,
                  **FAST)
    t = r["models"][-1]
    assert t["kind"] == "torch" and t["runs"] == FAST["runs"]
    assert t["input_shape"] == r["models"][0]["input_shape"]
    assert t["torch_threads"] == 1


def test_openvino_is_skipped_with_a_note_or_run(models, odd_models):
    r = run_bench([models["model.fp32"]], openvino=[models["model.fp32"]], **FAST)
    try:
        import openvino  # noqa: F401
    except ImportError:
        assert r["skipped"] and "not installed" in r["skipped"][0]["reason"]
        assert "skipped" in format_table(r)
    else:
        assert r["models"][1]["kind"] == "openvino" and r["models"][1]["runs"] == FAST["runs"]
        assert r["models"][1]["input_shapes"]["frames"] == r["models"][0]["input_shape"]
        with pytest.raises(EdgetrajError, match="not a window model"):
            run_bench([], openvino=[odd_models["float_input"]], **FAST)


# --------------------------------------------------------------------------- soak


def test_short_soak_shows_no_rss_growth_after_warmup(models):
    r = run_bench([models["model.int8"]], warmup=300, runs=3000)
    mem = r["memory"]
    assert mem["rss_samples"] >= 10
    # a leak of 350 bytes per run would show as 0.5 MB over the second half's 1500 runs; a
    # one-off allocator step after warm-up (seen: 0.6 MB) is allowed but not a steady climb
    assert mem["rss_growth_second_half_mb"] < 0.5, mem
    assert mem["rss_max_after_warmup_mb"] - mem["rss_after_warmup_mb"] < 2.0, mem
    assert len(mem["rss_trace_mb"]) == min(20, mem["rss_samples"])
