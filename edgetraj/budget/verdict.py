"""Does a counted model fit a device at a frame rate?

A node runs on the accelerator when the device has one, lists the node's op type (the float
op it counts as: QLinearConv -> Conv), accepts its precision (an int8 NPU does not run fp32
layers) and, for convs, its kernel size. Everything else falls back to the host CPU.

    time per inference = accelerator ops / (peak TOPS * utilisation)
                         + fallback ops / host CPU rate (int8 or fp32 rate by the op's precision)
    with ops = 2 * MACs + elementwise ops of the nodes on each side.
    required TOPS = total ops * fps / 1e12 (the throughput the stream needs, before
    utilisation; compare with the device's peak * utilisation).

Within budget means all three limits hold: time per inference <= 1 / fps, weight bytes <=
flash, peak activation bytes <= SRAM.

On an Arm Ethos-U profile (one with [vela]) the accelerator side is timed as Vela times it
(`npu_op_cycles`): per op the largest of its compute cycles and the access cycles of each
memory it uses (weights from the memory mode's weight memory, feature maps from its
feature-map memory or the SRAM cache), summed over the ops, at the system config's clock.
Placement there follows Vela's rules: a TFLite count carries each op's reason
(budget/tflite.py); an ONNX op counts as NPU work only if statically quantized (Ethos-U has
no dynamic quantization: a MatMulInteger or DynamicQuantize* node is host work).
"""

from __future__ import annotations

import math
from dataclasses import replace

from edgetraj.budget.costs import Count, NodeCount
from edgetraj.budget.devices import Device
from edgetraj.errors import EdgetrajError

# ORT's dynamically quantized forms: the input's scale is computed per call, which a
# fixed-point NPU (Ethos-U) cannot do
DYNAMIC_QUANTIZATION = {"MatMulInteger", "ConvInteger", "DynamicQuantizeLinear",
                        "DynamicQuantizeMatMul", "DynamicQuantizeLSTM", "MatMulIntegerToFloat"}


def runs_on_accelerator(node: NodeCount, device: Device) -> bool:
    if not device.has_accelerator or node.unknown or node.npu_reason:
        return False
    if device.vela is not None and node.source == "tflite":
        return True  # Vela's rules were applied when it was counted
    if not device.dynamic_quantization and \
            node.op_type.rsplit(".", 1)[-1] in DYNAMIC_QUANTIZATION:
        return False
    if node.canonical not in device.supported_ops or node.precision not in device.precisions:
        return False
    if node.kind == "conv" and device.conv_kernel_sizes is not None and node.conv_kernel:
        return all(k in device.conv_kernel_sizes for k in node.conv_kernel)
    return True


def _placement(count: Count, device: Device, memory_mode: str | None = None):
    """Per node: (node, where, seconds)."""
    acc_rate = device.effective_tops * 1e12
    vela = device.vela
    mode = vela.mode(memory_mode) if vela else None
    out = []
    for n in count.nodes:
        if vela is not None and runs_on_accelerator(n, device):
            cycles = npu_op_cycles(n, vela, mode)
            out.append((n, "accelerator" if cycles else "-", cycles / vela.core_clock_hz))
        elif n.ops == 0:
            out.append((n, "-", 0.0))
        elif runs_on_accelerator(n, device):
            out.append((n, "accelerator", n.ops / acc_rate))
        else:
            gops = device.cpu_gops_int8 if n.precision == "int8" else device.cpu_gops
            out.append((n, "host_cpu", n.ops / (gops * 1e9)))
    return out


