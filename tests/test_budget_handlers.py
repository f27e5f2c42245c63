"""Every op handler of the budgeter on one tiny node with shapes given by hand, and the
handler API: a caller's handler for a custom op, overriding a built-in, register_handler."""

from __future__ import annotations

import pytest
from onnx import TensorProto, helper
from test_budget import conv_model, custom_op_model  # the graphs test_budget.py builds

from edgetraj.budget import HANDLERS, Cost, Ctx, budget, count_model, register_handler
from edgetraj.budget import handlers as builtin
from edgetraj.budget.graph import Graph
from edgetraj.errors import EdgetrajError

F, U8, I8, I32 = TensorProto.FLOAT, TensorProto.UINT8, TensorProto.INT8, TensorProto.INT32
SCALAR = (F, [])  # a quantization scale or zero point: never counted


def _ctx(op: str, ins: list, outs: list, consts=(), domain: str = "", **attrs) -> Ctx:
    """The Ctx of one node: inputs i0, i1, ... and outputs o0, ... each given as dims or
    (elem_type, dims) (None: an absent optional input); inputs numbered in `consts` are
    initializers (their values are never read)."""
    def spec(s):
        return s if isinstance(s, tuple) else (F, s)

    in_names = [f"i{k}" if s is not None else "" for k, s in enumerate(ins)]
    out_names = [f"o{k}" for k in range(len(outs))]
    node = helper.make_node(op, in_names, out_names, domain=domain, **attrs)
    inits = [TensorProto(name=f"i{k}", data_type=spec(ins[k])[0], dims=spec(ins[k])[1])
             for k in consts]
    model = helper.make_model(helper.make_graph([node], "g", [], [], inits))
    shapes = {n: spec(s) for n, s in zip(in_names + out_names, ins + outs, strict=True)
              if s is not None}
    return Ctx(node, Graph(model, shapes))


