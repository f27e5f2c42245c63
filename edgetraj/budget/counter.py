"""Count the work of one inference of an ONNX graph: one small handler per op type.

`HANDLERS` maps an op type to a function `(ctx) -> Cost`, as fvcore does; adding an op is
adding one function. The counting convention (docs/budget.md states it in full):

- core MACs: Conv = Cout*Hout*Wout*(Cin/groups)*Kh*Kw (times batch), Gemm/MatMul = in*out per
  row, LSTM = 4*H*(input+H) per step per layer per direction, GRU 3*H*(input+H), RNN
  H*(input+H). Quantized forms count as their float op (QLinearConv, ConvInteger = Conv;
  QGemm, QLinearMatMul, MatMulInteger, DynamicQuantizeMatMul = Gemm/MatMul;
  DynamicQuantizeLSTM = LSTM).
- elementwise ops, unweighted: bias add 1/output, activations and residual adds 1/element,
  pooling and reductions 1/input element, LSTM/GRU gate arithmetic per step, Q/DQ 1/element,
  other elementwise-type ops (normalisation, softmax, resize, cast) 1/output element; pure
  data movement (reshape, transpose, concat, slice, ...) 0.
- ops = 2*MACs + elementwise, a derived figure.

An op with no handler is an error naming it (or, with allow_unknown, a row marked unknown
and a loud warning): never a silent 0.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import onnx
import onnx.inliner
from onnx import TensorProto, helper

from edgetraj.budget.load import DEFAULT_MAX_BYTES, load_model
from edgetraj.budget.shapes import infer_shapes, shapes_from_onnxruntime, tensor_dims
from edgetraj.errors import EdgetrajError

CONVENTION = (
    "core MACs: Conv = Cout*Hout*Wout*(Cin/groups)*Kh*Kw, Gemm/MatMul = in*out per row, "
    "LSTM = 4*H*(input+H) per step per layer per direction (GRU 3*H*(input+H)); quantized "
    "ops count as their float op; ops = 2*MACs + elementwise (bias add 1/output, "
    "activations and residual adds 1/element, pooling 1/input element, LSTM gate arithmetic "
    "per step, Q/DQ 1/element)")

_DEFAULT_DOMAINS = ("", "ai.onnx", "com.microsoft", "com.microsoft.nchwc")
_EIGHT_BIT = (TensorProto.INT8, TensorProto.UINT8)
_DTYPE_NAMES = {
    TensorProto.FLOAT: "fp32", TensorProto.FLOAT16: "fp16", TensorProto.BFLOAT16: "bf16",
    TensorProto.DOUBLE: "fp64", TensorProto.INT8: "int8", TensorProto.UINT8: "int8",
    TensorProto.INT16: "int16", TensorProto.UINT16: "int16", TensorProto.INT32: "int32",
    TensorProto.INT64: "int64", TensorProto.BOOL: "bool",
}
_FLOATS = (TensorProto.FLOAT, TensorProto.FLOAT16, TensorProto.BFLOAT16, TensorProto.DOUBLE)
# ops that only re-label or copy a tensor: followed when tracing constants and Q/DQ sources
_TRANSPARENT = {"Identity", "Reshape", "Transpose", "Flatten", "Squeeze", "Unsqueeze", "Cast"}
_RANDOM = {"RandomNormal", "RandomUniform", "RandomNormalLike", "RandomUniformLike",
           "Multinomial", "Bernoulli"}
# ops whose output is the input's buffer under another shape (peak memory aliasing)
_VIEWS = {"Identity", "Reshape", "Flatten", "Squeeze", "Unsqueeze", "Dropout"}


def itemsize(elem_type: int) -> int:
    try:
        return onnx.helper.tensor_dtype_to_np_dtype(elem_type).itemsize
    except (KeyError, TypeError, ValueError):
        return 1  # 4-bit and 8-bit float types: round up to a byte, never 0


def precision_bucket(precision: str | None) -> str:
    return precision if precision in ("int8", "fp32") else "other"


class ShapeUnknown(Exception):
    pass


@dataclass
class Cost:
    """What a handler returns for one node."""

    macs: int = 0
    elementwise: int = 0
    kind: str | None = None  # "conv", "matmul", "lstm", "gru", "rnn" for MAC-bearing ops
    canonical: str | None = None  # the float op it counts as (QLinearConv -> Conv)
    precision: str | None = None  # None: decided from the inputs
    param_slots: tuple[int, ...] | None = None  # None: the default rule (see _param_slots)


@dataclass
class NodeCount:
    name: str
    op_type: str  # domain-qualified for non-default domains, e.g. com.microsoft.QGemm
    canonical: str
    precision: str
    macs: int
    elementwise: int
    params: int
    weight_bytes: int
    output_shape: list[int] | None
    output_bytes: int
    kind: str | None = None
    conv_kernel: list[int] | None = None
    unknown: bool = False

    @property
    def ops(self) -> int:
        return 2 * self.macs + self.elementwise


@dataclass
class Count:
    """The work of one inference of one model at one batch size."""

    model: str
    batch: int
    nodes: list[NodeCount]
    weight_bytes: int
    weight_bytes_by_dtype: dict[str, int]
    peak_activation_bytes: int
    peak_at: str
    unknown_ops: list[str] = field(default_factory=list)
    unknown_size_tensors: int = 0
    opset: int = 0
    ort_shapes: int = 0  # tensors whose shapes came from onnxruntime, not onnx's inference

    @property
    def total_macs(self) -> int:
        return sum(n.macs for n in self.nodes)

    @property
    def macs_by_precision(self) -> dict[str, int]:
        out = {"int8": 0, "fp32": 0, "other": 0}
        for n in self.nodes:
            out[precision_bucket(n.precision)] += n.macs
        return out

    @property
    def macs_by_kind(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for n in self.nodes:
            if n.macs:
                out[n.kind or n.canonical] = out.get(n.kind or n.canonical, 0) + n.macs
        return out

    @property
    def int8_coverage(self) -> float:
        total = self.total_macs
        return self.macs_by_precision["int8"] / total if total else 0.0

    @property
    def elementwise_ops(self) -> int:
        return sum(n.elementwise for n in self.nodes)

    @property
    def total_ops(self) -> int:
        return 2 * self.total_macs + self.elementwise_ops

    @property
    def params(self) -> int:
        return sum(n.params for n in self.nodes)

    def summary(self) -> dict:
        byp = self.macs_by_precision
        return {
            "model": self.model, "batch": self.batch, "opset": self.opset,
            "convention": CONVENTION,
            "total_macs": self.total_macs, "int8_macs": byp["int8"], "fp32_macs": byp["fp32"],
            "other_macs": byp["other"], "macs_by_kind": self.macs_by_kind,
            "int8_coverage": self.int8_coverage, "elementwise_ops": self.elementwise_ops,
            "total_ops": self.total_ops, "params": self.params,
            "weight_bytes": self.weight_bytes, "weight_bytes_by_dtype": self.weight_bytes_by_dtype,
            "peak_activation_bytes": self.peak_activation_bytes, "peak_at": self.peak_at,
            "unknown_ops": self.unknown_ops, "unknown_size_tensors": self.unknown_size_tensors,
            "shapes_from_onnxruntime": self.ort_shapes,
        }

    def layers(self) -> list[dict]:
        return [asdict(n) | {"ops": n.ops} for n in self.nodes]


# --- the per-node context handlers see ----------------------------------------------------

class Ctx:
    """One node and what a handler may ask about it: attributes, shapes, types, constness."""

    def __init__(self, node: onnx.NodeProto, graph: _Graph):
        self.node = node
        self.g = graph
        self.attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}

    def attr(self, name, default=None):
        v = self.attrs.get(name, default)
        return v.decode() if isinstance(v, bytes) else v

    def has(self, i: int) -> bool:
        return i < len(self.node.input) and bool(self.node.input[i])

    def shape(self, name: str) -> list[int]:
        dims = self.g.shapes.get(name, (0, None))[1]
        if dims is None:
            raise ShapeUnknown(name)
        return dims

    def in_shape(self, i: int) -> list[int]:
        return self.shape(self.node.input[i])

    def out_shape(self, i: int = 0) -> list[int]:
        return self.shape(self.node.output[i])

    def in_numel(self, i: int = 0) -> int:
        return math.prod(self.in_shape(i))

    def out_numel(self, i: int = 0) -> int:
        return math.prod(self.out_shape(i))

    def in_type(self, i: int) -> int:
        return self.g.shapes.get(self.node.input[i], (0, None))[0]

    def is_const(self, i: int) -> bool:
        return self.has(i) and self.g.is_const(self.node.input[i])

    def source_type(self, i: int) -> int:
        """The type the data of input i really has: the 8-bit type behind a DequantizeLinear
        (through reshapes/transposes), else the input's own type."""
        name = self.node.input[i]
        seen = 0
        while seen < 50:
            prod = self.g.producer.get(name)
            if prod is None:
                break
            if prod.op_type == "DequantizeLinear":
                return self.g.shapes.get(prod.input[0], (0, None))[0]
            if prod.op_type in _TRANSPARENT - {"Cast"} and prod.input:
                name = prod.input[0]
                seen += 1
                continue
            break
        return self.in_type(i)

    def precision_of(self, slots) -> str:
        types = [self.source_type(i) for i in slots if self.has(i)]
        if types and all(t in _EIGHT_BIT for t in types):
            return "int8"
        for t in types:
            if t in _FLOATS:
                return _DTYPE_NAMES[t]
        return _DTYPE_NAMES.get(types[0], "other") if types else "other"


