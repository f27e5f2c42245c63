"""Memory of one inference: bytes of the stored weights (vs flash) and the peak of live
activations over the topological order (vs SRAM)."""

from __future__ import annotations

import math

from edgetraj.budget import onnx_light as onnx  # not `import onnx`: start-up (onnx_light)
from edgetraj.budget.graph import DTYPE_NAMES, Graph, itemsize
from edgetraj.budget.onnx_light import TensorProto
from edgetraj.budget.shapes import tensor_dims

# ops whose output is the input's buffer under another shape
_VIEWS = {"Identity", "Reshape", "Flatten", "Squeeze", "Unsqueeze", "Dropout"}


def weight_bytes(model: onnx.ModelProto) -> tuple[int, dict[str, int]]:
    """Bytes of every stored tensor (initializers and Constant values): what flash holds."""
    by: dict[str, int] = {}

    def add(t: TensorProto):
        name = DTYPE_NAMES.get(t.data_type, TensorProto.DataType.Name(t.data_type).lower())
        by[name] = by.get(name, 0) + math.prod(tensor_dims(t)) * itemsize(t.data_type)

    for t in model.graph.initializer:
        add(t)
    for n in model.graph.node:
        if n.op_type == "Constant":
            for a in n.attribute:
                if a.type == onnx.AttributeProto.TENSOR:
                    add(a.t)
    return sum(by.values()), dict(sorted(by.items()))


def _consumers(g: Graph) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for i, n in enumerate(g.nodes):
        for t in n.input:
            if t:
                out.setdefault(t, []).append(i)
    return out


def _root(parent: dict[str, str], t: str) -> str:
    while t in parent:
        t = parent[t]
    return t


def _buffer_parents(g: Graph, consumers: dict[str, list[int]]) -> dict[str, str]:
    """Tensor -> the tensor whose buffer it shares: views of their input, and Q/DQ taken as
    fused (as on an int8 device), so a quantized tensor is stored once, as 8-bit."""
    parent: dict[str, str] = {}
    for n in g.nodes:
        if not n.input or not n.input[0] or not n.output or g.is_const(n.output[0]):
            continue
        src = n.input[0]
        if n.op_type in _VIEWS or n.op_type == "DequantizeLinear":
            parent[n.output[0]] = _root(parent, src)
        elif n.op_type == "QuantizeLinear" and all(
                g.nodes[c].op_type == "QuantizeLinear" for c in consumers.get(src, [])):
            parent[n.output[0]] = _root(parent, src)
    return parent


def peak_activation(g: Graph) -> tuple[int, str, int]:
    """Peak bytes of live activations over the topological order, where it happens, and how
    many tensors had no known size.

    A tensor lives from the step that produces it (graph inputs: from the start) to its last
    consumer (graph outputs: to the end). Views (Reshape, Squeeze, ...) share their input's
    buffer; Q/DQ pairs are taken as fused; constants (weights and their DequantizeLinear)
    are not activations.
    """
    consumers = _consumers(g)
    parent = _buffer_parents(g, consumers)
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
        et, dims = g.type_and_dims(t)
        r = _root(parent, t)
        if dims is None:
            unknown += 1
            nbytes = 0
        else:
            nbytes = math.prod(dims) * itemsize(et)
        size[r] = nbytes if r not in size else min(size[r], nbytes)
        birth[r] = min(birth.get(r, step), step)
        last = end if t in g.outputs else max(consumers.get(t, [step]))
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