# op, domain, inputs, outputs, consts, attributes, the Cost it must give (worked by hand)
CASES = {
    # 6 x 8 x 8 outputs, each 4 x 3 x 3 MACs; the bias adds one per output
    "Conv": ("Conv", "", [[1, 4, 8, 8], [6, 4, 3, 3], [6]], [[1, 6, 8, 8]], (1, 2), {},
             Cost(macs=384 * 36, elementwise=384, kind="conv", canonical="Conv",
                  param_slots=(1, 2), conv_kernel=[3, 3])),
    # nchwc Conv = FusedConv: bias, Sum and activation, one per output each
    "nchwc.Conv": ("Conv", "com.microsoft.nchwc", [[1, 8, 8, 8], [8, 8, 1, 1], [8],
                                                   [1, 8, 8, 8]],
                   [[1, 8, 8, 8]], (1, 2), {"activation": "Relu"},
                   Cost(macs=512 * 8, elementwise=3 * 512, kind="conv", canonical="Conv",
                        param_slots=(1, 2), conv_kernel=[1, 1])),
    "FusedConv": ("FusedConv", "com.microsoft", [[1, 4, 8, 8], [6, 4, 3, 3]], [[1, 6, 8, 8]],
                  (1,), {"activation": "Relu"},
                  Cost(macs=384 * 36, elementwise=384, kind="conv", canonical="Conv",
                       param_slots=(1, 2), conv_kernel=[3, 3])),
    "NhwcConv": ("NhwcConv", "com.microsoft", [[1, 8, 8, 4], [6, 4, 3, 3]], [[1, 8, 8, 6]],
                 (1,), {}, Cost(macs=384 * 36, kind="conv", canonical="Conv",
                                param_slots=(1, 2), conv_kernel=[3, 3])),
    "QLinearConv": ("QLinearConv", "", [(U8, [1, 4, 8, 8]), SCALAR, SCALAR, (I8, [6, 4, 1, 1]),
                                        SCALAR, SCALAR, SCALAR, SCALAR, (I32, [6])],
                    [(U8, [1, 6, 8, 8])], (3, 8), {},
                    Cost(macs=384 * 4, elementwise=384, kind="conv", canonical="Conv",
                         precision="int8", param_slots=(3, 8), conv_kernel=[1, 1])),
    "ConvInteger": ("ConvInteger", "", [(U8, [1, 4, 8, 8]), (I8, [6, 4, 3, 3])],
                    [(I32, [1, 6, 6, 6])], (1,), {},
                    Cost(macs=216 * 36, kind="conv", canonical="Conv", precision="int8",
                         param_slots=(1,), conv_kernel=[3, 3])),
    # every one of the 4 x 5 x 5 input pixels scatters a 3 x 2 x 2 kernel
    "ConvTranspose": ("ConvTranspose", "", [[1, 4, 5, 5], [4, 3, 2, 2]], [[1, 3, 10, 10]], (1,),
                      {"strides": [2, 2]},
                      Cost(macs=100 * 12, kind="conv", canonical="ConvTranspose",
                           param_slots=(1, 2), conv_kernel=[2, 2])),
    "MatMul": ("MatMul", "", [[2, 3, 4], [4, 5]], [[2, 3, 5]], (1,), {},
               Cost(macs=30 * 4, kind="matmul", canonical="MatMul", param_slots=(0, 1))),
    # transA: K is a's second-to-last dim (7), not its last (3)
    "FusedMatMul": ("FusedMatMul", "com.microsoft", [[2, 7, 3], [7, 5]], [[2, 3, 5]], (1,),
                    {"transA": 1},
                    Cost(macs=30 * 7, kind="matmul", canonical="MatMul", param_slots=(0, 1))),
    "QLinearMatMul": ("QLinearMatMul", "", [(U8, [3, 4]), SCALAR, SCALAR, (I8, [4, 5]), SCALAR,
                                            SCALAR, SCALAR, SCALAR], [(U8, [3, 5])], (3,), {},
                      Cost(macs=60, kind="matmul", canonical="MatMul", precision="int8",
                           param_slots=(0, 3))),
    "MatMulInteger": ("MatMulInteger", "", [(U8, [3, 4]), (I8, [4, 5])], [(I32, [3, 5])], (1,),
                      {}, Cost(macs=60, kind="matmul", canonical="MatMul", precision="int8",
                               param_slots=(0, 1))),
    "MatMulIntegerToFloat": ("MatMulIntegerToFloat", "com.microsoft",
                             [(U8, [3, 4]), (I8, [4, 5]), SCALAR, SCALAR], [[3, 5]], (1,), {},
                             Cost(macs=60, kind="matmul", canonical="MatMul", precision="int8",
                                  param_slots=(0, 1, 6))),
    # quantizing A (12 elements) on the fly, then the bias add (15)
    "DynamicQuantizeMatMul": ("DynamicQuantizeMatMul", "com.microsoft",
                              [[3, 4], (I8, [4, 5]), SCALAR, SCALAR, [5]], [[3, 5]], (1, 4), {},
                              Cost(macs=60, elementwise=12 + 15, kind="matmul",
                                   canonical="MatMul", precision="int8", param_slots=(1, 4))),
    "Gemm": ("Gemm", "", [[7, 3], [7, 5], [5]], [[3, 5]], (1, 2), {"transA": 1},
             Cost(macs=15 * 7, elementwise=15, kind="matmul", canonical="Gemm",
                  param_slots=(0, 1, 2))),
    "FusedGemm": ("FusedGemm", "com.microsoft", [[3, 4], [4, 5]], [[3, 5]], (1,),
                  {"activation": "Relu"},
                  Cost(macs=60, elementwise=15, kind="matmul", canonical="Gemm",
                       param_slots=(0, 1, 2))),
    "QGemm": ("QGemm", "com.microsoft", [(U8, [3, 4]), SCALAR, SCALAR, (I8, [4, 5]), SCALAR,
                                         SCALAR, (I32, [5]), SCALAR, SCALAR],
              [(U8, [3, 5])], (3, 6), {},
              Cost(macs=60, elementwise=15, kind="matmul", canonical="Gemm", precision="int8",
                   param_slots=(0, 3, 6))),
    "Einsum": ("Einsum", "", [[3, 4], [4, 5]], [[3, 5]], (), {"equation": "ij,jk->ik"},
               Cost(macs=60, kind="matmul", canonical="MatMul", param_slots=(0, 1))),
    "Einsum-one-operand": ("Einsum", "", [[3, 4]], [[4, 3]], (), {"equation": "ij->ji"},
                           Cost(elementwise=12, canonical="Einsum", param_slots=())),
    # 5 steps x batch 2 x 1 direction; H = 4, input 8: 4*H*(8+H) MACs and 13 + 8 gate ops
    # per unit and step
    "LSTM": ("LSTM", "", [[5, 2, 8], [1, 16, 8], [1, 16, 4], [1, 32]], [[5, 1, 2, 4]],
             (1, 2, 3), {"hidden_size": 4},
             Cost(macs=10 * 4 * 4 * 12, elementwise=10 * 4 * 21, kind="lstm", canonical="LSTM",
                  precision="fp32", param_slots=(1, 2, 3, 7))),
    "LSTM-batch-first-peepholes": (
        "LSTM", "", [[2, 5, 8], [1, 16, 8], [1, 16, 4], None, None, None, None, [1, 12]],
        [[2, 5, 1, 4]], (1, 2, 7), {"hidden_size": 4, "layout": 1},
        Cost(macs=10 * 4 * 4 * 12, elementwise=10 * 4 * (13 + 6), kind="lstm",
             canonical="LSTM", precision="fp32", param_slots=(1, 2, 3, 7))),
    # W [dirs, in, 4H]; quantizing X (80 elements) on the fly
    "DynamicQuantizeLSTM": ("DynamicQuantizeLSTM", "com.microsoft",
                            [[5, 2, 8], (I8, [1, 8, 16]), (I8, [1, 4, 16]), [1, 32]],
                            [[5, 1, 2, 4]], (1, 2, 3), {"hidden_size": 4},
                            Cost(macs=1920, elementwise=840 + 80, kind="lstm",
                                 canonical="LSTM", precision="int8",
                                 param_slots=(1, 2, 3, 7))),
    "GRU": ("GRU", "", [[5, 2, 8], [1, 12, 8], [1, 12, 4], [1, 24]], [[5, 1, 2, 4]], (1, 2, 3),
            {"hidden_size": 4},
            Cost(macs=10 * 3 * 4 * 12, elementwise=10 * 4 * 16, kind="gru", canonical="GRU",
                 precision="fp32", param_slots=(1, 2, 3))),
    "RNN": ("RNN", "", [[5, 2, 8], [1, 4, 8], [1, 4, 4]], [[5, 1, 2, 4]], (1, 2),
            {"hidden_size": 4},
            Cost(macs=10 * 4 * 12, elementwise=10 * 4 * 2, kind="rnn", canonical="RNN",
                 precision="fp32", param_slots=(1, 2, 3))),
    "Gather-embedding": ("Gather", "", [[10, 4], (TensorProto.INT64, [3])], [[3, 4]], (0,), {},
                         Cost(canonical="Gather", param_slots=(0,))),
    "Gather-computed": ("Gather", "", [[10, 4], (TensorProto.INT64, [3])], [[3, 4]], (), {},
                        Cost(canonical="Gather", param_slots=())),
    "TopK": ("TopK", "", [[2, 10], (TensorProto.INT64, [1])], [[2, 3], (TensorProto.INT64,
                                                                      [2, 3])], (1,), {},
             Cost(elementwise=20, canonical="TopK", param_slots=())),
}