class _Graph:
    def __init__(self, model: onnx.ModelProto, shapes: dict):
        g = model.graph
        self.nodes = list(g.node)
        self.shapes = shapes
        self.inits = {t.name: t for t in g.initializer}
        self.producer = {o: n for n in self.nodes for o in n.output if o}
        self.inputs = [i.name for i in g.input if i.name not in self.inits]
        self.outputs = [o.name for o in g.output]
        self._const: dict[str, bool] = {}
        self._shape: dict[str, bool] = {}
        for n in self.nodes:  # in topological order, so the recursion below stays shallow
            for o in n.output:
                if o:
                    self.is_shape_value(o)

    def is_const(self, name: str) -> bool:
        if name in self._const:
            return self._const[name]
        if name in self.inits:
            res = True
        else:
            prod = self.producer.get(name)
            if prod is None:
                res = False
            elif prod.op_type == "Constant":
                res = True
            elif prod.op_type in _RANDOM or not any(prod.input):
                res = False
            else:  # computed from constants only: folded when the model is loaded
                res = all(self.is_const(i) for i in prod.input if i)
        self._const[name] = res
        return res

    def is_shape_value(self, name: str) -> bool:
        """Computed only from constants and Shape/Size of tensors: shape bookkeeping (the
        runtime knows these values before it runs a kernel), no work per inference."""
        if name in self._shape:
            return self._shape[name]
        prod = self.producer.get(name)
        if self.is_const(name):
            res = True
        elif prod is None or prod.op_type in _RANDOM:
            res = False
        elif prod.op_type in ("Shape", "Size"):
            res = True
        else:
            res = all(self.is_shape_value(i) for i in prod.input if i)
        self._shape[name] = res
        return res


