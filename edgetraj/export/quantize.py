"""INT8 post-training quantization of the exported models, and the check that it pays off.

The recipe (measured before any code was written; see docs/export.md):
- `quant_pre_process` first: without it the LSTM weights are not constants and extra Q/DQ
  nodes appear;
- static QDQ for the convs, calibrated on real frames of the training split (random
  tensors give misleading ranges);
- the fully connected layers: `fc="dynamic"` (default) as DynamicQuantizeMatMul (int8
  weights, input range per call; static 8-bit FC activations cost +1.7 % ADE on Level 2),
  `fc="static"` as QGemm. See FC_CHOICES. The trajectory layer stays FP32;
- U8 activations with (per-channel) S8 weights: MLAS's fast U8S8 kernels. S8 activations
  need `session.qdqisint8allowed=1` and ran 6-12x slower. `reduce_range` (7-bit weights)
  only where the CPU lacks VNNI: without it U8S8 uses vpmaddubsw, whose 16-bit
  intermediate sums can saturate;
- the model input is the uint8 frame itself: the float Cast + QuantizeLinear that static
  quantization puts in front of the stem conv is replaced by a DequantizeLinear of the raw
  uint8 pixels (scale 1, zero point 0: exact), so ORT fuses the stem into a QLinearConv fed
  by the input tensor directly and nothing float runs before it;
- the LSTM: static QDQ never quantizes it; `lstm="dynamic"` (default) makes it a
  DynamicQuantizeLSTM (int8 weights), `lstm="fp32"` keeps it float. See LSTM_CHOICES.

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

CALIBRATIONS = ("minmax", "entropy", "percentile")
# Relu and Flatten too: a quantized Relu right after a conv/gemm is removed and its range
# becomes the conv's output range (no DQ -> Q requantize left between them).
OP_TYPES = ["Conv", "Gemm", "MatMul", "Relu", "Flatten"]
LSTM_CHOICES = {
    "dynamic": "DynamicQuantizeLSTM (int8 weights, activations quantized per call): static QDQ "
               "cannot quantize an LSTM; the LSTM holds ~20 % of the parameters, so this takes "
               "the window file from ~0.40x to ~0.26x of FP32 (goal <= 0.3x) and the temporal "
               "head from ~1.05x to ~0.83x of FP32 time, for no measurable ADE change "
               "(+0.03 % either way on a Level-1 test split); the accuracy gate guards it",
    "fp32": "kept FP32 (standard ONNX LSTM, no contrib op): ~1-2 % of the window's MACs, the "
            "recurrent state stays exact; costs file size (window ~0.40x of FP32)",
}
FC_CHOICES = {
    "dynamic": "fully connected layers as DynamicQuantizeMatMul (int8 weights, input range "
               "measured per call): with static 8-bit activations the encoder's two FC layers "
               "cost +1.7 % test ADE on Level 2, dynamically quantized +0.2-0.3 %",
    "static": "fully connected layers static QDQ (QGemm, calibrated ranges)",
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
                    "quantize.gemm_path_convs)")
    elif gemm_convs:
        gemm_why = "asked for, but no AMX-INT8: every conv on ORT's symmetric-weight VNNI kernel"
    else:
        gemm_why = ("not asked for (the default): every conv on ORT's symmetric-weight VNNI "
                    "kernel; the AMX-INT8 QGEMM path is faster on one thread but slower with "
                    "2 threads and spinning off, the deployed setting (docs/export.md)")
    return {"activation_type": "uint8", "weight_type": "int8", "reduce_range": reduce_range,
            "why": why + "; U8 activations because S8 activations were 6-12x slower in ORT",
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
                   gemm_convs: bool = False):
    """FP32 ONNX file -> INT8 QDQ ONNX ModelProto (also written to `out_path`)."""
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
            str(pre), str(qdq), ArrayReader(inputs), quant_format=QuantFormat.QDQ,
            nodes_to_exclude=exclude,
            op_types_to_quantize=OP_TYPES, per_channel=per_channel, reduce_range=reduce_range,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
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


def gemm_to_matmul(model, skip: list[str]) -> list[str]:
    """Rewrite each Gemm (a torch Linear: transB=1, alpha=beta=1) not in `skip` as
    MatMul(x, W^T) + Add(b), the form ORT's dynamic quantizer understands (it has no Gemm
    handler). Returns the new MatMul node names."""
    from onnx import helper, numpy_helper

    g = model.graph
    inits = {t.name: t for t in g.initializer}
    names = []
    for n in list(g.node):
        if n.op_type != "Gemm" or n.name in skip or n.input[1] not in inits:
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
        if (attrs.get("transA", 0), attrs.get("transB", 0), attrs.get("alpha", 1.0),
                attrs.get("beta", 1.0)) != (0, 1, 1.0, 1.0) or len(n.input) < 3:
            continue
        w = numpy_helper.to_array(inits[n.input[1]])
        wt = numpy_helper.from_array(np.ascontiguousarray(w.T), f"{n.input[1]}_T")
        g.initializer.append(wt)
        mm = helper.make_node("MatMul", [n.input[0], wt.name], [f"{n.output[0]}_mm"],
                              name=f"{n.name}_MatMul")
        add = helper.make_node("Add", [mm.output[0], n.input[2]], [n.output[0]],
                               name=f"{n.name}_Add")
        i = list(g.node).index(n)
        g.node.remove(n)
        g.node.insert(i, add)
        g.node.insert(i, mm)
        names.append(mm.name)
    used = {i for n in g.node for i in n.input}
    for t in [t for t in g.initializer if t.name not in used]:
        g.initializer.remove(t)
    return names


def recurrent_gemms(model) -> list[str]:
    """The Gemm nodes of the step model's LSTM cells (export.CELLS in their names)."""
    return [n.name for n in model.graph.node
            if n.op_type == "Gemm" and "/lstm_cells." in n.name]