@pytest.mark.parametrize("case", list(CASES))
def test_every_handler_is_small_and_registered(case):
    """Each registered handler, on a tiny node, gives the count worked out by hand."""
    op, domain, ins, outs, consts, attrs, want = CASES[case]
    ctx = _ctx(op, ins, outs, consts, domain, **attrs)
    assert HANDLERS[op](ctx) == want


def _group_expectations(op: str) -> tuple[str, str | None]:
    """The float op a variant counts as, and its precision, by the naming rule."""
    canonical = {"CastLike": "Cast", "Upsample": "Resize"}.get(
        op, op.removeprefix("QLinear").removeprefix("Nhwc"))
    quantized = op.startswith("QLinear") or op in ("QuantizeLinear", "DequantizeLinear")
    return canonical, "int8" if quantized else None


@pytest.mark.parametrize("op", builtin.ELEMENTWISE)
def test_elementwise_ops_count_one_per_output_element(op):
    ins = {"BatchNormalization": 5, "QLinearAdd": 8, "QLinearMul": 8, "QuantizeLinear": 3,
           "DequantizeLinear": 3}.get(op, 1)
    cost = HANDLERS[op](_ctx(op, [[2, 3]] * ins, [[2, 3]]))
    canonical, precision = _group_expectations(op)
    # parameters: BN's scale and bias, never Q/DQ scales and zero points; others by the
    # default rule (None)
    slots = {"BatchNormalization": (1, 2), "QLinearAdd": (0, 3), "QLinearMul": (0, 3),
             "QuantizeLinear": (0,), "DequantizeLinear": (0,)}.get(op)
    assert cost == Cost(elementwise=6, canonical=canonical, precision=precision,
                        param_slots=slots)


