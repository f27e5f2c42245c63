"""The Ethos-U target as an export backend: full-INT8 TFLite files made with litert-torch
(PT2E, `npu_quantizer.NpuQuantizer`), run by the LiteRT interpreter for the accuracy gate,
and compiled by Arm's Vela, whose estimate is the audit (docs/npu.md).

Needs the `npu` extra (litert-torch, ai-edge-litert, ethos-u-vela); `check_npu_extra` says
so in one line before an export starts. Every file is written into the export's work folder
and committed with the ONNX files, so an export that fails leaves the previous files whole.

The converter's flatbuffer is rewritten (`postprocess`): the signature's I/O get the
model contract's names, the ModelSpec goes into the model's metadata ("edgetraj" buffer,
the same keys as the ONNX metadata_props), and the 16x8 trajectory layer's dropped QUANTIZE
is put back (`repair_16x8_inputs`).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np

from edgetraj.errors import EdgetrajError
from edgetraj.runtime.model_spec import (
    FRAME,
    FRAMES,
    PREVIOUS_FRAME,
    STATE_C,
    STATE_H,
    output_names,
)

NPU_PACKAGES = {"litert_torch": "litert-torch", "ai_edge_litert": "ai-edge-litert",
                "ethosu": "ethos-u-vela"}
CELL_STATE_HEADROOM = 1.25  # fixed cell-state scale = 1.25 max|c| / 127 over calibration
SPEC_METADATA = "edgetraj"  # the TFLite metadata entry holding the ModelSpec props (JSON)
VELA_FILES = {"compiled": ".vela.tflite", "summary_csv": ".vela-summary.csv",
              "per_layer_csv": ".vela-per-layer.csv", "log": ".vela.log"}
RECIPE = {
    "format": "full-integer TFLite (litert-torch PT2E, NpuQuantizer), no dynamic quantization",
    "weights": "int8 symmetric per output channel (MinMax, eps 2^-24)",
    "activations": "int8 asymmetric per tensor, MinMax on the calibration windows",
    "frame_input": "int8 = pixel - 128 (scale 1, zero point -128)",
    "lstm": "cells on the NPU: sigmoid 1/256 zp -128, tanh 1/128 zp 0, h fixed 1/128, cell "
            f"state c int8 at a fixed scale ({CELL_STATE_HEADROOM} max|c| / 127 on the "
            "calibration stream), so state outputs feed back byte for byte",
    "trajectory": "int16 (16x8 last layer)",
}


def check_npu_extra() -> None:
    missing = [pip for mod, pip in NPU_PACKAGES.items() if importlib.util.find_spec(mod) is None]
    if missing:
        raise EdgetrajError(f"an Ethos-U target needs the npu extra ({', '.join(missing)} "
                            "missing): pip install 'edgetraj[npu]' (docs/npu.md)")


def versions() -> dict:
    from importlib.metadata import version

    return {pip: version(pip) for pip in NPU_PACKAGES.values()}


@contextlib.contextmanager
def _quiet(log: Path):
    """The converter prints progress on stdout and C++ logs on fd 2: into `log`."""
    import sys

    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(log, "ab") as f:
        os.dup2(f.fileno(), 1)
        os.dup2(f.fileno(), 2)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


# ---- calibration inputs per kind ----------------------------------------------------------

def _torch_samples(kind: str, feeds) -> list[tuple]:
    """Export feeds (uint8 frames, float states) -> the NPU module's float argument tuples,
    one per call: encoder one frame, window one window (n, H, W, 3), step one step."""
    import torch

    def t(a):
        return torch.from_numpy(np.asarray(a, np.float32))

    if kind == "encoder":  # the pair stem's encoder takes the previous frame too
        return [tuple(t(f[None]) for f in fs)
                for fs in zip(*(feeds[k] for k in (FRAME, PREVIOUS_FRAME) if k in feeds),
                              strict=True)]
    if kind == "window":
        return [(t(w),) for w in feeds[FRAMES]]
    return [tuple(t(f[k]) for k in (FRAME, PREVIOUS_FRAME, STATE_H, STATE_C) if k in f)
            for f in feeds]


def _quantizer(kind: str, cell_scale: float):
    from edgetraj.export.npu_quantizer import HIDDEN_SPEC, PIXEL_SPEC, NpuQuantizer, fixed_spec

    # PREVIOUS_FRAME: the pair stem's (a module without that input has no such placeholder)
    inputs = {"encoder": {FRAME: PIXEL_SPEC, PREVIOUS_FRAME: PIXEL_SPEC},
              "window": {FRAMES: PIXEL_SPEC},
              "step": {FRAME: PIXEL_SPEC, PREVIOUS_FRAME: PIXEL_SPEC, STATE_H: HIDDEN_SPEC,
                       STATE_C: fixed_spec(cell_scale, 0)}}[kind]
    return NpuQuantizer(inputs, cell_scale, int16_outputs=() if kind == "encoder" else (0,))


def cell_state_scale(module, samples: list[tuple]) -> float:
    """The fixed int8 scale of the LSTM cell state: headroom x max|c| / 127 over the float
    module's calibration calls (1.0 for a module without cells)."""
    import torch

    from edgetraj.export.npu_wrappers import NpuCell, track_cell_state

    if not any(isinstance(m, NpuCell) for m in module.modules()):
        return 1.0
    with torch.no_grad(), track_cell_state(module) as absmax:
        for args in samples:
            module(*args)
        return CELL_STATE_HEADROOM * max(absmax(), 1e-3) / 127


