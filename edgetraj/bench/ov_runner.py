"""OpenVINO's CPU plugin on a window or step model, measured at its best: set up the way its
own `benchmark_app -hint none -nstreams 1 -nthreads N` (batch reshaped) sets it up, so that
bench's figure agrees with OpenVINO's tool (benchmarks/bench_peers.py checks it, within 10 %).
The older runner compiled the ONNX file as it was and fed a dict per call; benchmark_app
was then 1.35-1.48x faster on the same model. What it does instead:
- static input shapes: the model is reshaped to the shapes bench feeds before it is
  compiled (a batch axis left dynamic leaves the plugin shape inference and memory checks
  to do on every call);
- shared tensors: every input and output is an `ov.Tensor` on a preallocated numpy buffer,
  set on the infer request once; a run copies the new data into the input buffers (as
  ORT's IO binding would) and runs the request without passing inputs, so no per-call dict
  is converted (see OpenVINORequest for what each way costs);
- one stream, INFERENCE_NUM_THREADS = threads and ENABLE_CPU_PINNING, on the cores bench
  pinned (as ORT gets them);
- the LATENCY hint or none, whichever is faster (`hint="auto"`): when both compile to the
  same configuration (OpenVINO 2026.4: the CPU plugin's default is LATENCY) there is
  nothing to choose; otherwise a short interleaved probe picks one. The choice and why are
  in the result.

A step model's state is fed back run to run as the ORT step runner does (bench/runners.py).
The file is checked and its shapes resolved through ORT first, so a bad file gets the same
one-line errors as everywhere else and every runtime sees the same tensors.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from edgetraj.bench.inputs import InputPool
from edgetraj.bench.model_info import metadata
from edgetraj.bench.runners import step_feeds, window_feeds
from edgetraj.bench.timing import Runner
from edgetraj.errors import EdgetrajError

# OpenVINO's TBB workers keep spinning for a while after infer() returns: the ORT INT8
# window timed right after it ran 1.25x slower (0.91 vs 0.72 ms p50, 3 repeats, load 1.7)
# than the same model timed before it; after an untimed 1 ms pause the difference was gone.
# So the next runner gets the cores back before it is timed (on a device the frames are
# 100 ms apart anyway). Only between different runners: see timing.interleave.
OPENVINO_SETTLE_S = 0.001
HINTS = ("auto", "latency", "none")
PROBE_WARMUP, PROBE_ROUNDS = 5, 40  # the hint probe, when the two hints compile differently
# compiled properties that say how the plugin will run: equal for two hints = same config
_CONFIG_KEYS = ("PERFORMANCE_HINT", "NUM_STREAMS", "INFERENCE_NUM_THREADS",
                "ENABLE_CPU_PINNING", "INFERENCE_PRECISION_HINT", "EXECUTION_MODE_HINT",
                "SCHEDULING_CORE_TYPE", "ENABLE_HYPER_THREADING", "TBB_PARTITIONER")


def compile_config(threads: int, hint: str) -> dict:
    """The properties every compile gets; hint "none" sets no PERFORMANCE_HINT at all (as
    benchmark_app -hint none), "latency" sets LATENCY."""
    cfg = {"INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "ENABLE_CPU_PINNING": True}
    if hint == "latency":
        cfg["PERFORMANCE_HINT"] = "LATENCY"
    return cfg


def _prop(compiled, name: str):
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

    Why not `request.infer(...)` and `get_tensor(...).data`: on the INT8 step model (0.95 ms
    inside OpenVINO) infer() with the output dict it builds cost 46 us of Python around the
    run, reading three outputs through get_tensor 30 us more; start_async() + wait() on
    bound buffers costs 31 us (1000 rounds each, interleaved). benchmark_app reports the
    request's own latency, which has none of it."""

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

    def _bind(self, ov, name: str, shape, dtype) -> np.ndarray:
        buf = np.zeros(shape, dtype)  # C-contiguous, owned here, shared with the request
        self.request.set_tensor(name, ov.Tensor(buf, shared_memory=True))
        return buf

    def run(self, feed: dict[str, np.ndarray]) -> None:
        for name, value in feed.items():
            np.copyto(self.inputs[name], value)
        self.request.start_async()
        self.request.wait()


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


