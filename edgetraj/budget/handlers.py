"""One small counting function per op type, fvcore-style: `HANDLERS` maps an op type to a
function `(ctx: Ctx) -> Cost`. Adding an op is adding one function here; a caller can add or
override one with `register_handler` or `count_model(..., handlers={...})`.

Keys are bare op types for the default domains ("", ai.onnx, com.microsoft and its nchwc
layouts: "QGemm" serves com.microsoft.QGemm), or domain-qualified for any other domain
("acme.ops.Frobnicate", as the unknown-op error names it). The rules themselves are in
docs/budget.md, Counting convention.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

from edgetraj.budget.costs import Cost
from edgetraj.budget.graph import Ctx
from edgetraj.errors import EdgetrajError

Handler = Callable[[Ctx], Cost]
HANDLERS: dict[str, Handler] = {}


def handles(*op_types: str):
    """Decorator: register the function below for the built-in `op_types`."""
    def deco(fn: Handler) -> Handler:
        for op in op_types:
            HANDLERS[op] = fn
        return fn
    return deco


def check_handlers(handlers: Mapping[str, Handler]) -> None:
    for op, fn in handlers.items():
        if not isinstance(op, str) or not op:
            raise EdgetrajError(f"handlers: {op!r} is not an op type name")
        if not callable(fn):
            raise EdgetrajError(f"handlers[{op!r}]: not a function (got {type(fn).__name__})")


def register_handler(op_type: str, handler: Handler) -> Handler:
    """Count `op_type` with `handler` in every later count, replacing a built-in handler of
    the same name. Returns the handler (so it can be used as a decorator's body)."""
    check_handlers({op_type: handler})
    HANDLERS[op_type] = handler
    return handler


# --- convolutions -----------------------------------------------------------------------

def _conv_cost(ctx: Ctx, w_index: int, elementwise: int, precision: str | None,
          param_slots: tuple[int, ...]) -> Cost:
    """Every conv flavour here has weights [Cout, Cin/groups, k...]."""
    w = ctx.in_shape(w_index)
    return Cost(macs=ctx.out_numel() * math.prod(w[1:]), elementwise=elementwise, kind="conv",
                canonical="Conv", precision=precision, param_slots=param_slots,
                conv_kernel=w[2:])


def _bias(ctx: Ctx, slot: int) -> int:
    """A bias add: one per output element when the bias input is given."""
    return ctx.out_numel() if ctx.has(slot) else 0


@handles("Conv")
def conv(ctx):
    if ctx.node.domain == "com.microsoft.nchwc":  # X, W, B, Sum + activation, like FusedConv
        return fused_conv(ctx)
    return _conv_cost(ctx, 1, _bias(ctx, 2), None, (1, 2))


@handles("FusedConv")  # com.microsoft: Conv + optional residual Z + activation
def fused_conv(ctx):
    ew = ctx.out_numel() * (ctx.has(2) + ctx.has(3) + bool(ctx.attr("activation")))
    return _conv_cost(ctx, 1, ew, None, (1, 2))


@handles("NhwcConv")  # com.microsoft: Conv on NHWC data, weights still [Cout, Cin/g, k...]
def nhwc_conv(ctx):
    return _conv_cost(ctx, 1, _bias(ctx, 2), None, (1, 2))


@handles("QLinearConv")  # x, x_s, x_zp, w, w_s, w_zp, y_s, y_zp, B
def qlinear_conv(ctx):
    return _conv_cost(ctx, 3, _bias(ctx, 8), ctx.precision_of((0, 3)), (3, 8))


@handles("ConvInteger")  # x, w, x_zp, w_zp
def conv_integer(ctx):
    return _conv_cost(ctx, 1, 0, ctx.precision_of((0, 1)), (1,))


@handles("ConvTranspose")
def conv_transpose(ctx):
    w = ctx.in_shape(1)  # [Cin, Cout/groups, k...]: every input pixel scatters a kernel
    return Cost(macs=ctx.in_numel(0) * math.prod(w[1:]), elementwise=_bias(ctx, 2),
                kind="conv", canonical="ConvTranspose", param_slots=(1, 2), conv_kernel=w[2:])


# --- matrix products --------------------------------------------------------------------

def _matmul_macs(ctx: Ctx, a: int, trans_a=False) -> int:
    """Every output element is one dot product over the shared dimension K of input a."""
    sa = ctx.in_shape(a)
    k = sa[-2] if trans_a and len(sa) > 1 else sa[-1]
    return ctx.out_numel() * k


def _matmul_cost(ctx: Ctx, canonical: str, param_slots: tuple[int, ...], elementwise: int = 0,
            precision: str | None = None, trans_a: bool = False) -> Cost:
    return Cost(macs=_matmul_macs(ctx, 0, trans_a), elementwise=elementwise, kind="matmul",
                canonical=canonical, precision=precision, param_slots=param_slots)


@handles("MatMul")
def matmul(ctx):
    return _matmul_cost(ctx, "MatMul", (0, 1))


@handles("FusedMatMul")  # com.microsoft: MatMul with transposes and alpha
def fused_matmul(ctx):
    return _matmul_cost(ctx, "MatMul", (0, 1), trans_a=bool(ctx.attr("transA", 0)))


@handles("QLinearMatMul")  # a, a_s, a_zp, b, b_s, b_zp, y_s, y_zp
def qlinear_matmul(ctx):
    return _matmul_cost(ctx, "MatMul", (0, 3), precision=ctx.precision_of((0, 3)))


@handles("MatMulInteger", "MatMulIntegerToFloat")  # A, B, a_zp, b_zp (+ scales, bias)
def matmul_integer(ctx):
    slots = (0, 1, 6) if ctx.node.op_type == "MatMulIntegerToFloat" else (0, 1)
    return _matmul_cost(ctx, "MatMul", slots, precision=ctx.precision_of((0, 1)))


@handles("DynamicQuantizeMatMul")  # A (float, quantized on the fly), B (8-bit), b_s, b_zp, bias
def dynamic_quantize_matmul(ctx):
    ew = ctx.in_numel(0) + _bias(ctx, 4)  # quantizing A, then the bias add
    return _matmul_cost(ctx, "MatMul", (1, 4), ew, "int8")


@handles("Gemm", "FusedGemm")
def gemm(ctx):
    ew = _bias(ctx, 2) + (ctx.out_numel() if ctx.attr("activation") else 0)
    return _matmul_cost(ctx, "Gemm", (0, 1, 2), ew, trans_a=bool(ctx.attr("transA", 0)))


@handles("QGemm")  # A, a_s, a_zp, B, b_s, b_zp, C, y_s, y_zp
def qgemm(ctx):
    return _matmul_cost(ctx, "Gemm", (0, 3, 6), _bias(ctx, 6), ctx.precision_of((0, 3)),
                   bool(ctx.attr("transA", 0)))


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
def einsum(ctx):
    terms, rhs, sizes = _einsum_terms(ctx)
    if len(terms) == 1:  # a transpose, diagonal or reduction: no multiplies
        return Cost(elementwise=math.prod(ctx.in_shape(0)), canonical="Einsum", param_slots=())
    macs, acc = 0, terms[0]
    for k in range(1, len(terms)):
        later = set(rhs).union(*terms[k + 1:])
        labels = set(acc) | set(terms[k])
        macs += math.prod(sizes[c] for c in labels)
        acc = "".join(c for c in sorted(labels) if c in later)
    return Cost(macs=macs, kind="matmul", canonical="MatMul",
                param_slots=tuple(range(len(terms))))


# --- recurrent layers -------------------------------------------------------------------

def _recurrent(ctx: Ctx, gates: int, ew_per_h_bias: int, ew_per_h: int, w_input_dim: int,
               kind: str, canonical: str, precision: str,
               param_slots: tuple[int, ...] = (1, 2, 3, 7)) -> Cost:
    """MACs = gates*H*(input+H) per step per direction; gate arithmetic per step."""
    x = ctx.in_shape(0)
    seq, batch = (x[1], x[0]) if ctx.attr("layout", 0) else (x[0], x[1])
    w = ctx.in_shape(1)
    dirs, inp = w[0], w[w_input_dim]
    h = int(ctx.attr("hidden_size"))
    steps = seq * batch * dirs
    ew = steps * h * (ew_per_h + (ew_per_h_bias if ctx.has(3) else 0))
    if kind == "lstm" and ctx.has(7):  # peepholes: 3 multiplies and 3 adds per unit
        ew += steps * h * 6
    return Cost(macs=steps * gates * h * (inp + h), elementwise=ew, kind=kind,
                canonical=canonical, precision=precision, param_slots=param_slots)


# LSTM per step and unit: 4 adds of W*x + R*h, 8 bias adds (Wb + Rb), 4 activations
# (3 sigmoid + tanh), c = f*c + i*g (3), h = o*tanh(c) (2): 13 + 8 with biases.
@handles("LSTM")  # X [seq, batch, in], W [dirs, 4H, in], R [dirs, 4H, H], B [dirs, 8H]
def lstm(ctx):
    return _recurrent(ctx, 4, 8, 13, 2, "lstm", "LSTM", ctx.precision_of((0, 1, 2)))


@handles("DynamicQuantizeLSTM")  # com.microsoft: W [dirs, in, 4H], R [dirs, H, 4H]
def dynamic_quantize_lstm(ctx):
    cost = _recurrent(ctx, 4, 8, 13, 1, "lstm", "LSTM", "int8")
    cost.elementwise += ctx.in_numel(0)  # quantizing the input on the fly
    return cost


# GRU per step and unit: 3 adds of W*x + R*h, 6 bias adds, 3 activations, the reset-gate
# multiply (1), h = (1-z)*n + z*h (3): 10 + 6 with biases.
@handles("GRU")
def gru(ctx):
    return _recurrent(ctx, 3, 6, 10, 2, "gru", "GRU", ctx.precision_of((0, 1, 2)), (1, 2, 3))


# RNN per step and unit: 1 add of W*x + R*h, 2 bias adds, 1 activation.
@handles("RNN")
def rnn(ctx):
    return _recurrent(ctx, 1, 2, 2, 2, "rnn", "RNN", ctx.precision_of((0, 1, 2)), (1, 2, 3))


# --- elementwise, pooling, data movement ------------------------------------------------

ELEMENTWISE = (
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
POOLS = ("MaxPool", "AveragePool", "GlobalAveragePool", "GlobalMaxPool", "LpPool",
         "GlobalLpPool", "ReduceMean", "ReduceSum", "ReduceMax", "ReduceMin", "ReduceProd",
         "ReduceL1", "ReduceL2", "ReduceLogSum", "ReduceLogSumExp", "ReduceSumSquare",
         "ArgMax", "ArgMin", "QLinearAveragePool", "QLinearGlobalAveragePool", "NhwcMaxPool",
         "MaxRoiPool", "CumSum")
DATA_MOVEMENT = (
    "Reshape", "Flatten", "Squeeze", "Unsqueeze", "Transpose", "Concat", "Split", "Slice",
    "Identity", "Shape", "Size", "Constant", "ConstantOfShape", "Expand", "Tile", "Pad",
    "Range", "DepthToSpace", "SpaceToDepth", "Dropout", "QLinearConcat", "GatherElements",
    "GatherND", "ScatterND", "ScatterElements", "NonZero", "OneHot", "Trilu", "EyeLike",
    "ReorderInput", "ReorderOutput", "SequenceConstruct", "SplitToSequence",
    "ConcatFromSequence", "Compress", "ReverseSequence",
)
# the float op a quantized or layout variant counts as (a device lists float ops)
CANONICAL = {"QLinearAdd": "Add", "QLinearMul": "Mul", "QLinearSigmoid": "Sigmoid",
             "QLinearLeakyRelu": "LeakyRelu", "QLinearSoftmax": "Softmax",
             "QLinearAveragePool": "AveragePool", "QLinearGlobalAveragePool":
             "GlobalAveragePool", "QLinearConcat": "Concat", "NhwcMaxPool": "MaxPool",
             "CastLike": "Cast", "Upsample": "Resize"}
# inputs that are never parameters: Q/DQ scales and zero points
_META_SLOTS = {"QuantizeLinear": (1, 2), "DequantizeLinear": (1, 2),
               "QLinearAdd": (1, 2, 4, 5, 6, 7), "QLinearMul": (1, 2, 4, 5, 6, 7)}


@handles(*ELEMENTWISE)
def elementwise(ctx):
    op = ctx.node.op_type
    quantized = op.startswith("QLinear") or op in ("QuantizeLinear", "DequantizeLinear")
    slots = None  # the default rule: a bias after a MAC op, PRelu's slope
    if op == "BatchNormalization":
        slots = (1, 2)  # scale and bias; the running mean and var are statistics
    elif op in _META_SLOTS:
        slots = tuple(i for i in range(len(ctx.node.input)) if i not in _META_SLOTS[op])
    return Cost(elementwise=ctx.out_numel(), canonical=CANONICAL.get(op, op),
                precision="int8" if quantized else None, param_slots=slots)


@handles(*POOLS)
def pool(ctx):
    op = ctx.node.op_type
    return Cost(elementwise=ctx.in_numel(0), canonical=CANONICAL.get(op, op),
                precision="int8" if op.startswith("QLinear") else None, param_slots=())


@handles(*DATA_MOVEMENT)
def data_movement(ctx):
    op = ctx.node.op_type
    return Cost(canonical=CANONICAL.get(op, op), param_slots=())


@handles("Gather")  # an embedding lookup: the table (input 0) is a parameter when constant
def gather(ctx):
    return Cost(canonical="Gather", param_slots=(0,) if ctx.is_const(0) else ())


@handles("TopK")
def topk(ctx):
    return Cost(elementwise=ctx.in_numel(0), canonical="TopK", param_slots=())
