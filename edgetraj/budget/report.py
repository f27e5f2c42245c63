"""`edgetraj budget` as a library call: count, judge, and format (the CLI only prints)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

from edgetraj.budget.costs import CONVENTION
from edgetraj.budget.counter import count_model
from edgetraj.budget.devices import DEFAULT_DEVICE, load_device
from edgetraj.budget.handlers import Handler
from edgetraj.budget.load import DEFAULT_MAX_BYTES
from edgetraj.budget.tflite import count_tflite
from edgetraj.budget.verdict import combine, verdict
from edgetraj.errors import EdgetrajError


def budget(model: str | os.PathLike, device: str = DEFAULT_DEVICE, fps: float = 10.0,
           batch: int = 1, dims: dict[str, int] | None = None, allow_unknown: bool = False,
           max_bytes: int = DEFAULT_MAX_BYTES, streaming: tuple | None = None,
           per_layer: bool = False, handlers: Mapping[str, Handler] | None = None,
           memory_mode: str | None = None) -> dict:
    """The whole report. Top-level keys are the window model's verdict; with `streaming`
    (encoder, temporal) a `streaming` key holds the per-frame verdict (one encoder call +
    one temporal step), which then decides `decided_by`/`within_budget_overall`.
    `handlers` add or override op handlers for these counts (see count_model). A .tflite
    model is counted by budget/tflite.py (with Vela's placement rules on an Ethos-U
    profile); `memory_mode` picks one of an Ethos-U profile's memory modes."""
    dev = load_device(device)
    kw = dict(batch=batch, dims=dims, allow_unknown=allow_unknown, max_bytes=max_bytes,
              handlers=handlers)
    count = count_any(model, dev, **kw)
    out = verdict(count, dev, fps, per_layer, memory_mode)
    out["decided_by"] = "window"
    out["within_budget_overall"] = out["within_budget"]
    if streaming:
        encoder = count_any(streaming[0], dev, **kw)
        temporal = count_any(streaming[1], dev, **kw)
        frame = verdict(combine([encoder, temporal], "per-frame (encoder + temporal step)"),
                        dev, fps, per_layer, memory_mode)
        frame["encoder"] = verdict(encoder, dev, fps, memory_mode=memory_mode)
        frame["temporal"] = verdict(temporal, dev, fps, memory_mode=memory_mode)
        out["streaming"] = frame
        out["decided_by"] = "streaming"
        out["within_budget_overall"] = frame["within_budget"]
    return out


def count_any(model: str | os.PathLike, device, **kw):
    """count_model for ONNX, count_tflite for a .tflite (with the device's Vela op list)."""
    if str(model).endswith(".tflite"):
        if not Path(model).is_file():
            raise EdgetrajError(f"{model}: model file not found")
        return count_tflite(model, device.vela.tflite_ops if device.vela else None)
    return count_model(model, **kw)


def _num(x: int) -> str:
    """An integer with thousands separators."""
    return f"{x:,}"


def _format_bytes(x: int) -> str:
    return f"{x:,} B ({x / 2**20:.2f} MiB)"


def _format_ms(seconds: float) -> str:
    return f"{seconds * 1e3:.4g} ms"


