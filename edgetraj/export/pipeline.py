"""`edgetraj export`: a trained run -> ONNX models for the device, FP32 and INT8.

Writes into `out/` (default `export/`, see export/README.md and docs/export.md):
    model.{fp32,int8}.onnx      the window model: n uint8 frames -> 2H metres
    encoder.{fp32,int8}.onnx    streaming: one frame -> feature
    temporal.{fp32,int8}.onnx   streaming: n cached features -> 2H metres
    step.{fp32,int8}.onnx       streaming in one run: one frame + LSTM state -> 2H metres +
                                the next state
    export.json                 versions, settings, parity, sizes, accuracy gate

The files are the rows of a table (artefacts.build_artefacts). `export_run` validates the
options and the data, then: one loop exports each FP32 file and checks its parity on real
frames (against torch at batch 1 and 3, the streaming paths against the window model), one
loop quantizes each to INT8, the accuracy gate compares INT8 with FP32 on the test split
(ADE/FDE), the optimized graphs are audited, and the commit moves everything into place. All
files are built in a temporary folder inside `out/` and renamed only when everything
succeeded, so an interrupted export leaves the previous artefacts whole.

This module is the training side and imports torch; the runtime never imports it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from edgetraj import __version__
from edgetraj.atomic import temp_directory, write_json
from edgetraj.errors import EdgetrajError
from edgetraj.export.artefacts import (
    PARITY_BATCHES,
    WINDOW,
    Artefact,
    Checks,
    ExportData,
    Sessions,
    build_artefacts,
)
from edgetraj.export.backends import ONNX
from edgetraj.runtime.model_spec import PRECISIONS

PARITY_TOLERANCE_M = 1e-3  # FP32 ONNX vs torch, and streaming vs window: "tiny"
CALIB_SEED = 0
HOST = "host"  # the default target: this CPU's INT8 recipe, ONNX files only


# ---- data ---------------------------------------------------------------------------------

def _data_paths(run: Path, run_meta: dict, calib_data) -> tuple[list[Path], list[Path]]:
    """The recordings to calibrate and check on, and the run's mined ones (train --mine:
    loaded as mined again, their zebra-approach windows only, and never tested on)."""
    if calib_data:
        paths = [calib_data] if isinstance(calib_data, (str, os.PathLike)) else list(calib_data)
        return [Path(p) for p in paths], []
    from edgetraj.data.dataset import run_recordings

    return run_recordings(run, run_meta)


def _check_frame_size(paths: list[Path]) -> None:
    """Camera frames follow the one rule (any 4:3 size, docs/format.md) before calibrating."""
    import cv2

    from edgetraj.data.frames import check_frame_size
    from edgetraj.data.recording import load_recording

    for p in paths:
        rec = load_recording(p)
        img = cv2.imread(str(rec.image_path(0)), cv2.IMREAD_COLOR)
        if img is None:
            raise EdgetrajError(f"{rec.image_path(0)} (row 0): cannot decode image")
        check_frame_size(img.shape[1], img.shape[0], f"{rec.image_path(0)} (row 0)")


def _versions() -> dict:
    import onnx
    import onnxruntime
    import torch

    return {"edgetraj": __version__, "torch": torch.__version__, "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__, "numpy": np.__version__,
            "python": sys.version.split()[0]}



# ---- the export ---------------------------------------------------------------------------

def export_run(run, out="export", int8: bool = True, calib_data=None, calib_samples: int = 128,
               calibration: str = "minmax", per_channel: bool = True,
               max_ade_increase: float = 0.02, streaming: bool = True, *, lstm: str | None = None,
               fc: str | None = None, runtime: str = "ort", threads: int = 2,
               gemm_convs: bool = False, target: str = HOST, log=None) -> dict:
    """Export a run folder; returns the content of export.json.

    The accuracy gate never raises: a failing INT8 model is written and marked
    `"status": "failed"` in export.json (the CLI exits 3 on it; the user decides).
    `gemm_convs` opts into the AMX-INT8 conv rewrite (`onnx_passes.gemm_path_convs`): faster
    for a runtime on one thread, slower on two with spinning off (docs/export.md).
    `runtime` ("ort" or "openvino", quantize.RUNTIME_RECIPES) chooses `fc` and `lstm` where
    they are None: the INT8 files are made for that runtime (both run on either).
    `target`: "host" (this CPU's INT8 recipe, ONNX only) or a device profile name, whose
    `int8_recipe` the ONNX INT8 files follow; an Ethos-U profile also gets full-INT8 TFLite
    files of the window, encoder and step, gated like the ONNX INT8 ones and compiled by Vela
    (docs/npu.md).
    """
    say = log or (lambda m: None)
    t_start = time.perf_counter()
    run, out = Path(run), Path(out)
    fc, lstm = _runtime_choices(runtime, fc, lstm)
    _check_options(out, calib_samples, calibration, fc, lstm)
    device = _target_device(target, int8)
    data, report = _load(run, calib_data, calib_samples, threads, say)
    table = build_artefacts(data, device)
    rows = [r for r in table if streaming or not r.streaming]
    report["target"] = _describe_target(target, device)

    created = not out.exists()
    try:
        # named so that the next export sweeps it if this process is killed (atomic.py)
        work = temp_directory(out / "export")
    except OSError:
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise
    try:
        files: dict[str, dict] = {}

        def finish(row: Artefact, precision: str, model=None) -> None:
            spec = _spec(data, row, precision)
            files[row.file(precision)] = row.backend.finish(work / row.file(precision), spec,
                                                            model)

        fp32 = Sessions(rows, work, "fp32", threads)
        say("exporting FP32 ONNX")
        checks = Checks(data, fp32)
        report["parity"] = {}
        for row in rows:  # FP32: export, then check against torch / the window model
            if "fp32" in row.backend.precisions:
                row.backend.export(row, work / row.file("fp32"))
                finish(row, "fp32")
                report["parity"] |= row.parity(checks)
        warn = [f"parity {k} = {v:.3g} m exceeds {PARITY_TOLERANCE_M:g} m"
                for k, v in report["parity"].items() if v > PARITY_TOLERANCE_M]

        if int8:
            recipe = _quantization(report, data, calibration, per_channel, lstm, fc, gemm_convs,
                                   device)
            report["quantization"]["runtime"] = _runtime_record(runtime, fc, lstm)
            for row in rows:  # INT8: calibrate on the training split, quantize
                if row.announce:
                    say(row.announce.format(windows=len(data.calib_idx),
                                            calibration=calibration))
                feeds = row.calibration(fp32, data.calibration_feeds)
                model = row.backend.quantize(row, work / row.file("fp32"),
                                             work / row.file("int8"), feeds, work / "q", recipe)
                finish(row, "int8", model)
            say(f"accuracy check on {len(data.test_w)} test windows")
            int8_sessions = Sessions(rows, work, "int8", threads)
            _accuracy_gate(report, rows, checks, int8_sessions, max_ade_increase)
            for row in rows:
                if row.int8_parity:
                    report["parity"] |= row.int8_parity(checks, int8_sessions)
            report["size_ratio_int8_fp32"] = (files[f"{WINDOW}.int8.onnx"]["bytes"]
                                              / files[f"{WINDOW}.fp32.onnx"]["bytes"])
        else:
            report["accuracy"] = {"split": "test", "windows": len(data.test_w),
                                  "fp32": _summary(data, checks.window_fp32)}
        if any(r.backend.audit_key == "vela" for r in rows):
            say(f"compiling the TFLite files with Vela for {device.name}")
        audit_warnings, kept = _audit(report, rows, files, work, threads)
        report["files"] = files
        report["warnings"] = warn + audit_warnings
        report["seconds"] = round(time.perf_counter() - t_start, 2)
        write_json(work / "export.json", report)
        _commit(work, out, list(files) + kept, _artefact_names(table))
    except OSError as e:
        if e.filename is None:  # some writers (onnx, torch) do not say where: name the folder
            raise OSError(e.errno, e.strerror, str(out)) from None
        raise
    finally:
        shutil.rmtree(work, ignore_errors=True)
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()  # a failed first export leaves no empty folder behind
    for w_ in report["warnings"]:
        say(f"warning: {w_}")
    return json.loads((out / "export.json").read_text())


def _target_device(target: str, int8: bool):
    """The device profile of `target` (None for the host); an NPU target is checked for the
    npu extra here, before any work."""
    from edgetraj.budget.devices import load_device, shipped_devices

    if target == HOST:
        return None
    if target not in shipped_devices():
        raise EdgetrajError(f"--target: unknown target {target!r} (one of {HOST}, "
                            f"{', '.join(shipped_devices())})")
    device = load_device(target)
    if device.vela is not None:
        from edgetraj.export.tflite_backend import check_npu_extra

        check_npu_extra()
        if not int8:
            raise EdgetrajError(f"--target {target}: the NPU runs INT8 only; drop --no-int8")
    return device


def _describe_target(target: str, device) -> dict:
    """export.json's "target": the device, its recipe, and for an NPU the TFLite recipe,
    the converter's and Vela's versions and the system config."""
    if device is None:
        return {"name": HOST}
    out = {"name": target, "device_profile": device.source, "int8_recipe": device.int8_recipe}
    if device.vela is not None:
        from edgetraj.budget.vela import vela_version
        from edgetraj.export.tflite_backend import RECIPE, versions

        out |= {"tflite_recipe": RECIPE, "versions": versions(), "vela_version": vela_version(),
                "accelerator": device.vela.accelerator,
                "system_config": device.vela.system_config,
                "memory_mode": device.vela.memory_mode}
    return out


def _artefact_names(table: list[Artefact]) -> list[str]:
    """Every file an export may write for these stems (stale ones are removed): the ONNX
    pair, and the TFLite file with Vela's files whatever the target."""
    from edgetraj.export.tflite_backend import VELA_FILES

    names = [r.file(p) for r in table for p in PRECISIONS if r.backend is ONNX]
    for stem in {r.stem for r in table}:
        names += [f"{stem}.int8.tflite"] + [f"{stem}.int8{s}" for s in VELA_FILES.values()]
    return names


def _runtime_choices(runtime: str, fc: str | None, lstm: str | None) -> tuple[str, str]:
    """(fc, lstm): as given, else the recipe of the runtime the INT8 files are made for."""
    from edgetraj.export.quantize import RUNTIME_RECIPES

    if runtime not in RUNTIME_RECIPES:
        raise EdgetrajError(f"--runtime: unknown runtime {runtime!r} (one of "
                            f"{', '.join(RUNTIME_RECIPES)})")
    return fc or RUNTIME_RECIPES[runtime]["fc"], lstm or RUNTIME_RECIPES[runtime]["lstm"]


def _runtime_record(runtime: str, fc: str, lstm: str) -> dict:
    """export.json's quantization.runtime: what the INT8 files were made for, and whether
    --fc/--lstm overrode its recipe."""
    from edgetraj.export.quantize import RUNTIME_RECIPES

    r = RUNTIME_RECIPES[runtime]
    return {"name": runtime, "why": r["why"],
            "recipe_as_is": (fc, lstm) == (r["fc"], r["lstm"])}


def _check_options(out: Path, calib_samples: int, calibration: str, fc: str, lstm: str) -> None:
    from edgetraj.export import quantize

    if calib_samples < 1:
        raise EdgetrajError(f"--calib-samples: must be >= 1, got {calib_samples}")
    if calibration not in quantize.CALIBRATIONS:
        raise EdgetrajError(f"--calibration: unknown method {calibration!r} "
                            f"(one of {', '.join(quantize.CALIBRATIONS)})")
    if fc not in quantize.FC_CHOICES:
        raise EdgetrajError(f"fc: unknown choice {fc!r} (one of {', '.join(quantize.FC_CHOICES)})")
    if lstm not in quantize.LSTM_CHOICES:
        raise EdgetrajError(f"lstm: unknown choice {lstm!r} (one of "
                            f"{', '.join(quantize.LSTM_CHOICES)})")
    if out.exists() and not out.is_dir():
        raise EdgetrajError(f"{out}: exists and is not a folder")


def _load(run: Path, calib_data, calib_samples: int, threads: int,
          say) -> tuple[ExportData, dict]:
    """The run, its frames (checked: size, camera, both splits present) and the windows
    drawn for parity and calibration; and the head of export.json."""
    from edgetraj.data.dataset import load_dataset
    from edgetraj.runtime.session import describe_options
    from edgetraj.train.loop import load_run

    net, cfg, run_meta = load_run(run)
    paths, mined = _data_paths(run, run_meta, calib_data)
    _check_frame_size(paths + mined)
    say(f"loading frames of {len(paths)} recording(s)"
        + (f" and the mined windows of {len(mined)}" if mined else ""))
    ds = load_dataset(paths, cfg.data, mine=mined)
    # the camera the model learnt from; calibration and the accuracy check need its frames
    camera = float((run_meta.get("sources") or [{}])[0].get("camera_ahead_m", 0.0))
    if abs(ds.camera_ahead_m - camera) > 1e-9:
        raise EdgetrajError(f"{paths[0]}: frames from a camera {ds.camera_ahead_m:g} m ahead, "
                            f"but the run was trained on a camera {camera:g} m ahead")
    train_w, test_w = ds.split("train"), ds.split("test")
    if len(train_w) < 1:
        raise EdgetrajError(f"{paths[0]}: no training-split windows to calibrate on")
    if len(test_w) < 1:
        raise EdgetrajError(f"{paths[0]}: no test-split windows for the accuracy check")
    rng = np.random.default_rng(CALIB_SEED)  # parity windows first, then calibration's
    parity_idx = {b: rng.choice(len(test_w), size=b, replace=len(test_w) < b)
                  for b in PARITY_BATCHES}
    calib_idx = np.sort(rng.choice(len(train_w), size=min(calib_samples, len(train_w)),
                                   replace=False))
    data = ExportData(net, cfg, ds, train_w, test_w, camera, parity_idx, calib_idx)
    report: dict = {
        "status": "ok", "failure": None, "edgetraj_version": __version__,
        "versions": _versions(), "opset": _opset(), "run": str(run),
        "run_best_epoch": run_meta.get("best_epoch"), "config": cfg.to_dict(),
        "data": {"recordings": [str(p) for p in paths], "mined": [str(p) for p in mined],
                 "sha256": [s["sha256"] for s in ds.sources],
                 "windows": {"train": len(train_w), "test": len(test_w)}},
        "session": describe_options(threads),
    }
    return data, report


def _opset() -> int:
    from edgetraj.export.torch_wrappers import OPSET

    return OPSET


def _spec(data: ExportData, row: Artefact, precision: str):
    """The ModelSpec written into a file."""
    from edgetraj.runtime.model_spec import ModelSpec
    from edgetraj.train.model import RGB_MEAN, RGB_STD

    return ModelSpec.for_export(data.cfg.to_dict(), row.kind, precision,
                                data.net.encoder.out_features, __version__, RGB_MEAN, RGB_STD,
                                data.camera_ahead_m)


def _quantization(report: dict, data: ExportData, calibration: str, per_channel: bool,
                  lstm: str, fc: str, gemm_convs: bool, device=None) -> dict:
    """The INT8 recipe for this CPU, or for a target `device` the one its profile names
    (devices.INT8_RECIPES), recorded in export.json ("cpu", "quantization"); returns the
    quantizer's arguments."""
    from edgetraj.export import quantize

    cpu = quantize.cpu_info()
    types = quantize.choose_types(cpu, gemm_convs)
    if device is not None:
        from edgetraj.budget.devices import INT8_RECIPES

        r = INT8_RECIPES[device.int8_recipe]
        types = types | {"activation_type": r["activation_type"], "weight_type": "int8",
                         "reduce_range": r["reduce_range"],
                         "why": f"--target {device.name}: recipe {device.int8_recipe}: "
                                f"{r['why']} (docs/npu.md)", "gemm_convs": False,
                         "gemm_convs_why": "not for a target device (an x86 AMX rewrite)"}
    cal = data.calibration_feeds
    h = hashlib.sha256(cal["frames"].tobytes())
    if data.odometry:
        h.update(cal["odometry"].tobytes())
    report["cpu"] = cpu
    report["quantization"] = {
        "format": "QDQ static" + (", fully connected layers dynamic" if fc == "dynamic"
                                  else "") + (", LSTM dynamic" if lstm == "dynamic" else ""),
        "op_types_static": quantize.OP_TYPES,
        "activation_type": types["activation_type"], "weight_type": types["weight_type"],
        "per_channel": per_channel, "reduce_range": types["reduce_range"],
        "why": types["why"], "calibration": calibration,
        "calib_samples": int(len(data.calib_idx)), "calib_split": "train",
        "calib_data_sha256": h.hexdigest(),
        "input": "uint8 frame fed to the stem's DequantizeLinear (scale 1, zero point 0)",
        "lstm": {"precision": "int8-dynamic" if lstm == "dynamic" else "fp32",
                 "why": quantize.LSTM_CHOICES[lstm]},
        "fc": {"precision": "int8-dynamic" if fc == "dynamic" else "int8-static",
               "why": quantize.FC_CHOICES[fc]},
        "gemm_path_convs": {"applied": types["gemm_convs"], "why": types["gemm_convs_why"]},
    }
    recipe = dict(calibration=calibration, per_channel=per_channel,
                  reduce_range=types["reduce_range"], lstm=lstm, fc=fc,
                  gemm_convs=types["gemm_convs"])
    # the host recipe keeps quantize_model's default activation type (uint8), as before
    return recipe | ({"activation_type": types["activation_type"]} if device else {})


def _summary(data: ExportData, trajectories: np.ndarray) -> dict:
    from edgetraj.eval.metrics import summary

    return summary(trajectories.reshape(len(data.test_w), data.cfg.data.horizon, 2),
                   data.test_w.target)


def _accuracy_gate(report: dict, rows: list[Artefact], checks: Checks, int8: Sessions,
                   max_ade_increase: float) -> None:
    """ADE/FDE of FP32 and of every INT8 path on the test split; the gated ones (the INT8
    window, and for an NPU target its TFLite window and step) fail the gate when their ADE
    exceeds FP32's by more than `max_ade_increase` (relative)."""
    data = checks.data
    pred = {"fp32": checks.window_fp32}
    for row in rows:
        if row.accuracy_key:
            pred[row.accuracy_key] = row.trajectories(int8, data.test_feeds)
    gated = [r.accuracy_key for r in rows if r.gated]
    for key in gated:  # "int8_vs_fp32_max_abs_m", "tflite_vs_fp32_max_abs_m", ...
        diff = np.abs(pred[key] - pred["fp32"])
        report["parity"][f"{key}_vs_fp32_max_abs_m"] = float(diff.max())
        report["parity"][f"{key}_vs_fp32_mean_abs_m"] = float(diff.mean())
    acc = {k: _summary(data, v) for k, v in pred.items()}
    a32 = acc["fp32"]["ade_m"]
    increase = {k: (acc[k]["ade_m"] - a32) / max(a32, 1e-9) for k in gated}
    failed = [k for k in gated if not increase[k] <= max_ade_increase]
    report["accuracy"] = {
        "split": "test", "windows": len(data.test_w), **acc,
        "ade_increase_rel": increase["int8"], "max_ade_increase_rel": max_ade_increase,
        "passed": not failed,
    }
    if len(gated) > 1:
        report["accuracy"]["ade_increase_rel_by_model"] = increase
    if failed:
        report["status"] = "failed"
        report["failure"] = "; ".join(
            f"{'INT8' if k == 'int8' else k} ADE {acc[k]['ade_m']:.4f} m vs FP32 {a32:.4f} m: "
            f"+{100 * increase[k]:.2f} % exceeds --max-ade-increase "
            f"{100 * max_ade_increase:.2f} % (FDE {acc[k]['fde_m']:.4f} vs "
            f"{acc['fp32']['fde_m']:.4f} m)" for k in failed)


def _audit(report: dict, rows: list[Artefact], files: dict, work: Path,
           threads: int) -> tuple[list[str], list[str]]:
    """What the runtime actually runs, per file: ORT's optimized graph (export.json
    "optimized_graph"), Vela's compilation of a TFLite file ("vela"). Returns the INT8
    files' warnings and the extra files to keep (Vela's)."""
    backend = {r.file(p): r.backend for r in rows for p in r.backend.precisions}
    warn, kept = [], []
    for name in files:
        info = backend[name].audit(work / name, work / "q", threads)
        warn += info.pop("warnings") if files[name]["precision"] == "int8" else []
        kept += info.get("files", []) if backend[name].audit_key == "vela" else []
        report.setdefault(backend[name].audit_key, {})[name] = info
    return warn, kept


def _commit(work: Path, out: Path, names: list[str], artefacts: list[str]) -> None:
    """Move the finished files into `out`, export.json last; drop stale `artefacts` of an
    earlier export that this one did not produce (e.g. INT8 files after --no-int8)."""
    for name in names:
        os.replace(work / name, out / name)
    for name in artefacts:
        if name not in names and (out / name).exists():
            (out / name).unlink()
    os.replace(work / "export.json", out / "export.json")


def format_export(r: dict) -> str:
    lines = [f"export {r['status']}: {', '.join(r['files'])}"]
    p = r.get("parity", {})
    lines.append("parity (max abs, m): " + ", ".join(f"{k} {v:.2e}" for k, v in p.items()))
    acc = r.get("accuracy", {})
    for k in ("fp32", "int8", "int8_streaming", "int8_step", "tflite", "tflite_step"):
        if k in acc and acc[k]["windows"]:
            lines.append(f"  {k:15s} ADE {acc[k]['ade_m']:.4f} m  FDE {acc[k]['fde_m']:.4f} m "
                         f"({acc[k]['windows']} test windows)")
    if "ade_increase_rel" in acc:
        lines.append(f"INT8 ADE change {100 * acc['ade_increase_rel']:+.2f} % "
                     f"(limit {100 * acc['max_ade_increase_rel']:+.2f} %)")
    if "size_ratio_int8_fp32" in r:
        lines.append(f"size int8/fp32 {r['size_ratio_int8_fp32']:.3f}")
    og = r.get("optimized_graph", {})
    for name, info in og.items():
        if name.endswith("int8.onnx"):
            lines.append(f"  {name}: {info['int8_convs']} int8 convs, {info['float_convs']} "
                         f"float convs, {info['dequantize_linear']} DequantizeLinear left")
    for name, v in r.get("vela", {}).items():
        lines.append(f"  {name}: Vela {v['accelerator']} {v['system_config']}/"
                     f"{v['memory_mode']}: {v['inference_time_ms']:.3f} ms, {v['npu_ops']} NPU "
                     f"/ {v['cpu_ops']} CPU ops, {v['macs']:,} MACs, SRAM "
                     f"{v['sram_used_bytes']:,} B")
    for w in r.get("warnings", []):
        lines.append(f"warning: {w}")
    if r.get("failure"):
        lines.append(f"FAILED: {r['failure']}")
    return "\n".join(lines)
