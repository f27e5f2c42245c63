"""The Ethos-U target: `export_run(target=...)`'s TFLite files, Vela's verdict on them, and
`budget` against Vela (docs/npu.md).

The export tests need the npu extra (litert-torch, ai-edge-litert, ethos-u-vela) and skip
cleanly without it, so `make test` runs the rest; `make test-npu` builds .venv-npu and runs
them all. What needs no extra (the option errors, Vela's file parsers, the profiles'
placement rules on ONNX files) always runs.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from edgetraj.budget import load_device, shipped_devices
from edgetraj.budget import vela as vela_mod
from edgetraj.budget.report import budget
from edgetraj.errors import EdgetrajError

NPU_EXTRA = all(importlib.util.find_spec(m) for m in ("litert_torch", "ai_edge_litert", "ethosu"))
needs_npu = pytest.mark.skipif(not NPU_EXTRA, reason="needs the npu extra (make test-npu)")
needs_vela = pytest.mark.skipif(not vela_mod.vela_available(), reason="needs ethos-u-vela")
ETHOS = [d for d in shipped_devices() if load_device(d).vela is not None]
MODELS = ("model", "encoder", "step")
ROOT = Path(__file__).resolve().parents[1]


# ---- options: no extra needed ---------------------------------------------------------------

def test_unknown_target_is_one_line(trained_run, tmp_path):
    from edgetraj.export.pipeline import export_run

    with pytest.raises(EdgetrajError, match=r"--target: unknown target 'ethos-u99'.*host"):
        export_run(trained_run, tmp_path / "out", target="ethos-u99")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_npu_target_without_the_extra_is_one_line(trained_run, tmp_path, monkeypatch):
    from edgetraj.export.pipeline import export_run

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "litert_torch" else real(name, *a))
    with pytest.raises(EdgetrajError, match=r"needs the npu extra \(.*litert-torch.* missing\)"):
        export_run(trained_run, tmp_path / "out", target="ethos-u55-256")


def test_shipped_ethos_profiles_name_their_recipe_and_memory_modes():
    assert set(ETHOS) >= {"ethos-u55-256", "ethos-u65-512"}
    for name in ETHOS:
        d = load_device(name)
        assert d.int8_recipe == "s8s8" and not d.dynamic_quantization
        assert d.vela.memory_mode in d.vela.memory_modes and "LSTM" in d.supported_ops
        assert "UNIDIRECTIONAL_SEQUENCE_LSTM" in d.vela.tflite_ops
    with pytest.raises(EdgetrajError, match="--memory-mode: 'Nope' is not one of"):
        load_device("ethos-u55-256").vela.mode("Nope")


@needs_vela
@pytest.mark.parametrize("name", ETHOS)
def test_profile_numbers_are_vela_ini_numbers(name):
    """The clock and bytes/cycle in the profile are what Vela's own vela.ini gives, and
    every memory mode puts weights and feature maps where vela.ini does."""
    v = load_device(name).vela
    for mode in v.memory_modes:
        ini = vela_mod.memory_model(v.accelerator, v.system_config, mode)
        assert ini["core_clock_hz"] == v.core_clock_hz
        assert {k: m["bytes_per_cycle"] for k, m in ini["memories"].items()} == v.memories
        m = v.mode(mode)
        assert (m["weights"], m["feature_maps"]) == (ini["weights_in"], ini["feature_maps_in"])
        assert m.get("cache_bytes") == ini["arena_cache_bytes"]
    assert (v.system_config, v.memory_mode) == vela_mod.DEFAULTS[v.accelerator.rsplit("-", 1)[0]]


@needs_vela
def test_profile_op_list_is_vela_supported_operators():
    from ethosu.vela import tflite_mapping
    from ethosu.vela.tflite.BuiltinOperator import BuiltinOperator
    from ethosu.vela.tflite_supported_operators import TFLiteSupportedOperators

    names = {v: k for k, v in vars(BuiltinOperator).items() if not k.startswith("_")}
    vela_ops = {names[code] for code, (op, *_) in tflite_mapping.builtin_operator_map.items()
                if op in TFLiteSupportedOperators.supported_operators}
    for name in ETHOS:
        assert load_device(name).vela.tflite_ops == vela_ops


def test_constraints_npu_differs_from_constraints_only_where_it_says():
    def pins(path):
        return {m[1].lower().replace("_", "-"): m[2] for m in re.finditer(
            r"^([A-Za-z0-9_.\-]+)==(\S+)", (ROOT / path).read_text(), re.M)}

    base, npu = pins("constraints.txt"), pins("constraints-npu.txt")
    # typing_extensions is the reason for the file; pydantic 2.12+ (the sweep extra's, never
    # installed in .venv-npu) needs typing_extensions >= 4.14, so the npu venv keeps its own
    differ = {k for k in base if k in npu and npu[k] != base[k]}
    assert differ <= {"typing-extensions", "pydantic", "pydantic-core", "typing-inspection"}
    assert "typing-extensions" in differ
    assert npu["litert-torch"] == "0.10.0" and npu["ethos-u-vela"] == "5.2.0"


# ---- Vela's files: parsers, no extra needed ---------------------------------------------

VELA_LOG = """Warning (supported operators) operator: SIN, ofm: 'y'
Reason: Operation has tensor with unsupported DataType Float32
   Tensor 'x' has data type: float32
