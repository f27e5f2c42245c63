"""OpenVINO's CPU plugin as a deployment runtime, set up at its best (the way its own
`benchmark_app -hint none -nstreams 1 -nthreads N` sets it up; docs/bench.md, "The peers at
their best"): static input shapes, shared input and output tensors set on the infer request
once, one stream, INFERENCE_NUM_THREADS = threads with CPU pinning, and the faster of the
LATENCY hint and none. `Predictor(..., runtime="openvino")` and `edgetraj bench --openvino`
(bench/ov_runner.py) both run models through here, so what is measured is what is deployed.

OpenVINO is optional (the `bench` extra) and imported only when asked for; torch-free.
"""

from __future__ import annotations

import os
import time

import numpy as np

from edgetraj.errors import EdgetrajError

INSTALL_HINT = "pip install 'edgetraj[bench]'"


def import_openvino():
    """The openvino module, or one line saying how to install it."""
    try:
        import openvino
    except ImportError:
        raise EdgetrajError(f"runtime openvino: OpenVINO is not installed ({INSTALL_HINT})") \
            from None
    return openvino


# OpenVINO's TBB workers keep spinning for a while after infer() returns: the ORT INT8
# window timed right after it ran 1.25x slower (0.91 vs 0.72 ms p50, 3 repeats, load 1.7)
# than the same model timed before it; after an untimed 1 ms pause the difference was gone.
# So the next runner gets the cores back before it is timed (on a device the frames are
# 100 ms apart anyway). Only between different runners: see timing.interleave.
OPENVINO_SETTLE_S = 0.001
HINTS = ("auto", "latency", "none")
PROBE_WARMUP, PROBE_ROUNDS = 5, 40  # the hint probe, when the two hints compile differently
# compiled properties that say how the plugin will run: equal for two hints = same config
CONFIG_KEYS = ("PERFORMANCE_HINT", "NUM_STREAMS", "INFERENCE_NUM_THREADS",
                "ENABLE_CPU_PINNING", "INFERENCE_PRECISION_HINT", "EXECUTION_MODE_HINT",
                "SCHEDULING_CORE_TYPE", "ENABLE_HYPER_THREADING", "TBB_PARTITIONER")