# --- handlers: one per op type ------------------------------------------------------------

Handler = Callable[[Ctx], Cost]
HANDLERS: dict[str, Handler] = {}


def handles(*op_types: str):
    def deco(fn: Handler) -> Handler:
        for op in op_types:
            HANDLERS[op] = fn
        return fn
    return deco


def _conv_macs(ctx: Ctx, w_index: int) -> int:
    w = ctx.in_shape(w_index)  # [Cout, Cin/groups, k...] in every conv flavour here
    return ctx.out_numel() * math.prod(w[1:])


@handles("Conv")
def _conv(ctx):
    if ctx.node.domain == "com.microsoft.nchwc":  # X, W, B, Sum + activation, like FusedConv
        return _fused_conv(ctx)
    bias = ctx.out_numel() if ctx.has(2) else 0
    return Cost(_conv_macs(ctx, 1), bias, "conv", "Conv", None, (1, 2))


@handles("FusedConv")  # com.microsoft: Conv + optional residual Z + activation
def _fused_conv(ctx):
    n = ctx.out_numel()
    ew = n * (ctx.has(2) + ctx.has(3) + bool(ctx.attr("activation")))
    return Cost(_conv_macs(ctx, 1), ew, "conv", "Conv", None, (1, 2))


@handles("NhwcConv")  # com.microsoft: Conv on NHWC data, weights still [Cout, Cin/g, k...]
def _nhwc_conv(ctx):
    bias = ctx.out_numel() if ctx.has(2) else 0
    return Cost(_conv_macs(ctx, 1), bias, "conv", "Conv", None, (1, 2))


@handles("QLinearConv")  # x, x_s, x_zp, w, w_s, w_zp, y_s, y_zp, B
def _qlinear_conv(ctx):
    bias = ctx.out_numel() if ctx.has(8) else 0
    return Cost(_conv_macs(ctx, 3), bias, "conv", "Conv", ctx.precision_of((0, 3)), (3, 8))


@handles("ConvInteger")  # x, w, x_zp, w_zp
def _conv_integer(ctx):
    return Cost(_conv_macs(ctx, 1), 0, "conv", "Conv", ctx.precision_of((0, 1)), (1,))


@handles("ConvTranspose")
def _conv_transpose(ctx):
    w = ctx.in_shape(1)  # [Cin, Cout/groups, k...]: every input pixel scatters a kernel
    macs = ctx.in_numel(0) * math.prod(w[1:])
    bias = ctx.out_numel() if ctx.has(2) else 0
    return Cost(macs, bias, "conv", "ConvTranspose", None, (1, 2))


def _matmul_macs(ctx: Ctx, a: int, b: int, trans_a=False) -> int:
    """Every output element is one dot product over the shared dimension K."""
    sa = ctx.in_shape(a)
    k = sa[-2] if trans_a and len(sa) > 1 else sa[-1]
    return ctx.out_numel() * k


