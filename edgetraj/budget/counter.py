"""Count the work of one inference of an ONNX graph: walk its nodes in order, ask each
node's handler (budget/handlers.py, one small function per op type) for its `Cost`, and
add what the walk knows: precision, parameters, output bytes; then the memory figures
(budget/memory.py). The counting convention (docs/budget.md states it in full):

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
from collections.abc import Mapping
from pathlib import Path

from edgetraj.budget import onnx_light as onnx  # not `import onnx`: start-up (onnx_light)
from edgetraj.budget.costs import CONVENTION, Cost, Count, NodeCount
from edgetraj.budget.graph import FLOATS, Ctx, Graph, ShapeUnknown, itemsize
from edgetraj.budget.handlers import CANONICAL, HANDLERS, Handler, check_handlers
from edgetraj.budget.load import DEFAULT_MAX_BYTES, load_model
from edgetraj.budget.memory import peak_activation, weight_bytes
from edgetraj.budget.shapes import infer_shapes, shapes_from_onnxruntime
from edgetraj.errors import EdgetrajError

# the names this module always had: report.py, verdict.py and callers import them from here
__all__ = ["CONVENTION", "HANDLERS", "Count", "NodeCount", "count_graph", "count_model"]

# domains whose ops a bare op type in HANDLERS serves ("QGemm" for com.microsoft.QGemm)
_DEFAULT_DOMAINS = ("", "ai.onnx", "com.microsoft", "com.microsoft.nchwc")
_MAC_OPS = {"Conv", "ConvTranspose", "MatMul", "Gemm", "QLinearConv", "QLinearMatMul",
            "ConvInteger", "MatMulInteger", "MatMulIntegerToFloat", "DynamicQuantizeMatMul",
            "QGemm", "FusedConv", "FusedGemm", "FusedMatMul", "NhwcConv"}
_BIAS_PATH = {"DequantizeLinear", "QuantizeLinear", "Identity", "Reshape", "Flatten", "Squeeze",
              "Unsqueeze", "Transpose", "Cast"}


def _after_mac_op(g: Graph, name: str) -> bool:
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
        et, dims = ctx.g.type_and_dims(node.input[i])
        if ctx.is_const(i) and et in FLOATS and dims is not None and math.prod(dims) > 1:
            out.append(i)
    return tuple(out)


def _params(ctx: Ctx, cost: Cost) -> tuple[int, int]:
    """Elements and bytes of the constant inputs in the node's parameter slots (bytes of
    the stored type: a weight behind a DequantizeLinear counts as 8-bit)."""
    params = pbytes = 0
    for i in _param_slots(ctx, cost):
        if ctx.is_const(i):
            dims = ctx.g.type_and_dims(ctx.node.input[i])[1]
            if dims is None:
                continue
            n = math.prod(dims)
            params += n
            pbytes += n * itemsize(ctx.source_type(i))
    return params, pbytes


def _precision(ctx: Ctx, cost: Cost) -> str:
    """The handler's, else decided from the data inputs (a MAC op's first two)."""
    if cost.precision is not None:
        return cost.precision
    node = ctx.node
    data_slots = (0, 1) if cost.kind else tuple(
        i for i in range(len(node.input)) if not ctx.is_const(i))[:2] or (0,)
    return ctx.precision_of(data_slots) if node.input else "other"


def _output_bytes(g: Graph, node: onnx.NodeProto) -> int:
    out = 0
    for o in node.output:
        et, dims = g.type_and_dims(o) if o else (0, None)
        if dims is not None and not g.is_const(o):
            out += math.prod(dims) * itemsize(et)
    return out


def _qualified(node: onnx.NodeProto) -> str:
    """The op type as rows and errors name it: domain-qualified outside the ONNX domain."""
    domain = node.domain or ""
    return node.op_type if domain in ("", "ai.onnx") else f"{domain}.{node.op_type}"


def _handler_for(node: onnx.NodeProto, op: str, table: Mapping[str, Handler]) -> Handler | None:
    if op in table:  # the qualified name first: a caller may override one domain's op
        return table[op]
    return table.get(node.op_type) if (node.domain or "") in _DEFAULT_DOMAINS else None


def _unknown_row(model: str, label: str, op: str, node: onnx.NodeProto,
                 allow_unknown: bool) -> NodeCount:
    msg = (f"{model}: node {label!r}: operator {op} has no counting handler"
           + (" (control flow: its body cannot be counted statically)"
              if node.op_type in ("If", "Loop", "Scan") else ""))
    if not allow_unknown:
        raise EdgetrajError(msg + "; pass --allow-unknown to count it as unknown")
    warnings.warn(f"UNKNOWN OP, NOT COUNTED: {msg}", stacklevel=3)  # count_graph's caller
    return NodeCount(name=label, op_type=op, canonical=node.op_type, precision="other",
                     unknown=True)


def _count_node(ctx: Ctx, handler: Handler, model: str, label: str, op: str) -> NodeCount:
    try:
        cost = handler(ctx)
    except ShapeUnknown as e:
        e.args = (e.args[0], label, op)
        raise
    if not isinstance(cost, Cost):
        raise EdgetrajError(f"{model}: node {label!r}: the handler for {op} returned "
                            f"{type(cost).__name__}, not a Cost")
    node = ctx.node
    params, pbytes = _params(ctx, cost)
    return NodeCount(
        name=label, op_type=op, canonical=cost.canonical or node.op_type,
        precision=_precision(ctx, cost), macs=cost.macs, elementwise=cost.elementwise,
        params=params, weight_bytes=pbytes,
        output_shape=ctx.g.type_and_dims(node.output[0])[1] if node.output else None,
        output_bytes=_output_bytes(ctx.g, node), kind=cost.kind, conv_kernel=cost.conv_kernel)


def count_graph(model: onnx.ModelProto, shapes: dict, name: str = "model", batch: int = 1,
                allow_unknown: bool = False,
                handlers: Mapping[str, Handler] | None = None) -> Count:
    """Count `model` with the tensor `shapes` given; `handlers` add to or override HANDLERS."""
    table = {**HANDLERS, **handlers} if handlers else HANDLERS
    g = Graph(model, shapes)
    rows, unknown_ops = [], []
    for k, node in enumerate(g.nodes):
        label = node.name or f"{node.op_type}_{k}"
        op = _qualified(node)
        handler = _handler_for(node, op, table)
        if handler is None:
            rows.append(_unknown_row(name, label, op, node, allow_unknown))
            unknown_ops.append(op)
        elif node.output and all(g.is_shape_value(o) for o in node.output if o):
            # computed from constants only (a weight's DequantizeLinear, an exporter's
            # Concat of LSTM gate weights) or shape bookkeeping (Shape -> Gather -> Concat):
            # no work per inference; weights count as parameters where they are used
            rows.append(NodeCount(name=label, op_type=op, precision="const",
                                  canonical=CANONICAL.get(node.op_type, node.op_type)))
        else:
            rows.append(_count_node(Ctx(node, g), handler, name, label, op))
    wbytes, wby = weight_bytes(model)
    peak, at, unknown_sizes = peak_activation(g)
    opset = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 0)
    return Count(model=name, batch=batch, nodes=rows, weight_bytes=wbytes,
                 weight_bytes_by_dtype=wby, peak_activation_bytes=peak, peak_at=at,
                 unknown_ops=unknown_ops, unknown_size_tensors=unknown_sizes, opset=opset)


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
                allow_unknown: bool = False, max_bytes: int = DEFAULT_MAX_BYTES,
                handlers: Mapping[str, Handler] | None = None) -> Count:
    """Count one inference of the ONNX model at `path` at batch size `batch`.

    `handlers` maps op types to functions `(ctx) -> Cost` used for this count only, before
    the built-in HANDLERS (see budget/handlers.py and docs/budget.md, Custom handlers)."""
    if handlers:
        check_handlers(handlers)
    model = load_model(path, max_bytes)
    try:
        model = onnx.inliner.inline_local_functions(model) if model.functions else model
    except Exception as e:  # a malformed function body
        raise EdgetrajError(f"{path}: cannot inline its local functions: {e}") from None
    shapes = infer_shapes(path, model, batch, dims)
    batch = _effective_batch(model, shapes, batch)
    try:
        return count_graph(model, shapes, str(Path(path)), batch, allow_unknown, handlers)
    except ShapeUnknown:
        pass
    # onnx could not infer a shape the count needs: ask onnxruntime (it knows contrib ops)
    extra = {k: v for k, v in shapes_from_onnxruntime(path, model, batch, dims, max_bytes)
             .items() if shapes.get(k, (0, None))[1] is None}
    try:
        count = count_graph(model, shapes | extra, str(Path(path)), batch, allow_unknown,
                            handlers)
    except ShapeUnknown as e:
        tensor, label, op = e.args
        raise EdgetrajError(
            f"{path}: node {label!r} ({op}): the shape of tensor {tensor!r} could not be "
            "inferred (by onnx or onnxruntime); check the input shapes (--batch, --dim)"
        ) from None
    count.ort_shapes = len(extra)
    return count
