"""Oracle tests of the counter on real exported models: ResNet-18 (FP32, QDQ, QOperator,
dynamic, ORT-optimized), LSTM/GRU stacks against the hand formula, and our own CNN-LSTM
against a hand formula sheet and a torch-side count of the same module."""

from __future__ import annotations

import logging
import math
import warnings

import numpy as np
import onnx
import pytest

torch = pytest.importorskip("torch")
from torch import nn  # noqa: E402

from edgetraj.budget import count_model  # noqa: E402

RESNET18_MACS = 1_814_073_344
RESNET18_CONV_MACS = 1_813_561_344
RESNET18_FC_MACS = 512_000
RESNET18_PARAMS = 11_689_512
RESNET18_BN_CHANNELS = 4_800  # sum of BatchNorm widths: a folded BN keeps C of its 2C params


# --- a torch-side count of the same convention (forward hooks) ----------------------------

def torch_macs(module: nn.Module, *inputs) -> dict[str, int]:
    """Core MACs by kind from forward hooks on Conv2d / Linear / LSTM / GRU."""
    out = {"conv": 0, "matmul": 0, "lstm": 0, "gru": 0}

    def conv(m, args, y):
        out["conv"] += y.numel() * (m.in_channels // m.groups) * math.prod(m.kernel_size)

    def linear(m, args, y):
        out["matmul"] += y.numel() * m.in_features

    def rnn(m, args, y):
        x = args[0]
        seq, batch = (x.shape[1], x.shape[0]) if m.batch_first else (x.shape[0], x.shape[1])
        gates = 4 if isinstance(m, nn.LSTM) else 3
        dirs = 2 if m.bidirectional else 1
        h = m.hidden_size
        total = 0
        for layer in range(m.num_layers):
            inp = m.input_size if layer == 0 else h * dirs
            total += gates * h * (inp + h)
        out["lstm" if gates == 4 else "gru"] += seq * batch * dirs * total

    hooks = []
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            hooks.append(m.register_forward_hook(conv))
        elif isinstance(m, nn.Linear):
            hooks.append(m.register_forward_hook(linear))
        elif isinstance(m, (nn.LSTM, nn.GRU)):
            hooks.append(m.register_forward_hook(rnn))
    try:
        with torch.no_grad():
            module(*inputs)
    finally:
        for h in hooks:
            h.remove()
    return {k: v for k, v in out.items() if v}


# --- ResNet-18 in plain torch (no torchvision here) ----------------------------------------

class Block(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.c1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.b1 = nn.BatchNorm2d(cout)
        self.c2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.b2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU()
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False),
                                      nn.BatchNorm2d(cout))

    def forward(self, x):
        y = self.b2(self.c2(self.relu(self.b1(self.c1(x)))))
        return self.relu(y + (x if self.down is None else self.down(x)))


class ResNet18(nn.Module):
    def __init__(self):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64),
                                  nn.ReLU(), nn.MaxPool2d(3, 2, 1))
        blocks, cin = [], 64
        for cout, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            blocks += [Block(cin, cout, stride), Block(cout, cout, 1)]
            cin = cout
        self.layers = nn.Sequential(*blocks)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512, 1000)

    def forward(self, x):
        return self.fc(torch.flatten(self.pool(self.layers(self.stem(x))), 1))


def _export(module, args, path, names, dynamo=False, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if dynamo:
            dims = {names[0]: {0: torch.export.Dim("batch", min=1, max=64)}}
            torch.onnx.export(module, args, str(path), input_names=names[:1],
                              output_names=names[1:], dynamo=True, dynamic_shapes=dims,
                              opset_version=18, verbose=False)
        else:
            axes = {n: {0: "batch"} for n in names}
            torch.onnx.export(module, args, str(path), input_names=names[:1],
                              output_names=names[1:], dynamo=False, opset_version=17,
                              dynamic_axes=axes, **kw)
    return path


class _Reader:
    """A small CalibrationDataReader of random inputs: enough for counting."""

    def __init__(self, name, shape, n=2):
        self.items = iter([{name: np.random.default_rng(i).standard_normal(shape)
                            .astype(np.float32)} for i in range(n)])

    def get_next(self):
        return next(self.items, None)


def _quantize(src, dst, kind, name, shape):
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_dynamic, quantize_static
    logging.disable(logging.WARNING)  # ORT's quantizer nags about pre-processing
    try:
        if kind == "dynamic":
            quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8)
        else:
            fmt = QuantFormat.QDQ if kind == "qdq" else QuantFormat.QOperator
            quantize_static(str(src), str(dst), _Reader(name, shape), quant_format=fmt,
                            per_channel=True)
    finally:
        logging.disable(logging.NOTSET)
    return dst


