"""Shapes of every tensor at a fixed batch size, from onnx shape inference (no torch, no ORT).

The model's symbolic batch dimension is set to `batch` (1 by default) on the graph inputs,
the exporter's own value_info (which may carry symbolic dims) is dropped, and onnx's shape
inference runs with data propagation (so Reshape targets computed from Shape ops resolve).
onnx knows nothing of the com.microsoft ops that quantized and ORT-optimized graphs contain
(QGemm, QLinearAdd, FusedConv, ...), so for those a small rule below computes the output
shape, and inference runs again to carry it downstream.

Weights are turned into typed graph inputs for inference so their bytes are never copied
into the C++ side; only small constants (the ones shape inference needs) keep their values.
"""

from __future__ import annotations

import math

import numpy as np

from edgetraj.budget import onnx_light as onnx  # not `import onnx`: start-up (onnx_light)
from edgetraj.budget.onnx_light import TensorProto, helper, numpy_helper
from edgetraj.errors import EdgetrajError, first_line

_SMALL_CONST_ELEMENTS = 4096


def tensor_dims(t: TensorProto) -> list[int]:
    return [int(d) for d in t.dims]


def _light_model(model: onnx.ModelProto) -> onnx.ModelProto:
    """A copy for shape inference: big initializers become typed inputs (no bytes)."""
    light = onnx.ModelProto()  # built field by field: never copy the weights
    light.ir_version = max(model.ir_version, 4)  # IR >= 4: inputs need not list initializers
    light.opset_import.extend(model.opset_import)
    g = light.graph
    g.name = model.graph.name
    g.node.extend(model.graph.node)
    g.output.extend(model.graph.output)
    init_names = set()
    for t in model.graph.initializer:
        init_names.add(t.name)
        if math.prod(t.dims) <= _SMALL_CONST_ELEMENTS and t.data_location != TensorProto.EXTERNAL:
            g.initializer.append(t)
        else:
            g.input.append(helper.make_tensor_value_info(t.name, t.data_type, list(t.dims)))
    for i in model.graph.input:
        if i.name not in init_names:
            g.input.append(i)
    for o in g.output:  # drop the exporter's (maybe symbolic) output shapes: inference redoes them
        if o.type.HasField("tensor_type"):
            o.type.tensor_type.ClearField("shape")
    return light


def _fix_inputs(path, graph: onnx.GraphProto, batch: int, dims: dict[str, int],
                init_names: set[str]) -> bool:
    """Give every symbolic input dimension a size; True if some input had a free batch."""
    free_batch = False
    for inp in graph.input:
        if inp.name in init_names or not inp.type.HasField("tensor_type"):
            continue
        tt = inp.type.tensor_type
        if not tt.HasField("shape"):
            raise EdgetrajError(f"{path}: input {inp.name!r} has no shape; cannot count")
        for k, d in enumerate(tt.shape.dim):
            if d.HasField("dim_value") and d.dim_value > 0:
                continue
            name = d.dim_param if d.HasField("dim_param") else ""
            if name and name in dims:
                value = dims[name]
            elif k == 0:
                value = batch  # the first free dimension of an input is its batch
                free_batch = True
            else:
                raise EdgetrajError(
                    f"{path}: input {inp.name!r} dimension {k} ({name or 'unnamed'}) is "
                    f"symbolic; give it a size with --dim {name or 'NAME'}=N")
            d.Clear()
            d.dim_value = value
    return free_batch


def _read_shapes(model: onnx.ModelProto) -> dict[str, tuple[int, list[int] | None]]:
    out = {}
    g = model.graph
    for vi in list(g.input) + list(g.value_info) + list(g.output):
        if not vi.type.HasField("tensor_type"):
            continue
        tt = vi.type.tensor_type
        dims = None
        if tt.HasField("shape"):
            dims = []
            for d in tt.shape.dim:
                if d.HasField("dim_value") and d.dim_value >= 0:
                    dims.append(int(d.dim_value))
                else:
                    dims = None
                    break
        prev = out.get(vi.name)
        if prev is None or (prev[1] is None and dims is not None) or prev[0] == 0:
            out[vi.name] = (int(tt.elem_type), dims)
    for t in g.initializer:
        out[t.name] = (int(t.data_type), tensor_dims(t))
    return out


