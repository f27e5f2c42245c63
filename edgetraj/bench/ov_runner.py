"""OpenVINO's CPU plugin on a window or step model, measured at its best: set up the way its
own `benchmark_app -hint none -nstreams 1 -nthreads N` (batch reshaped) sets it up, so that
bench's figure agrees with OpenVINO's tool (benchmarks/bench_peers.py checks it, within 10 %).
The setup itself (compile, hint, shared tensors) is the runtime's,
edgetraj/runtime/openvino_session.py, which `Predictor(..., runtime="openvino")` runs too.
The older runner compiled the ONNX file as it was and fed a dict per call; benchmark_app
was then 1.35-1.48x faster on the same model. What it does instead:
- static input shapes: the model is reshaped to the shapes bench feeds before it is
  compiled (a batch axis left dynamic leaves the plugin shape inference and memory checks
  to do on every call);
- shared tensors: every input and output is an `ov.Tensor` on a preallocated numpy buffer,
  set on the infer request once; a run copies the new data into the input buffers (as
  ORT's IO binding would) and runs the request without passing inputs, so no per-call dict
  is converted (see runtime/openvino_session.OpenVINORequest for what each way costs);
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

from pathlib import Path

import numpy as np

from edgetraj.bench.inputs import InputPool
from edgetraj.bench.model_info import metadata
from edgetraj.bench.runners import step_feeds, window_feeds
from edgetraj.bench.timing import Runner
from edgetraj.runtime.openvino_session import (  # the runtime's; bench times it as deployed
    CONFIG_KEYS,
    HINTS,  # noqa: F401 (bench's callers import these from here)
    OPENVINO_SETTLE_S,
    OpenVINORequest,
    choose_hint,
    compile_config,
    compile_static,  # noqa: F401
    compiled_property,
)


def _stepper(kind: str, req: OpenVINORequest, feeds: list[dict], own_ms: list):
    """`step(i)`: one run on pool entry i, returning the first output; a step model's next
    state copied back into its state inputs (as the ORT step runner feeds its outputs back).
    Each run's own latency (request.latency, ms: what benchmark_app reports) goes to
    `own_ms` (reading it costs ~1 us, inside the timed call)."""
    first = next(iter(req.outputs.values()))
    request = req.request
    if kind != "step":
        def step(i: int):
            req.run(feeds[i])
            own_ms.append(request.latency)
            return first
        return step
    h_in, c_in = req.inputs["state_h"], req.inputs["state_c"]
    h_out, c_out = req.outputs["state_h_out"], req.outputs["state_c_out"]

    def step_with_state(i: int):
        req.run(feeds[i])
        own_ms.append(request.latency)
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
    compiled, used, why = choose_hint(core, source, shapes, threads, hint, feeds)
    req = OpenVINORequest(compiled, feeds[0])
    if kind == "step":  # the state is not fed from the pool: it lives in the request's inputs
        feeds = [{k: v for k, v in f.items() if not k.startswith("state_")} for f in feeds]
    name, own_ms = Path(source).name, []
    return Runner(f"openvino {'step ' if kind == 'step' else ''}{name}", "openvino",
                  _stepper(kind, req, feeds, own_ms), {
                      "path": str(source), "runtime": "openvino", "model_kind": kind,
                      "shapes_from": str(path),
                      "input_shapes": {k: [int(d) for d in i.get_shape()] for i in
                                       compiled.inputs for k in [i.get_any_name()]},
                      "precision": meta.get("edgetraj.precision"), "openvino": ov.__version__,
                      "hint": used, "hint_choice": why, "config": compile_config(threads, used),
                      "feed": "shared input and output tensors set once; data copied in, "
                              "infer() without inputs (as benchmark_app -api sync)",
                      **{k.lower(): compiled_property(compiled, k) for k in CONFIG_KEYS},
                      "settle_after_ms": OPENVINO_SETTLE_S * 1e3},
                  settle_s=OPENVINO_SETTLE_S, handle=req, own_ms=own_ms)
