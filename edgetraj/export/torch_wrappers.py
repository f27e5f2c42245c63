"""The torch modules that are exported, and the exporter call.

`export_modules(net, cfg)` turns a trained TrajectoryNet into the four modules written as
ONNX (window, encoder, temporal, step), each with exact rewrites that make the ONNX graph
cheaper for ONNX Runtime; every rewrite is checked against the unchanged torch model by the
export's parity step. The model code (`edgetraj/train/model.py`) stays as trained. Why each
rewrite, and what it measured: docs/export.md, "Steps and checks" and "The step model".
"""

from __future__ import annotations

import copy
import types
import warnings
from pathlib import Path
from typing import NamedTuple

import torch
from torch import nn

from edgetraj.export.onnx_passes import CELLS, drop_zero_lstm_states

OPSET = 17
# Below this |yaw rate| (rad/s) the short prior divides by this value instead (x = v t
# exactly in float32, y ~ 0): only an exact 0 is singular, and odometry never holds values
# this small.
PRIOR_TINY_YAW_RATE = 1e-12


class ExportModules(NamedTuple):
    window: nn.Module    # n frames (+ odometry) -> trajectory
    encoder: nn.Module   # one frame (and the one before, for the pair stem) -> feature
    temporal: nn.Module  # n features (+ odometry) -> trajectory
    step: nn.Module      # one frame + LSTM state (+ odometry) -> trajectory + next state


def export_modules(net, cfg) -> ExportModules:
    """The window, encoder, temporal and step modules of a (copied) trained net, with the
    input normalisation folded into the stem and the target de-normalisation into the last
    layer: every exported model takes uint8 pixels and returns metres."""
    net = copy.deepcopy(net).eval()
    net.encoder.fold_normalisation_()
    encoder = Encoder(net.encoder, cfg.data.image_height, cfg.data.image_width).eval()
    net.fold_denormalisation_()
    short_prior_(net.temporal)
    temporal = Temporal(net.temporal).eval()
    window = Window(encoder, temporal, cfg.data.n_past).eval()
    return ExportModules(window, encoder, temporal, step_module(encoder, net.temporal,
                                                                cfg.data.n_past))