def _choose_hint(core, source, shapes, threads: int, hint: str, feeds: list[dict]):
    """(compiled model, the hint used, why): `hint` as asked, or for "auto" the faster of
    LATENCY and none (no probe when both compile to the same configuration)."""
    if hint not in HINTS:
        raise EdgetrajError(f"openvino hint: unknown {hint!r} (one of {', '.join(HINTS)})")
    if hint != "auto":
        return compile_static(core, source, shapes, threads, hint), hint, "as asked"
    compiled = {h: compile_static(core, source, shapes, threads, h) for h in ("latency", "none")}
    configs = {h: {k: _prop(c, k) for k in _CONFIG_KEYS} for h, c in compiled.items()}
    if configs["latency"] == configs["none"]:
        return compiled["latency"], "latency", (
            "latency and none compile to the same configuration (PERFORMANCE_HINT "
            f"{configs['none']['PERFORMANCE_HINT']} either way): nothing to choose")
    requests = {h: OpenVINORequest(c, feeds[0]) for h, c in compiled.items()}
    p50 = _probe_p50_ms(requests, feeds)
    best = min(p50, key=p50.get)
    return compiled[best], best, f"faster in a {PROBE_ROUNDS}-run interleaved probe " \
        f"(p50 ms: {', '.join(f'{h} {v}' for h, v in p50.items())})"


def _stepper(kind: str, req: OpenVINORequest, feeds: list[dict]):
    """`step(i)`: one run on pool entry i, returning the first output; a step model's next
    state copied back into its state inputs (as the ORT step runner feeds its outputs back)."""
    first = next(iter(req.outputs.values()))
    if kind != "step":
        def step(i: int):
            req.run(feeds[i])
            return first
        return step
    h_in, c_in = req.inputs["state_h"], req.inputs["state_c"]
    h_out, c_out = req.outputs["state_h_out"], req.outputs["state_c_out"]

    def step_with_state(i: int):
        req.run(feeds[i])
        np.copyto(h_in, h_out)
        np.copyto(c_in, c_out)
        return first
    return step_with_state


def openvino_runner(path, threads: int, batch: int, pool: InputPool, hint: str = "auto",
                    source=None) -> Runner:
    """OpenVINO's CPU plugin on ONNX file `path` (a window or a step model), default
    precision (bf16 where AMX is). `source` compiles another file of the same model instead
    (an OpenVINO IR .xml, e.g. an NNCF-quantized one) with `path`'s inputs and shapes."""
    import openvino as ov

    from edgetraj.runtime.session import make_session

    sess = make_session(path, threads=1, optimization="disable")
    meta = metadata(sess)
    kind = "step" if meta.get("edgetraj.kind") == "step" else "window"
    if kind == "step":
        meta, _, _, feeds, state = step_feeds(path, sess, batch, pool)
        feeds = [{**f, **state} for f in feeds]  # the start state, then fed back in place
    else:
        meta, _, feeds = window_feeds(path, sess, batch, pool)
    del sess
    source = path if source is None else source
    shapes = {k: tuple(v.shape) for k, v in feeds[0].items()}
    core = ov.Core()
    compiled, used, why = _choose_hint(core, source, shapes, threads, hint, feeds)
    req = OpenVINORequest(compiled, feeds[0])
    if kind == "step":  # the state is not fed from the pool: it lives in the request's inputs
        feeds = [{k: v for k, v in f.items() if not k.startswith("state_")} for f in feeds]
    name = Path(source).name
    return Runner(f"openvino {'step ' if kind == 'step' else ''}{name}", "openvino",
                  _stepper(kind, req, feeds), {
                      "path": str(source), "runtime": "openvino", "model_kind": kind,
                      "shapes_from": str(path),
                      "input_shapes": {k: [int(d) for d in i.get_shape()] for i in
                                       compiled.inputs for k in [i.get_any_name()]},
                      "precision": meta.get("edgetraj.precision"), "openvino": ov.__version__,
                      "hint": used, "hint_choice": why, "config": compile_config(threads, used),
                      "feed": "shared input and output tensors set once; data copied in, "
                              "start_async() + wait() without inputs",
                      **{k.lower(): _prop(compiled, k) for k in _CONFIG_KEYS},
                      "settle_after_ms": OPENVINO_SETTLE_S * 1e3},
                  settle_s=OPENVINO_SETTLE_S, handle=req)
