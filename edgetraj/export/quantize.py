"""INT8 post-training quantization of the exported models, and the check that it pays off.

The recipe (`quantize_model`; each choice and what it measured: docs/export.md, "The INT8
recipe"):
- `quant_pre_process` first: without it the LSTM weights are not constants and extra Q/DQ
  nodes appear;
- static QDQ for the convs, calibrated on real frames of the training split (random
  tensors give misleading ranges);
- the fully connected layers dynamic (`fc="dynamic"`, the default: int8 weights, input
  range per call) or static QDQ (`fc="static"`); the trajectory layer stays FP32;
- U8 activations with (per-channel) S8 weights: MLAS's fast U8S8 kernels; `reduce_range`
  (7-bit weights) only where the CPU lacks VNNI, whose absence lets U8S8's 16-bit
  intermediate sums saturate;
- the model input is the uint8 frame itself (`onnx_passes.uint8_input_dq`): nothing float
  runs before the stem's QLinearConv;
- the LSTM: static QDQ never quantizes it; `lstm="dynamic"` (default) makes it a
  DynamicQuantizeLSTM (int8 weights), `lstm="fp32"` keeps it float.

`check_optimized_graph` loads the quantized model the way the runtime does (graph
optimisation ALL) with `optimized_model_filepath` and reports what ORT actually runs: every
conv should be a fused int8 kernel.
"""

from __future__ import annotations

import contextlib
import io
import logging
import platform
from collections import Counter
from pathlib import Path

import numpy as np

from edgetraj.errors import EdgetrajError
from edgetraj.export.onnx_passes import (
    GEMM_CONV_MIN_K,
    GraphIndex,
    gemm_path_convs,
    gemm_to_matmul,
    output_layers,
    recurrent_gemms,
    uint8_input_dq,
)

CALIBRATIONS = ("minmax", "entropy", "percentile")
# Relu and Flatten too: a quantized Relu right after a conv/gemm is removed and its range
# becomes the conv's output range (no DQ -> Q requantize left between them).
OP_TYPES = ["Conv", "Gemm", "MatMul", "Relu", "Flatten"]
# Each choice's recipe, as export.json records it ("why"); what it measured: docs/export.md.
LSTM_CHOICES = {
    "dynamic": "DynamicQuantizeLSTM: int8 weights, activations quantized per call (static QDQ "
               "cannot quantize an LSTM); size, speed and accuracy as measured: "
               "docs/export.md, 'The INT8 recipe'",
    "fp32": "kept FP32 (standard ONNX LSTM, no contrib op): the recurrent state stays exact, "
            "the file is larger; docs/export.md, 'The INT8 recipe'",
}
FC_CHOICES = {
    "dynamic": "fully connected layers as DynamicQuantizeMatMul: int8 weights, input range "
               "measured per call (static 8-bit FC activations cost accuracy where measured: "
               "docs/export.md, 'The INT8 recipe')",
    "static": "fully connected layers static QDQ (QGemm, calibrated ranges)",
}
# The runtime an INT8 file is made for (`export --runtime`) sets the FC and LSTM choices
# unless they are given. OpenVINO runs ORT's DynamicQuantizeMatMul in f32 and
# DynamicQuantizeLSTM on a reference kernel (benchmarks/results/profile_peers-xeon-amx.md),
# so its files are all static QDQ with the LSTM float: faster than OpenVINO's FP32 on an
# AMX host, where the ORT recipe's files are slower than it (docs/export.md, "For OpenVINO").
RUNTIME_RECIPES = {
    "ort": {"fc": "dynamic", "lstm": "dynamic",
            "why": "ONNX Runtime: dynamic FC and LSTM (its fast DynamicQuantize kernels)"},
    "openvino": {"fc": "static", "lstm": "fp32",
                 "why": "OpenVINO: static QDQ FC layers (int8 kernels) and a float LSTM "
                        "(bf16 where AMX is); OpenVINO runs the dynamic contrib ops in f32 "
                        "or on reference kernels (docs/export.md, 'For OpenVINO')"},
}
# CPU flags that decide the int8 recipe (recorded in export.json).
RELEVANT_FLAGS = ("sse4_1", "avx2", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni",
                  "amx_tile", "amx_int8", "amx_bf16", "avx512_bf16", "asimddp", "i8mm")