def _ort_optimized(src, dst):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.optimized_model_filepath = str(dst)
    so.log_severity_level = 3
    ort.InferenceSession(str(src), so, providers=["CPUExecutionProvider"])
    return dst


@pytest.fixture(scope="module")
def resnet(tmp_path_factory):
    torch.manual_seed(0)
    net = ResNet18()
    for m in net.modules():  # realistic BN statistics (the defaults fold to all-zero biases)
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.1, 0.1)
    net.eval()
    d = tmp_path_factory.mktemp("resnet")
    x = torch.randn(2, 3, 224, 224)  # batch 2: a batch-1 example can freeze the batch at 1
    names = ["x", "y"]
    files = {
        # BN kept as BatchNormalization nodes, so the torch parameter count survives
        "fp32": _export(net, (x,), d / "fp32.onnx", names,
                        training=torch.onnx.TrainingMode.PRESERVE, do_constant_folding=False),
        # the exporter's default: BN folded into the convs
        "fp32_folded": _export(net, (x,), d / "folded.onnx", names),
    }
    shape = (1, 3, 224, 224)
    for kind in ("qdq", "qoperator", "dynamic"):
        files[kind] = _quantize(files["fp32"], d / f"{kind}.onnx", kind, "x", shape)
    files["qdq_ort_optimized"] = _ort_optimized(files["qdq"], d / "qdq_opt.onnx")
    files["fp32_ort_optimized"] = _ort_optimized(files["fp32_folded"], d / "fp32_opt.onnx")
    return net, files


@pytest.mark.parametrize("variant", ["fp32", "qdq", "qoperator", "dynamic",
                                     "qdq_ort_optimized"])
def test_resnet18_exact_macs_and_params(resnet, variant):
    net, files = resnet
    c = count_model(files[variant])
    assert c.total_macs == RESNET18_MACS
    assert c.macs_by_kind == {"conv": RESNET18_CONV_MACS, "matmul": RESNET18_FC_MACS}
    assert c.params == RESNET18_PARAMS == sum(p.numel() for p in net.parameters())
    want_int8 = 0.0 if variant == "fp32" else 1.0
    assert c.int8_coverage == want_int8
    assert c.macs_by_precision["int8"] == (RESNET18_MACS if want_int8 else 0)


def test_resnet18_graph_forms_really_differ(resnet):
    """The variants are what their names say (a test that could pass on one file twice)."""
    _, files = resnet
    ops = {k: {(n.domain, n.op_type) for n in onnx.load(str(p), load_external_data=False)
               .graph.node} for k, p in files.items()}
    assert ("", "QLinearConv") in ops["qoperator"] and ("", "QGemm") not in ops["qoperator"]
    assert ("com.microsoft", "QGemm") in ops["qoperator"]
    assert ("", "ConvInteger") in ops["dynamic"] and ("", "MatMulInteger") in ops["dynamic"]
    assert ("", "DequantizeLinear") in ops["qdq"] and ("", "Conv") in ops["qdq"]
    assert ("com.microsoft", "QLinearConv") in ops["qdq_ort_optimized"]
    assert any(d == "com.microsoft.nchwc" for d, _ in ops["fp32_ort_optimized"])
    assert ("", "BatchNormalization") in ops["fp32"]
    assert ("", "BatchNormalization") not in ops["fp32_folded"]


@pytest.mark.parametrize("variant", ["fp32_folded", "fp32_ort_optimized"])
def test_resnet18_folded_bn(resnet, variant):
    """BN folded into the conv leaves a bias of C for its 2C parameters: exactly 4,800 fewer
    parameters; the MACs are the same."""
    _, files = resnet
    c = count_model(files[variant])
    assert c.total_macs == RESNET18_MACS
    assert c.macs_by_kind == {"conv": RESNET18_CONV_MACS, "matmul": RESNET18_FC_MACS}
    assert c.params == RESNET18_PARAMS - RESNET18_BN_CHANNELS


