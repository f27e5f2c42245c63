"""What a count is made of: `Cost` (a handler's answer for one node), `NodeCount` (one row
of the count) and `Count` (one inference of one model), with the convention they follow."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

CONVENTION = (
    "core MACs: Conv = Cout*Hout*Wout*(Cin/groups)*Kh*Kw, Gemm/MatMul = in*out per row, "
    "LSTM = 4*H*(input+H) per step per layer per direction (GRU 3*H*(input+H)); quantized "
    "ops count as their float op; ops = 2*MACs + elementwise (bias add 1/output, "
    "activations and residual adds 1/element, pooling 1/input element, LSTM gate arithmetic "
    "per step, Q/DQ 1/element)")


def precision_bucket(precision: str | None) -> str:
    return precision if precision in ("int8", "fp32") else "other"


@dataclass(kw_only=True)
class Cost:
    """What a handler returns for one node. Only what the op has needs saying:
    `Cost(macs=m, kind="matmul", canonical="MatMul", param_slots=(0, 1))`."""

    macs: int = 0
    elementwise: int = 0
    kind: str | None = None  # "conv", "matmul", "lstm", "gru", "rnn" for MAC-bearing ops
    canonical: str | None = None  # the float op it counts as (QLinearConv -> Conv)
    precision: str | None = None  # None: decided from the inputs
    param_slots: tuple[int, ...] | None = None  # None: the default rule (counter._param_slots)
    conv_kernel: list[int] | None = None  # a conv's kernel size (a device may limit it)


@dataclass(kw_only=True)
class NodeCount:
    name: str
    op_type: str  # domain-qualified for non-default domains, e.g. com.microsoft.QGemm
    canonical: str
    precision: str
    macs: int = 0
    elementwise: int = 0
    params: int = 0
    weight_bytes: int = 0
    output_shape: list[int] | None = None
    output_bytes: int = 0
    kind: str | None = None
    conv_kernel: list[int] | None = None
    unknown: bool = False
    # what the NPU time model needs (verdict.py): feature-map bytes the op reads (None: not
    # known, e.g. an ONNX count), whether it moves data at all (a reshape does not), and for
    # a TFLite count why Vela's rules keep it off the NPU (None: they allow it)
    input_bytes: int | None = None
    moves_data: bool = True
    npu_reason: str | None = None
    source: str = "onnx"  # or "tflite" (budget/tflite.py: NHWC, Vela's rules applied)

    @property
    def ops(self) -> int:
        return 2 * self.macs + self.elementwise


@dataclass(kw_only=True)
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