def infer_shapes(path, model: onnx.ModelProto, batch: int = 1,
                 dims: dict[str, int] | None = None) -> dict[str, tuple[int, list[int] | None]]:
    """name -> (onnx elem type, dims or None when unknown), for every tensor of the graph."""
    if batch < 1:
        raise EdgetrajError(f"--batch: must be at least 1, got {batch}")
    light = _light_model(model)
    init_names = {t.name for t in model.graph.initializer}
    if not _fix_inputs(path, light.graph, batch, dims or {}, init_names) and batch != 1:
        raise EdgetrajError(f"--batch {batch}: {path} has no symbolic batch dimension (its "
                            "batch is fixed at export); count it without --batch")
    forced: dict = {}  # shapes onnx cannot give (contrib ops) or gives wrong (ceil pools)
    for _ in range(20):  # each round resolves at least one com.microsoft op, or stops
        try:
            inferred = onnx.shape_inference.infer_shapes(light, strict_mode=False,
                                                         data_prop=True)
        except Exception:
            try:
                inferred = onnx.shape_inference.infer_shapes(light, strict_mode=False)
            except Exception as e:  # a type or rank error in the model itself
                first = first_line(e)
                raise EdgetrajError(f"{path}: onnx shape inference failed: {first}") from None
        shapes = _read_shapes(inferred) | forced
        added = _apply_rules(inferred, shapes) + _fix_ceil_pools(inferred, shapes, forced)
        forced.update({name: shapes[name] for name in added})
        folded = _fold_shape_values(light, shapes)
        if not added and not folded:
            return shapes
        # only the forced shapes go back in: everything downstream is inferred again from them
        light.graph.ClearField("value_info")
        light.graph.value_info.extend(
            helper.make_tensor_value_info(name, et, d) for name, (et, d) in forced.items()
            if name not in init_names)
    return shapes


def _fix_ceil_pools(model: onnx.ModelProto, shapes: dict, forced: dict) -> list[str]:
    """onnx's inference for opsets before 22 keeps a last ceil_mode window that starts in the
    end padding; onnxruntime and torch drop it (and later ONNX opsets say so). Count what
    runs: force the runtime's shape. Returns the outputs whose shape was corrected."""
    fixed = []
    for node in model.graph.node:
        if node.op_type not in ("MaxPool", "AveragePool", "LpPool") or \
                node.domain not in ("", "ai.onnx") or not _attrs(node).get("ceil_mode", 0):
            continue
        x = shapes.get(node.input[0], (0, None))[1]
        out = node.output[0]
        et, have = shapes.get(out, (0, None))
        if x is None or out in forced:
            continue
        want = _pool_like(node, lambda n: shapes.get(n, (0, None))[1], channels_last=0)
        if want is not None and want != have:
            shapes[out] = (et or TensorProto.FLOAT, want)
            fixed.append(out)
    return fixed


# --- shape arithmetic onnx's data propagation misses -------------------------------------
# Exporters compute Reshape targets from Shape ops (Shape -> Slice -> Mul -> Concat); when
# onnx's data propagation gives up on such a chain, the small int64 values are evaluated here
# with onnx's numpy reference ops, and the chain is replaced by constants in the copy that
# shape inference sees (never in the model that is counted).
_VALUE_OPS = {"Gather", "Slice", "Concat", "Unsqueeze", "Squeeze", "Cast", "Mul", "Add", "Sub",
              "Div", "Reshape", "Identity", "Equal", "Where", "Max", "Min", "ReduceProd",
              "Abs", "Neg", "Less", "Greater", "Not", "Range", "Sqrt", "Floor", "Ceil"}
_VALUE_LIMIT = 1024