def output_layers(model) -> list[str]:
    """The Gemm/MatMul nodes that produce a float graph output (through element-wise or
    shape ops only): the trajectory layer. They stay FP32: quantizing the output to 8 bits
    would put a ~range/255 step on every coordinate, for no speed (a 2H-wide layer)."""
    g = model.graph
    producer = {o: n for n in g.node for o in n.output}
    passthrough = {"Mul", "Add", "Sub", "Div", "Reshape", "Squeeze", "Unsqueeze", "Identity",
                   "Flatten"}
    names, todo, seen = [], [o.name for o in g.output], set()
    while todo:
        t = todo.pop()
        n = producer.get(t)
        if n is None or n.name in seen:
            continue
        seen.add(n.name)
        if n.op_type in ("Gemm", "MatMul"):
            names.append(n.name)
        elif n.op_type in passthrough:
            todo += [i for i in n.input if i in producer]
    return names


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
    calibrator.collect_data(ArrayReader(inputs))
    save_tensors_data(calibrator.compute_data(), cache)
    return cache


# Convs whose weight matrix has at least this many rows (input channels x kernel area) get
# the zero-point rewrite below on CPUs with AMX-INT8.
GEMM_CONV_MIN_K = 512


def gemm_path_convs(model, min_k: int = GEMM_CONV_MIN_K) -> list[str]:
    """Move the big convs from ORT's symmetric-weight int8 conv kernel to its im2col + QGEMM
    path, exactly: int8 weights q with zero point 0 become q - 1 with zero point -1 (the
    dequantized weights are bit-identical).

    ORT runs a QLinearConv whose weight zero points are all 0 on its "ConvSym" kernels
    (AVX512-VNNI here), any other on im2col + MLAS QGEMM, which has AMX-INT8 kernels. Per
    node, INT8 window, 1 thread (profile): the 3x3 convs with K = 576 and 1152 took 224 ->
    122 us and 224 -> 108 us, the K = 288 conv 259 -> 232 us, but the stem (K = 48) 90 ->
    160 us; so only convs with K >= `min_k`. Returns the rewritten weight names.
    """
    from onnx import numpy_helper

    g = model.graph
    inits = {t.name: t for t in g.initializer}
    consumers: dict[str, list] = {}
    for n in g.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    done = []
    for dq in g.node:
        if dq.op_type != "DequantizeLinear" or len(dq.input) < 3 or dq.input[0] not in inits \
                or dq.input[2] not in inits:
            continue
        users = consumers.get(dq.output[0], [])
        if not users or any(u.op_type != "Conv" or u.input[1] != dq.output[0] for u in users):
            continue
        q = numpy_helper.to_array(inits[dq.input[0]])
        zp = numpy_helper.to_array(inits[dq.input[2]])
        if q.dtype != np.int8 or q.ndim != 4 or zp.any() or q.min() < -127 or \
                int(np.prod(q.shape[1:])) < min_k or len(consumers[dq.input[2]]) != 1:
            continue
        inits[dq.input[0]].CopyFrom(numpy_helper.from_array((q - 1).astype(np.int8),
                                                            dq.input[0]))
        inits[dq.input[2]].CopyFrom(numpy_helper.from_array(np.full_like(zp, -1),
                                                            dq.input[2]))
        done.append(dq.input[0])
    return done


def uint8_input_dq(model) -> int:
    """Feed the stem's DequantizeLinear from the raw uint8 input (scale 1, zero point 0).

    Static quantization leaves `uint8 -> Cast(float) -> QuantizeLinear -> DequantizeLinear`
    in front of the stem: a float cast and a float quantize of every pixel. Since the pixel
    values *are* uint8 with scale 1, the DequantizeLinear can read the (transposed/reshaped)
    uint8 tensor directly; ORT then fuses DQ+Conv+Q into a QLinearConv on the input.
    Returns how many such chains were rewritten.
    """
    import onnx
    from onnx import TensorProto, numpy_helper

    g = model.graph
    producer = {o: n for n in g.node for o in n.output}
    consumers: dict[str, list] = {}
    for n in g.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    elem = {vi.name: vi.type.tensor_type.elem_type for vi in
            list(g.input) + list(g.value_info) + list(g.output)}
    inits = {t.name for t in g.initializer}
    rewritten, drop = 0, []
    for q in list(g.node):
        if q.op_type != "QuantizeLinear":
            continue
        cast = producer.get(q.input[0])
        if cast is None or cast.op_type != "Cast" or elem.get(cast.input[0]) != TensorProto.UINT8:
            continue
        if len(consumers.get(cast.output[0], [])) != 1:
            continue  # the float pixels are used elsewhere too: leave the graph alone
        dqs = consumers.get(q.output[0], [])
        if not dqs or any(d.op_type != "DequantizeLinear" for d in dqs):
            continue
        scale, zp = f"{q.output[0]}_u8_scale", f"{q.output[0]}_u8_zero_point"
        if scale not in inits:
            g.initializer.append(numpy_helper.from_array(np.array(1.0, np.float32), scale))
            g.initializer.append(numpy_helper.from_array(np.array(0, np.uint8), zp))
            inits |= {scale, zp}
        for d in dqs:
            d.input[0], d.input[1] = cast.input[0], scale
            if len(d.input) > 2:
                d.input[2] = zp
            else:
                d.input.append(zp)
            for a in list(d.attribute):
                if a.name == "axis":
                    d.attribute.remove(a)
        drop += [q, cast]
        rewritten += 1
    for n in drop:
        g.node.remove(n)
    onnx.checker.check_model(model)
    return rewritten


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
    producer = {o: n for n in opt.graph.node for o in n.output}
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
