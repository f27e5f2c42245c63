"""The graph as the counter sees it: tensor shapes and types, producers, which tensors are
constant, and `Ctx`, the one node a handler is asked about."""

from __future__ import annotations

import math

from edgetraj.budget import onnx_light as onnx  # not `import onnx`: start-up (onnx_light)
from edgetraj.budget.onnx_light import TensorProto, helper

_EIGHT_BIT = (TensorProto.INT8, TensorProto.UINT8)
FLOATS = (TensorProto.FLOAT, TensorProto.FLOAT16, TensorProto.BFLOAT16, TensorProto.DOUBLE)
DTYPE_NAMES = {
    TensorProto.FLOAT: "fp32", TensorProto.FLOAT16: "fp16", TensorProto.BFLOAT16: "bf16",
    TensorProto.DOUBLE: "fp64", TensorProto.INT8: "int8", TensorProto.UINT8: "int8",
    TensorProto.INT16: "int16", TensorProto.UINT16: "int16", TensorProto.INT32: "int32",
    TensorProto.INT64: "int64", TensorProto.BOOL: "bool",
}
# ops that only re-label or copy a tensor: followed when tracing constants and Q/DQ sources
_TRANSPARENT = {"Identity", "Reshape", "Transpose", "Flatten", "Squeeze", "Unsqueeze", "Cast"}
_RANDOM = {"RandomNormal", "RandomUniform", "RandomNormalLike", "RandomUniformLike",
           "Multinomial", "Bernoulli"}


def itemsize(elem_type: int) -> int:
    try:
        return onnx.helper.tensor_dtype_to_np_dtype(elem_type).itemsize
    except (KeyError, TypeError, ValueError):
        return 1  # 4-bit and 8-bit float types: round up to a byte, never 0


class ShapeUnknown(Exception):
    """A handler needed the shape of a tensor that shape inference left unknown (the
    counter then asks onnxruntime, and names the node if that fails too)."""


class Graph:
    def __init__(self, model: onnx.ModelProto, shapes: dict):
        g = model.graph
        self.nodes = list(g.node)
        self.shapes = shapes  # tensor name -> (elem_type, dims or None)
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

    def type_and_dims(self, name: str) -> tuple[int, list[int] | None]:
        return self.shapes.get(name, (0, None))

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


class Ctx:
    """One node and what a handler may ask about it: attributes, shapes, types, constness."""

    def __init__(self, node: onnx.NodeProto, graph: Graph):
        self.node = node
        self.g = graph
        self.attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}

    def attr(self, name, default=None):
        v = self.attrs.get(name, default)
        return v.decode() if isinstance(v, bytes) else v

    def has(self, i: int) -> bool:
        return i < len(self.node.input) and bool(self.node.input[i])

    def shape(self, name: str) -> list[int]:
        dims = self.g.type_and_dims(name)[1]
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
        return self.g.type_and_dims(self.node.input[i])[0]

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
                return self.g.type_and_dims(prod.input[0])[0]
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
            if t in FLOATS:
                return DTYPE_NAMES[t]
        return DTYPE_NAMES.get(types[0], "other") if types else "other"