def _fold_shape_values(light: onnx.ModelProto, shapes: dict) -> bool:
    g = light.graph
    values = {t.name: numpy_helper.to_array(t) for t in g.initializer
              if math.prod(t.dims) <= _VALUE_LIMIT and t.data_type in (
                  TensorProto.INT64, TensorProto.INT32)}
    opset = [o for o in light.opset_import if o.domain in ("", "ai.onnx")]
    folded = []
    for node in g.node:
        if node.domain not in ("", "ai.onnx") or not node.output:
            continue
        val = None
        try:
            if node.op_type == "Shape":
                dims = shapes.get(node.input[0], (0, None))[1]
                if dims is not None:
                    a = _attrs(node)
                    val = np.array(dims[a.get("start", 0):a.get("end", len(dims))], np.int64)
            elif node.op_type == "Size":
                dims = shapes.get(node.input[0], (0, None))[1]
                if dims is not None:
                    val = np.array(math.prod(dims), np.int64)
            elif node.op_type in _VALUE_OPS and len(node.output) == 1 and all(
                    (not i) or i in values for i in node.input):
                # the whole of onnx (1 s of imports), only for a chain inference missed
                from onnx.reference import ReferenceEvaluator

                model = helper.make_model(
                    helper.make_graph([node], "v", [], [helper.make_tensor_value_info(
                        node.output[0], TensorProto.UNDEFINED, None)]),
                    opset_imports=opset)
                val = ReferenceEvaluator(model).run(
                    None, {i: values[i] for i in node.input if i})[0]
                val = np.asarray(val)
        except Exception:  # evaluation is best effort: onnx inference stays the authority
            val = None
        if val is not None and val.size <= _VALUE_LIMIT and val.dtype.kind in "iub":
            values[node.output[0]] = val
            folded.append(node)
    if not folded:
        return False
    done = {n.output[0] for n in folded}
    needed = {i for n in g.node if n.output[0] not in done for i in n.input}
    needed |= {o.name for o in g.output}
    keep = [n for n in g.node if not (n.output and n.output[0] in done)]
    del g.node[:]
    g.node.extend(keep)
    have = {t.name for t in g.initializer}
    for name in sorted(done & needed - have):
        g.initializer.append(numpy_helper.from_array(values[name], name))
    return True


# --- shape rules for ops onnx's inference does not know (com.microsoft contrib ops) -------