def verdict(count: Count, device: Device, fps: float = 10.0, per_layer: bool = False,
            memory_mode: str | None = None) -> dict:
    if not fps > 0:
        raise EdgetrajError(f"--fps: must be positive, got {fps}")
    if memory_mode and device.vela is None:
        raise EdgetrajError(f"--memory-mode: {device.name} has no Vela memory modes (an "
                            "Ethos-U profile has)")
    placed = _placement(count, device, memory_mode)
    acc = [(n, t) for n, w, t in placed if w == "accelerator"]
    cpu = [(n, t) for n, w, t in placed if w == "host_cpu"]
    t_acc = sum(t for _, t in acc)
    t_cpu = sum(t for _, t in cpu)
    time_s = t_acc + t_cpu
    frame_s = 1.0 / fps
    fallback_by_op: dict[str, int] = {}
    for n, _ in cpu:
        key = f"{n.canonical} ({n.precision})"
        fallback_by_op[key] = fallback_by_op.get(key, 0) + n.ops
    over = []
    if time_s > frame_s:
        over.append(f"time: {time_s * 1e3:.3g} ms per inference exceeds the "
                    f"{frame_s * 1e3:.3g} ms frame budget at {fps:g} fps")
    if count.weight_bytes > device.flash_bytes:
        over.append(f"flash: weights need {count.weight_bytes} bytes, the device has "
                    f"{device.flash_bytes}")
    if count.peak_activation_bytes > device.sram_bytes:
        over.append(f"sram: peak activations need {count.peak_activation_bytes} bytes, the "
                    f"device has {device.sram_bytes}")
    required_tops = count.total_ops * fps / 1e12
    out = count.summary() | {
        "device": device.name,
        "device_profile": device.summary(),
        "fps": fps,
        "accelerator_macs": sum(n.macs for n, _ in acc),
        "accelerator_ops": sum(n.ops for n, _ in acc),
        "fallback_macs": sum(n.macs for n, _ in cpu),
        "fallback_ops": sum(n.ops for n, _ in cpu),
        "fallback_ops_by_op": dict(sorted(fallback_by_op.items(), key=lambda kv: -kv[1])),
        "accelerator_time_s": t_acc,
        "host_cpu_time_s": t_cpu,
        "time_per_inference_s": time_s,
        "frame_budget_s": frame_s,
        "headroom": 1.0 - time_s / frame_s,
        "max_fps": (1.0 / time_s) if time_s > 0 else None,
        "required_tops": required_tops,
        "device_effective_tops": device.effective_tops,
        "flash_bytes": device.flash_bytes,
        "sram_bytes": device.sram_bytes,
        "within_budget": not over,
        "over_budget": over,
        "complete": not count.unknown_ops,
    }
    if device.vela is not None:
        v = device.vela
        out["time_model"] = {
            "kind": "Vela-like: per NPU op max(compute, weight and feature-map access "
                    "cycles), summed", "accelerator": v.accelerator,
            "system_config": v.system_config, "memory_mode": v.mode(memory_mode),
            "core_clock_hz": v.core_clock_hz,
            "npu_cycles": round(t_acc * v.core_clock_hz)}
        out["fallback_reasons"] = _fallback_reasons(placed, device)
    if per_layer:
        out["layers"] = [n_dict | {"where": w, "time_s": t}
                         for (n, w, t), n_dict in zip(placed, count.layers(), strict=True)]
    return out


def _fallback_reasons(placed, device: Device) -> dict[str, int]:
    """Why ops with work stay on the host: reason -> how many ops."""
    out: dict[str, int] = {}
    for n, where, _ in placed:
        if where != "host_cpu":
            continue
        why = n.npu_reason or (
            "dynamic quantization (Ethos-U has fixed scales)"
            if n.op_type.rsplit(".", 1)[-1] in DYNAMIC_QUANTIZATION else
            f"{n.precision} not in {'/'.join(device.precisions)}"
            if n.precision not in device.precisions else f"{n.canonical} not supported")
        out[why] = out.get(why, 0) + 1
    return out


# ---- the Ethos-U time model ---------------------------------------------------------------

# ONNX's Q/DQ pairs fold into the integer ops on an NPU; views move no data
_FOLDED = {"QuantizeLinear", "DequantizeLinear", "Reshape", "Flatten", "Squeeze", "Unsqueeze",
           "Identity", "Dropout"}