Network summary for net
CPU operators = 1 (7.7%)
NPU operators = 12 (92.3%)
   CPU: Sin = y (outputs ['y'])
   NPU: Conv2DBias = c (outputs ['c'])
"""


def test_vela_log_fallbacks_and_counts():
    assert vela_mod.cpu_fallbacks(VELA_LOG) == [{
        "op": "SIN", "ofm": "y", "reason": "Operation has tensor with unsupported DataType "
        "Float32", "detail": "Tensor 'x' has data type: float32"}]
    counts = vela_mod.op_counts(VELA_LOG)
    assert (counts["cpu"], counts["npu"]) == (1, 12)
    assert counts["cpu_ops"] == ["Sin"] and counts["npu_ops"] == ["Conv2DBias"]


def test_vela_summary_and_per_layer_csv(tmp_path):
    s = tmp_path / "s.csv"
    s.write_text("network,system_config,nn_macs,inference_time,cycles_total\n"
                 "net,Ethos_U55_High_End_Embedded,1000,0.002,1000000\n")
    assert vela_mod.read_summary(s) == {"network": "net", "nn_macs": 1000.0,
                                        "system_config": "Ethos_U55_High_End_Embedded",
                                        "inference_time": 0.002, "cycles_total": 1e6}
    p = tmp_path / "p.csv"
    p.write_text("Original Operator,Target,Op Cycles,NPU,SRAM AC,MAC Count,Name\n"
                 "Conv2D,NPU,90,80,90,512,c\nConv2D,NPU,0,0,0,0,c\n")
    rows = vela_mod.read_per_layer(p)
    assert rows[0]["Op Cycles"] == 90.0 and rows[0]["Name"] == "c" and len(rows) == 2
    short = tmp_path / "short.csv"
    short.write_text("network\n")
    with pytest.raises(EdgetrajError, match="without a value row"):
        vela_mod.read_summary(short)


# ---- budget's placement rules on the ONNX files (core export, no extra) ---------------------

def test_dynamic_quantization_is_host_work_on_ethos(exported_dir):
    """The host recipe's INT8 ONNX files quantize the FC layers dynamically: Ethos-U cannot,
    so they are host work there (they used to count as NPU int8); the convs stay NPU."""
    r = budget(exported_dir / "model.int8.onnx", "ethos-u55-256")
    assert r["fallback_macs"] > 0 and r["accelerator_macs"] > 0
    assert any("dynamic quantization" in k for k in r["fallback_reasons"])
    generic = budget(exported_dir / "model.int8.onnx", "generic-npu-1tops")
    assert generic["fallback_macs"] < r["fallback_macs"]  # that profile has no such rule


# ---- the NPU export (npu extra) -----------------------------------------------------------

@pytest.fixture(scope="session")
def npu_export(trained_run, tmp_path_factory) -> Path:
    """The tiny run exported for ethos-u55-256 (read-only)."""
    if not NPU_EXTRA:
        pytest.skip("needs the npu extra (make test-npu)")
    from edgetraj.export.pipeline import export_run

    out = tmp_path_factory.mktemp("npu") / "export"
    export_run(trained_run, out, calib_samples=16, target="ethos-u55-256")
    return out


def _report(d: Path) -> dict:
    return json.loads((d / "export.json").read_text())


@needs_npu
def test_npu_export_writes_tflite_and_vela_files(npu_export):
    r = _report(npu_export)
    assert r["status"] == "ok" and r["target"]["name"] == "ethos-u55-256"
    assert r["target"]["versions"]["ethos-u-vela"] == "5.2.0"
    for stem in MODELS:
        name = f"{stem}.int8.tflite"
        assert (npu_export / name).is_file() and r["files"][name]["precision"] == "int8"
        for suffix in (".vela.tflite", ".vela-summary.csv", ".vela-per-layer.csv", ".vela.log"):
            assert (npu_export / f"{stem}.int8{suffix}").is_file()
        v = r["vela"][name]
        assert v["cpu_ops"] == 0 and v["cpu_fallbacks"] == [] and v["npu_ops"] > 0
        assert v["system_config"] == "Ethos_U55_High_End_Embedded"
        assert v["memory_mode"] == "Shared_Sram" and v["inference_time_ms"] > 0
        assert v["off_chip_flash_used_bytes"] > 0 and v["sram_used_bytes"] > 0
        # the numbers are Vela's own summary's
        summary = vela_mod.read_summary(npu_export / f"{stem}.int8.vela-summary.csv")
        assert v["cycles_total"] == int(summary["cycles_total"])
    assert not list(npu_export.glob(".export-*"))  # no work folder left


@needs_npu
def test_npu_files_are_full_integer_with_the_contract(npu_export):
    from edgetraj.export.tflite_backend import TfliteSession, read_spec_props
    from edgetraj.runtime.model_spec import ModelSpec

    r = _report(npu_export)
    for stem, kind in (("model", "window"), ("encoder", "encoder"), ("step", "step")):
        path = npu_export / f"{stem}.int8.tflite"
        spec = ModelSpec.from_props(read_spec_props(path), str(path))
        assert spec.kind == kind and spec.precision == "int8"
        sess = TfliteSession(path)
        assert set(sess.inputs) == set(spec.inputs) and sess.output_names == spec.outputs
        io = r["files"][path.name]["io"]
        assert all(d["dtype"] in ("int8", "int16") for d in io.values())
    io = r["files"]["step.int8.tflite"]["io"]
    assert io["trajectory"]["dtype"] == "int16"
    # the state outputs have the inputs' scales, so they feed back byte for byte
    for s in ("state_h", "state_c"):
        assert io[s]["scale"] == io[f"{s}_out"]["scale"] and io[s]["zero_point"] == 0
    assert io["state_h"]["scale"] == 1 / 128
    assert io["frame"]["scale"] == 1.0 and io["frame"]["zero_point"] == -128


@needs_npu
def test_npu_accuracy_is_gated_and_parity_reported(npu_export):
    r = _report(npu_export)
    acc, par = r["accuracy"], r["parity"]
    assert set(acc["ade_increase_rel_by_model"]) == {"int8", "tflite", "tflite_step"}
    assert acc["passed"] and all(v <= acc["max_ade_increase_rel"]
                                 for v in acc["ade_increase_rel_by_model"].values())
    assert acc["tflite"]["windows"] == acc["fp32"]["windows"] > 0
    # the integer models follow the FP32 ones closely (metres; the tiny run predicts a few m)
    assert 0 < par["tflite_vs_fp32_max_abs_m"] < 0.05
    assert 0 < par["tflite_step_vs_fp32_max_abs_m"] < 0.05
    assert par["tflite_encoder_vs_fp32_max_abs"] < 0.1 * par["encoder_fp32_absmax"]


@needs_npu
def test_npu_gate_fails_with_exit_3_mechanism(trained_run, npu_export, tmp_path):
    """A limit no integer model can meet fails the export the way the ONNX gate does (status
    failed, files kept): the TFLite window is among the failures. Window only, to be quick;
    the same seed gives the same TFLite bytes as the full export."""
    from edgetraj.export.pipeline import export_run

    r = export_run(trained_run, tmp_path / "e", calib_samples=16, target="ethos-u55-256",
                   streaming=False, max_ade_increase=-1.0)
    assert r["status"] == "failed" and "tflite ADE" in r["failure"]
    assert (tmp_path / "e" / "model.int8.tflite").is_file()
    same = hashlib.sha256((tmp_path / "e" / "model.int8.tflite").read_bytes()).hexdigest()
    assert same == _report(npu_export)["files"]["model.int8.tflite"]["sha256"]


@needs_npu
def test_vela_failure_is_one_line_and_leaves_the_export_whole(trained_run, npu_export,
                                                               tmp_path, monkeypatch):
    out = tmp_path / "e"
    shutil.copytree(npu_export, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    monkeypatch.setattr(vela_mod, "VELA_COMMAND", [vela_mod.VELA_COMMAND[0], "-c",
                                                   "import sys; print('no NPU today'); "
                                                   "sys.exit(3)"])
    from edgetraj.export.pipeline import export_run

    with pytest.raises(EdgetrajError, match=r"Vela failed for ethos-u55-256 \(exit 3\): "
                                            r"no NPU today"):
        export_run(trained_run, out, calib_samples=16, target="ethos-u55-256",
                   streaming=False)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


@needs_npu
def test_host_onnx_files_do_not_depend_on_the_npu_rows(npu_export, exported_dir):
    """The FP32 ONNX files are the same whatever the target."""
    a, b = _report(npu_export)["files"], _report(exported_dir)["files"]
    for stem in ("model", "encoder", "temporal", "step"):
        assert a[f"{stem}.fp32.onnx"]["sha256"] == b[f"{stem}.fp32.onnx"]["sha256"]


# ---- budget against Vela on the test suite's own models -------------------------------------

def _vela_on(npu_export: Path, stem: str, device: str, tmp_path: Path) -> tuple[dict, list]:
    """Vela's record and per-layer rows for one exported file on `device` (the export's own
    files for its target, else Vela run here)."""
    r = _report(npu_export)
    if device == r["target"]["name"]:
        return (r["vela"][f"{stem}.int8.tflite"],
                vela_mod.read_per_layer(npu_export / f"{stem}.int8.vela-per-layer.csv"))
    v = load_device(device).vela
    rec = vela_mod.run_vela(npu_export / f"{stem}.int8.tflite", v.accelerator,
                            tmp_path / device, v.system_config, v.memory_mode)
    return rec, vela_mod.read_per_layer(rec["files"]["per_layer_csv"])


@needs_npu
@pytest.mark.parametrize("device", ETHOS)
@pytest.mark.parametrize("stem", MODELS)
def test_budget_agrees_with_vela(npu_export, stem, device, tmp_path):
    """budget's time within 20 % of Vela's estimate; its MACs are Vela's conv and FC MACs
    exactly (Vela's nn_macs also counts one per element of its LUT, copy and quantize ops:
    a few thousand more); every op on the NPU as Vela placed it."""
    v, layers = _vela_on(npu_export, stem, device, tmp_path)
    r = budget(npu_export / f"{stem}.int8.tflite", device)
    assert r["fallback_ops"] == 0 and v["cpu_ops"] == 0
    assert r["accelerator_time_s"] * 1e3 == pytest.approx(v["inference_time_ms"], rel=0.2)
    vela_core = sum(row["MAC Count"] for row in layers
                    if row["NNG Operator"] in ("Conv2D", "DepthwiseConv2D", "FullyConnected"))
    assert r["accelerator_macs"] == vela_core
    assert 0 <= v["macs"] - r["accelerator_macs"] <= 0.01 * v["macs"]
    assert r["time_model"]["system_config"] == v["system_config"]


# ---- the INT8 recipe follows the target (no extra needed) -----------------------------------

def test_target_recipe_quantizes_onnx_for_the_device(trained_run, exported_dir, tmp_path):
    """--target rpi4-cpu (an Arm CPU: s8s8) gives int8 activations where the host recipe
    (this x86 CPU) gives uint8; the FP32 file is the host's byte for byte."""
    import onnx

    from edgetraj.export.pipeline import export_run

    r = export_run(trained_run, tmp_path / "e", calib_samples=16, target="rpi4-cpu",
                   streaming=False)
    q = r["quantization"]
    assert r["target"]["int8_recipe"] == "s8s8" and q["activation_type"] == "int8"
    assert "rpi4-cpu" in q["why"] and not q["reduce_range"]
    assert not list((tmp_path / "e").glob("*.tflite"))  # no NPU: ONNX only

    def zero_point_types(path):
        m = onnx.load(str(path))
        init = {t.name: t.data_type for t in m.graph.initializer}
        return {init[n.input[2]] for n in m.graph.node
                if n.op_type == "QuantizeLinear" and len(n.input) > 2 and n.input[2] in init}

    assert zero_point_types(tmp_path / "e" / "model.int8.onnx") == {onnx.TensorProto.INT8}
    assert zero_point_types(exported_dir / "model.int8.onnx") == {onnx.TensorProto.UINT8}
    assert r["files"]["model.fp32.onnx"]["sha256"] == \
        _report(exported_dir)["files"]["model.fp32.onnx"]["sha256"]
    assert _report(exported_dir)["target"] == {"name": "host"}


