"""The pieces of `onnx` the budgeter uses, without `import onnx`'s start-up cost.

`import onnx` imports ml_dtypes, whose extension registers its dtypes' ufunc loops with numpy
one by one (quadratic in numpy 2.x's loop lists): 1.2 s of the 1.8 s an `edgetraj budget`
took, for a count that takes 20 ms. Counting needs none of it: the protobuf classes, the
C++ shape inference and inliner, and a few helpers over common dtypes. This module gives
those under onnx's own names (`onnx.ModelProto`, `helper.make_tensor_value_info`,
`numpy_helper.to_array`, `shape_inference.infer_shapes`, `inliner.inline_local_functions`).

Where onnx is already imported (training, export, the tests) it simply is onnx. Else its
generated protobuf module is loaded on its own, and its C++ extension under its own name, so
a later `import onnx` in the same process shares them (one set of classes, one extension: a
nanobind extension cannot load twice): a finder gives that import's module its
`onnx_cpp2py_export` attribute, which the import system sets only for modules it loads
itself. Anything outside the common dtypes (bfloat16, float8, int4, strings, external data)
falls back to the real onnx, imported then.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys
from types import SimpleNamespace

import numpy as np

_EXTENSION = "onnx.onnx_cpp2py_export"


def _full():
    import onnx

    return onnx


def _load_light():
    """(the onnx_ml_pb2 module, the C++ extension), without running onnx/__init__.py."""
    spec = importlib.util.find_spec("onnx")
    root = spec.submodule_search_locations[0]

    def load(name: str, location: str):
        s = importlib.util.spec_from_file_location(name, location)
        module = importlib.util.module_from_spec(s)
        sys.modules[name] = module
        s.loader.exec_module(module)
        return module

    pb2 = load("edgetraj.budget._onnx_ml_pb2", f"{root}/onnx_ml_pb2.py")
    name = _EXTENSION.rsplit(".", 1)[1]
    origin = next(f"{root}/{name}{suffix}" for suffix in importlib.machinery.EXTENSION_SUFFIXES
                  if os.path.isfile(f"{root}/{name}{suffix}"))
    ext = load(_EXTENSION, origin)
    sys.meta_path.insert(0, _AttachExtension(ext))
    return pb2, ext


class _AttachExtension(importlib.abc.MetaPathFinder):
    """When onnx itself is imported later, give its module the extension we loaded (the
    import system only sets a submodule attribute for submodules it loads itself)."""

    def __init__(self, ext):
        self.ext = ext

    def find_spec(self, name, path=None, target=None):
        if name != "onnx":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec("onnx")
        run_init, ext = spec.loader.exec_module, self.ext

        def exec_module(module):
            module.onnx_cpp2py_export = ext
            run_init(module)

        spec.loader.exec_module = exec_module
        return spec


def _full_inliner():
    import onnx.inliner

    return onnx.inliner


if "onnx" in sys.modules or importlib.util.find_spec("onnx") is None:
    _pb2, _C = _full(), None
else:
    _pb2, _C = _load_light()

ModelProto = _pb2.ModelProto
GraphProto = _pb2.GraphProto
NodeProto = _pb2.NodeProto
TensorProto = _pb2.TensorProto
SparseTensorProto = _pb2.SparseTensorProto
AttributeProto = _pb2.AttributeProto
ValueInfoProto = _pb2.ValueInfoProto

# the dtypes numpy has itself, as onnx maps them (FLOAT16 travels in int32_data as bits)
_NP = {TensorProto.FLOAT: np.float32, TensorProto.DOUBLE: np.float64,
       TensorProto.FLOAT16: np.float16, TensorProto.INT8: np.int8, TensorProto.UINT8: np.uint8,
       TensorProto.INT16: np.int16, TensorProto.UINT16: np.uint16,
       TensorProto.INT32: np.int32, TensorProto.UINT32: np.uint32,
       TensorProto.INT64: np.int64, TensorProto.UINT64: np.uint64, TensorProto.BOOL: np.bool_,
       TensorProto.COMPLEX64: np.complex64, TensorProto.COMPLEX128: np.complex128}
_FROM_NP = {np.dtype(v): k for k, v in _NP.items()}
_FIELD = {TensorProto.FLOAT: "float_data", TensorProto.DOUBLE: "double_data",
          TensorProto.INT64: "int64_data", TensorProto.UINT32: "uint64_data",
          TensorProto.UINT64: "uint64_data"}


def tensor_dtype_to_np_dtype(elem_type: int) -> np.dtype:
    if elem_type in _NP:
        return np.dtype(_NP[elem_type])
    return _full().helper.tensor_dtype_to_np_dtype(elem_type)


def to_array(t: TensorProto) -> np.ndarray:
    """A tensor's values (onnx.numpy_helper.to_array for numpy's own dtypes)."""
    if t.data_type not in _NP or t.data_location == TensorProto.EXTERNAL \
            or t.data_type in (TensorProto.COMPLEX64, TensorProto.COMPLEX128) \
            or sys.byteorder != "little":
        return _full().numpy_helper.to_array(t)
    dtype, dims = np.dtype(_NP[t.data_type]), tuple(t.dims)
    if t.HasField("raw_data"):
        return np.frombuffer(t.raw_data, dtype=dtype).reshape(dims).copy()
    if t.data_type == TensorProto.FLOAT16:
        return np.array(t.int32_data, np.uint16).view(np.float16).reshape(dims)
    values = getattr(t, _FIELD.get(t.data_type, "int32_data"))
    return np.array(values).astype(dtype).reshape(dims)


def from_array(arr: np.ndarray, name: str | None = None) -> TensorProto:
    arr = np.asarray(arr)
    if arr.dtype not in _FROM_NP or sys.byteorder != "little":
        return _full().numpy_helper.from_array(arr, name)
    t = TensorProto(dims=arr.shape, data_type=_FROM_NP[arr.dtype],
                    raw_data=np.ascontiguousarray(arr).tobytes())
    if name:
        t.name = name
    return t


def make_tensor_value_info(name: str, elem_type: int, shape) -> ValueInfoProto:
    v = ValueInfoProto(name=name)
    tt = v.type.tensor_type
    tt.elem_type = elem_type
    if shape is not None:
        tt.shape.SetInParent()
        for d in shape:
            dim = tt.shape.dim.add()
            if isinstance(d, (int, np.integer)):
                dim.dim_value = int(d)
            elif isinstance(d, str):
                dim.dim_param = d
    return v


def make_graph(nodes, name: str, inputs, outputs, initializer=None) -> GraphProto:
    g = GraphProto(name=name)
    g.node.extend(nodes)
    g.input.extend(inputs)
    g.output.extend(outputs)
    g.initializer.extend(initializer or [])
    return g


_VALUE = {AttributeProto.FLOAT: "f", AttributeProto.INT: "i", AttributeProto.STRING: "s",
          AttributeProto.TENSOR: "t", AttributeProto.SPARSE_TENSOR: "sparse_tensor",
          AttributeProto.GRAPH: "g", AttributeProto.TYPE_PROTO: "tp"}
_VALUES = {AttributeProto.FLOATS: "floats", AttributeProto.INTS: "ints",
           AttributeProto.STRINGS: "strings", AttributeProto.TENSORS: "tensors",
           AttributeProto.SPARSE_TENSORS: "sparse_tensors", AttributeProto.GRAPHS: "graphs",
           AttributeProto.TYPE_PROTOS: "type_protos"}


def get_attribute_value(attr: AttributeProto):
    """onnx.helper.get_attribute_value."""
    if attr.ref_attr_name:
        raise ValueError(f"Cannot get value of reference attribute: {attr}")
    if attr.type in _VALUE:
        return getattr(attr, _VALUE[attr.type])
    if attr.type in _VALUES:
        return list(getattr(attr, _VALUES[attr.type]))
    if attr.type == AttributeProto.UNDEFINED:
        return None
    raise ValueError(f"Unsupported ONNX attribute: {attr}")


def infer_shapes(model: ModelProto, check_type: bool = False, strict_mode: bool = False,
                 data_prop: bool = False) -> ModelProto:
    """onnx.shape_inference.infer_shapes."""
    if _C is None:
        return _full().shape_inference.infer_shapes(model, check_type, strict_mode, data_prop)
    return ModelProto.FromString(_C.shape_inference.infer_shapes(
        model.SerializeToString(), check_type, strict_mode, data_prop))


def inline_local_functions(model: ModelProto, convert_version: bool = False) -> ModelProto:
    """onnx.inliner.inline_local_functions."""
    if _C is None:
        return _full().inliner.inline_local_functions(model, convert_version)
    return ModelProto.FromString(_C.inliner.inline_local_functions(model.SerializeToString(),
                                                                   convert_version))


def make_model(graph: GraphProto, **kwargs) -> ModelProto:
    return _full().helper.make_model(graph, **kwargs)  # rare paths only (the reference run)


if _C is None:  # onnx itself is loaded: its own helpers, exactly
    helper, numpy_helper = _pb2.helper, _pb2.numpy_helper
    shape_inference, inliner = _pb2.shape_inference, _full_inliner()
else:
    helper = SimpleNamespace(tensor_dtype_to_np_dtype=tensor_dtype_to_np_dtype,
                             make_tensor_value_info=make_tensor_value_info,
                             make_graph=make_graph, make_model=make_model,
                             get_attribute_value=get_attribute_value)
    numpy_helper = SimpleNamespace(to_array=to_array, from_array=from_array)
    shape_inference = SimpleNamespace(infer_shapes=infer_shapes)
    inliner = SimpleNamespace(inline_local_functions=inline_local_functions)