@handles("MatMul")
def _matmul(ctx):
    return Cost(_matmul_macs(ctx, 0, 1), 0, "matmul", "MatMul", None, (0, 1))


@handles("FusedMatMul")  # com.microsoft: MatMul with transposes and alpha
def _fused_matmul(ctx):
    macs = _matmul_macs(ctx, 0, 1, bool(ctx.attr("transA", 0)))
    return Cost(macs, 0, "matmul", "MatMul", None, (0, 1))


@handles("QLinearMatMul")  # a, a_s, a_zp, b, b_s, b_zp, y_s, y_zp
def _qlinear_matmul(ctx):
    return Cost(_matmul_macs(ctx, 0, 3), 0, "matmul", "MatMul", ctx.precision_of((0, 3)),
                (0, 3))


@handles("MatMulInteger", "MatMulIntegerToFloat")  # A, B, a_zp, b_zp (+ scales, bias)
def _matmul_integer(ctx):
    slots = (0, 1, 6) if ctx.node.op_type == "MatMulIntegerToFloat" else (0, 1)
    return Cost(_matmul_macs(ctx, 0, 1), 0, "matmul", "MatMul", ctx.precision_of((0, 1)),
                slots)


@handles("DynamicQuantizeMatMul")  # A (float, quantized on the fly), B (8-bit), b_s, b_zp, bias
def _dynamic_quantize_matmul(ctx):
    n = ctx.out_numel()
    ew = ctx.in_numel(0) + (n if ctx.has(4) else 0)  # quantizing A, then the bias add
    return Cost(_matmul_macs(ctx, 0, 1), ew, "matmul", "MatMul", "int8", (1, 4))


@handles("Gemm", "FusedGemm")
def _gemm(ctx):
    macs = _matmul_macs(ctx, 0, 1, bool(ctx.attr("transA", 0)))
    n = ctx.out_numel()
    ew = (n if ctx.has(2) else 0) + (n if ctx.attr("activation") else 0)
    return Cost(macs, ew, "matmul", "Gemm", None, (0, 1, 2))


@handles("QGemm")  # A, a_s, a_zp, B, b_s, b_zp, C, y_s, y_zp
def _qgemm(ctx):
    macs = _matmul_macs(ctx, 0, 3, bool(ctx.attr("transA", 0)))
    bias = ctx.out_numel() if ctx.has(6) else 0
    return Cost(macs, bias, "matmul", "Gemm", ctx.precision_of((0, 3)), (0, 3, 6))


def _recurrent(ctx: Ctx, gates: int, ew_per_h_bias: int, ew_per_h: int, w_input_dim: int,
               kind: str, canonical: str, precision=None, slots=(1, 2, 3, 7)) -> Cost:
    """MACs = gates*H*(input+H) per step per direction; gate arithmetic per step."""
    x = ctx.in_shape(0)
    layout = ctx.attr("layout", 0)
    seq, batch = (x[1], x[0]) if layout else (x[0], x[1])
    w = ctx.in_shape(1)
    dirs, inp = w[0], w[w_input_dim]
    h = int(ctx.attr("hidden_size"))
    steps = seq * batch * dirs
    macs = steps * gates * h * (inp + h)
    ew = steps * h * (ew_per_h + (ew_per_h_bias if ctx.has(3) else 0))
    if kind == "lstm" and ctx.has(7):  # peepholes: 3 multiplies and 3 adds per unit
        ew += steps * h * 6
    return Cost(macs, ew, kind, canonical, precision, slots)


def _einsum_terms(ctx: Ctx) -> tuple[list[str], str, dict[str, int]]:
    """Operand label strings, output labels and label sizes; '...' becomes one label per
    broadcast dimension (digits, which letters never are)."""
    eq = ctx.attr("equation").replace(" ", "")
    lhs, _, rhs = eq.partition("->")
    terms = lhs.split(",")
    sizes: dict[str, int] = {}
    out_terms = []
    n_ell = max([len(ctx.in_shape(k)) - (len(t) - 3) for k, t in enumerate(terms)
                 if "..." in t] or [0])
    for k, t in enumerate(terms):
        shape = ctx.in_shape(k)
        if "..." in t:  # broadcast dimensions align from the right
            n = len(shape) - (len(t) - 3)
            t = t.replace("...", "".join(str(d) for d in range(n_ell - n, n_ell)))
        for label, d in zip(t, shape, strict=True):
            sizes[label] = max(sizes.get(label, 1), d)
        out_terms.append(t)
    if not rhs and "->" not in eq:  # implicit output: labels seen once, in order
        rhs = "".join(sorted(c for c in sizes if lhs.count(c) == 1 and c.isalpha()))
        rhs = "".join(str(d) for d in range(n_ell)) + rhs
    rhs = rhs.replace("...", "".join(str(d) for d in range(n_ell)))
    return out_terms, rhs, sizes