_COST_CLASS = {"Add": "add", "Sub": "add", "Relu": "add", "Clip": "add", "Max": "add",
               "Min": "add", "LeakyRelu": "add", "Mul": "mul", "Sigmoid": "lut", "Tanh": "lut",
               "Exp": "lut", "HardSwish": "lut", "Softmax": "lut", "Transpose": "transpose",
               "Concat": "move", "Slice": "move", "Split": "move", "Pad": "move",
               "AveragePool": "pool", "MaxPool": "pool", "ReduceMean": "pool",
               "GlobalAveragePool": "pool"}


def _out_channels(n: NodeCount) -> int:
    """Output channels of a conv: TFLite rows are NHWC, ONNX NCHW."""
    shape = n.output_shape or [1]
    return int(shape[-1] if n.source == "tflite" else shape[1] if len(shape) > 1 else 1)


def _elements(n: NodeCount) -> int:
    return math.prod(n.output_shape) if n.output_shape else n.elementwise


def npu_op_cycles(n: NodeCount, vela, mode: dict) -> float:
    """One NPU op's cycles as Vela counts them: max(compute, access cycles of the weights'
    memory, of the feature maps' memory). Compute: a conv at conv_utilisation x MACs/cycle,
    less below conv_ofm_granule output channels; a fully connected layer limited by its
    weight stream (fc_weights_per_cycle); other ops a fixed cost plus cycles per element of
    their class (vela.op_costs, fitted to Vela 5.2 on the edgetraj models: docs/npu.md)."""
    c = vela.op_costs
    if n.canonical in _FOLDED and n.source == "onnx" or not n.moves_data:
        return 0.0
    mpc = vela.macs_per_cycle
    weight_bytes = 0.0
    if n.kind == "conv":
        cout = _out_channels(n)
        compute = c["conv_cycles_per_op"] + n.macs / (
            mpc * c["conv_utilisation"] * min(1.0, cout / c["conv_ofm_granule"]))
        weight_bytes = n.weight_bytes + c["encoded_bytes_per_channel"] * cout
    elif n.kind in ("matmul", "lstm"):
        compute = c["fc_cycles_per_op"] + max(n.macs / mpc,
                                              n.params / c["fc_weights_per_cycle"])
        weight_bytes = n.weight_bytes + c["encoded_bytes_per_channel"] * (
            (n.output_shape or [1])[-1])
    else:
        cls = _COST_CLASS.get(n.canonical, "move")
        elems = n.elementwise if cls == "pool" and n.elementwise else _elements(n)
        if cls == "move":  # Vela copies in 16-byte bricks of the innermost dimension
            depth = (n.output_shape or [1])[-1] or 1
            elems = elems // depth * 16 * math.ceil(depth / 16)
        compute = c.get(f"{cls}_cycles_per_op", 0.0) + c[f"{cls}_cycles_per_element"] * elems
    fm_bytes = (n.input_bytes if n.input_bytes is not None else n.output_bytes) + n.output_bytes
    fm_mem = mode["feature_maps"]
    if "cache" in mode and fm_bytes <= mode.get("cache_bytes", 0):
        fm_mem = mode["cache"]
    return max(compute, weight_bytes / vela.memories[mode["weights"]],
               fm_bytes / vela.memories[fm_mem])


def combine(counts: list[Count], name: str) -> Count:
    """One frame of the streaming pair: the parts run one after another, so their work and
    weights add up and the peak activation memory is the largest of the parts'."""
    nodes = []
    for c in counts:
        nodes += [replace(n, name=f"{c.model}:{n.name}") for n in c.nodes]
    by: dict[str, int] = {}
    for c in counts:
        for k, v in c.weight_bytes_by_dtype.items():
            by[k] = by.get(k, 0) + v
    peak = max(counts, key=lambda c: c.peak_activation_bytes)
    return Count(model=name, batch=counts[0].batch, nodes=nodes,
                 weight_bytes=sum(c.weight_bytes for c in counts), weight_bytes_by_dtype=by,
                 peak_activation_bytes=peak.peak_activation_bytes,
                 peak_at=f"{peak.model}:{peak.peak_at}",
                 unknown_ops=[u for c in counts for u in c.unknown_ops],
                 unknown_size_tensors=sum(c.unknown_size_tensors for c in counts),
                 opset=counts[0].opset)