def convert(module, kind: str, samples: list[tuple], path: Path, log: Path) -> dict:
    """Calibrate (PT2E) and convert `module` to a full-integer .tflite at `path` (before
    `postprocess`); returns what export.json records about it."""
    import torch

    torch.manual_seed(0)
    with _quiet(log):  # importing litert-torch prints torchao's CUDA-kernel warnings
        import litert_torch
        from litert_torch.quantize.quant_config import QuantConfig
        from torchao.quantization.pt2e.quantize_pt2e import convert_pt2e, prepare_pt2e

        scale = cell_state_scale(module, samples)
        quantizer = _quantizer(kind, scale)
        gm = torch.export.export(module.eval(), samples[0]).module()
        gm = prepare_pt2e(gm, quantizer)
        with torch.no_grad():
            for args in samples:
                gm(*args)
        qm = convert_pt2e(gm, fold_quantize=False)
        edge = litert_torch.convert(qm, samples[0],
                                    quant_config=QuantConfig(pt2e_quantizer=quantizer))
        edge.export(str(path))
    return {"cell_state_scale": scale if kind != "encoder" else None,
            "calibration_calls": len(samples)}


# ---- the flatbuffer rewrite ---------------------------------------------------------------

def postprocess(src: Path, dst: Path, inputs: list[str], outputs: list[str],
                spec_props: dict | None = None) -> None:
    """src .tflite -> dst: integer graph I/O (a QUANTIZE on a float input or a DEQUANTIZE on
    an output is dropped: Vela would run it on the CPU), the contract's I/O names in the
    signature, the 16x8 repair, and the ModelSpec in the metadata."""
    import flatbuffers
    from ai_edge_litert import schema_py_generated as fb

    model = fb.ModelT.InitFromPackedBuf(Path(src).read_bytes(), 0)
    codes = [max(c.builtinCode, c.deprecatedBuiltinCode) for c in model.operatorCodes]
    for sg in model.subgraphs:
        keep = []
        for op in sg.operators:
            code = codes[op.opcodeIndex]
            if code == fb.BuiltinOperator.QUANTIZE and op.inputs[0] in sg.inputs and \
                    sg.tensors[op.inputs[0]].type == fb.TensorType.FLOAT32:
                sg.inputs = [op.outputs[0] if t == op.inputs[0] else t for t in sg.inputs]
            elif code == fb.BuiltinOperator.DEQUANTIZE and op.outputs[0] in sg.outputs:
                sg.outputs = [op.inputs[0] if t == op.outputs[0] else t for t in sg.outputs]
            else:
                keep.append(op)
        sg.operators = keep
    for sig in model.signatureDefs or []:
        sg = model.subgraphs[sig.subgraphIndex]
        # the converter names them args_0, ... and output_0, ... in the module's order
        for maps, tensors, names in ((sig.inputs, sg.inputs, inputs),
                                     (sig.outputs, sg.outputs, outputs)):
            maps.sort(key=lambda m: int(m.name.rsplit(b"_", 1)[-1]))
            for m, t, name in zip(maps, tensors, names, strict=True):
                m.tensorIndex, m.name = t, name.encode()
    repair_16x8_inputs(model)
    if spec_props is not None:
        _set_metadata(model, SPEC_METADATA, json.dumps(spec_props, sort_keys=True).encode())
    b = flatbuffers.Builder(1024)
    b.Finish(model.Pack(b), file_identifier=b"TFL3")
    Path(dst).write_bytes(bytes(b.Output()))


