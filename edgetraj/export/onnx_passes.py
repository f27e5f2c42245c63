"""Rewrites and queries of ONNX graphs, each exact (the model computes the same values).

After the torch export: `drop_zero_lstm_states`. Around quantization (quantize.py):
`output_layers` and `recurrent_gemms` pick the nodes kept out of static quantization,
`gemm_to_matmul` prepares the FC layers for dynamic quantization, `uint8_input_dq` feeds the
stem from the uint8 input and `gemm_path_convs` (opt-in) moves big convs to ORT's QGEMM
path. Every pass reads the graph through one `GraphIndex`. Why each exists, and what it
bought: docs/export.md, "Steps and checks" and "The INT8 recipe".
"""

from __future__ import annotations

import numpy as np

# The step model's LSTM cell modules are an attribute of this name (torch_wrappers.Step), so
# their Gemm nodes are named "/lstm_cells.<layer>/...": `recurrent_gemms` finds them so.
CELLS = "lstm_cells"
# Convs whose weight matrix has at least this many rows (input channels x kernel area) get
# the zero-point rewrite of `gemm_path_convs`.
GEMM_CONV_MIN_K = 512


class GraphIndex:
    """Who produces and who consumes each tensor of a graph, and its initializers: the one
    lookup the passes share. A snapshot: build a new one after changing the graph."""

    def __init__(self, graph):
        self.graph = graph
        self.producer = {o: n for n in graph.node for o in n.output}
        self.consumers: dict[str, list] = {}
        for n in graph.node:
            for i in n.input:
                self.consumers.setdefault(i, []).append(n)
        self.initializers = {t.name: t for t in graph.initializer}

    def elem_types(self) -> dict[str, int]:
        """Tensor name -> ONNX element type, for the inputs, outputs and value_info."""
        g = self.graph
        return {vi.name: vi.type.tensor_type.elem_type
                for vi in list(g.input) + list(g.value_info) + list(g.output)}


def prune_dead_nodes(graph) -> None:
    """Remove nodes whose outputs neither another node nor the graph output uses, until none
    is left."""
    outputs = {o.name for o in graph.output}
    while True:
        used = {i for m in graph.node for i in m.input} | outputs
        dead = [m for m in graph.node if not any(o in used for o in m.output)]
        if not dead:
            return
        for m in dead:
            graph.node.remove(m)


def drop_unused_initializers(graph) -> None:
    used = {i for n in graph.node for i in n.input}
    for t in [t for t in graph.initializer if t.name not in used]:
        graph.initializer.remove(t)


def drop_zero_lstm_states(model) -> int:
    """Remove the all-zero initial h/c the exporter builds for each LSTM (Shape -> Gather ->
    Concat -> ConstantOfShape -> Slice, per layer, every call): an absent initial state *is*
    zero in ONNX, and fewer tiny ops matter for the streaming head, whose cost is per-op
    overhead. Returns the number of LSTM inputs dropped."""
    from onnx import numpy_helper

    g = model.graph
    producer = GraphIndex(g).producer

    def is_zeros(name: str) -> bool:
        n = producer.get(name)
        while n is not None and n.op_type in ("Slice", "Split", "Squeeze", "Unsqueeze"):
            n = producer.get(n.input[0])
        if n is None or n.op_type != "ConstantOfShape":
            return False
        value = [a for a in n.attribute if a.name == "value"]
        return not value or not numpy_helper.to_array(value[0].t).any()

    dropped = 0
    for n in g.node:
        if n.op_type == "LSTM":
            for i in (5, 6):
                if len(n.input) > i and n.input[i] and is_zeros(n.input[i]):
                    n.input[i] = ""
                    dropped += 1
            while n.input and not n.input[-1]:  # trailing empty optional inputs: not needed
                n.input.pop()
    prune_dead_nodes(g)
    return dropped


def output_layers(model) -> list[str]:
    """The Gemm/MatMul nodes that produce a float graph output (through element-wise or
    shape ops only): the trajectory layer. They stay FP32: an 8-bit output would put a
    ~range/255 step on every coordinate, for no speed (a 2H-wide layer)."""
    g = model.graph
    producer = GraphIndex(g).producer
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


def recurrent_gemms(model) -> list[str]:
    """The Gemm nodes of the step model's LSTM cells."""
    return [n.name for n in model.graph.node
            if n.op_type == "Gemm" and f"/{CELLS}." in n.name]


def gemm_to_matmul(model, skip: list[str]) -> list[str]:
    """Rewrite each Gemm (a torch Linear: transB=1, alpha=beta=1) not in `skip` as
    MatMul(x, W^T) + Add(b), the form ORT's dynamic quantizer understands (it has no Gemm
    handler). Returns the new MatMul node names."""
    from onnx import helper, numpy_helper

    g = model.graph
    inits = GraphIndex(g).initializers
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
    drop_unused_initializers(g)
    return names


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
    index = GraphIndex(g)
    producer, consumers, elem = index.producer, index.consumers, index.elem_types()
    inits = set(index.initializers)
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


def gemm_path_convs(model, min_k: int = GEMM_CONV_MIN_K) -> list[str]:
    """Move the big convs from ORT's symmetric-weight int8 conv kernel to its im2col + QGEMM
    path, exactly: int8 weights q with zero point 0 become q - 1 with zero point -1 (the
    dequantized weights are bit-identical; symmetric quantization never uses -128).

    ORT runs a QLinearConv whose weight zero points are all 0 on its "ConvSym" kernels, any
    other on im2col + MLAS QGEMM, which has AMX-INT8 kernels; that pays only for convs with
    K >= `min_k` (docs/export.md, "Conv kernels"). Returns the rewritten weight names.
    """
    from onnx import numpy_helper

    g = model.graph
    index = GraphIndex(g)
    inits, consumers = index.initializers, index.consumers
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