def test_resnet18_torch_side_count_agrees(resnet):
    net, _ = resnet
    assert torch_macs(net, torch.randn(1, 3, 224, 224)) == {
        "conv": RESNET18_CONV_MACS, "matmul": RESNET18_FC_MACS}


def test_resnet18_batch_and_weights(resnet):
    _, files = resnet
    c1 = count_model(files["fp32"])
    c3 = count_model(files["fp32"], batch=3)
    assert c3.total_macs == 3 * RESNET18_MACS
    assert c3.params == c1.params and c3.weight_bytes == c1.weight_bytes
    assert c3.peak_activation_bytes == 3 * c1.peak_activation_bytes
    # fp32 weights: 4 bytes per stored element (BN running stats included: flash holds them)
    assert c1.weight_bytes == 4 * (RESNET18_PARAMS + 2 * RESNET18_BN_CHANNELS)
    q = count_model(files["qdq"])
    assert q.weight_bytes_by_dtype["int8"] >= 11_166_912 + 512_000  # conv + fc weights
    assert q.weight_bytes < 0.3 * c1.weight_bytes
    assert q.peak_activation_bytes < 0.3 * c1.peak_activation_bytes  # uint8 activations


@pytest.mark.slow  # the dynamo exporter takes ~10 s on ResNet-18 here
def test_resnet18_dynamo_export_with_external_data(resnet, tmp_path):
    """The dynamo exporter writes the weights to a side file and folds BN: counted exactly
    without reading the weights."""
    net, _ = resnet
    path = _export(net, (torch.randn(2, 3, 224, 224),), tmp_path / "dynamo.onnx", ["x", "y"],
                   dynamo=True)
    assert path.with_name("dynamo.onnx.data").is_file() and path.stat().st_size < 1_000_000
    c = count_model(path)
    assert c.total_macs == RESNET18_MACS
    assert c.macs_by_kind == {"conv": RESNET18_CONV_MACS, "matmul": RESNET18_FC_MACS}
    assert c.params == RESNET18_PARAMS - RESNET18_BN_CHANNELS


# --- LSTM / GRU stacks against the hand formula ---------------------------------------------

class Seq(nn.Module):
    def __init__(self, rnn):
        super().__init__()
        self.rnn = rnn

    def forward(self, x):
        return self.rnn(x)[0]


def _rnn_formula(gates, inp, h, layers, steps, batch=1, dirs=1):
    return steps * batch * dirs * sum(gates * h * ((inp if k == 0 else h * dirs) + h)
                                      for k in range(layers))


@pytest.mark.parametrize("layers", [1, 2, 3, 4])
def test_lstm_layers_match_formula(tmp_path, layers):
    torch.manual_seed(layers)
    inp, h, steps = 24, 16, 7
    net = Seq(nn.LSTM(inp, h, layers, batch_first=True)).eval()
    path = _export(net, (torch.randn(2, steps, inp),), tmp_path / "lstm.onnx", ["x", "y"])
    c = count_model(path)
    want = _rnn_formula(4, inp, h, layers, steps)
    assert c.total_macs == c.macs_by_kind["lstm"] == want
    assert torch_macs(net, torch.randn(1, steps, inp)) == {"lstm": want}
    assert count_model(path, batch=5).total_macs == 5 * want
    assert c.params == sum(p.numel() for p in net.parameters())
    # gate arithmetic per step per layer: 21 per unit with biases (docs/budget.md)
    lstm_rows = [n for n in c.nodes if n.kind == "lstm"]
    assert len(lstm_rows) == layers
    assert sum(n.elementwise for n in lstm_rows) == steps * layers * 21 * h


def test_bidirectional_lstm_and_gru(tmp_path):
    torch.manual_seed(0)
    x = torch.randn(2, 6, 10)
    bi = Seq(nn.LSTM(10, 12, 2, batch_first=True, bidirectional=True)).eval()
    c = count_model(_export(bi, (x,), tmp_path / "bi.onnx", ["x", "y"]))
    assert c.total_macs == _rnn_formula(4, 10, 12, 2, 6, dirs=2)
    assert c.total_macs == torch_macs(bi, x[:1])["lstm"]
    gru = Seq(nn.GRU(10, 12, 2, batch_first=True)).eval()
    c = count_model(_export(gru, (x,), tmp_path / "gru.onnx", ["x", "y"]))
    assert c.total_macs == c.macs_by_kind["gru"] == _rnn_formula(3, 10, 12, 2, 6)