VNNI_FLAGS = ("avx512_vnni", "avx_vnni", "amx_int8")


def cpu_info(path: str = "/proc/cpuinfo") -> dict:
    """Model name and the int8-relevant flags of this CPU."""
    name, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path(path).read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip().lower()
            if key == "model name" and name in ("", platform.machine(), platform.processor()):
                name = value.strip()
            elif key in ("flags", "features") and not flags:
                flags = set(value.split())
    except OSError:
        pass
    return {"model_name": name, "machine": platform.machine(),
            "flags": sorted(f for f in RELEVANT_FLAGS if f in flags),
            "all_flags": " ".join(sorted(flags))}


def choose_types(cpu: dict, gemm_convs: bool = False) -> dict:
    """Activation / weight types and reduce_range from the CPU's flags; `gemm_convs` asks for
    the AMX-INT8 conv rewrite (`gemm_path_convs`), applied only where the CPU has AMX-INT8."""
    flags = set(cpu["flags"])
    x86 = cpu["machine"].lower() in ("x86_64", "amd64", "i686", "x86")
    if x86:
        vnni = bool(flags & set(VNNI_FLAGS))
        reduce_range = not vnni
        why = ("VNNI present (" + ", ".join(sorted(flags & set(VNNI_FLAGS))) + "): U8S8 "
               "with full 8-bit weights" if vnni else
               "no VNNI: U8S8 via vpmaddubsw can saturate 16-bit sums, so reduce_range "
               "(7-bit weights)")
    else:
        reduce_range = False
        why = "non-x86: U8S8 without reduce_range (ARM dot-product kernels do not saturate)"
    amx = x86 and "amx_int8" in flags
    if gemm_convs and amx:
        gemm_why = (f"asked for, AMX-INT8 present: convs with K >= {GEMM_CONV_MIN_K} take ORT's "
                    "im2col + QGEMM path (weight zero point -1, exact; see "
                    "onnx_passes.gemm_path_convs)")
    elif gemm_convs:
        gemm_why = "asked for, but no AMX-INT8: every conv on ORT's symmetric-weight conv kernel"
    else:
        gemm_why = ("not asked for (the default): every conv on ORT's symmetric-weight conv "
                    "kernel; when the AMX-INT8 QGEMM path pays: docs/export.md, 'Conv kernels'")
    return {"activation_type": "uint8", "weight_type": "int8", "reduce_range": reduce_range,
            "why": why + "; U8 activations with S8 weights: ORT's fast U8S8 kernels "
                   "(docs/export.md, 'The INT8 recipe')",
            "gemm_convs": gemm_convs and amx, "gemm_convs_why": gemm_why}


class ArrayReader:
    """A CalibrationDataReader over in-memory arrays: one dict of inputs per batch, or,
    given a list of feed dicts (the step model: one frame and its state each), those."""

    def __init__(self, inputs: dict[str, np.ndarray] | list[dict], batch: int = 8):
        self.inputs = inputs
        self.batch = batch
        self.n = len(inputs) if isinstance(inputs, list) else len(next(iter(inputs.values())))
        self.pos = 0

    def get_next(self):
        if self.pos >= self.n:
            return None
        if isinstance(self.inputs, list):
            self.pos += 1
            return self.inputs[self.pos - 1]
        sl = slice(self.pos, self.pos + self.batch)
        self.pos += self.batch
        return {k: np.ascontiguousarray(v[sl]) for k, v in self.inputs.items()}

    def rewind(self):
        self.pos = 0


def _reader(inputs, calibration: str, batch: int = 8) -> ArrayReader:
    """The calibration reader. ORT's histogram calibrators (entropy, percentile) stack the
    batches and fail on a shorter last one, so for them the batch is the largest size up
    to `batch` that divides the inputs evenly (MinMax keeps `batch`: its ranges do not
    depend on the batching)."""
    n = len(inputs) if isinstance(inputs, list) else len(next(iter(inputs.values())))
    if calibration != "minmax":
        batch = max(b for b in range(1, batch + 1) if n % b == 0)
    return ArrayReader(inputs, batch)