def _block(r: dict, title: str) -> list[str]:
    dev = r["device_profile"]
    cov = r["int8_coverage"] * 100
    kinds = " · ".join(f"{k} {_num(v)}" for k, v in r["macs_by_kind"].items()) or "none"
    wby = ", ".join(f"{k} {_num(v)}" for k, v in r["weight_bytes_by_dtype"].items())
    lines = [
        f"{title}: {r['model']}  (batch {r['batch']}, opset {r['opset']})",
        f"  core MACs          {_num(r['total_macs'])}  (int8 {_num(r['int8_macs'])} = "
        f"{cov:.1f} %, fp32 {_num(r['fp32_macs'])}, other {_num(r['other_macs'])})",
        f"    by kind          {kinds}",
        f"  elementwise ops    {_num(r['elementwise_ops'])}",
        f"  ops (2*MACs + ew)  {_num(r['total_ops'])}",
        f"  params             {_num(r['params'])}",
        f"  weights            {_format_bytes(r['weight_bytes'])}  [{wby}]",
        f"  peak activations   {_format_bytes(r['peak_activation_bytes'])}  (at {r['peak_at']})",
    ]
    if r["unknown_size_tensors"]:
        lines.append(f"  WARNING: {r['unknown_size_tensors']} tensors of unknown size are not in "
                     "the peak activation figure")
    if r.get("shapes_from_onnxruntime"):
        lines.append(f"  note: {r['shapes_from_onnxruntime']} tensor shapes came from "
                     "onnxruntime (onnx's shape inference could not give them)")
    if r["unknown_ops"]:
        lines.append(f"  UNKNOWN OPS, NOT COUNTED: {', '.join(sorted(set(r['unknown_ops'])))}"
                     " -- every figure below is a lower bound")
    if "time_model" in r:  # an Ethos-U profile: Vela's per-op model
        t = r["time_model"]
        mode = t["memory_mode"]
        lines.append(f"  on accelerator     {_num(r['accelerator_macs'])} MACs, "
                     f"{_num(t['npu_cycles'])} cycles at {t['core_clock_hz'] / 1e6:g} MHz "
                     f"({t['accelerator']}, {t['system_config']}, {mode['name']}: weights in "
                     f"{mode['weights']}, feature maps in {mode['feature_maps']}) -> "
                     f"{_format_ms(r['accelerator_time_s'])}")
        for why, n in r["fallback_reasons"].items():
            lines.append(f"    not on the NPU   {n} op(s): {why}")
    elif dev["peak_int8_tops"] > 0:
        lines.append(f"  on accelerator     {_num(r['accelerator_macs'])} MACs, "
                     f"{_num(r['accelerator_ops'])} ops at {dev['peak_int8_tops']:g} TOPS x "
                     f"{dev['utilisation']:g} -> {_format_ms(r['accelerator_time_s'])}")
    fb = ", ".join(f"{k} {_num(v)}" for k, v in list(r["fallback_ops_by_op"].items())[:6])
    lines += [
        f"  on host CPU        {_num(r['fallback_ops'])} ops ({fb or 'none'}) at "
        f"{dev['host_cpu_gops']:g}/{dev['host_cpu_gops_int8']:g} GOPS fp32/int8 -> "
        f"{_format_ms(r['host_cpu_time_s'])}",
        f"  time / inference   {_format_ms(r['time_per_inference_s'])}  (frame budget "
        f"{_format_ms(r['frame_budget_s'])} at {r['fps']:g} fps, headroom "
        f"{r['headroom'] * 100:.1f} %, max {r['max_fps'] or float('inf'):.4g} fps)",
        f"  required TOPS      {r['required_tops']:.4g} at {r['fps']:g} fps (device effective "
        f"{r['device_effective_tops']:.4g})",
        f"  weights / flash    {_num(r['weight_bytes'])} / {_num(r['flash_bytes'])} B",
        f"  activations / SRAM {_num(r['peak_activation_bytes'])} / {_num(r['sram_bytes'])} B",
        "  verdict            " + ("WITHIN BUDGET" if r["within_budget"] else
                                   "OVER BUDGET: " + "; ".join(r["over_budget"])),
    ]
    return lines


def _table(layers: list[dict]) -> list[str]:
    head = (f"  {'#':>4} {'node':<40} {'op':<22} {'prec':<5} {'where':<11} {'MACs':>14} "
            f"{'elementwise':>12} {'params':>10} {'out bytes':>11} {'time ms':>9}  out shape")
    lines = [head]
    for i, row in enumerate(layers):
        name = row["name"] if len(row["name"]) <= 40 else "…" + row["name"][-39:]
        op = row["op_type"] + (" UNKNOWN" if row["unknown"] else "")
        lines.append(
            f"  {i:>4} {name:<40} {op[-22:]:<22} {row['precision']:<5} {row['where']:<11} "
            f"{row['macs']:>14,} {row['elementwise']:>12,} {row['params']:>10,} "
            f"{row['output_bytes']:>11,} {row['time_s'] * 1e3:>9.4f}  "
            f"{'x'.join(map(str, row['output_shape'])) if row['output_shape'] else '?'}")
    return lines


def format_budget(r: dict) -> str:
    dev = r["device_profile"]
    lines = [f"convention: {CONVENTION}",
             f"device: {dev['name']}: {dev['description']} ({dev['source']})", ""]
    lines += _block(r, "model")
    if "layers" in r:
        lines += _table(r["layers"])
    if "streaming" in r:
        s = r["streaming"]
        lines.append("")
        lines += _block(s["encoder"], "streaming encoder (one frame)")
        lines += _block(s["temporal"], "streaming temporal (one step)")
        lines += _block(s, "streaming per frame")
        if "layers" in s:
            lines += _table(s["layers"])
        lines.append(f"decided by the streaming per-frame cost: "
                     f"{'WITHIN BUDGET' if s['within_budget'] else 'OVER BUDGET'}")
    return "\n".join(lines)