def test_lstm_dynamo_export(tmp_path):
    """The dynamo exporter computes the LSTM's reshape targets from Shape ops: still exact."""
    torch.manual_seed(0)
    net = Seq(nn.LSTM(8, 16, 2, batch_first=True)).eval()
    path = _export(net, (torch.randn(2, 5, 8),), tmp_path / "lstm.onnx", ["x", "y"],
                   dynamo=True)
    assert count_model(path).total_macs == _rnn_formula(4, 8, 16, 2, 5)


# --- a small CNN-LSTM: QDQ keeps the LSTM in FP32, dynamic quantization does not --------------

class CnnLstm(nn.Module):
    def __init__(self):
        super().__init__()
        self.enc = nn.Sequential(nn.Conv2d(3, 16, 4, 4), nn.ReLU(), nn.Conv2d(16, 32, 3, 2, 1),
                                 nn.ReLU(), nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.lstm = nn.LSTM(32, 32, 2, batch_first=True)
        self.head = nn.Linear(32, 10)

    def forward(self, x):
        b, t = x.shape[:2]
        f = self.enc(x.flatten(0, 1)).view(b, t, -1)
        return self.head(self.lstm(f)[0][:, -1])


CNN_LSTM_CONV = 5 * (16 * 16 * 16 * 3 * 16 + 32 * 8 * 8 * 16 * 9)
CNN_LSTM_LSTM = 5 * (4 * 32 * (32 + 32)) * 2
CNN_LSTM_FC = 320


@pytest.fixture(scope="module")
def cnn_lstm(tmp_path_factory):
    from onnxruntime.quantization.shape_inference import quant_pre_process
    torch.manual_seed(0)
    net = CnnLstm().eval()
    d = tmp_path_factory.mktemp("cnnlstm")
    fp32 = _export(net, (torch.randn(2, 5, 3, 64, 64),), d / "fp32.onnx", ["x", "y"])
    pre = d / "pre.onnx"
    quant_pre_process(str(fp32), str(pre))  # without it the LSTM weights are not constants
    shape = (1, 5, 3, 64, 64)
    return net, {"fp32": fp32, "qdq": _quantize(pre, d / "qdq.onnx", "qdq", "x", shape),
                 "dynamic": _quantize(pre, d / "dyn.onnx", "dynamic", "x", shape)}


def test_cnn_lstm_static_qdq_shows_fp32_lstm(cnn_lstm):
    net, files = cnn_lstm
    total = CNN_LSTM_CONV + CNN_LSTM_LSTM + CNN_LSTM_FC
    assert torch_macs(net, torch.randn(1, 5, 3, 64, 64)) == {
        "conv": CNN_LSTM_CONV, "lstm": CNN_LSTM_LSTM, "matmul": CNN_LSTM_FC}
    c = count_model(files["qdq"])
    assert c.total_macs == total
    assert c.macs_by_precision == {"int8": CNN_LSTM_CONV + CNN_LSTM_FC,
                                   "fp32": CNN_LSTM_LSTM, "other": 0}
    assert c.int8_coverage == pytest.approx((total - CNN_LSTM_LSTM) / total)
    assert {n.precision for n in c.nodes if n.kind == "lstm"} == {"fp32"}


def test_cnn_lstm_dynamic_quantization_counts_dq_lstm(cnn_lstm):
    _, files = cnn_lstm
    c = count_model(files["dynamic"])
    ops = {n.op_type for n in c.nodes}
    assert "com.microsoft.DynamicQuantizeLSTM" in ops
    assert c.total_macs == CNN_LSTM_CONV + CNN_LSTM_LSTM + CNN_LSTM_FC
    assert c.macs_by_kind["lstm"] == CNN_LSTM_LSTM
    assert c.int8_coverage == 1.0
    assert c.params == count_model(files["fp32"]).params


def test_cnn_lstm_ort_optimized_graphs(cnn_lstm, tmp_path):
    """ORT_ENABLE_ALL rewrites QDQ into com.microsoft QLinearConv/QGemm and the dynamic
    model's MatMul into DynamicQuantizeMatMul: same MACs, same precisions."""
    _, files = cnn_lstm
    qdq = count_model(_ort_optimized(files["qdq"], tmp_path / "qdq_opt.onnx"))
    dyn = count_model(_ort_optimized(files["dynamic"], tmp_path / "dyn_opt.onnx"))
    assert "com.microsoft.DynamicQuantizeMatMul" in {n.op_type for n in dyn.nodes}
    total = CNN_LSTM_CONV + CNN_LSTM_LSTM + CNN_LSTM_FC
    assert qdq.total_macs == total and dyn.total_macs == total
    assert qdq.macs_by_precision["fp32"] == CNN_LSTM_LSTM
    assert dyn.int8_coverage == 1.0


def test_qoperator_matmul_on_3d_input(tmp_path):
    """Linear on a (B, T, F) input exports as MatMul + Add: QLinearMatMul counts as MatMul,
    the bias behind QLinearAdd is a parameter."""
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(16, 24), nn.ReLU(), nn.Linear(24, 8)).eval()
    fp32 = _export(net, (torch.randn(2, 7, 16),), tmp_path / "mlp.onnx", ["x", "y"])
    q = _quantize(fp32, tmp_path / "q.onnx", "qoperator", "x", (1, 7, 16))
    c = count_model(q)
    assert "QLinearMatMul" in {n.op_type for n in c.nodes}
    assert c.total_macs == 7 * (16 * 24 + 24 * 8) == count_model(fp32).total_macs
    assert c.int8_coverage == 1.0
    assert c.params == sum(p.numel() for p in net.parameters())