def _method(calibration: str):
    from onnxruntime.quantization import CalibrationMethod

    if calibration not in CALIBRATIONS:
        raise EdgetrajError(f"--calibration: unknown method {calibration!r} "
                            f"(one of {', '.join(CALIBRATIONS)})")
    return {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
            "percentile": CalibrationMethod.Percentile}[calibration]


def quantize_model(fp32_path: Path, out_path: Path, inputs: dict[str, np.ndarray],
                   work: Path, calibration: str = "minmax", per_channel: bool = True,
                   reduce_range: bool = False, lstm: str = "dynamic", fc: str = "dynamic",
                   gemm_convs: bool = False, activation_type: str = "uint8"):
    """FP32 ONNX file -> INT8 QDQ ONNX ModelProto (also written to `out_path`).
    `activation_type` "int8" is a device profile's s8s8 recipe (export --target)."""
    import onnx
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_dynamic, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if lstm not in LSTM_CHOICES:
        raise EdgetrajError(f"lstm: unknown choice {lstm!r} (one of {', '.join(LSTM_CHOICES)})")
    if fc not in FC_CHOICES:
        raise EdgetrajError(f"fc: unknown choice {fc!r} (one of {', '.join(FC_CHOICES)})")
    work.mkdir(parents=True, exist_ok=True)
    pre = work / f"{fp32_path.stem}.pre.onnx"
    quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=False)
    m = onnx.load(str(pre))
    exclude = output_layers(m)
    # the step model's LSTM cells follow the LSTM choice, never static (their inputs include
    # the recurrent state: a calibrated 8-bit range would compound over the n steps)
    cells = recurrent_gemms(m)
    gemms = [n.name for n in m.graph.node if n.op_type == "Gemm"]
    convert = [g for g in gemms if g not in exclude and g not in cells and fc == "dynamic"]
    convert += cells if lstm == "dynamic" else []
    dynamic_nodes = gemm_to_matmul(m, [g for g in gemms if g not in convert])
    onnx.save(m, str(pre))
    exclude += dynamic_nodes + cells
    qdq = work / f"{fp32_path.stem}.qdq.onnx"
    cache = None
    with contextlib.redirect_stdout(io.StringIO()):  # ORT's calibrators print progress
        if calibration == "entropy":
            cache = _entropy_ranges(pre, inputs, work / f"{fp32_path.stem}.entropy.json")
        quantize_static(
            str(pre), str(qdq), _reader(inputs, calibration), quant_format=QuantFormat.QDQ,
            nodes_to_exclude=exclude,
            op_types_to_quantize=OP_TYPES, per_channel=per_channel, reduce_range=reduce_range,
            activation_type=QuantType.QInt8 if activation_type == "int8" else QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=_method(calibration), calibration_cache_path=cache,
            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True,
                           "CalibMovingAverage": False})
    model = onnx.load(str(qdq))
    if lstm == "dynamic":
        dynamic_nodes += [n.name for n in model.graph.node if n.op_type == "LSTM"]
    if dynamic_nodes:
        dyn = work / f"{fp32_path.stem}.dyn.onnx"
        logging.disable(logging.WARNING)  # "check if the model is already quantized": it is,
        try:                              # on purpose (QDQ convs, now LSTM/FC on top)
            quantize_dynamic(str(qdq), str(dyn), op_types_to_quantize=["LSTM", "MatMul"],
                             nodes_to_quantize=dynamic_nodes, weight_type=QuantType.QInt8,
                             per_channel=False, reduce_range=reduce_range)
        finally:
            logging.disable(logging.NOTSET)
        model = onnx.load(str(dyn))
    uint8_input_dq(model)
    if gemm_convs:
        gemm_path_convs(model)
    onnx.checker.check_model(model)
    onnx.save(model, str(out_path))
    return model