def _attrs(node) -> dict:
    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def conv_out_spatial(in_sp, kernel, a: dict, ceil_mode: bool = False) -> list[int]:
    n = len(in_sp)
    strides = list(a.get("strides") or [1] * n)
    dil = list(a.get("dilations") or [1] * n)
    pads = list(a.get("pads") or [0] * (2 * n))
    auto = a.get("auto_pad", b"NOTSET")
    auto = auto.decode() if isinstance(auto, bytes) else auto
    out = []
    for i in range(n):
        if auto in ("SAME_UPPER", "SAME_LOWER"):
            out.append(-(-in_sp[i] // strides[i]))
            continue
        eff = dil[i] * (kernel[i] - 1) + 1
        p = 0 if auto == "VALID" else pads[i] + pads[i + n]
        num = in_sp[i] + p - eff
        o = (-(-num // strides[i]) if ceil_mode else num // strides[i]) + 1
        if ceil_mode and (o - 1) * strides[i] >= in_sp[i] + pads[i]:
            o -= 1  # a last window that would start in the end padding is dropped
        out.append(o)
    return out


def _broadcast(*shapes):
    return list(np.broadcast_shapes(*[tuple(s) for s in shapes]))


def _conv_like(node, get, w_index, channels_last=None):
    x, w = get(node.input[0]), get(node.input[w_index])
    if x is None or w is None:
        return None
    a = _attrs(node)
    cl = a.get("channels_last", 0) if channels_last is None else channels_last
    sp = x[1:-1] if cl else x[2:]
    out_sp = conv_out_spatial(sp, w[2:], a)
    return [x[0], *out_sp, w[0]] if cl else [x[0], w[0], *out_sp]


def _pool_like(node, get, channels_last=None):
    x = get(node.input[0])
    if x is None:
        return None
    a = _attrs(node)
    cl = a.get("channels_last", 0) if channels_last is None else channels_last
    sp = x[1:-1] if cl else x[2:]
    out_sp = conv_out_spatial(sp, list(a["kernel_shape"]), a, bool(a.get("ceil_mode", 0)))
    return [x[0], *out_sp, x[-1]] if cl else [x[0], x[1], *out_sp]


def _matmul_shape(a, b):
    if a is None or b is None:
        return None
    a2 = a if len(a) > 1 else [1, *a]
    b2 = b if len(b) > 1 else [*b, 1]
    out = _broadcast(a2[:-2], b2[:-2]) + [a2[-2], b2[-1]]
    if len(a) == 1:
        out.pop(-2)
    if len(b) == 1:
        out.pop(-1)
    return out


def _gemm_shape(node, get, b_index):
    a, b = get(node.input[0]), get(node.input[b_index])
    if a is None or b is None:
        return None
    at = _attrs(node)
    m = a[1] if at.get("transA", 0) else a[0]
    n = b[0] if at.get("transB", 0) else b[1]
    return [m, n]


def _same_as_input(node, get):
    return get(node.input[0])


def _qlinear_concat(node, get):
    xs = [get(node.input[i]) for i in range(2, len(node.input), 3)]
    if not xs or any(x is None for x in xs):
        return None
    axis = _attrs(node)["axis"] % len(xs[0])
    out = list(xs[0])
    out[axis] = sum(x[axis] for x in xs)
    return out


def _qlinear_gap(node, get):
    x = get(node.input[0])
    if x is None:
        return None
    if _attrs(node).get("channels_last", 0):
        return [x[0], *[1] * (len(x) - 2), x[-1]]
    return [x[0], x[1], *[1] * (len(x) - 2)]


def _dq_lstm(node, get):
    x, w = get(node.input[0]), get(node.input[1])
    if x is None or w is None:
        return None
    h = _attrs(node)["hidden_size"]
    d = w[0]
    return [[x[0], d, x[1], h], [d, x[1], h], [d, x[1], h]]


# op type -> (shape function, index of the input whose elem type the output has, or a fixed
# type by name)
_RULES = {
    "QLinearConv": (lambda n, g: _conv_like(n, g, 3), 7),
    "NhwcConv": (lambda n, g: _conv_like(n, g, 1, channels_last=1), 0),
    "FusedConv": (lambda n, g: _conv_like(n, g, 1), 0),
    "ConvInteger": (lambda n, g: _conv_like(n, g, 1), "int32"),
    "NhwcMaxPool": (lambda n, g: _pool_like(n, g, channels_last=1), 0),
    "QLinearAveragePool": (_pool_like, 4),
    "QLinearGlobalAveragePool": (_qlinear_gap, 4),
    "QGemm": (lambda n, g: _gemm_shape(n, g, 3), 8),
    "FusedGemm": (lambda n, g: _gemm_shape(n, g, 1), 0),
    "QLinearMatMul": (lambda n, g: _matmul_shape(g(n.input[0]), g(n.input[3])), 7),
    "MatMulInteger": (lambda n, g: _matmul_shape(g(n.input[0]), g(n.input[1])), "int32"),
    "MatMulIntegerToFloat": (lambda n, g: _matmul_shape(g(n.input[0]), g(n.input[1])),
                             "float"),
    "DynamicQuantizeMatMul": (lambda n, g: _matmul_shape(g(n.input[0]), g(n.input[1])),
                              "float"),
    "FusedMatMul": (lambda n, g: _fused_matmul(n, g), 0),
    "QLinearAdd": (lambda n, g: _bcast2(g(n.input[0]), g(n.input[3])), 7),
    "QLinearMul": (lambda n, g: _bcast2(g(n.input[0]), g(n.input[3])), 7),
    "QLinearConcat": (_qlinear_concat, 1),
    "QLinearSigmoid": (_same_as_input, 0),
    "QLinearLeakyRelu": (_same_as_input, 0),
    "QLinearSoftmax": (_same_as_input, 0),
    "QuickGelu": (_same_as_input, 0),
    "Gelu": (_same_as_input, 0),
    "FastGelu": (_same_as_input, 0),
    "BiasGelu": (_same_as_input, 0),
    "QuantizeLinear": (_same_as_input, 2),
    "DequantizeLinear": (_same_as_input, "float"),
    "DynamicQuantizeLSTM": (_dq_lstm, 0),
    # ORT's NCHWc layout (com.microsoft.nchwc, from ORT_ENABLE_ALL on x86): the blocked
    # channel padding is ignored in shapes; ReorderOutput restores the true channel count.
    ("com.microsoft.nchwc", "ReorderInput"): (lambda n, g: _reorder_input(n, g), 0),
    ("com.microsoft.nchwc", "ReorderOutput"): (lambda n, g: _reorder_output(n, g), 0),
    ("com.microsoft.nchwc", "Conv"): (lambda n, g: _conv_like(n, g, 1, channels_last=0), 0),
    ("com.microsoft.nchwc", "MaxPool"): (lambda n, g: _pool_like(n, g, channels_last=0), 0),
    ("com.microsoft.nchwc", "AveragePool"): (lambda n, g: _pool_like(n, g, channels_last=0), 0),
    ("com.microsoft.nchwc", "GlobalAveragePool"): (_qlinear_gap, 0),
    ("com.microsoft.nchwc", "GlobalMaxPool"): (_qlinear_gap, 0),
    ("com.microsoft.nchwc", "Upsample"): (lambda n, g: _upsample(n, g), 0),
}


def _reorder_input(node, get):
    x = get(node.input[0])
    if x is None:
        return None
    return [x[0], x[-1], *x[1:-1]] if _attrs(node).get("channels_last", 0) else x


def _reorder_output(node, get):
    x = get(node.input[0])
    if x is None:
        return None
    c = _attrs(node)["channels"]
    return [x[0], *x[2:], c] if _attrs(node).get("channels_last", 0) else [x[0], c, *x[2:]]


def _upsample(node, get):
    x = get(node.input[0])
    if x is None:
        return None
    scales = list(_attrs(node)["scales"])
    return [int(d * s) for d, s in zip(x, [1] * (len(x) - len(scales)) + scales, strict=True)]


def _bcast2(a, b):
    if a is None or b is None:
        return None
    return _broadcast(a, b)


def _fused_matmul(node, get):
    a, b = get(node.input[0]), get(node.input[1])
    if a is None or b is None:
        return None
    at = _attrs(node)
    if at.get("transA", 0):
        a = [*a[:-2], a[-1], a[-2]]
    if at.get("transB", 0):
        b = [*b[:-2], b[-1], b[-2]]
    return _matmul_shape(a, b)


def _apply_rules(model: onnx.ModelProto, shapes: dict) -> list[str]:
    """Fill in outputs of known contrib ops that inference left unknown; the names added."""
    added = []

    def get(name):
        return shapes.get(name, (0, None))[1] if name else None

    for node in model.graph.node:
        rule = _RULES.get((node.domain, node.op_type)) or (
            _RULES.get(node.op_type) if node.domain in ("", "ai.onnx", "com.microsoft") else None)
        if rule is None or not node.output:
            continue
        if all(shapes.get(o, (0, None))[1] is not None for o in node.output if o):
            continue
        fn, typ = rule
        try:
            res = fn(node, get)
        except (KeyError, IndexError, ValueError, TypeError):
            res = None
        if res is None:
            continue
        outs = res if res and isinstance(res[0], list) else [res]
        if isinstance(typ, str):  # a fixed output type
            et = {"int32": TensorProto.INT32, "float": TensorProto.FLOAT}[typ]
        elif typ < len(node.input) and node.input[typ]:  # the type of that input
            et = shapes.get(node.input[typ], (0, None))[0] or TensorProto.FLOAT
        else:  # e.g. QuantizeLinear without a zero point: uint8 by the spec
            et = TensorProto.UINT8 if node.op_type == "QuantizeLinear" else TensorProto.FLOAT
        for o, d in zip(node.output, outs, strict=False):
            if o and shapes.get(o, (0, None))[1] is None:
                shapes[o] = (int(et), [int(v) for v in d])
                added.append(o)
    return added


# --- last resort: onnxruntime's own shape inference (it knows the contrib ops) -------------

_ORT_TYPES = {"float": TensorProto.FLOAT, "double": TensorProto.DOUBLE,
              "float16": TensorProto.FLOAT16, "bfloat16": TensorProto.BFLOAT16,
              "uint8": TensorProto.UINT8, "int8": TensorProto.INT8, "int16": TensorProto.INT16,
              "uint16": TensorProto.UINT16, "int32": TensorProto.INT32,
              "int64": TensorProto.INT64, "bool": TensorProto.BOOL}


def shapes_from_onnxruntime(path, model: onnx.ModelProto, batch: int = 1,
                            dims: dict[str, int] | None = None,
                            max_bytes: int = 2 * 1024**3) -> dict:
    """Shapes of every node output as onnxruntime sees them, for when onnx's inference and
    the rules above leave a shape the count needs unknown. Builds a session (ORT infers
    shapes of contrib ops while it loads) and only if some shape is still symbolic runs it
    once on zero inputs. Needs the weights, so external data (already checked to stay in the
    model's folder) is read, within `max_bytes` in total. {} when onnxruntime is missing."""
    try:
        import onnxruntime as ort
    except ImportError:
        return {}
    from pathlib import Path

    m = onnx.ModelProto()
    m.CopyFrom(model)
    base = Path(path).parent.resolve()
    total = 0
    for t in m.graph.initializer:
        if t.data_location != TensorProto.EXTERNAL:
            continue
        info = {e.key: e.value for e in t.external_data}
        target = (base / info["location"]).resolve()
        offset = int(info.get("offset", 0))
        length = int(info["length"]) if "length" in info else target.stat().st_size - offset
        total += length
        if total > max_bytes:
            raise EdgetrajError(f"{path}: external data is more than the {max_bytes}-byte "
                                "bound (--max-bytes)")
        with open(target, "rb") as f:
            f.seek(offset)
            t.raw_data = f.read(length)
        del t.external_data[:]
        t.data_location = TensorProto.DEFAULT
    init_names = {t.name for t in m.graph.initializer}
    _fix_inputs(path, m.graph, batch, dims or {}, init_names)
    have = {o.name for o in m.graph.output}
    for node in m.graph.node:
        for o in node.output:
            if o and o not in have:
                m.graph.output.append(onnx.ValueInfoProto(name=o))
                have.add(o)
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    so.log_severity_level = 3
    try:
        sess = ort.InferenceSession(m.SerializeToString(), so,
                                    providers=["CPUExecutionProvider"])
        outs = sess.get_outputs()
        if any(not all(isinstance(d, int) for d in (o.shape or [None])) for o in outs):
            feeds = {}
            for i in sess.get_inputs():
                dtype = helper.tensor_dtype_to_np_dtype(_ORT_TYPES[i.type[7:-1]])
                feeds[i.name] = np.zeros([int(d) for d in i.shape], dtype)
            values = sess.run(None, feeds)
            return {o.name: (_ORT_TYPES.get(o.type[7:-1], 0), list(v.shape))
                    for o, v in zip(outs, values, strict=True) if hasattr(v, "shape")}
    except Exception:  # ORT cannot load or run it either: the caller reports the gap
        return {}
    return {o.name: (_ORT_TYPES.get(o.type[7:-1], 0), [int(d) for d in o.shape]) for o in outs}