# ---- budget's memory modes and the LiteRT bench runner -------------------------------------

@needs_npu
def test_memory_mode_moves_the_weights(npu_export):
    """Weights in SRAM instead of flash: the weight stream no longer bounds the FC layers."""
    step = npu_export / "step.int8.tflite"
    flash = budget(step, "ethos-u55-256")
    sram = budget(step, "ethos-u55-256", memory_mode="Sram_Only")
    assert flash["time_model"]["memory_mode"]["weights"] == "OffChipFlash"
    assert sram["time_model"]["memory_mode"]["weights"] == "Sram"
    assert sram["accelerator_time_s"] < flash["accelerator_time_s"]
    with pytest.raises(EdgetrajError, match="--memory-mode: rpi4-cpu has no Vela memory"):
        budget(step, "rpi4-cpu", memory_mode="Sram_Only")


@needs_npu
def test_litert_runner_streams_the_step(npu_export):
    from edgetraj.bench.inputs import InputPool
    from edgetraj.bench.litert_runner import litert_runner_for

    runner = litert_runner_for(npu_export / "step.int8.tflite")(1, 1, InputPool(1))
    assert runner.kind == "litert" and runner.info["model_kind"] == "step"
    ys = [runner.step(i % 4) for i in range(6)]
    assert ys[0].dtype == np.int16 and ys[0].shape == (1, 6)
    assert any(not np.array_equal(ys[0], y) for y in ys[1:])  # the state carries over
    window = litert_runner_for(npu_export / "model.int8.tflite")(1, 1, InputPool(1))
    assert window.step(0).shape == (1, 6)
    with pytest.raises(EdgetrajError, match="batch 1"):
        litert_runner_for(npu_export / "step.int8.tflite")(1, 2, InputPool(2))