@handles("Einsum")  # contracted pairwise left to right: each step multiplies every label
def _einsum(ctx):
    terms, rhs, sizes = _einsum_terms(ctx)
    if len(terms) == 1:  # a transpose, diagonal or reduction: no multiplies
        return Cost(0, math.prod(ctx.in_shape(0)), None, "Einsum", None, ())
    macs, acc = 0, terms[0]
    for k in range(1, len(terms)):
        later = set(rhs).union(*terms[k + 1:])
        labels = set(acc) | set(terms[k])
        macs += math.prod(sizes[c] for c in labels)
        acc = "".join(c for c in sorted(labels) if c in later)
    return Cost(macs, 0, "matmul", "MatMul", None, tuple(range(len(terms))))


# LSTM per step and unit: 4 adds of W*x + R*h, 8 bias adds (Wb + Rb), 4 activations
# (3 sigmoid + tanh), c = f*c + i*g (3), h = o*tanh(c) (2): 13 + 8 with biases.
@handles("LSTM")  # X [seq, batch, in], W [dirs, 4H, in], R [dirs, 4H, H], B [dirs, 8H]
def _lstm(ctx):
    return _recurrent(ctx, 4, 8, 13, 2, "lstm", "LSTM",
                      ctx.precision_of((0, 1, 2)))


@handles("DynamicQuantizeLSTM")  # com.microsoft: W [dirs, in, 4H], R [dirs, H, 4H]
def _dq_lstm(ctx):
    lstm = _recurrent(ctx, 4, 8, 13, 1, "lstm", "LSTM", "int8", (1, 2, 3, 7))
    lstm.elementwise += ctx.in_numel(0)  # quantizing the input on the fly
    return lstm


# GRU per step and unit: 3 adds of W*x + R*h, 6 bias adds, 3 activations, the reset-gate
# multiply (1), h = (1-z)*n + z*h (3): 10 + 6 with biases.
@handles("GRU")
def _gru(ctx):
    return _recurrent(ctx, 3, 6, 10, 2, "gru", "GRU", ctx.precision_of((0, 1, 2)),
                      (1, 2, 3))


# RNN per step and unit: 1 add of W*x + R*h, 2 bias adds, 1 activation.
@handles("RNN")
def _rnn(ctx):
    return _recurrent(ctx, 1, 2, 2, 2, "rnn", "RNN", ctx.precision_of((0, 1, 2)),
                      (1, 2, 3))


_ELEMENTWISE = (
    # activations
    "Relu", "LeakyRelu", "PRelu", "Sigmoid", "HardSigmoid", "HardSwish", "Tanh", "Clip",
    "Elu", "Selu", "Celu", "Softplus", "Softsign", "Gelu", "FastGelu", "QuickGelu", "Mish",
    "ThresholdedRelu", "Shrink", "Erf", "Exp", "Log", "Sqrt", "Reciprocal", "Neg", "Abs",
    "Sign", "Floor", "Ceil", "Round", "Sin", "Cos", "Not", "IsNaN", "IsInf",
    # binary (residual adds, scaling)
    "Add", "Sub", "Mul", "Div", "Pow", "Max", "Min", "Mean", "Sum", "Mod", "Where",
    "Equal", "Less", "LessOrEqual", "Greater", "GreaterOrEqual", "And", "Or", "Xor",
    "BitShift", "BiasGelu",
    # other elementwise-type: normalisation, softmax, resampling, conversion
    "BatchNormalization", "InstanceNormalization", "LayerNormalization",
    "SimplifiedLayerNormalization", "SkipLayerNormalization", "LpNormalization",
    "GroupNormalization", "LRN", "Softmax", "LogSoftmax", "Hardmax", "Resize", "Upsample",
    "Cast", "CastLike", "QuantizeLinear", "DequantizeLinear", "DynamicQuantizeLinear",
    "QLinearAdd", "QLinearMul", "QLinearSigmoid", "QLinearLeakyRelu", "QLinearSoftmax",
)
_CANONICAL = {"QLinearAdd": "Add", "QLinearMul": "Mul", "QLinearSigmoid": "Sigmoid",
              "QLinearLeakyRelu": "LeakyRelu", "QLinearSoftmax": "Softmax",
              "QLinearAveragePool": "AveragePool", "QLinearGlobalAveragePool":
              "GlobalAveragePool", "QLinearConcat": "Concat", "NhwcMaxPool": "MaxPool",
              "CastLike": "Cast", "Upsample": "Resize"}