def compile_config(threads: int, hint: str) -> dict:
    """The properties every compile gets; hint "none" sets no PERFORMANCE_HINT at all (as
    benchmark_app -hint none), "latency" sets LATENCY."""
    cfg = {"INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "ENABLE_CPU_PINNING": True}
    if hint == "latency":
        cfg["PERFORMANCE_HINT"] = "LATENCY"
    return cfg


def compiled_property(compiled, name: str):
    try:
        v = compiled.get_property(name)
    except Exception:  # a property this plugin version does not have
        return None
    return v.to_string() if hasattr(v, "to_string") else str(v)


class OpenVINORequest:
    """A compiled model's infer request on shared tensors: every input and output is an
    `ov.Tensor` on a preallocated numpy buffer, set once. `run(feed)` copies the feed into
    the input buffers and runs the request without passing inputs; the outputs land in
    `self.outputs`.

    The run is a synchronous infer() with no inputs and shared outputs, as benchmark_app
    -api sync runs it: start_async() + wait() costs about as much Python around the call,
    but in a fresh process its request.latency was 1.05-1.20x benchmark_app's on all six
    models tried, where infer() was within 3 % (benchmarks/probe_openvino_gap.py,
    docs/bench.md). The outputs are read from the bound buffers, not from infer()'s dict."""

    def __init__(self, compiled, first_feed: dict[str, np.ndarray]):
        import openvino as ov

        self.compiled, self.request = compiled, compiled.create_infer_request()
        self.inputs: dict[str, np.ndarray] = {}
        self.outputs: dict[str, np.ndarray] = {}
        for name, value in first_feed.items():
            self.inputs[name] = self._bind(ov, name, value.shape, value.dtype)
        for out in compiled.outputs:
            dtype = out.get_element_type().to_dtype()
            self.outputs[out.get_any_name()] = self._bind(ov, out.get_any_name(),
                                                          tuple(out.get_shape()), dtype)
        self._output_list = list(self.outputs.values())

    def _bind(self, ov, name: str, shape, dtype) -> np.ndarray:
        buf = np.zeros(shape, dtype)  # C-contiguous, owned here, shared with the request
        self.request.set_tensor(name, ov.Tensor(buf, shared_memory=True))
        return buf

    def run(self, feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        """Copy `feed` into the input buffers, run; the output buffers in graph order."""
        for name, value in feed.items():
            np.copyto(self.inputs[name], value)
        self.request.infer(share_outputs=True, decode_strings=False)
        return self._output_list


def compile_static(core, source, shapes: dict[str, tuple], threads: int, hint: str):
    """Read `source` (ONNX or IR), fix every input to its static shape, compile it."""
    try:
        model = core.read_model(os.fspath(source))
        missing = set(shapes) - {n for i in model.inputs for n in i.get_names()}
        if missing:
            raise EdgetrajError(f"{source}: OpenVINO model has no input(s) "
                                f"{', '.join(sorted(missing))}")
        model.reshape({name: list(shape) for name, shape in shapes.items()})
        return core.compile_model(model, "CPU", compile_config(threads, hint))
    except EdgetrajError:
        raise
    except Exception as e:  # OpenVINO raises RuntimeError with a multi-line story
        # whose first lines name source files ("Exception from src/...") and last the cause
        lines = [ln for ln in str(e).strip().splitlines() if ln.strip()] or [type(e).__name__]
        raise EdgetrajError(f"{source}: OpenVINO cannot compile it: {lines[-1][:300]}") from e


def _probe_p50_ms(requests: dict[str, OpenVINORequest], feeds: list[dict]) -> dict:
    """Median ms of each request over PROBE_ROUNDS interleaved runs (after a warm-up)."""
    times: dict[str, list[int]] = {k: [] for k in requests}
    for r in range(PROBE_WARMUP + PROBE_ROUNDS):
        for k, req in requests.items():
            t0 = time.perf_counter_ns()
            req.run(feeds[r % len(feeds)])
            if r >= PROBE_WARMUP:
                times[k].append(time.perf_counter_ns() - t0)
            time.sleep(OPENVINO_SETTLE_S)
    return {k: round(float(np.median(v)) / 1e6, 4) for k, v in times.items()}


def choose_hint(core, source, shapes, threads: int, hint: str, feeds: list[dict]):
    """(compiled model, the hint used, why): `hint` as asked, or for "auto" the faster of
    LATENCY and none (no probe when both compile to the same configuration)."""
    if hint not in HINTS:
        raise EdgetrajError(f"openvino hint: unknown {hint!r} (one of {', '.join(HINTS)})")
    if hint != "auto":
        return compile_static(core, source, shapes, threads, hint), hint, "as asked"
    compiled = {h: compile_static(core, source, shapes, threads, h) for h in ("latency", "none")}
    configs = {h: {k: compiled_property(c, k) for k in CONFIG_KEYS} for h, c in compiled.items()}
    if configs["latency"] == configs["none"]:
        return compiled["latency"], "latency", (
            "latency and none compile to the same configuration (PERFORMANCE_HINT "
            f"{configs['none']['PERFORMANCE_HINT']} either way): nothing to choose")
    requests = {h: OpenVINORequest(c, feeds[0]) for h, c in compiled.items()}
    p50 = _probe_p50_ms(requests, feeds)
    best = min(p50, key=p50.get)
    return compiled[best], best, f"faster in a {PROBE_ROUNDS}-run interleaved probe " \
        f"(p50 ms: {', '.join(f'{h} {v}' for h, v in p50.items())})"


def openvino_request(path, first_feed: dict[str, np.ndarray], threads: int = 2,
                     hint: str = "auto") -> OpenVINORequest:
    """ONNX file `path` compiled for the static shapes of `first_feed` (name -> array, the
    batch fixed), with the faster hint, on shared tensors: what `Predictor(...,
    runtime="openvino")` runs. The hint used and why are on the request (`hint`,
    `hint_choice`)."""
    ov = import_openvino()
    shapes = {k: tuple(v.shape) for k, v in first_feed.items()}
    compiled, used, why = choose_hint(ov.Core(), path, shapes, threads, hint, [first_feed])
    req = OpenVINORequest(compiled, first_feed)
    req.hint, req.hint_choice = used, why
    return req