@pytest.mark.parametrize("op", builtin.POOLS)
def test_pools_and_reductions_count_one_per_input_element(op):
    cost = HANDLERS[op](_ctx(op, [[1, 2, 4, 4]], [[1, 2, 2, 2]]))
    canonical, precision = _group_expectations(op)
    assert cost == Cost(elementwise=32, canonical=canonical, precision=precision,
                        param_slots=())


@pytest.mark.parametrize("op", builtin.DATA_MOVEMENT)
def test_data_movement_costs_nothing(op):
    cost = HANDLERS[op](_ctx(op, [[2, 3]], [[3, 2]]))
    assert cost == Cost(canonical=_group_expectations(op)[0], param_slots=())


def test_no_handler_is_left_untested():
    tested = {HANDLERS[c[0]] for c in CASES.values()} | {
        HANDLERS[op] for group in (builtin.ELEMENTWISE, builtin.POOLS, builtin.DATA_MOVEMENT)
        for op in group}
    untested = {op for op, fn in HANDLERS.items() if fn not in tested}
    assert not untested, f"handlers without a tiny-node test: {sorted(untested)}"


# --- the handler API -----------------------------------------------------------------------

def _frobnicate(ctx: Ctx) -> Cost:
    return Cost(macs=3 * ctx.in_numel(0), kind="matmul", canonical="Frobnicate")


def test_a_callers_handler_counts_a_custom_op(tmp_path):
    path = custom_op_model(tmp_path / "m.onnx")
    c = count_model(path, handlers={"acme.ops.Frobnicate": _frobnicate})
    assert c.unknown_ops == [] and c.total_macs == 12 and c.elementwise_ops == 4  # + Relu
    row = next(n for n in c.nodes if n.name == "frob")
    assert (row.op_type, row.kind, row.canonical, row.precision) == (
        "acme.ops.Frobnicate", "matmul", "Frobnicate", "fp32")
    unknown = r"acme\.ops\.Frobnicate has no counting handler"
    with pytest.raises(EdgetrajError, match=unknown):  # a bare name: default domains only
        count_model(path, handlers={"Frobnicate": _frobnicate})
    with pytest.raises(EdgetrajError, match=unknown):  # the handler was for that count only
        count_model(path)
    assert "acme.ops.Frobnicate" not in HANDLERS


def test_a_callers_handler_overrides_a_built_in(tmp_path):
    """A device that fuses the bias add into the conv: the built-in wrapped, bias dropped."""
    path = conv_model(tmp_path / "m.onnx", hw=8, cin=3, cout=4)  # Conv + bias, Relu

    def conv_fused_bias(ctx):
        cost = builtin.conv(ctx)
        cost.elementwise = 0
        return cost

    default = count_model(path)
    fused = count_model(path, handlers={"Conv": conv_fused_bias})
    assert default.elementwise_ops == 2 * 4 * 8 * 8 and fused.elementwise_ops == 4 * 8 * 8
    assert fused.total_macs == default.total_macs == 4 * 64 * 27
    assert budget(path, handlers={"Conv": conv_fused_bias})["elementwise_ops"] == 4 * 8 * 8
    assert count_model(path).elementwise_ops == default.elementwise_ops  # HANDLERS untouched


@pytest.fixture
def restore_handlers():
    saved = dict(HANDLERS)
    yield
    HANDLERS.clear()
    HANDLERS.update(saved)


def test_register_handler_applies_to_every_later_count(tmp_path, restore_handlers):
    path = custom_op_model(tmp_path / "m.onnx")
    assert register_handler("acme.ops.Frobnicate", _frobnicate) is _frobnicate
    assert count_model(path).total_macs == 12
    register_handler("Relu", lambda ctx: Cost(elementwise=2 * ctx.out_numel(), canonical="Relu"))
    assert count_model(path).elementwise_ops == 8


@pytest.mark.parametrize("handlers, message", [
    ({"Conv": 3}, r"handlers\['Conv'\]: not a function"),
    ({"": _frobnicate}, "not an op type name"),
    ({"Conv": lambda ctx: {"macs": 1}}, r"m\.onnx: node 'conv': the handler for Conv returned "
                                        "dict, not a Cost"),
])
def test_a_bad_handler_is_one_clear_error(tmp_path, handlers, message):
    with pytest.raises(EdgetrajError, match=message):
        count_model(conv_model(tmp_path / "m.onnx"), handlers=handlers)


def test_register_handler_refuses_a_non_function(restore_handlers):
    with pytest.raises(EdgetrajError, match="not a function"):
        register_handler("Conv", None)
    assert HANDLERS["Conv"] is builtin.conv
