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
"""

from __future__ import annotations

from dataclasses import replace

from edgetraj.budget.costs import Count, NodeCount
from edgetraj.budget.devices import Device
from edgetraj.errors import EdgetrajError


def runs_on_accelerator(node: NodeCount, device: Device) -> bool:
    if not device.has_accelerator or node.unknown:
        return False
    if node.canonical not in device.supported_ops or node.precision not in device.precisions:
        return False
    if node.kind == "conv" and device.conv_kernel_sizes is not None and node.conv_kernel:
        return all(k in device.conv_kernel_sizes for k in node.conv_kernel)
    return True


def _placement(count: Count, device: Device):
    """Per node: (node, where, seconds)."""
    acc_rate = device.effective_tops * 1e12
    out = []
    for n in count.nodes:
        if n.ops == 0:
            out.append((n, "-", 0.0))
        elif runs_on_accelerator(n, device):
            out.append((n, "accelerator", n.ops / acc_rate))
        else:
            gops = device.cpu_gops_int8 if n.precision == "int8" else device.cpu_gops
            out.append((n, "host_cpu", n.ops / (gops * 1e9)))
    return out


def verdict(count: Count, device: Device, fps: float = 10.0, per_layer: bool = False) -> dict:
    if not fps > 0:
        raise EdgetrajError(f"--fps: must be positive, got {fps}")
    placed = _placement(count, device)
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
    if per_layer:
        out["layers"] = [n_dict | {"where": w, "time_s": t}
                         for (n, w, t), n_dict in zip(placed, count.layers(), strict=True)]
    return out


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