# inputs that are never parameters: Q/DQ scales and zero points, BN running statistics
_META_SLOTS = {"QuantizeLinear": (1, 2), "DequantizeLinear": (1, 2),
               "BatchNormalization": (3, 4), "QLinearAdd": (1, 2, 4, 5, 6, 7),
               "QLinearMul": (1, 2, 4, 5, 6, 7)}


@handles(*_ELEMENTWISE)
def _elementwise(ctx):
    op = ctx.node.op_type
    canonical = _CANONICAL.get(op, op)
    precision = None
    if op.startswith("QLinear") or op in ("QuantizeLinear", "DequantizeLinear"):
        precision = "int8"
    meta = _META_SLOTS.get(op, ())
    slots = tuple(i for i in range(len(ctx.node.input)) if i not in meta)
    if op == "BatchNormalization":
        slots = (1, 2)  # scale and bias are parameters; mean and var are statistics
        return Cost(0, ctx.out_numel(), None, canonical, precision, slots)
    return Cost(0, ctx.out_numel(), None, canonical, precision,
                None if op not in _META_SLOTS else slots)


_POOLS = ("MaxPool", "AveragePool", "GlobalAveragePool", "GlobalMaxPool", "LpPool",
          "GlobalLpPool", "ReduceMean", "ReduceSum", "ReduceMax", "ReduceMin", "ReduceProd",
          "ReduceL1", "ReduceL2", "ReduceLogSum", "ReduceLogSumExp", "ReduceSumSquare",
          "ArgMax", "ArgMin", "QLinearAveragePool", "QLinearGlobalAveragePool", "NhwcMaxPool",
          "MaxRoiPool", "CumSum")


@handles(*_POOLS)
def _pool(ctx):
    op = ctx.node.op_type
    precision = "int8" if op.startswith("QLinear") else None
    return Cost(0, ctx.in_numel(0), None, _CANONICAL.get(op, op), precision, ())


_DATA_MOVEMENT = (
    "Reshape", "Flatten", "Squeeze", "Unsqueeze", "Transpose", "Concat", "Split", "Slice",
    "Identity", "Shape", "Size", "Constant", "ConstantOfShape", "Expand", "Tile", "Pad",
    "Range", "DepthToSpace", "SpaceToDepth", "Dropout", "QLinearConcat", "GatherElements",
    "GatherND", "ScatterND", "ScatterElements", "NonZero", "OneHot", "Trilu", "EyeLike",
    "ReorderInput", "ReorderOutput", "SequenceConstruct", "SplitToSequence", "ConcatFromSequence", "Compress", "ReverseSequence",
)


@handles(*_DATA_MOVEMENT)
def _data_movement(ctx):
    op = ctx.node.op_type
    return Cost(0, 0, None, _CANONICAL.get(op, op), None, ())


@handles("Gather")  # an embedding lookup: the table (input 0) is a parameter when constant
def _gather(ctx):
    return Cost(0, 0, None, "Gather", None, (0,) if ctx.is_const(0) else ())


@handles("TopK")
def _topk(ctx):
    return Cost(0, ctx.in_numel(0), None, "TopK", None, ())


# --- putting it together ------------------------------------------------------------------

_MAC_OPS = {"Conv", "ConvTranspose", "MatMul", "Gemm", "QLinearConv", "QLinearMatMul",
            "ConvInteger", "MatMulInteger", "MatMulIntegerToFloat", "DynamicQuantizeMatMul",
            "QGemm", "FusedConv", "FusedGemm", "FusedMatMul", "NhwcConv"}
_BIAS_PATH = {"DequantizeLinear", "QuantizeLinear", "Identity", "Reshape", "Flatten", "Squeeze",
              "Unsqueeze", "Transpose", "Cast"}


def _after_mac_op(g: _Graph, name: str) -> bool:
    """Does tensor `name` come straight from a MAC op (through Q/DQ, casts, reshapes, and
    the dynamic-quantization rescale Mul whose inputs are all computed)?"""
    for _ in range(20):
        prod = g.producer.get(name)
        if prod is None:
            return False
        if prod.op_type in _MAC_OPS:
            return True
        if prod.op_type == "Mul" and not any(g.is_const(i) for i in prod.input if i):
            name = prod.input[0]
        elif prod.op_type in _BIAS_PATH and prod.input:
            name = prod.input[0]
        else:
            return False
    return False


