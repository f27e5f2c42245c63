"""The budgeter on small hand-built ONNX graphs: counting rules, unknown ops, shapes, peak
memory, unsafe files, devices, the verdict and the CLI. (Exported-model oracles, ResNet-18
and our CNN-LSTM, are in test_budget_models.py.)"""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from onnx import TensorProto, helper, numpy_helper

from edgetraj.budget import (
    combine,
    count_model,
    load_device,
    shipped_devices,
    verdict,
)
from edgetraj.budget.verdict import npu_op_cycles
from edgetraj.cli import cli
from edgetraj.errors import EdgetrajError
from edgetraj.testing import random_weight, save_graph

F = TensorProto.FLOAT


_save = save_graph
_w = random_weight


def conv_model(path: Path, batch="N", hw=16, cin=3, cout=8, k=3, stride=1, groups=1) -> Path:
    x = helper.make_tensor_value_info("x", F, [batch, cin, hw, hw])
    y = helper.make_tensor_value_info("y", F, None)
    nodes = [helper.make_node("Conv", ["x", "w", "b"], ["c"], name="conv", pads=[1] * 4,
                              strides=[stride] * 2, group=groups),
             helper.make_node("Relu", ["c"], ["y"], name="relu")]
    return _save(path, nodes, [x], [y], [_w("w", cout, cin // groups, k, k), _w("b", cout)])


# --- counting rules -------------------------------------------------------------------------

def test_conv_formula_bias_activation_and_params(tmp_path):
    c = count_model(conv_model(tmp_path / "m.onnx", hw=16, cin=4, cout=8, stride=2))
    out = 8 * 8 * 8  # Cout * Hout * Wout
    assert c.total_macs == out * 4 * 3 * 3
    assert c.elementwise_ops == out + out  # bias add + ReLU, 1 per output each
    assert c.total_ops == 2 * c.total_macs + c.elementwise_ops
    assert c.params == 8 * 4 * 9 + 8
    assert c.weight_bytes == 4 * c.params
    g = count_model(conv_model(tmp_path / "g.onnx", hw=16, cin=8, cout=8, groups=4))
    assert g.total_macs == 8 * 16 * 16 * (8 // 4) * 9  # Cin/groups


def test_matmul_gemm_and_pool_rules(tmp_path):
    x = helper.make_tensor_value_info("x", F, [1, 6, 10, 10])
    y = helper.make_tensor_value_info("y", F, None)
    nodes = [helper.make_node("MaxPool", ["x"], ["p"], kernel_shape=[2, 2], strides=[2, 2]),
             helper.make_node("Flatten", ["p"], ["f"]),
             helper.make_node("Gemm", ["f", "w", "b"], ["g"], transB=1),
             helper.make_node("Reshape", ["g", "shape"], ["r"]),
             helper.make_node("MatMul", ["r", "w2"], ["y"])]
    inits = [_w("w", 12, 150), _w("b", 12),
             numpy_helper.from_array(np.array([1, 3, 4], np.int64), "shape"), _w("w2", 4, 5)]
    c = count_model(_save(tmp_path / "m.onnx", nodes, [x], [y], inits))
    assert c.macs_by_kind == {"matmul": 150 * 12 + 3 * 4 * 5}
    assert c.elementwise_ops == 600 + 12  # pooling 1/input element, bias 1/output
    assert c.params == 12 * 150 + 12 + 4 * 5  # the int64 shape is not a parameter


@pytest.mark.parametrize("equation, shapes, macs", [
    ("bij,bjk->bik", ([2, 3, 4], [2, 4, 5]), 2 * 3 * 4 * 5),
    ("...ij,...jk->...ik", ([2, 3, 4], [2, 4, 5]), 2 * 3 * 4 * 5),
    ("ij,jk,kl->il", ([3, 4], [4, 5], [5, 6]), 3 * 4 * 5 + 3 * 5 * 6),
    ("...ij,...jk->...ik", ([3, 4], [7, 2, 4, 5]), 7 * 2 * 3 * 4 * 5),
    ("ij->ji", ([3, 4],), 0),
])
def test_einsum(tmp_path, equation, shapes, macs):
    names = [f"x{k}" for k in range(len(shapes))]
    ins = [helper.make_tensor_value_info(n, F, s) for n, s in zip(names, shapes, strict=True)]
    y = helper.make_tensor_value_info("y", F, None)
    path = _save(tmp_path / "m.onnx", [helper.make_node("Einsum", names, ["y"],
                                                        equation=equation)], ins, [y])
    assert count_model(path).total_macs == macs


# every handler on a tiny node, and callers' own handlers: test_budget_handlers.py


# --- unknown ops: an error that names them, or a loud unknown row -------------------------------

def custom_op_model(path):
    """Relu, then acme.ops.Frobnicate (named 'frob'): an op no handler knows."""
    x = helper.make_tensor_value_info("x", F, [1, 4])
    y = helper.make_tensor_value_info("y", F, None)
    nodes = [helper.make_node("Relu", ["x"], ["r"]),
             helper.make_node("Frobnicate", ["r"], ["y"], name="frob", domain="acme.ops")]
    return _save(path, nodes, [x], [y], domains=["acme.ops"])


def test_unknown_op_is_an_error_naming_it(tmp_path):
    path = custom_op_model(tmp_path / "m.onnx")
    with pytest.raises(EdgetrajError, match=r"'frob'.*acme\.ops\.Frobnicate.*--allow-unknown"):
        count_model(path)
    with pytest.warns(UserWarning, match="UNKNOWN OP, NOT COUNTED.*Frobnicate"):
        c = count_model(path, allow_unknown=True)
    assert c.unknown_ops == ["acme.ops.Frobnicate"]
    row = [n for n in c.nodes if n.unknown]
    assert [r.name for r in row] == ["frob"]
    r = CliRunner().invoke(cli, ["budget", "--model", str(path)])
    assert r.exit_code == 2 and "Frobnicate" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(cli, ["budget", "--model", str(path), "--allow-unknown", "--json"])
    assert r.exit_code == 0, r.output
    assert "WARNING" in r.stderr and "Frobnicate" in r.stderr
    data = json.loads(r.stdout)
    assert data["unknown_ops"] == ["acme.ops.Frobnicate"] and data["complete"] is False


def test_control_flow_is_not_silently_zero(tmp_path):
    body = helper.make_graph(
        [helper.make_node("Identity", ["c_in"], ["c_out"])], "body",
        [helper.make_tensor_value_info("i", TensorProto.INT64, []),
         helper.make_tensor_value_info("c_in", TensorProto.BOOL, [])],
        [helper.make_tensor_value_info("c_out", TensorProto.BOOL, [])])
    x = helper.make_tensor_value_info("n", TensorProto.INT64, [])
    c = helper.make_tensor_value_info("cond", TensorProto.BOOL, [])
    path = _save(tmp_path / "loop.onnx", [helper.make_node("Loop", ["n", "cond"], [],
                                                           body=body, name="loop")],
                 [x, c], [])
    with pytest.raises(EdgetrajError, match="Loop.*control flow"):
        count_model(path)


# --- shapes: symbolic batch, other symbolic dims ---------------------------------------------

def test_symbolic_batch_and_named_dims(tmp_path):
    path = conv_model(tmp_path / "m.onnx", batch="batch")
    one = count_model(path).total_macs
    assert count_model(path, batch=4).total_macs == 4 * one
    x = helper.make_tensor_value_info("x", F, ["batch", "seq", 8])
    y = helper.make_tensor_value_info("y", F, None)
    seq = _save(tmp_path / "seq.onnx", [helper.make_node("MatMul", ["x", "w"], ["y"])], [x],
                [y], [_w("w", 8, 3)])
    with pytest.raises(EdgetrajError, match="seq.*--dim seq=N"):
        count_model(seq)
    assert count_model(seq, dims={"seq": 7}).total_macs == 7 * 8 * 3
    r = CliRunner().invoke(cli, ["budget", "--model", str(seq), "--dim", "seq=7", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["total_macs"] == 7 * 8 * 3
    r = CliRunner().invoke(cli, ["budget", "--model", str(seq), "--dim", "seq=x"])
    assert r.exit_code == 2 and "--dim" in r.output


def test_fixed_batch_is_not_silently_rescaled(tmp_path):
    """A model exported with its batch fixed (the dynamo exporter does this with a batch-1
    example) cannot be counted at another batch: an error, not a silent batch-1 count."""
    path = conv_model(tmp_path / "m.onnx", batch=1)
    assert count_model(path).total_macs == count_model(
        conv_model(tmp_path / "d.onnx", batch="N")).total_macs
    fixed2 = count_model(conv_model(tmp_path / "two.onnx", batch=2))
    assert fixed2.batch == 2 and fixed2.total_macs == 2 * count_model(path).total_macs
    with pytest.raises(EdgetrajError, match="--batch 2.*no symbolic batch"):
        count_model(path, batch=2)


def test_ceil_mode_pool_counts_what_runs(tmp_path):
    """7 -> MaxPool(k2, s2, pad 1, ceil): onnx's inference at opset 17 says 5, onnxruntime
    (and torch) run 4, because the last window would start in the padding. The conv after
    it is counted on what runs."""
    import onnxruntime as ort

    x = helper.make_tensor_value_info("x", F, [1, 2, 7, 7])
    y = helper.make_tensor_value_info("y", F, None)
    nodes = [helper.make_node("MaxPool", ["x"], ["p"], kernel_shape=[2, 2], strides=[2, 2],
                              pads=[1] * 4, ceil_mode=1),
             helper.make_node("Conv", ["p", "w"], ["y"])]
    path = _save(tmp_path / "m.onnx", nodes, [x], [y], [_w("w", 3, 2, 1, 1)])
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    ran = sess.run(None, {"x": np.zeros((1, 2, 7, 7), np.float32)})[0].shape
    assert ran == (1, 3, 4, 4)
    c = count_model(path)
    assert c.nodes[1].output_shape == list(ran)
    assert c.total_macs == 3 * 4 * 4 * 2


def test_contrib_op_shapes_are_inferred(tmp_path):
    """onnx knows nothing of com.microsoft ops: the counter's own rules give the shapes."""
    x = helper.make_tensor_value_info("x", F, [1, 4, 8, 8])
    y = helper.make_tensor_value_info("y", F, None)
    nodes = [helper.make_node("FusedConv", ["x", "w", "b"], ["c"], domain="com.microsoft",
                              activation="Relu", pads=[1] * 4, kernel_shape=[3, 3]),
             helper.make_node("FusedConv", ["c", "w2"], ["y"], domain="com.microsoft",
                              strides=[2, 2], kernel_shape=[1, 1])]
    path = _save(tmp_path / "m.onnx", nodes, [x], [y], [_w("w", 6, 4, 3, 3), _w("b", 6),
                                                         _w("w2", 5, 6, 1, 1)],
                 domains=["com.microsoft"])
    c = count_model(path)
    assert c.total_macs == 6 * 64 * 4 * 9 + 5 * 16 * 6
    assert c.nodes[1].output_shape == [1, 5, 4, 4]


def test_onnxruntime_fills_shapes_onnx_cannot_infer(tmp_path):
    """SkipLayerNormalization (com.microsoft) has no shape rule here: onnxruntime's own
    inference gives its output shape, so the MatMul after it is still counted exactly."""
    x = helper.make_tensor_value_info("x", F, [1, 4, 8])
    y = helper.make_tensor_value_info("y", F, None)
    nodes = [helper.make_node("SkipLayerNormalization", ["x", "x", "g", "b"], ["s"],
                              domain="com.microsoft"),
             helper.make_node("MatMul", ["s", "w"], ["y"])]
    inits = [_w("g", 8), _w("b", 8), _w("w", 8, 3)]
    c = count_model(_save(tmp_path / "m.onnx", nodes, [x], [y], inits,
                          domains=["com.microsoft"]))
    assert c.total_macs == 4 * 8 * 3
    assert c.ort_shapes >= 1 and c.summary()["shapes_from_onnxruntime"] == c.ort_shapes


def test_long_graph_does_not_recurse_too_deep(tmp_path):
    x = helper.make_tensor_value_info("t0", F, [1, 10])
    y = helper.make_tensor_value_info("t3000", F, None)
    nodes = [helper.make_node("Relu", [f"t{i}"], [f"t{i + 1}"]) for i in range(3000)]
    c = count_model(_save(tmp_path / "m.onnx", nodes, [x], [y]))
    assert c.elementwise_ops == 3000 * 10 and c.peak_activation_bytes == 80


# --- peak activation memory over tensor lifetimes ----------------------------------------------

def test_peak_activation_by_hand(tmp_path):
    """x -> a=Relu(x) -> b=Relu(a) -> c=Add(a, b) -> y=Reshape(c): 1000 floats each.
    Step 0 holds x, a; step 1 a, b; step 2 a, b, c = 12,000 bytes; the Reshape is a view."""
    x = helper.make_tensor_value_info("x", F, [1, 1000])
    y = helper.make_tensor_value_info("y", F, None)
    nodes = [helper.make_node("Relu", ["x"], ["a"], name="r1"),
             helper.make_node("Relu", ["a"], ["b"], name="r2"),
             helper.make_node("Add", ["a", "b"], ["c"], name="add"),
             helper.make_node("Reshape", ["c", "s"], ["y"], name="view")]
    s = numpy_helper.from_array(np.array([10, 100], np.int64), "s")
    c = count_model(_save(tmp_path / "m.onnx", nodes, [x], [y], [s]))
    assert c.peak_activation_bytes == 12_000
    assert c.peak_at == "add"
    assert c.elementwise_ops == 3000 and c.params == 0


# --- unsafe or wrong files ---------------------------------------------------------------------

def _external_model(tmp_path: Path, location: str, length: int = 4 * 64) -> Path:
    x = helper.make_tensor_value_info("x", F, [1, 64])
    y = helper.make_tensor_value_info("y", F, None)
    w = TensorProto(name="w", data_type=F, dims=[64, 64])
    w.data_location = TensorProto.EXTERNAL
    for k, v in (("location", location), ("offset", "0"), ("length", str(4 * 64 * 64))):
        entry = w.external_data.add()
        entry.key, entry.value = k, v
    path = tmp_path / "models" / "m.onnx"
    path.parent.mkdir(parents=True, exist_ok=True)
    return _save(path, [helper.make_node("MatMul", ["x", "w"], ["y"])], [x], [y], [w])


def test_external_data_inside_folder_is_counted_without_reading_it(tmp_path):
    path = _external_model(tmp_path, "weights.bin")
    (path.parent / "weights.bin").write_bytes(b"\0" * (4 * 64 * 64))
    c = count_model(path)
    assert c.total_macs == 64 * 64 and c.params == 64 * 64


@pytest.mark.parametrize("location, message", [
    ("../secret.bin", "outside the model's folder"),
    ("sub/../../secret.bin", "outside the model's folder"),
    ("/etc/passwd", "absolute"),
    ("C:/Windows/secret.bin", "absolute"),
    ("missing.bin", "missing"),
])
def test_external_data_traversal_is_refused(tmp_path, location, message):
    (tmp_path / "secret.bin").write_bytes(b"\0" * (4 * 64 * 64))
    path = _external_model(tmp_path, location)
    with pytest.raises(EdgetrajError, match=message):
        count_model(path)
    r = CliRunner().invoke(cli, ["budget", "--model", str(path)])
    assert r.exit_code == 2 and message in r.output and "Traceback" not in r.output


def test_external_data_symlink_out_of_folder_and_short_file(tmp_path):
    (tmp_path / "secret.bin").write_bytes(b"\0" * (4 * 64 * 64))
    path = _external_model(tmp_path, "link.bin")
    os.symlink(tmp_path / "secret.bin", path.parent / "link.bin")
    with pytest.raises(EdgetrajError, match="outside the model's folder"):
        count_model(path)
    path = _external_model(tmp_path / "b", "short.bin")
    (path.parent / "short.bin").write_bytes(b"\0" * 100)
    with pytest.raises(EdgetrajError, match="beyond the end"):
        count_model(path)


@pytest.mark.parametrize("name, words", [
    ("text.onnx", "text file"),
    ("pickle.onnx", "pickle"),
    ("zip.onnx", "zip"),
    ("empty.onnx", "empty"),
    ("truncated.onnx", "not an ONNX model"),
])
def test_non_onnx_files_are_refused_in_one_line(tmp_path, name, words):
    good = conv_model(tmp_path / "good.onnx").read_bytes()
    data = {"text.onnx": b"this is not a model\n",
            "pickle.onnx": pickle.dumps({"weights": [1, 2, 3]}),
            "zip.onnx": b"PK\x03\x04" + b"\0" * 40,
            "empty.onnx": b"",
            "truncated.onnx": good[: len(good) // 2]}[name]
    p = tmp_path / name
    p.write_bytes(data)
    with pytest.raises(EdgetrajError, match=words):
        count_model(p)
    r = CliRunner().invoke(cli, ["budget", "--model", str(p)])
    assert r.exit_code == 2
    assert len(r.output.strip().splitlines()) == 1 and name in r.output, r.output


def test_missing_file_is_refused(tmp_path):
    with pytest.raises(EdgetrajError, match="no such file"):
        count_model(tmp_path / "absent.onnx")


def test_size_bound_is_checked_before_reading(tmp_path):
    path = conv_model(tmp_path / "m.onnx")
    with pytest.raises(EdgetrajError, match="--max-bytes"):
        count_model(path, max_bytes=100)
    r = CliRunner().invoke(cli, ["budget", "--model", str(path), "--max-bytes", "100"])
    assert r.exit_code == 2 and "--max-bytes" in r.output


# --- devices ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", shipped_devices())
def test_shipped_device_loads_and_cites_its_source(name):
    dev = load_device(name)
    text = Path(dev.source).read_text()
    assert "Source" in text or "source" in text
    assert dev.sram_bytes > 0 and dev.flash_bytes > 0 and dev.cpu_gops > 0


def test_shipped_devices_and_their_figures():
    assert {"generic-npu-1tops", "ethos-u55-256", "ethos-u65-512", "k210-kpu",
            "rpi4-cpu"} <= set(shipped_devices())
    u55, u65 = load_device("ethos-u55-256"), load_device("ethos-u65-512")
    # clocks of Vela's default system configs (U55 High_End_Embedded 500 MHz, U65
    # Client_Server 1 GHz); Vela places int8 LSTM cells on the NPU, never dynamic quantization
    assert u55.peak_int8_tops == pytest.approx(256 * 2 * 500e6 / 1e12)
    assert u65.peak_int8_tops == pytest.approx(512 * 2 * 1e9 / 1e12)
    assert "LSTM" in u55.supported_ops and "LSTM" in u65.supported_ops
    assert not u55.dynamic_quantization and not u65.dynamic_quantization
    assert not load_device("rpi4-cpu").has_accelerator
    assert load_device("k210-kpu").conv_kernel_sizes == (1, 3)


def _device_file(tmp_path, **over) -> Path:
    fields = {"peak_int8_tops": "1.0", "utilisation": "0.5", "sram_bytes": "1000000",
              "flash_bytes": "1000000", "gops": "1.0"} | over
    text = f"""name = "mine"
[accelerator]
peak_int8_tops = {fields['peak_int8_tops']}
utilisation = {fields['utilisation']}
precisions = ["int8"]
supported_ops = ["Conv"]
[host_cpu]
gops = {fields['gops']}
[memory]
sram_bytes = {fields['sram_bytes']}
flash_bytes = {fields['flash_bytes']}
"""
    p = tmp_path / "mine.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("field, value, message", [
    ("utilisation", "1.5", r"\[accelerator\] utilisation: must be at most 1"),
    ("sram_bytes", '"lots"', r"\[memory\] sram_bytes: must be int"),
])
def test_bad_device_field_is_named(tmp_path, field, value, message):
    with pytest.raises(EdgetrajError, match=message):
        load_device(_device_file(tmp_path, **{field: value}))


def test_user_device_file_bad_toml_and_unknown_name(tmp_path):
    assert load_device(_device_file(tmp_path)).name == "mine"
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [")
    with pytest.raises(EdgetrajError, match="not valid TOML"):
        load_device(bad)
    with pytest.raises(EdgetrajError, match="unknown device 'nope'.*ethos-u55-256"):
        load_device("nope")


# --- the verdict --------------------------------------------------------------------------

def _qdq_conv_lstm(tmp_path) -> Path:
    """uint8 x -> DQ -> Conv (int8 weights via DQ) -> Q -> DQ -> reshape -> LSTM (fp32)."""
    x = helper.make_tensor_value_info("x", TensorProto.UINT8, [1, 3, 8, 8])
    y = helper.make_tensor_value_info("y", F, None)
    s = numpy_helper.from_array(np.array(0.02, np.float32), "s")
    zp = numpy_helper.from_array(np.array(128, np.uint8), "zp")
    wq = numpy_helper.from_array(np.ones((4, 3, 3, 3), np.int8), "wq")
    wzp = numpy_helper.from_array(np.array(0, np.int8), "wzp")
    shape = numpy_helper.from_array(np.array([1, 1, 4 * 64], np.int64), "shape")
    h = 8
    nodes = [
        helper.make_node("DequantizeLinear", ["x", "s", "zp"], ["xf"]),
        helper.make_node("DequantizeLinear", ["wq", "s", "wzp"], ["wf"]),
        helper.make_node("Conv", ["xf", "wf"], ["c"], pads=[1] * 4, name="conv"),
        helper.make_node("QuantizeLinear", ["c", "s", "zp"], ["cq"]),
        helper.make_node("DequantizeLinear", ["cq", "s", "zp"], ["cf"]),
        helper.make_node("Reshape", ["cf", "shape"], ["seq"]),
        helper.make_node("LSTM", ["seq", "W", "R", "B"], ["y"], hidden_size=h, name="lstm"),
    ]
    inits = [s, zp, wq, wzp, shape, _w("W", 1, 4 * h, 256), _w("R", 1, 4 * h, h),
             _w("B", 1, 8 * h)]
    return _save(tmp_path / "qdq.onnx", nodes, [x], [y], inits)


CONV_MACS = 4 * 64 * 3 * 9
LSTM_MACS = 4 * 8 * (256 + 8)


def test_qdq_precision_and_lstm_fallback_on_ethos(tmp_path):
    c = count_model(_qdq_conv_lstm(tmp_path))
    assert c.macs_by_precision == {"int8": CONV_MACS, "fp32": LSTM_MACS, "other": 0}
    assert c.int8_coverage == pytest.approx(CONV_MACS / (CONV_MACS + LSTM_MACS))
    assert c.params == 4 * 3 * 9 + 4 * 8 * 256 + 4 * 8 * 8 + 8 * 8
    # Q/DQ taken as fused: x stays uint8 (192 B) into the conv, whose output is stored as
    # its quantized form (256 B, not 1024 B of float): peak 448 B at the conv
    assert c.peak_activation_bytes == 192 + 256 and c.peak_at == "conv"
    dev = load_device("ethos-u55-256")
    v = verdict(c, dev, fps=10)
    conv_ops = 2 * CONV_MACS  # no bias, no activation
    lstm = next(n for n in c.nodes if n.kind == "lstm")
    assert v["accelerator_macs"] == CONV_MACS and v["fallback_macs"] == LSTM_MACS
    assert "LSTM (fp32)" in v["fallback_ops_by_op"]
    cpu_ops = v["fallback_ops"]
    assert cpu_ops >= lstm.ops
    acc_ops = v["accelerator_ops"]
    assert acc_ops >= conv_ops
    # Ethos-U: the accelerator side is timed as Vela does (per op cycles at the clock)
    npu = sum(npu_op_cycles(n, dev.vela, dev.vela.mode()) for n in c.nodes
              if n.canonical in dev.supported_ops and n.precision in dev.precisions)
    want = npu / dev.vela.core_clock_hz + sum(
        n.ops / ((dev.cpu_gops_int8 if n.precision == "int8" else dev.cpu_gops) * 1e9)
        for n in c.nodes if n.ops and not (n.canonical in dev.supported_ops
                                           and n.precision in dev.precisions))
    assert v["time_per_inference_s"] == pytest.approx(want)
    assert v["required_tops"] == pytest.approx(c.total_ops * 10 / 1e12)
    assert v["within_budget"] and v["headroom"] > 0.99
    # a generic NPU that runs LSTM in int8 only still sends this fp32 LSTM to the host
    g = verdict(c, load_device("generic-npu-1tops"), fps=10)
    assert g["fallback_macs"] == LSTM_MACS


def test_over_budget_names_each_limit(tmp_path):
    c = count_model(conv_model(tmp_path / "m.onnx", hw=64, cin=16, cout=32))
    small = load_device(_device_file(tmp_path, sram_bytes="1000", flash_bytes="100",
                                     peak_int8_tops="0.000001"))
    v = verdict(c, small, fps=30)
    assert not v["within_budget"]
    text = " ".join(v["over_budget"])
    assert "time" in text and "flash" in text and "sram" in text
    assert v["headroom"] < 0
    ok = verdict(c, load_device(_device_file(tmp_path / "..", sram_bytes="10000000",
                                             flash_bytes="10000000")), fps=1)
    assert ok["within_budget"] and ok["over_budget"] == []


@pytest.mark.parametrize("k", [3, 5])
def test_fp32_convs_never_run_on_an_int8_kpu(tmp_path, k):
    c = count_model(conv_model(tmp_path / "m.onnx", k=k))
    assert verdict(c, load_device("k210-kpu"))["accelerator_macs"] == 0


def test_kernel_size_limit_sends_conv_to_host(tmp_path):
    k210 = load_device("k210-kpu")
    q = count_model(_qdq_conv_lstm(tmp_path))
    assert verdict(q, k210)["accelerator_macs"] == CONV_MACS  # int8 3x3: on the KPU
    assert q.nodes[[n.name for n in q.nodes].index("conv")].conv_kernel == [3, 3]
    small = replace(k210, conv_kernel_sizes=(1,))  # the same conv on a 1x1-only KPU
    assert verdict(q, small)["accelerator_macs"] == 0


def test_combine_for_streaming(tmp_path):
    a = count_model(conv_model(tmp_path / "a.onnx"))
    b = count_model(_qdq_conv_lstm(tmp_path))
    both = combine([a, b], "frame")
    assert both.total_macs == a.total_macs + b.total_macs
    assert both.weight_bytes == a.weight_bytes + b.weight_bytes
    assert both.peak_activation_bytes == max(a.peak_activation_bytes, b.peak_activation_bytes)


# --- the CLI -------------------------------------------------------------------------------

def test_cli_json_keys_exit_codes_per_layer_and_streaming(tmp_path):
    enc = conv_model(tmp_path / "enc.onnx")
    temporal = _qdq_conv_lstm(tmp_path)
    run = CliRunner().invoke
    r = run(cli, ["budget", "--model", str(enc), "--json", "--device", "ethos-u55-256", "--fps",
                  "10"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert not {"total_macs", "int8_macs", "int8_coverage", "params", "weight_bytes",
                "peak_activation_bytes", "required_tops", "device", "fps",
                "within_budget"} - set(d)
    assert d["device"] == "ethos-u55-256" and d["fps"] == 10 and d["within_budget"] is True
    assert d["total_macs"] == count_model(enc).total_macs
    r = run(cli, ["budget", "--model", str(enc), "--per-layer"])
    assert r.exit_code == 0 and "conv" in r.stdout and "relu" in r.stdout
    assert "core MACs" in r.stdout and "convention" in r.stdout
    r = run(cli, ["budget", "--model", str(enc), "--fps", "1e9", "--device", "rpi4-cpu"])
    assert r.exit_code == 3 and "over budget" in r.output and "time" in r.output
    tiny = _device_file(tmp_path, sram_bytes="100")
    r = run(cli, ["budget", "--model", str(enc), "--device", str(tiny), "--fps", "1"])
    assert r.exit_code == 3 and "sram" in r.output and "time" not in r.stderr
    r = run(cli, ["budget", "--model", str(enc), "--device", "nope"])
    assert r.exit_code == 2 and "unknown device" in r.output
    r = run(cli, ["budget", "--model", str(enc), "--fps", "0"])
    assert r.exit_code == 2 and "--fps" in r.output
    r = run(cli, ["budget", "--model", str(enc), "--streaming", str(enc), str(temporal),
                  "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    s = d["streaming"]
    assert s["total_macs"] == count_model(enc).total_macs + count_model(temporal).total_macs
    assert s["encoder"]["total_macs"] == d["total_macs"]
    assert d["decided_by"] == "streaming"


def test_budget_path_never_imports_torch(tmp_path):
    path = conv_model(tmp_path / "m.onnx")
    code = ("import sys; from click.testing import CliRunner; from edgetraj.cli import cli; "
            f"r = CliRunner().invoke(cli, ['budget', '--model', {str(path)!r}, '--json']); "
            "assert r.exit_code == 0, r.output; "
            "assert 'torch' not in sys.modules, 'torch imported'; "
            "assert 'onnxruntime' not in sys.modules, 'onnxruntime imported'")
    with warnings.catch_warnings():
        subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


# --- sparse initializers and tensors inside attributes (control-flow bodies) -----------------

def _sparse_matmul_model(path: Path, location: str | None = None) -> Path:
    """x (1, 2) @ w (2, 4), w a sparse initializer of 2 non-zeros (checker- and ORT-valid);
    with `location`, its values live in that external file."""
    import onnx

    values = numpy_helper.from_array(np.array([1.0, 2.0], np.float32), "w")
    if location is not None:
        values.ClearField("raw_data")
        values.data_location = TensorProto.EXTERNAL
        for k, v in (("location", location), ("offset", "0"), ("length", "8")):
            entry = values.external_data.add()
            entry.key, entry.value = k, v
    sparse = helper.make_sparse_tensor(values, numpy_helper.from_array(
        np.array([0, 5], np.int64), "w_idx"), [2, 4])
    graph = helper.make_graph([helper.make_node("MatMul", ["x", "w"], ["y"])], "g",
                              [helper.make_tensor_value_info("x", F, [1, 2])],
                              [helper.make_tensor_value_info("y", F, [1, 4])],
                              sparse_initializer=[sparse])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return path


def test_sparse_initializer_is_counted_as_the_dense_tensor_a_runtime_holds(tmp_path):
    import onnxruntime as ort

    path = _sparse_matmul_model(tmp_path / "sparse.onnx")
    y = ort.InferenceSession(str(path)).run(None, {"x": np.ones((1, 2), np.float32)})[0]
    assert y.tolist() == [[1.0, 2.0, 0.0, 0.0]]  # a valid model ORT runs
    c = count_model(path)
    assert c.total_macs == 2 * 4 and c.params == 8
    r = CliRunner().invoke(cli, ["budget", "--model", str(path), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["total_macs"] == 8


@pytest.mark.parametrize("location, message", [
    ("../secret.bin", "outside the model's folder"),
    ("/etc/passwd", "absolute"),
    ("missing.bin", "missing"),
])
def test_sparse_initializer_external_data_is_checked(tmp_path, location, message):
    (tmp_path / "secret.bin").write_bytes(b"\0" * 8)
    path = _sparse_matmul_model(tmp_path / "models" / "m.onnx", location)
    r = CliRunner().invoke(cli, ["budget", "--model", str(path)])
    assert r.exit_code == 2 and message in r.stderr and "Traceback" not in r.output, r.output


def test_sparse_initializer_inside_the_folder_is_read(tmp_path):
    path = _sparse_matmul_model(tmp_path / "models" / "m.onnx", "w.bin")
    (path.parent / "w.bin").write_bytes(np.array([1.0, 2.0], np.float32).tobytes())
    assert count_model(path).total_macs == 8


def _external_tensor(name: str, location: str) -> TensorProto:
    t = TensorProto(name=name, data_type=F, dims=[4])
    t.data_location = TensorProto.EXTERNAL
    for k, v in (("location", location), ("offset", "0"), ("length", "16")):
        entry = t.external_data.add()
        entry.key, entry.value = k, v
    return t


def _if_model(path: Path, then_const: helper.AttributeProto | None = None,
              attr_field: str = "value") -> Path:
    """An If whose branches are Constants: the then-branch's tensor is given (external
    data, say) in attribute `attr_field` (value, sparse_value)."""
    def branch(name, attrs):
        return helper.make_graph([helper.make_node("Constant", [], [f"{name}_out"], **attrs)],
                                 name, [], [helper.make_tensor_value_info(f"{name}_out", F,
                                                                          [4])])
    const = numpy_helper.from_array(np.zeros(4, np.float32), "c")
    then = branch("then", {attr_field: then_const} if then_const is not None
                  else {"value": const})
    other = branch("else", {"value": const})
    node = helper.make_node("If", ["cond"], ["y"], then_branch=then, else_branch=other)
    path.parent.mkdir(parents=True, exist_ok=True)
    return _save(path, [node], [helper.make_tensor_value_info("cond", TensorProto.BOOL, [])],
                 [helper.make_tensor_value_info("y", F, [4])])


@pytest.mark.parametrize("attr_field", ["value", "sparse_value"])
@pytest.mark.parametrize("location, message", [
    ("../../secret.bin", "outside the model's folder"),
    ("/etc/passwd", "absolute"),
])
def test_external_data_inside_control_flow_bodies_is_checked(tmp_path, attr_field, location,
                                                              message):
    (tmp_path / "secret.bin").write_bytes(b"\0" * 16)
    tensor = _external_tensor("c", location)
    if attr_field == "sparse_value":
        tensor = helper.make_sparse_tensor(tensor, numpy_helper.from_array(
            np.arange(4, dtype=np.int64), "c_idx"), [4])
    path = _if_model(tmp_path / "models" / "sub" / "if.onnx", tensor, attr_field)
    r = CliRunner().invoke(cli, ["budget", "--model", str(path)])
    assert r.exit_code == 2 and message in r.stderr and "Traceback" not in r.output, r.output


def test_tensors_in_an_attribute_of_an_undeclared_type_are_checked_too(tmp_path):
    # a file may fill the `tensors` field of an attribute whose type says INT: a reader that
    # trusts the type would skip it, a runtime may not
    attr = helper.make_attribute("value_int", 1)
    attr.tensors.append(_external_tensor("c", "/etc/passwd"))
    node = helper.make_node("Constant", [], ["y"])
    node.attribute.append(attr)
    path = _save(tmp_path / "c.onnx", [node], [], [helper.make_tensor_value_info("y", F, [])])
    with pytest.raises(EdgetrajError, match="absolute"):
        count_model(path)
