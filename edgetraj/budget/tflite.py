"""Count a .tflite file as `count_model` counts an ONNX one: the same `Count` rows, so the
verdict and the report take either. Standard library and numpy only: the flatbuffer is read
with a small reader of the TFLite schema's few tables used here (no tflite or flatbuffers
package on the runtime side).

Conventions as for ONNX (costs.CONVENTION): CONV_2D = Cout*Hout*Wout*Cin*Kh*Kw MACs,
DEPTHWISE_CONV_2D = out elements * Kh*Kw, FULLY_CONNECTED = rows * in * out,
UNIDIRECTIONAL_SEQUENCE_LSTM = 4*H*(input+H) per step; elementwise ops 1/output element;
data movement 0 ops (the NPU time model still charges its bytes). Each row also carries
what Vela's placement needs (`npu_reason`: why the op cannot run on the NPU, or None) and
its bytes: weights, feature maps read and written.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

from edgetraj.budget.costs import Count, NodeCount
from edgetraj.errors import EdgetrajError

# TFLite BuiltinOperator codes -> names (schema.fbs), the ones an edgetraj model or a
# common CNN uses; another code is named BUILTIN_<n> and counted as data movement.
BUILTINS = {0: "ADD", 1: "AVERAGE_POOL_2D", 2: "CONCATENATION", 3: "CONV_2D",
            4: "DEPTHWISE_CONV_2D", 6: "DEQUANTIZE", 9: "FULLY_CONNECTED", 14: "LOGISTIC",
            17: "MAX_POOL_2D", 18: "MUL", 19: "RELU", 21: "RELU6", 22: "RESHAPE",
            25: "SOFTMAX", 28: "TANH", 32: "CUSTOM", 34: "PAD", 39: "TRANSPOSE", 40: "MEAN",
            41: "SUB", 42: "DIV", 43: "SQUEEZE", 44: "UNIDIRECTIONAL_SEQUENCE_LSTM",
            45: "STRIDED_SLICE", 47: "EXP", 49: "SPLIT", 53: "CAST", 55: "MAXIMUM",
            57: "MINIMUM", 65: "SLICE", 66: "SIN", 67: "TRANSPOSE_CONV", 70: "EXPAND_DIMS",
            78: "POW", 83: "PACK", 88: "UNPACK", 98: "LEAKY_RELU", 102: "SPLIT_V",
            108: "COS", 114: "QUANTIZE", 117: "HARD_SWISH", 126: "BATCH_MATMUL"}
# TensorType -> (name, bytes per element)
TYPES = {0: ("fp32", 4), 1: ("fp16", 2), 2: ("int32", 4), 3: ("uint8", 1), 4: ("int64", 8),
         6: ("bool", 1), 7: ("int16", 2), 9: ("int8", 1), 10: ("fp64", 8)}
# The ONNX op each counts as (so profiles' supported_ops and the report read alike)
CANONICAL = {"ADD": "Add", "SUB": "Sub", "MUL": "Mul", "DIV": "Div", "CONV_2D": "Conv",
             "DEPTHWISE_CONV_2D": "Conv", "TRANSPOSE_CONV": "ConvTranspose",
             "FULLY_CONNECTED": "Gemm", "BATCH_MATMUL": "MatMul", "LOGISTIC": "Sigmoid",
             "TANH": "Tanh", "RELU": "Relu", "RELU6": "Clip", "LEAKY_RELU": "LeakyRelu",
             "HARD_SWISH": "HardSwish", "AVERAGE_POOL_2D": "AveragePool",
             "MAX_POOL_2D": "MaxPool", "MEAN": "ReduceMean", "SOFTMAX": "Softmax",
             "QUANTIZE": "QuantizeLinear", "DEQUANTIZE": "DequantizeLinear",
             "RESHAPE": "Reshape", "SQUEEZE": "Squeeze", "EXPAND_DIMS": "Unsqueeze",
             "TRANSPOSE": "Transpose", "CONCATENATION": "Concat", "PACK": "Concat",
             "SLICE": "Slice", "STRIDED_SLICE": "Slice", "SPLIT": "Split",
             "SPLIT_V": "Split", "PAD": "Pad", "UNIDIRECTIONAL_SEQUENCE_LSTM": "LSTM",
             "EXP": "Exp", "SIN": "Sin", "COS": "Cos", "POW": "Pow", "CAST": "Cast",
             "MAXIMUM": "Max", "MINIMUM": "Min"}
MOVEMENT = {"RESHAPE", "SQUEEZE", "EXPAND_DIMS", "TRANSPOSE", "CONCATENATION", "PACK",
            "UNPACK", "SLICE", "STRIDED_SLICE", "SPLIT", "SPLIT_V", "PAD", "CUSTOM"}
# a view (no bytes move), or a PAD that Vela folds into the next conv's padding
FREE = {"RESHAPE", "SQUEEZE", "EXPAND_DIMS", "PAD"}
SLICES = {"SLICE", "STRIDED_SLICE"}  # read only what they write
POOLS = {"AVERAGE_POOL_2D", "MAX_POOL_2D", "MEAN"}


# ---- a minimal flatbuffer reader ----------------------------------------------------------

class _Table:
    """One flatbuffer table at `pos` of `buf`: fields by their schema index."""

    def __init__(self, buf: bytes, pos: int):
        self.buf, self.pos = buf, pos
        vt = pos - struct.unpack_from("<i", buf, pos)[0]
        n = (struct.unpack_from("<H", buf, vt)[0] - 4) // 2
        self.offsets = struct.unpack_from(f"<{n}H", buf, vt + 4)

    def _at(self, field: int) -> int:
        return self.offsets[field] if field < len(self.offsets) else 0

    def scalar(self, field: int, fmt: str, default=0):
        off = self._at(field)
        return struct.unpack_from("<" + fmt, self.buf, self.pos + off)[0] if off else default

    def _target(self, field: int) -> int | None:
        off = self._at(field)
        if not off:
            return None
        at = self.pos + off
        return at + struct.unpack_from("<I", self.buf, at)[0]

    def table(self, field: int) -> _Table | None:
        at = self._target(field)
        return _Table(self.buf, at) if at is not None else None

    def vector_len(self, field: int) -> int:
        at = self._target(field)
        return struct.unpack_from("<I", self.buf, at)[0] if at is not None else 0

    def vector(self, field: int, fmt: str) -> tuple:
        at = self._target(field)
        if at is None:
            return ()
        n = struct.unpack_from("<I", self.buf, at)[0]
        return struct.unpack_from(f"<{n}{fmt}", self.buf, at + 4)

    def tables(self, field: int) -> list[_Table]:
        at = self._target(field)
        if at is None:
            return []
        n = struct.unpack_from("<I", self.buf, at)[0]
        return [_Table(self.buf, at + 4 + 4 * k + struct.unpack_from("<I", self.buf,
                                                                     at + 4 + 4 * k)[0])
                for k in range(n)]

    def string(self, field: int) -> str:
        at = self._target(field)
        if at is None:
            return ""
        n = struct.unpack_from("<I", self.buf, at)[0]
        return self.buf[at + 4:at + 4 + n].decode("utf-8", "replace")


@dataclass
class Tensor:
    name: str
    shape: tuple[int, ...]
    dtype: str
    itemsize: int
    const: bool          # has data in a buffer (a weight)
    per_channel: bool    # quantized with more than one scale

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * self.itemsize


@dataclass
class Op:
    name: str                # its first output tensor's name
    op_type: str
    inputs: list[Tensor]
    outputs: list[Tensor]
    stride: tuple[int, int] | None


def read_tflite(path: str | Path) -> list[Op]:
    """The first subgraph's operators with their tensors (schema field numbers as in
    tensorflow/lite/schema/schema.fbs)."""
    path = Path(path)
    buf = path.read_bytes()
    if len(buf) < 8 or buf[4:8] != b"TFL3":
        raise EdgetrajError(f"{path}: not a TFLite flatbuffer (no TFL3 identifier)")
    model = _Table(buf, struct.unpack_from("<I", buf, 0)[0])
    codes = [max(c.scalar(0, "b"), c.scalar(3, "i")) for c in model.tables(1)]
    buffers = [b.vector_len(0) or b.scalar(2, "Q") for b in model.tables(4)]
    graph = model.tables(2)[0]
    tensors = []
    for t in graph.tables(0):
        q = t.table(4)
        kind, size = TYPES.get(t.scalar(1, "b"), ("other", 1))
        buf_idx = t.scalar(2, "I")
        tensors.append(Tensor(t.string(3), tuple(t.vector(0, "i")), kind, size,
                              const=0 < buf_idx < len(buffers) and buffers[buf_idx] > 0,
                              per_channel=q is not None and q.vector_len(2) > 1))
    ops = []
    for op in graph.tables(3):
        code = codes[op.scalar(0, "I")]
        name = BUILTINS.get(code, f"BUILTIN_{code}")
        ins = [tensors[i] for i in op.vector(1, "i") if i >= 0]
        outs = [tensors[i] for i in op.vector(2, "i") if i >= 0]
        opts = op.table(4)
        stride = None
        if name in ("CONV_2D", "DEPTHWISE_CONV_2D") and opts is not None:
            stride = (opts.scalar(2, "i", 1), opts.scalar(1, "i", 1))  # (h, w)
        elif name in ("AVERAGE_POOL_2D", "MAX_POOL_2D") and opts is not None:
            stride = (opts.scalar(2, "i", 1), opts.scalar(1, "i", 1))
        ops.append(Op(outs[0].name if outs else f"{name}_{len(ops)}", name, ins, outs, stride))
    return ops


def read_metadata(path: str | Path) -> dict[str, bytes]:
    """The model's metadata entries (name -> buffer bytes), e.g. edgetraj's ModelSpec."""
    buf = Path(path).read_bytes()
    model = _Table(buf, struct.unpack_from("<I", buf, 0)[0])
    buffers = model.tables(4)
    out = {}
    for m in model.tables(6):
        idx = m.scalar(1, "I")
        out[m.string(0)] = bytes(buffers[idx].vector(0, "B")) if idx < len(buffers) else b""
    return out


# ---- counting -----------------------------------------------------------------------------

def _macs(op: Op) -> tuple[int, str | None, list[int] | None]:
    """(MACs, kind, conv kernel) of one op."""
    out = op.outputs[0]
    if op.op_type == "CONV_2D":
        w = op.inputs[1].shape  # (cout, kh, kw, cin)
        return math.prod(out.shape) * w[1] * w[2] * w[3], "conv", [w[1], w[2]]
    if op.op_type == "DEPTHWISE_CONV_2D":
        w = op.inputs[1].shape  # (1, kh, kw, cout)
        return math.prod(out.shape) * w[1] * w[2], "conv", [w[1], w[2]]
    if op.op_type == "FULLY_CONNECTED":
        w = op.inputs[1].shape  # (out, in)
        return math.prod(out.shape) // w[0] * w[0] * w[1], "matmul", None
    if op.op_type == "UNIDIRECTIONAL_SEQUENCE_LSTM":
        x, hid = op.inputs[0].shape, op.inputs[4].shape[0]  # input-to-forget weights (H, I)
        steps = math.prod(x[:-1])
        return steps * 4 * hid * (x[-1] + hid), "lstm", None
    return 0, None, None


def _precision(op: Op) -> str:
    data = [t for t in op.inputs + op.outputs if not t.const and t.dtype != "int32"]
    kinds = {t.dtype for t in data}
    if not kinds or kinds <= {"int8", "uint8"}:
        return "int8"
    if kinds <= {"int8", "uint8", "int16"}:
        return "int16" if "int16" in kinds else "int8"
    return "fp32" if kinds & {"fp32", "fp16"} else sorted(kinds)[0]


def count_tflite(path: str | Path, npu_ops: frozenset[str] | None = None) -> Count:
    """Count one inference of a .tflite model; with `npu_ops` (a device's TFLite ops, e.g.
    Vela's supported list) each row says why it cannot run there (`npu_reason`)."""
    ops = read_tflite(path)
    rows, weights, by_dtype = [], 0, {}
    live = {}  # activation tensor -> bytes, for the peak below
    for op in ops:
        macs, kind, kernel = _macs(op)
        consts = [t for t in op.inputs if t.const]
        wbytes = sum(t.nbytes for t in consts)
        for t in consts:
            by_dtype[t.dtype] = by_dtype.get(t.dtype, 0) + t.nbytes
        weights += wbytes
        out_bytes = sum(t.nbytes for t in op.outputs)
        moved = op.op_type in MOVEMENT
        elementwise = 0 if moved or macs and kind != "lstm" else \
            sum(math.prod(t.shape) for t in (op.inputs[:1] if op.op_type in POOLS
                                              else op.outputs))
        row = NodeCount(name=op.name, op_type=op.op_type,
                        canonical=CANONICAL.get(op.op_type, op.op_type),
                        precision=_precision(op), macs=macs, elementwise=elementwise,
                        params=sum(math.prod(t.shape) for t in consts), weight_bytes=wbytes,
                        output_shape=list(op.outputs[0].shape) if op.outputs else None,
                        output_bytes=out_bytes, kind=kind, conv_kernel=kernel,
                        input_bytes=out_bytes if op.op_type in SLICES else
                        sum(t.nbytes for t in op.inputs if not t.const),
                        moves_data=op.op_type not in FREE,
                        npu_reason=None if npu_ops is None else npu_reason(op, npu_ops),
                        source="tflite")
        rows.append(row)
        for t in op.outputs:
            live[t.name] = t.nbytes
    peak = max(live.values(), default=0)  # the largest single activation (a lower bound)
    return Count(model=str(path), batch=1, nodes=rows, weight_bytes=weights,
                 weight_bytes_by_dtype=dict(sorted(by_dtype.items())),
                 peak_activation_bytes=peak, peak_at=max(live, key=live.get, default=""),
                 opset=0)


# ---- Vela's placement rules (ethosu/vela/tflite_supported_operators.py, Vela 5.2) ---------

NPU_DTYPES = {"int8", "uint8", "int16"}
INT32_OPS = {"ADD", "SUB", "MUL", "ARG_MAX", "MIRROR_PAD", "SHAPE", "TRANSPOSE"}
BATCH1_OPS = {"CONV_2D", "DEPTHWISE_CONV_2D", "TRANSPOSE_CONV", "AVERAGE_POOL_2D",
              "MAX_POOL_2D"}
STRIDE_RANGE = (1, 3)
DIM_RANGE = (1, 65535)


def npu_reason(op: Op, npu_ops: frozenset[str]) -> str | None:
    """Why Vela would leave `op` on the CPU (its constraint's wording), or None: the op
    type, the tensor data types, the dimension range, batch 1 for convs and pools, the
    stride range, constant weights."""
    if op.op_type not in npu_ops:
        return f"Unsupported opType {op.op_type}"
    tensors = op.inputs[:2] + op.outputs if op.op_type not in ("CONCATENATION", "PACK") \
        else op.inputs + op.outputs
    for t in tensors:
        ok = NPU_DTYPES | ({"int32"} if op.op_type in INT32_OPS else set())
        if t.dtype not in ok and not (t.const and t.dtype == "int32"):
            return f"Operation has tensor with unsupported DataType {t.dtype} ('{t.name}')"
        if not all(DIM_RANGE[0] <= d <= DIM_RANGE[1] for d in t.shape):
            return f"Tensor dimensions must be in the range {DIM_RANGE} ('{t.name}' " \
                   f"{list(t.shape)})"
    if op.op_type in BATCH1_OPS and op.inputs and op.inputs[0].shape[:1] not in ((), (1,)):
        return "IFM Tensor batch size must be 1"
    if op.stride and not all(STRIDE_RANGE[0] <= s <= STRIDE_RANGE[1] for s in op.stride):
        return f"Stride must be in the range {STRIDE_RANGE} (has {op.stride})"
    if op.op_type in ("CONV_2D", "DEPTHWISE_CONV_2D", "FULLY_CONNECTED") and \
            not op.inputs[1].const:
        return "Weight tensor must be constant"
    return None