def _param_slots(ctx: Ctx, cost: Cost) -> tuple[int, ...]:
    """Default rule for elementwise ops: the constant float input of an Add/Sub that follows
    a MAC op is its bias, a parameter (Linear on a 3-D input exports as MatMul + Add). Other
    constants (input normalisation, output de-normalisation, clip bounds, shapes) are
    constants, not parameters: torch holds them as buffers."""
    if cost.param_slots is not None:
        return cost.param_slots
    node = ctx.node
    if node.op_type == "PRelu":
        return (1,)
    if node.op_type not in ("Add", "Sub"):
        return ()
    data = [i for i in node.input if i and not ctx.g.is_const(i)]
    if not data or not any(_after_mac_op(ctx.g, t) for t in data):
        return ()
    out = []
    for i in range(len(node.input)):
        et, dims = ctx.g.shapes.get(node.input[i], (0, None))
        if ctx.is_const(i) and et in _FLOATS and dims is not None and math.prod(dims) > 1:
            out.append(i)
    return tuple(out)


def _weight_bytes(model: onnx.ModelProto) -> tuple[int, dict[str, int]]:
    """Bytes of every stored tensor (initializers and Constant values): what flash holds."""
    by: dict[str, int] = {}

    def add(t: TensorProto):
        name = _DTYPE_NAMES.get(t.data_type, TensorProto.DataType.Name(t.data_type).lower())
        by[name] = by.get(name, 0) + math.prod(tensor_dims(t)) * itemsize(t.data_type)

    for t in model.graph.initializer:
        add(t)
    for n in model.graph.node:
        if n.op_type == "Constant":
            for a in n.attribute:
                if a.type == onnx.AttributeProto.TENSOR:
                    add(a.t)
    return sum(by.values()), dict(sorted(by.items()))


def _peak_activation(g: _Graph) -> tuple[int, str, int]:
    """Peak bytes of live activations over the topological order, and where it happens.

    A tensor lives from the step that produces it (graph inputs: from the start) to its last
    consumer (graph outputs: to the end). Views (Reshape, Squeeze, ...) share their input's
    buffer; Q/DQ pairs are taken as fused, as on an int8 device, so a tensor is stored in its
    quantized form; constants (weights and their DequantizeLinear) are not activations.
    """
    parent: dict[str, str] = {}

    def root(t):
        while t in parent:
            t = parent[t]
        return t

    consumers: dict[str, list[int]] = {}
    for i, n in enumerate(g.nodes):
        for t in n.input:
            if t:
                consumers.setdefault(t, []).append(i)
    for n in g.nodes:
        if not n.input or not n.input[0] or not n.output or g.is_const(n.output[0]):
            continue
        src = n.input[0]
        if n.op_type in _VIEWS or n.op_type == "DequantizeLinear":
            parent[n.output[0]] = root(src)
        elif n.op_type == "QuantizeLinear" and all(
                g.nodes[c].op_type == "QuantizeLinear" for c in consumers.get(src, [])):
            parent[n.output[0]] = root(src)
    size: dict[str, int] = {}
    birth: dict[str, int] = {}
    death: dict[str, int] = {}
    unknown = 0
    end = len(g.nodes)
    tensors = [(t, -1) for t in g.inputs] + [
        (o, i) for i, n in enumerate(g.nodes) for o in n.output if o]
    for t, step in tensors:
        if g.is_const(t):
            continue
        et, dims = g.shapes.get(t, (0, None))
        r = root(t)
        if dims is None:
            unknown += 1
            nbytes = 0
        else:
            nbytes = math.prod(dims) * itemsize(et)
        size[r] = nbytes if r not in size else min(size[r], nbytes)
        birth[r] = min(birth.get(r, step), step)
        last = max(consumers.get(t, [step]))
        if t in g.outputs:
            last = end
        death[r] = max(death.get(r, last), last)
    delta = [0] * (end + 2)
    for r, b in birth.items():
        delta[max(b, 0)] += size[r]
        delta[min(death[r], end) + 1] -= size[r]
    peak, live, at = 0, 0, 0
    for i in range(end + 1):
        live += delta[i]
        if live > peak:
            peak, at = live, i
    where = (g.nodes[at].name or g.nodes[at].op_type) if at < end else "graph outputs"
    return peak, where, unknown