def _entropy_ranges(pre: Path, inputs: dict[str, np.ndarray], cache: Path) -> Path:
    """Entropy calibration with a real search. quantize_static builds its EntropyCalibrater
    with 128 histogram bins for 128 quantized bins, so the only candidate threshold is the
    full range and 'entropy' silently equals MinMax; here the histogram has 2048 bins and
    the ranges go to quantize_static through its calibration cache."""
    from onnxruntime.quantization import CalibrationMethod, create_calibrator
    from onnxruntime.quantization.calibrate import save_tensors_data

    calibrator = create_calibrator(
        pre, OP_TYPES, augmented_model_path=str(cache.with_suffix(".augmented.onnx")),
        calibrate_method=CalibrationMethod.Entropy,
        extra_options={"symmetric": False, "num_bins": 2048, "num_quantized_bins": 128})
    calibrator.collect_data(_reader(inputs, "entropy"))
    save_tensors_data(calibrator.compute_data(), cache)
    return cache


# ---- what ORT actually runs ---------------------------------------------------------------

INT8_CONV_KERNELS = {"QLinearConv", "NhwcQLinearConv"}
FLOAT_COMPUTE = {"Conv", "FusedConv", "NchwcConv", "Gemm", "MatMul", "FusedMatMul", "FusedGemm",
                 "NhwcFusedConv"}
INT8_FUSED = {"QLinearConv", "NhwcQLinearConv", "QGemm", "QLinearMatMul", "MatMulIntegerToFloat",
              "DynamicQuantizeLSTM", "DynamicQuantizeMatMul", "QLinearAdd", "QLinearMul",
              "QLinearGlobalAveragePool", "QLinearAveragePool", "QLinearConcat", "QLinearSigmoid",
              "QLinearLeakyRelu", "QLinearSoftmax"}


def node_counts(model) -> dict[str, int]:
    """Op type -> count (custom domains prefixed, e.g. com.microsoft.QGemm)."""
    c = Counter((f"{n.domain}." if n.domain not in ("", "ai.onnx") else "") + n.op_type
                for n in model.graph.node)
    return dict(sorted(c.items()))


def check_optimized_graph(path: Path, optimized_path: Path, threads: int = 2) -> dict:
    """Build an ORT session (level ALL), save the optimized graph, and report its kernels.

    An int8 model should run every conv as a fused int8 kernel (QLinearConv, NHWC); a
    DequantizeLinear feeding a float compute op means that op runs on a generic float kernel
    with a dequantize in front: slower than FP32, and reported as a warning.
    """
    import onnx

    from edgetraj.runtime.session import make_session

    optimized_path.parent.mkdir(parents=True, exist_ok=True)
    make_session(path, threads=threads, optimized_model_path=optimized_path)
    opt = onnx.load(str(optimized_path))
    producer = GraphIndex(opt.graph).producer
    counts = node_counts(opt)
    base = Counter(n.op_type for n in opt.graph.node)
    warnings, generic, float_ops = [], [], []
    for n in opt.graph.node:
        if n.op_type in FLOAT_COMPUTE:
            # quantized *weights* dequantized in front of a float kernel: meant to be int8
            # but ORT did not fuse it (a float layer by choice has float weights)
            w = producer.get(n.input[1]) if len(n.input) > 1 else None
            if w is not None and w.op_type == "DequantizeLinear":
                generic.append(f"{n.op_type} {n.name}")
            else:
                float_ops.append(f"{n.op_type} {n.name}")
    if generic:
        warnings.append(f"{path.name}: {len(generic)} int8 op(s) left on a generic float "
                        f"kernel behind DequantizeLinear: {', '.join(generic[:5])}")
    float_convs = sum(base[k] for k in ("Conv", "FusedConv", "NchwcConv", "NhwcFusedConv"))
    int8_convs = sum(base[k] for k in INT8_CONV_KERNELS)
    if float_convs:
        warnings.append(f"{path.name}: {float_convs} conv(s) still run in float")
    return {
        "nodes": counts,
        "int8_convs": int8_convs,
        "float_convs": float_convs,
        "all_convs_int8": float_convs == 0 and int8_convs > 0,
        "int8_fused_ops": sum(v for k, v in base.items() if k in INT8_FUSED),
        "quantize_linear": base["QuantizeLinear"],
        "dequantize_linear": base["DequantizeLinear"],
        "generic_int8_ops": generic,
        "float_compute_ops": float_ops,
        "warnings": warnings,
    }