class Encoder(nn.Module):
    """The FrameEncoder with its k x k stride-k stem rewritten as a (k, 1) stride-(k, 1) conv
    over 3k channels of the frame viewed as (H, W/k, 3k), a free reshape of NHWC: the same
    sums, but ORT's int8 im2col copies k runs of 3k bytes per output pixel instead of k*k
    runs of 3 bytes.

    With the squeeze + flatten head it flattens in NHWC order (the first FC layer's input
    columns permuted to match): ORT runs the convs channels-last, so an NCHW flatten would
    cost a Transpose.

    The pair stem takes the previous frame too, concatenated with the frame on the uint8
    channels (a free Concat before the first conv, which then sees 6k channels).
    """

    def __init__(self, enc, height: int, width: int):
        super().__init__()
        k, cout, cin = enc.stem.kernel_size[0], enc.stem.out_channels, enc.stem.in_channels
        if enc.stem.stride[0] != k or enc.stem.padding[0] != 0:
            raise RuntimeError("FrameEncoder.stem is expected to be a k x k stride-k "
                               "patchify conv")
        self.pair, self.channels = enc.pair, cin
        self.patch = nn.Conv2d(cin * k, cout, (k, 1), (k, 1), bias=True)
        with torch.no_grad():  # (cout, c, dy, dx) -> (cout, dx*cin + c, dy, 1)
            self.patch.weight.copy_(enc.stem.weight.permute(0, 3, 1, 2)
                                    .reshape(cout, k * cin, k, 1))
            self.patch.bias.copy_(enc.stem.bias)
        self.stem_act, self.convs, self.pool, self.fc = enc.stem_act, enc.convs, enc.pool, enc.fc
        self.out_features = enc.out_features
        self.k, self.height, self.width = k, height, width
        self.nhwc_flatten = isinstance(enc.pool[0], nn.Conv2d)
        if self.nhwc_flatten:
            fc0, c = enc.fc[0], enc.pool[0].out_channels
            with torch.no_grad():
                fc0.weight.copy_(fc0.weight.view(fc0.out_features, c, -1).transpose(1, 2)
                                 .reshape(fc0.out_features, -1))

    def forward(self, frames: torch.Tensor, previous: torch.Tensor | None = None) -> torch.Tensor:
        k = self.k
        if self.pair:
            frames = torch.cat([frames, previous], dim=-1)
        x = frames.reshape(-1, self.height, self.width // k, k * self.channels) \
            .permute(0, 3, 1, 2).float()
        x = self.convs(self.stem_act(self.patch(x)))
        if self.nhwc_flatten:  # squeeze conv + ReLU, flattened in NHWC order
            x = self.pool[1](self.pool[0](x)).permute(0, 2, 3, 1).flatten(1)
        else:
            x = self.pool(x)
        return self.fc(x)


class Temporal(nn.Module):
    """The TemporalHead (its de-normalisation folded, its prior shortened): n features ->
    metres."""

    def __init__(self, temporal):
        super().__init__()
        self.temporal = temporal

    def forward(self, features: torch.Tensor, odometry: torch.Tensor | None = None):
        return self.temporal(features, odometry)


class Window(nn.Module):
    """n frames (n + 1 for the pair stem: the first one's predecessor first) -> metres.
    Reshapes with constant n/H/W/F and -1 for the batch, so the graph has a truly dynamic
    batch and no Shape arithmetic."""

    def __init__(self, encoder: Encoder, temporal: Temporal, n: int):
        super().__init__()
        self.encoder, self.head, self.n = encoder, temporal, n

    def forward(self, frames: torch.Tensor, odometry: torch.Tensor | None = None):
        e, shape = self.encoder, (-1, self.encoder.height, self.encoder.width, 3)
        if e.pair:
            feats = e(frames[:, 1:].reshape(shape), frames[:, :-1].reshape(shape))
        else:
            feats = e(frames.reshape(shape))
        return self.head(feats.reshape(-1, self.n, e.out_features), odometry)


def short_prior_(temporal) -> None:
    """Give the (copied) TemporalHead an `output` with the same CTRV prior and standstill
    switch in 14 ONNX ops instead of ~36: each of them is pure per-op overhead on a
    (batch, 2H) tensor.

    With a = w t: x = v sin(w t)/w and y = 2 v sin^2(w t/2)/w, so one Sin over the
    interleaved angles [w t1, w t1/2, w t2, ...] and one Pow with exponents [1, 2, 1, 2, ...]
    give x1, y1, x2, ... up to v/w (and the 2 of y, folded with prior_scale into a constant).
    sin and the division are accurate in float32 down to the tiniest rates, so the model's
    small-angle series is not needed; only w = 0 is replaced (PRIOR_TINY_YAW_RATE). The
    standstill switch `moving * y + (moving - 1) * mean_scaled` is
    `where(moving, y, -mean_scaled)`. A cca prior keeps `kinematic_prior`'s ops.
    """
    if temporal.prior != "ctrv":
        return
    t = temporal.offsets
    angles = torch.stack([t, t / 2], -1).flatten()  # x1, y1, x2, y2, ...
    powers = torch.tensor([1.0, 2.0]).repeat(len(t))
    scale = torch.tensor([1.0, 2.0]).repeat(len(t)) * temporal.prior_scale
    tiny = torch.tensor(PRIOR_TINY_YAW_RATE)
    standstill = temporal.standstill_speed

    def output(self, hidden, odometry):
        y = self.head(hidden)
        last = odometry[:, -1]
        v, w = last[:, 0:1], last[:, 1:2]
        w = torch.where(w.abs() < tiny, tiny, w)
        prior = torch.pow(torch.sin(w * angles), powers) * (v / w) * scale
        if standstill > 0:
            y = torch.where(v >= standstill, y, -self.mean_scaled)
        return y + prior

    temporal.output = types.MethodType(output, temporal)


# torch's gate order is i, f, g, o; the cells put the three sigmoid gates first: i, f, o | g
def _gate_order(hid: int) -> torch.Tensor:
    return torch.cat([torch.arange(0, 2 * hid), torch.arange(3 * hid, 4 * hid),
                      torch.arange(2 * hid, 3 * hid)])


class Cell(nn.Module):
    """One LSTM layer's time step for all n runs at once, as one Gemm on [x, h] plus the
    gate functions: ORT's LSTM kernel costs tens of us per call whatever the sequence
    length, a prepacked Gemm on the same weights a few us."""

    def __init__(self, lstm: nn.LSTM, layer: int, n: int):
        super().__init__()
        hid = self.hidden = lstm.hidden_size
        self.n = n
        w_ih = getattr(lstm, f"weight_ih_l{layer}").detach()
        w_hh = getattr(lstm, f"weight_hh_l{layer}").detach()
        bias = getattr(lstm, f"bias_ih_l{layer}").detach() + \
            getattr(lstm, f"bias_hh_l{layer}").detach()
        order = _gate_order(hid)
        self.gates = nn.Linear(w_ih.shape[1] + hid, 4 * hid)
        with torch.no_grad():
            self.gates.weight.copy_(torch.cat([w_ih, w_hh], 1)[order])
            self.gates.bias.copy_(bias[order])

    def forward(self, x, h0, c0):
        hid = self.hidden
        x = x.expand(self.n, x.shape[1])  # layer 0: the same new frame for all n runs
        s, g = self.gates(torch.cat([x, h0], 1)).split([3 * hid, hid], 1)
        i, f, o = s.sigmoid().split(hid, 1)
        c = f * c0 + i * g.tanh()
        return o * c.tanh(), c


class Step(nn.Module):
    """The streaming step: one new frame + the recurrent state -> trajectory + next state.

    The window model runs its LSTM from a zero state over the last n frames, so a stream
    cannot carry one LSTM state from push to push. But every frame is step k of exactly n
    windows (those ending at it and the n-1 after), so the step keeps the n-1 unfinished
    runs' states (per layer h and c, rows ordered by steps done), starts a new run from zero,
    moves all n one time step with the new frame's feature (one batch-n step), and the run
    that now has n steps is the window ending at this frame: its last hidden state goes
    through the head. Same arithmetic per run as the window (the parity check compares them).
    """

    def __init__(self, encoder: Encoder, temporal, n: int):
        super().__init__()
        lstm = temporal.lstm
        self.encoder, self.temporal, self.n = encoder, temporal, n
        setattr(self, CELLS, nn.ModuleList([Cell(lstm, k, n) for k in range(lstm.num_layers)]))
        self.register_buffer("zero", torch.zeros(lstm.num_layers, 1, lstm.hidden_size))

    def forward(self, frame, state_h, state_c, odometry=None):
        return self.advance(self.encoder(frame), state_h, state_c, odometry)

    def advance(self, x, state_h, state_c, odometry=None):
        """The new frame's feature x (1, F) through the n runs and the head."""
        # odometry: the new frame's (1, 2); with the cca prior the previous frame's and the
        # new one's (1, 2, 2), since the acceleration needs two speeds. The cells take the
        # new frame's, the head's prior the (1, k, 2) sequence.
        n, temporal = self.n, self.temporal
        new, seq = odometry, odometry
        if odometry is not None:
            if odometry.dim() == 2:
                seq = odometry[:, None]
            else:
                new = odometry[:, -1]
        if temporal.odometry:
            x = torch.cat([x, new], 1)
        h0, c0 = torch.cat([self.zero, state_h], 1), torch.cat([self.zero, state_c], 1)
        hs, cs = [], []
        for k, cell in enumerate(getattr(self, CELLS)):
            x, c = cell(x, h0[k], c0[k])
            hs.append(x)
            cs.append(c)
        # the run that started n-1 frames ago is done; head + prior as TemporalHead.forward
        y = temporal.output(x[n - 1:], seq)
        return y, torch.stack(hs)[:, :n - 1], torch.stack(cs)[:, :n - 1]


class PairStep(Step):
    """The pair stem's step: the previous frame is an input too (the caller keeps it, as
    the LSTM state), so the encoder still runs once per new frame."""

    def forward(self, frame, previous_frame, state_h, state_c, odometry=None):
        return self.advance(self.encoder(frame, previous_frame), state_h, state_c, odometry)


def step_module(encoder: Encoder, temporal, n: int) -> Step:
    return (PairStep if encoder.pair else Step)(encoder, temporal, n).eval()


def torch_export(module, args: tuple, path: Path, input_names: list[str],
                 output_names: list[str], dynamic_batch: bool = True) -> None:
    """Write `module` as ONNX (opset OPSET) with the exporter's all-zero LSTM states removed."""
    dynamic = {name: {0: "batch"} for name in input_names + output_names} \
        if dynamic_batch else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TorchScript-exporter deprecation and tracer notes
        # dynamo=False: the TorchScript exporter turns nn.LSTM into one ONNX LSTM op per
        # layer, which ORT runs as a fused kernel and the quantizer understands.
        torch.onnx.export(module, args, str(path), dynamo=False, opset_version=OPSET,
                          input_names=input_names, output_names=output_names,
                          dynamic_axes=dynamic, do_constant_folding=True)
    import onnx

    model = onnx.load(str(path))
    if drop_zero_lstm_states(model):
        onnx.save(model, str(path))