def _set_metadata(model, name: str, data: bytes) -> None:
    from ai_edge_litert import schema_py_generated as fb

    buf = fb.BufferT()
    buf.data = list(data)
    model.buffers.append(buf)
    entry = fb.MetadataT()
    entry.name, entry.buffer = name.encode(), len(model.buffers) - 1
    model.metadata = [m for m in (model.metadata or []) if m.name != name.encode()] + [entry]


def read_spec_props(path: Path) -> dict:
    """The ModelSpec props stored by `postprocess` (empty if there are none)."""
    from edgetraj.budget.tflite import read_metadata

    data = read_metadata(path).get(SPEC_METADATA)
    return json.loads(data.decode()) if data else {}


def repair_16x8_inputs(model) -> int:
    """litert-torch 0.10 drops the int8 -> int16 QUANTIZE in front of a 16x8
    FULLY_CONNECTED while it still scales the bias for the int16 input, so the FC reads int8
    (LiteRT then returns zeros). Put it back: an int16 input tensor with scale = bias scale
    / weight scale (what the converter assumed). Returns how many were repaired."""
    from ai_edge_litert import schema_py_generated as fb

    codes = [max(c.builtinCode, c.deprecatedBuiltinCode) for c in model.operatorCodes]
    fixed = 0
    for sg in model.subgraphs:
        ops = []
        for op in sg.operators:
            if codes[op.opcodeIndex] == fb.BuiltinOperator.FULLY_CONNECTED and \
                    sg.tensors[op.outputs[0]].type == fb.TensorType.INT16 and \
                    sg.tensors[op.inputs[0]].type == fb.TensorType.INT8:
                src, w, bias = (sg.tensors[i] for i in op.inputs[:3])
                t = fb.TensorT()
                t.shape, t.type = list(src.shape), fb.TensorType.INT16
                t.name = (src.name or b"x") + b"_int16"
                t.buffer = 0  # the empty buffer: a run-time tensor
                t.quantization = fb.QuantizationParametersT()
                t.quantization.scale = [float(bias.quantization.scale[0]
                                              / w.quantization.scale[0])]
                t.quantization.zeroPoint = [0]
                sg.tensors.append(t)
                q = fb.OperatorT()
                q.opcodeIndex = _opcode(model, fb.BuiltinOperator.QUANTIZE)
                q.inputs, q.outputs = [op.inputs[0]], [len(sg.tensors) - 1]
                op.inputs = [len(sg.tensors) - 1] + list(op.inputs[1:])
                ops.append(q)
                fixed += 1
            ops.append(op)
        sg.operators = ops
    return fixed


def _opcode(model, builtin: int) -> int:
    from ai_edge_litert import schema_py_generated as fb

    for k, c in enumerate(model.operatorCodes):
        if max(c.builtinCode, c.deprecatedBuiltinCode) == builtin:
            return k
    c = fb.OperatorCodeT()
    c.builtinCode, c.deprecatedBuiltinCode, c.version = builtin, min(builtin, 127), 1
    model.operatorCodes.append(c)
    return len(model.operatorCodes) - 1


# ---- running a .tflite as a session -------------------------------------------------------

class TfliteSession:
    """A .tflite behind the ONNX session interface the export's checks use:
    `run(None, feeds)` with the ONNX files' feeds (uint8 frames, float states, any batch)
    -> float outputs in the contract's order. Inputs are quantized with the file's own
    parameters, outputs dequantized; a batch runs item by item (the file has batch 1)."""

    def __init__(self, path: Path, threads: int = 1):
        from ai_edge_litert.interpreter import Interpreter

        self.interpreter = Interpreter(model_path=str(path), num_threads=threads)
        self.interpreter.allocate_tensors()
        # the signature names the tensors (the contract's names, set by postprocess); the
        # interpreter's own set/invoke/get avoids the signature runner's re-allocation
        runner = self.interpreter.get_signature_runner()
        self.inputs = runner.get_input_details()
        self.outputs = runner.get_output_details()
        # the signature lists names alphabetically; the contract's order is the kind's
        kind = read_spec_props(path).get("edgetraj.kind")
        self.output_names = output_names(kind) if kind else sorted(self.outputs)

    def _one(self, feeds: dict) -> list[np.ndarray]:
        it = self.interpreter
        for k, v in feeds.items():
            it.set_tensor(self.inputs[k]["index"], quantize(np.asarray(v), self.inputs[k]))
        it.invoke()
        return [dequantize(it.get_tensor(self.outputs[k]["index"]), self.outputs[k])
                for k in self.output_names]

    def run(self, names, feeds: dict) -> list[np.ndarray]:
        first = next(iter(feeds))
        shape = tuple(self.inputs[first]["shape"])
        if tuple(np.shape(feeds[first])) == shape:
            return self._one(feeds)
        batch = len(feeds[first])
        outs = [self._one({k: np.asarray(v[b]).reshape(self.inputs[k]["shape"])
                           for k, v in feeds.items()}) for b in range(batch)]
        return [np.concatenate([o[i] for o in outs]) for i in range(len(self.output_names))]


