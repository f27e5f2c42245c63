"""A PT2E quantizer for Arm Ethos-U: every tensor int8 (int16 where asked), nothing float.

litert-torch's own PT2EQuantizer annotates conv/linear/add/mul/cat/sigmoid only: TANH, the
LSTM cell state and the graph inputs stay float, and Vela then puts those ops on the CPU
(14 CPU ops in the step, 161 in the window, docs/npu.md). `NpuQuantizer` annotates every
node of the exported aten graph:

- conv2d / linear: per-channel symmetric int8 weights, MinMax with eps 2**-24 (litert-torch's
  floor 2**-12 crushes the stem weights once the input normalisation is folded in); the
  bias stays float and the converter makes it int32; a following ReLU is fused (the output
  is observed after it);
- sigmoid / tanh: TFLite's required output scales (1/256 zp -128 and 1/128 zp 0);
- the LSTM cell: c = f*c0 + i*g (an ADD of two MULs feeding a TANH) gets a *fixed* scale and
  h = o*tanh(c) TANH's, so a state output can be fed back as the next input byte for byte;
- reshape/permute/slice/cat share their input's scale (cat: its first quantized input's);
  everything else MinMax-calibrated int8 per tensor;
- graph inputs get the specs given by name (the frame: scale 1 zp -128, i.e. pixel - 128);
  `int16_outputs` names graph outputs whose producer runs 16x8 (int16 activations).

Rules the modules must follow (npu_wrappers.py does): no split (slices), no concat of
differently scaled tensors (two FCs and an ADD instead), batch 1 per op.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass

import torch
from torch.fx import Node
from torchao.quantization.pt2e.observer import MinMaxObserver, PerChannelMinMaxObserver
from torchao.quantization.pt2e.quantizer import (
    FixedQParamsQuantizationSpec,
    QuantizationAnnotation,
    QuantizationSpec,
    Quantizer,
    SharedQuantizationSpec,
)

aten = torch.ops.aten
EPS = 2.0 ** -24

SHAPE_OPS = {aten.reshape.default, aten.view.default, aten.permute.default,
             aten.slice.Tensor, aten.select.int, aten.flatten.using_ints,
             aten.unsqueeze.default, aten.squeeze.dim, aten.clone.default,
             aten.expand.default, aten.contiguous.default, aten.dropout.default,
             aten._unsafe_view.default, aten.view_copy.default, aten.permute_copy.default,
             aten.slice_copy.Tensor}
CONCAT_OPS = {aten.cat.default, aten.stack.default}
WEIGHTED_OPS = {aten.conv2d.default, aten.linear.default}
CALIBRATED_OPS = {aten.add.Tensor, aten.mul.Tensor, aten.sub.Tensor, aten.mean.dim}


def act_spec(bits: int = 8) -> QuantizationSpec:
    """A MinMax-calibrated activation: int8 asymmetric, or int16 symmetric (TFLite's 16x8)."""
    lo, hi = -(2 ** (bits - 1)), 2 ** (bits - 1) - 1
    if bits == 16:
        return QuantizationSpec(dtype=torch.int16, quant_min=lo + 1, quant_max=hi,
                                qscheme=torch.per_tensor_symmetric,
                                observer_or_fake_quant_ctr=MinMaxObserver.with_args(eps=EPS))
    return QuantizationSpec(dtype=torch.int8, quant_min=lo, quant_max=hi,
                            qscheme=torch.per_tensor_affine,
                            observer_or_fake_quant_ctr=MinMaxObserver.with_args(eps=EPS))


def fixed_spec(scale: float, zero_point: int) -> FixedQParamsQuantizationSpec:
    """A fixed int8 scale and zero point (no observer)."""
    return FixedQParamsQuantizationSpec(dtype=torch.int8, scale=scale, zero_point=zero_point,
                                        quant_min=-128, quant_max=127,
                                        qscheme=torch.per_tensor_affine)


WEIGHT_SPEC = QuantizationSpec(
    dtype=torch.int8, quant_min=-127, quant_max=127, qscheme=torch.per_channel_symmetric,
    ch_axis=0, observer_or_fake_quant_ctr=PerChannelMinMaxObserver.with_args(eps=EPS))
SIGMOID_SPEC = fixed_spec(1 / 256, -128)
TANH_SPEC = fixed_spec(1 / 128, 0)
PIXEL_SPEC = fixed_spec(1.0, -128)   # int8 input = pixel - 128, exactly
HIDDEN_SPEC = TANH_SPEC              # h = o * tanh(c) lies in (-1, 1)


@dataclass(frozen=True)
class _GlobalConfig:  # litert_torch's QuantConfig reads quantizer.global_config.is_dynamic
    is_dynamic: bool = False


def _is_cell_state(node: Node) -> bool:
    """c = f * c0 + i * g: an ADD of two MULs whose result feeds a TANH."""
    return (node.target == aten.add.Tensor
            and any(u.target == aten.tanh.default for u in node.users)
            and all(isinstance(a, Node) and a.target == aten.mul.Tensor for a in node.args))


def _is_hidden_state(node: Node) -> bool:
    """h = o * tanh(c), with c a cell state."""
    return node.target == aten.mul.Tensor and any(
        isinstance(a, Node) and a.target == aten.tanh.default and _is_cell_state(a.args[0])
        for a in node.args)


class NpuQuantizer(Quantizer):
    """See the module docstring. `input_specs`: graph input name -> fixed spec (None:
    calibrated); `cell_c_scale`: the fixed scale of every LSTM cell state (zero point 0)."""

    def __init__(self, input_specs: dict[str, QuantizationSpec | None], cell_c_scale: float,
                 int16_outputs: tuple[int, ...] = ()):
        super().__init__()
        self.input_specs = input_specs
        self.cell_c_spec = fixed_spec(cell_c_scale, 0)
        self.int16_outputs = set(int16_outputs)   # indices into the graph's outputs
        self.global_config = _GlobalConfig()

    def validate(self, model) -> None:
        pass

    def annotate(self, gm: torch.fx.GraphModule) -> torch.fx.GraphModule:
        quantized: set[Node] = set()        # nodes whose output carries an observer
        out_node = next(n for n in gm.graph.nodes if n.op == "output")
        int16_nodes = {out_node.args[0][i] for i in self.int16_outputs}

        def annotate(node, inputs: dict, output):
            node.meta["quantization_annotation"] = QuantizationAnnotation(
                input_qspec_map=inputs, output_qspec=output, _annotated=True)
            if output is not None:
                quantized.add(node)

        def shared(node, args):
            return {a: SharedQuantizationSpec(a) for a in args
                    if isinstance(a, Node) and a in quantized}

        for node in gm.graph.nodes:
            if node.op == "placeholder":
                if node.name in self.input_specs:
                    annotate(node, {}, self.input_specs[node.name] or act_spec())
            elif node.op == "call_function" and node.target != operator.getitem:
                self._annotate_op(node, annotate, shared, quantized, int16_nodes)
        return gm

    def _annotate_op(self, node: Node, annotate, shared, quantized: set, int16_nodes: set):
        t, args, users = node.target, node.args, list(node.users)
        bits = 16 if node in int16_nodes else 8
        if t in WEIGHTED_OPS:
            # int16 output: a 16x8 layer, its input re-quantized to int16 (LiteRT's
            # int8-in / int16-out FULLY_CONNECTED returns zeros)
            inputs = shared(node, [args[0]]) if bits == 8 else {args[0]: act_spec(16)}
            inputs[args[1]] = WEIGHT_SPEC
            fused = len(users) == 1 and users[0].target == aten.relu.default
            annotate(node, inputs, None if fused else act_spec(bits))
        elif t == aten.relu.default:
            fused = isinstance(args[0], Node) and args[0].target in WEIGHTED_OPS
            annotate(node, {} if fused else shared(node, [args[0]]), act_spec())
        elif t == aten.sigmoid.default:
            annotate(node, shared(node, [args[0]]), SIGMOID_SPEC)
        elif t == aten.tanh.default:
            annotate(node, shared(node, [args[0]]), TANH_SPEC)
        elif t in SHAPE_OPS:
            if args[0] in quantized:
                annotate(node, {args[0]: SharedQuantizationSpec(args[0])},
                         SharedQuantizationSpec(args[0]))
        elif t in CONCAT_OPS:
            parts = list(args[0])
            ref = next((p for p in parts if p in quantized), None)
            if ref is not None:
                annotate(node, {p: SharedQuantizationSpec(ref) for p in parts},
                         SharedQuantizationSpec(ref))
        elif t in CALIBRATED_OPS:
            spec = (self.cell_c_spec if _is_cell_state(node) else
                    HIDDEN_SPEC if _is_hidden_state(node) else act_spec(bits))
            annotate(node, shared(node, [a for a in args if isinstance(a, Node)]), spec)
        else:
            raise NotImplementedError(f"NpuQuantizer: no rule for {t} ({node.name})")