# --- our own CNN-LSTM (edgetraj.train.model) ---------------------------------------------------------

def trajectorynet_formula(cfg) -> dict[str, int]:
    """The hand formula sheet for TrajectoryNet, from its config alone."""
    d, m = cfg.data, cfg.model
    h, w = d.image_height // 4, d.image_width // 4
    conv = m.stem_channels * h * w * 3 * 4 * 4  # 4x4 stride-4 patchify stem
    cin = m.stem_channels
    for cout, s in zip(m.conv_channels, m.conv_strides, strict=True):
        h, w = (h + 2 - 3) // s + 1, (w + 2 - 3) // s + 1
        conv += cout * h * w * cin * 9
        cin = cout
    if m.squeeze_channels:
        conv += m.squeeze_channels * h * w * cin  # 1x1 squeeze
        flat = m.squeeze_channels * h * w
    else:
        flat = cin
    fc = flat * m.enc_fc1 + m.enc_fc1 * m.enc_fc2
    per_frame = {"conv": conv, "matmul": fc}
    lstm_in = m.enc_fc2 + (2 if m.odometry else 0)
    hh = m.lstm_hidden
    lstm = d.n_past * sum(4 * hh * ((lstm_in if k == 0 else hh) + hh)
                          for k in range(m.lstm_layers))
    head = hh * m.head_fc1 + m.head_fc1 * m.head_fc2 + m.head_fc2 * 2 * d.horizon
    return {"conv": d.n_past * conv, "matmul": d.n_past * fc + head, "lstm": lstm,
            "per_frame": per_frame, "temporal": {"lstm": lstm, "matmul": head}}


def test_trajectorynet_default_matches_formula_sheet_and_torch(tmp_path):
    from edgetraj.config import Config
    from edgetraj.train.model import TrajectoryNet

    cfg = Config()
    torch.manual_seed(0)
    net = TrajectoryNet(cfg).eval()
    d = cfg.data
    frames = torch.randint(0, 255, (2, d.n_past, d.image_height, d.image_width, 3),
                           dtype=torch.uint8)
    sheet = trajectorynet_formula(cfg)
    want = {k: sheet[k] for k in ("conv", "matmul", "lstm")}
    # by hand for the default config (96x128 frames, n=5, H=5): 44,957,696 MACs per frame
    assert sheet["per_frame"]["conv"] + sheet["per_frame"]["matmul"] == 44_957_696
    assert sum(want.values()) == 226_493_696
    assert torch_macs(net, frames[:1]) == want
    # BN kept as nodes so torch's parameter count survives the export exactly
    path = _export(net, (frames,), tmp_path / "net.onnx", ["frames", "trajectory"],
                   training=torch.onnx.TrainingMode.PRESERVE, do_constant_folding=False)
    c = count_model(path)
    assert c.macs_by_kind == want
    assert c.params == sum(p.numel() for p in net.parameters())
    folded = count_model(_export(net, (frames,), tmp_path / "folded.onnx",
                                 ["frames", "trajectory"]))
    assert folded.macs_by_kind == want
    inp = onnx.load(str(path), load_external_data=False).graph.input[0]
    assert inp.type.tensor_type.elem_type == onnx.TensorProto.UINT8