def count_graph(model: onnx.ModelProto, shapes: dict, name: str = "model", batch: int = 1,
                allow_unknown: bool = False) -> Count:
    g = _Graph(model, shapes)
    rows = []
    unknown_ops = []
    for k, node in enumerate(g.nodes):
        label = node.name or f"{node.op_type}_{k}"
        domain = node.domain or ""
        op = node.op_type if domain in ("", "ai.onnx") else f"{domain}.{node.op_type}"
        ctx = Ctx(node, g)
        handler = HANDLERS.get(node.op_type) if domain in _DEFAULT_DOMAINS else None
        if handler is None:
            msg = (f"{name}: node {label!r}: operator {op} has no counting handler"
                   + (" (control flow: its body cannot be counted statically)"
                      if node.op_type in ("If", "Loop", "Scan") else ""))
            if not allow_unknown:
                raise EdgetrajError(msg + "; pass --allow-unknown to count it as unknown")
            warnings.warn(f"UNKNOWN OP, NOT COUNTED: {msg}", stacklevel=2)
            unknown_ops.append(op)
            rows.append(NodeCount(label, op, node.op_type, "other", 0, 0, 0, 0, None, 0,
                                  unknown=True))
            continue
        if node.output and all(g.is_shape_value(o) for o in node.output if o):
            # computed from constants only (a weight's DequantizeLinear, an exporter's
            # Concat of LSTM gate weights) or shape bookkeeping (Shape -> Gather -> Concat):
            # no work per inference; weights count as parameters where they are used
            rows.append(NodeCount(label, op, _CANONICAL.get(node.op_type, node.op_type),
                                  "const", 0, 0, 0, 0, None, 0))
            continue
        try:
            cost = handler(ctx)
        except ShapeUnknown as e:
            e.args = (e.args[0], label, op)
            raise
        precision = cost.precision
        if precision is None:
            data_slots = (0, 1) if cost.kind else tuple(
                i for i in range(len(node.input)) if not ctx.is_const(i))[:2] or (0,)
            precision = ctx.precision_of(data_slots) if node.input else "other"
        params = 0
        pbytes = 0
        for i in _param_slots(ctx, cost):
            if ctx.is_const(i):
                et, dims = g.shapes.get(node.input[i], (0, None))
                if dims is None:
                    continue
                n = math.prod(dims)
                params += n
                pbytes += n * itemsize(ctx.source_type(i))
        out_shape = g.shapes.get(node.output[0], (0, None))[1] if node.output else None
        out_bytes = 0
        for o in node.output:
            et, dims = g.shapes.get(o, (0, None)) if o else (0, None)
            if dims is not None and not g.is_const(o):
                out_bytes += math.prod(dims) * itemsize(et)
        kernel = None
        if cost.kind == "conv":
            w_index = 3 if node.op_type == "QLinearConv" else 1
            kernel = ctx.in_shape(w_index)[2:]
        rows.append(NodeCount(label, op, cost.canonical or node.op_type, precision, cost.macs,
                              cost.elementwise, params, pbytes, out_shape, out_bytes,
                              cost.kind, kernel))
    wbytes, wby = _weight_bytes(model)
    peak, at, unknown_sizes = _peak_activation(g)
    opset = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 0)
    return Count(name, batch, rows, wbytes, wby, peak, at, unknown_ops, unknown_sizes, opset)


def _effective_batch(model: onnx.ModelProto, shapes: dict, batch: int) -> int:
    """The requested batch, or the model's own when its batch is fixed at export."""
    inits = {t.name for t in model.graph.initializer}
    first = None
    for i in model.graph.input:
        if i.name in inits or not i.type.tensor_type.shape.dim:
            continue
        d = i.type.tensor_type.shape.dim[0]
        if not (d.HasField("dim_value") and d.dim_value > 0):
            return batch  # a free batch dimension: set to the requested batch
        if first is None:
            first = shapes.get(i.name, (0, None))[1]
    return first[0] if first else batch


def count_model(path: str | os.PathLike, batch: int = 1, dims: dict[str, int] | None = None,
                allow_unknown: bool = False, max_bytes: int = DEFAULT_MAX_BYTES) -> Count:
    """Count one inference of the ONNX model at `path` at batch size `batch`."""
    model = load_model(path, max_bytes)
    try:
        model = onnx.inliner.inline_local_functions(model) if model.functions else model
    except Exception as e:  # a malformed function body
        raise EdgetrajError(f"{path}: cannot inline its local functions: {e}") from None
    shapes = infer_shapes(path, model, batch, dims)
    batch = _effective_batch(model, shapes, batch)
    try:
        return count_graph(model, shapes, str(Path(path)), batch, allow_unknown)
    except ShapeUnknown:
        pass
    # onnx could not infer a shape the count needs: ask onnxruntime (it knows contrib ops)
    extra = {k: v for k, v in shapes_from_onnxruntime(path, model, batch, dims, max_bytes)
             .items() if shapes.get(k, (0, None))[1] is None}
    merged = shapes | extra
    try:
        count = count_graph(model, merged, str(Path(path)), batch, allow_unknown)
    except ShapeUnknown as e:
        tensor, label, op = e.args
        raise EdgetrajError(
            f"{path}: node {label!r} ({op}): the shape of tensor {tensor!r} could not be "
            "inferred (by onnx or onnxruntime); check the input shapes (--batch, --dim)"
        ) from None
    count.ort_shapes = len(extra)
    return count