def quantize(a: np.ndarray, detail: dict) -> np.ndarray:
    dtype = detail["dtype"]
    if dtype == np.float32:
        return a.astype(np.float32)
    scale, zp = detail["quantization"]
    info = np.iinfo(dtype)
    return np.clip(np.round(a.astype(np.float64) / scale) + zp, info.min, info.max).astype(dtype)


def dequantize(a: np.ndarray, detail: dict) -> np.ndarray:
    if detail["dtype"] == np.float32:
        return a.astype(np.float32)
    scale, zp = detail["quantization"]
    return ((a.astype(np.float64) - zp) * scale).astype(np.float32)


# ---- the backend --------------------------------------------------------------------------

class TfliteBackend:
    """Full-INT8 TFLite for one Ethos-U device profile (its Vela accelerator, system config
    and memory mode), with the methods the export pipeline calls (backends.OnnxBackend)."""

    suffix = ".tflite"
    precisions = ("int8",)
    audit_key = "vela"

    def __init__(self, device):
        self.device = device

    def export(self, row, path: Path) -> None:
        raise RuntimeError("the TFLite backend writes INT8 files only")

    def quantize(self, row, fp32: Path | None, int8: Path, feeds, work: Path, recipe: dict):
        """Calibrate and convert the row's NPU module on the calibration feeds; returns
        export.json's notes on it (the ModelSpec goes in at `finish`)."""
        work.mkdir(parents=True, exist_ok=True)
        raw = work / f"{int8.stem}.converter.tflite"
        info = convert(row.module, row.kind, _torch_samples(row.kind, feeds), raw,
                       work / "converter.log")
        return {"raw": raw, **info}

    def finish(self, path: Path, spec, model=None) -> dict:
        """Write the ModelSpec into the file's metadata; its export.json "files" entry."""
        raw = model.pop("raw")
        postprocess(raw, path, spec.inputs, spec.outputs, spec.to_props())
        sess = TfliteSession(path)
        io = {k: {"dtype": np.dtype(d["dtype"]).name, "shape": [int(x) for x in d["shape"]],
                  "scale": float(d["quantization"][0]),
                  "zero_point": int(d["quantization"][1])}
              for k, d in {**sess.inputs, **sess.outputs}.items()}
        return {"kind": spec.kind, "precision": spec.precision, "bytes": path.stat().st_size,
                "sha256": hashlib.sha256(path.read_bytes()).hexdigest(), "io": io,
                "quantization": model}

    def session(self, path: Path, threads: int):
        return TfliteSession(path, threads)

    def audit(self, path: Path, work: Path, threads: int) -> dict:
        """Vela's compilation of the file for this device: placement, cycles, time and
        memory (budget.vela.run_vela); Vela's own files are kept beside it."""
        from edgetraj.budget.vela import run_vela

        v = self.device.vela
        out = work / f"vela-{path.stem}"
        rec = run_vela(path, v.accelerator, out, v.system_config, v.memory_mode)
        outputs = []
        for key, suffix in VELA_FILES.items():
            name = path.name.removesuffix(self.suffix) + suffix
            shutil.move(rec["files"][key], path.parent / name)
            outputs.append(name)
        rec["files"] = outputs
        shutil.rmtree(out, ignore_errors=True)
        cpu = rec["cpu_fallbacks"]
        rec["warnings"] = [f"{path.name}: {len(cpu)} op(s) left on the CPU by Vela: "
                           + "; ".join(f"{c['op']} ({c['reason']})" for c in cpu[:5])] \
            if cpu else []
        return rec
