"""A full-integer .tflite (export --target ethos-u55-256) timed on the LiteRT interpreter, as
an `extra` runner of `run_bench`: `run_bench(extra=[litert_runner_for("step.int8.tflite")])`.
Torch-free; needs ai-edge-litert (the npu extra). This times the host CPU's interpreter
(XNNPACK), not the NPU: Vela's estimate in export.json is the NPU's figure.

Feeds follow the file's contract (its ModelSpec in the TFLite metadata): a window gets n
frames, the encoder and the step one frame, as int8 = pixel - 128; the step's int8 state
outputs are fed back byte for byte, as on the device.
"""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path

import numpy as np

from edgetraj.bench.inputs import InputPool
from edgetraj.bench.timing import Runner
from edgetraj.budget.tflite import read_metadata
from edgetraj.errors import EdgetrajError
from edgetraj.runtime.model_spec import FRAME, FRAMES, STATE_C, STATE_H, ModelSpec


def _pixels(frames: np.ndarray, detail: dict) -> np.ndarray:
    """uint8 pixels -> the file's int8 input (scale 1, zero point -128: pixel - 128)."""
    scale, zp = detail["quantization"]
    if detail["dtype"] != np.int8 or (scale, zp) != (1.0, -128):
        raise EdgetrajError(f"frame input is {detail['dtype'].__name__} scale {scale} zero "
                            f"point {zp}, not int8 pixel - 128")
    return (frames.astype(np.int16) - 128).astype(np.int8).reshape(detail["shape"])


def litert_runner(path, threads: int, batch: int, pool: InputPool) -> Runner:
    """The .tflite at `path` (window, encoder or step) on the LiteRT interpreter."""
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError:
        raise EdgetrajError("timing a .tflite needs ai-edge-litert: pip install "
                            "'edgetraj[npu]'") from None
    path = Path(path)
    if not path.is_file():
        raise EdgetrajError(f"{path}: model file not found")
    props = json.loads(read_metadata(path).get("edgetraj", b"{}") or b"{}")
    spec = ModelSpec.from_props(props, str(path))
    if batch != 1:
        raise EdgetrajError(f"{path}: a TFLite file has batch 1 (got --batch {batch})")
    it = Interpreter(model_path=str(path), num_threads=threads)
    it.allocate_tensors()
    sig = it.get_signature_runner()
    ins, outs = sig.get_input_details(), sig.get_output_details()
    h, w, n = spec.image_height, spec.image_width, spec.n_past
    if spec.kind == "window":
        frames = [_pixels(f[0], ins[FRAMES]) for f in pool.windows((1, n, h, w, 3))]
    else:
        frames = [_pixels(f, ins[FRAME]) for f in pool.frames((1, h, w, 3))]
    image = FRAMES if spec.kind == "window" else FRAME
    state = {k: np.zeros(ins[k]["shape"], ins[k]["dtype"]) for k in (STATE_H, STATE_C)
             if k in ins}

    def step(i: int):
        it.set_tensor(ins[image]["index"], frames[i])
        for k, v in state.items():
            it.set_tensor(ins[k]["index"], v)
        it.invoke()
        for k in state:  # the int8 state outputs share the inputs' scales: fed back as is
            state[k] = it.get_tensor(outs[f"{k}_out"]["index"])
        return it.get_tensor(outs[spec.outputs[0]]["index"])

    return Runner(f"litert {path.name}", "litert", step, {
        "path": str(path), "model_kind": spec.kind, "precision": spec.precision,
        "interpreter": "ai_edge_litert (XNNPACK), host CPU", "threads": threads})


def litert_runner_for(path):
    """A runner factory for `run_bench(extra=...)`."""
    return partial(litert_runner, path)