def test_exported_artefacts_of_a_run(exported_dir):
    """The export's own files (tiny config): FP32 and INT8 count alike, and the window model
    is n encoder calls plus one temporal call."""
    import json

    from conftest import tiny_config

    sheet = trajectorynet_formula(tiny_config())
    n = tiny_config().data.n_past
    meta = json.loads((exported_dir / "export.json").read_text())
    assert meta  # the export wrote its record
    counts = {f: count_model(exported_dir / f"{f}.onnx") for f in (
        "model.fp32", "model.int8", "encoder.fp32", "encoder.int8", "temporal.fp32",
        "temporal.int8")}
    window = {k: sheet[k] for k in ("conv", "matmul", "lstm")}
    assert counts["model.fp32"].macs_by_kind == window
    assert counts["model.int8"].macs_by_kind == window
    assert counts["encoder.fp32"].macs_by_kind == sheet["per_frame"]
    assert counts["temporal.int8"].macs_by_kind == sheet["temporal"]
    assert counts["model.int8"].total_macs == n * counts["encoder.int8"].total_macs + \
        counts["temporal.int8"].total_macs
    assert counts["model.int8"].int8_coverage > 0.9
    assert counts["model.fp32"].int8_coverage == 0.0


# --- the counter's own conv/pool output-shape rule (used for contrib ops) vs torch ---------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=60, deadline=None)
@given(size=st.integers(5, 40), k=st.integers(1, 5), stride=st.integers(1, 3),
       pad=st.integers(0, 2), dil=st.integers(1, 2), ceil=st.booleans())
def test_conv_and_pool_output_shape_rule_matches_torch(size, k, stride, pad, dil, ceil):
    from edgetraj.budget.shapes import conv_out_spatial

    eff = dil * (k - 1) + 1
    if size + 2 * pad < eff:
        return
    attrs = {"strides": [stride, stride], "pads": [pad] * 4, "dilations": [dil, dil]}
    x = torch.zeros(1, 1, size, size + 3)
    conv = torch.nn.functional.conv2d(x, torch.zeros(1, 1, k, k), stride=stride,
                                      padding=pad, dilation=dil)
    assert conv_out_spatial([size, size + 3], [k, k], attrs) == list(conv.shape[2:])
    if 2 * pad <= k:  # torch's pooling limit on padding
        pool = torch.nn.functional.max_pool2d(x, k, stride, pad, dil, ceil_mode=ceil)
        want = list(pool.shape[2:])
        assert conv_out_spatial([size, size + 3], [k, k], attrs, ceil_mode=ceil) == want


@settings(max_examples=12, deadline=None)
@given(layers=st.lists(st.tuples(st.integers(1, 4), st.integers(1, 3), st.integers(0, 2),
                                 st.integers(1, 2), st.sampled_from([1, 2])),
                       min_size=1, max_size=3),
       hw=st.integers(12, 24), fc=st.integers(1, 9))
def test_random_cnn_exports_count_like_torch(tmp_path_factory, layers, hw, fc):
    """Random conv stacks (kernel, stride, padding, dilation, groups) + a Linear: the ONNX
    count equals the torch-side count of the same module, exactly."""
    mods, c, size = [], 4, hw
    for k, stride, pad, dil, groups in layers:
        if size + 2 * pad < dil * (k - 1) + 1:
            break
        mods += [nn.Conv2d(c, 4 * groups, k, stride, pad, dil, groups=groups), nn.ReLU()]
        c = 4 * groups
        size = (size + 2 * pad - dil * (k - 1) - 1) // stride + 1
    net = nn.Sequential(*mods, nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(c, fc)).eval()
    x = torch.randn(2, 4, hw, hw)
    path = _export(net, (x,), tmp_path_factory.mktemp("rnd") / "m.onnx", ["x", "y"])
    want = torch_macs(net, x[:1])
    c = count_model(path)
    assert c.macs_by_kind == want
    assert c.params == sum(p.numel() for p in net.parameters())
