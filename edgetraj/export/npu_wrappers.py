"""The torch modules behind the Ethos-U TFLite files: encoder, streaming step and window,
written so that every op has an int8 form Vela places on the NPU (docs/npu.md says what
each rewrite measured). All are exact rewrites of the trained net in float, checked by the
export's accuracy comparison against the FP32 ONNX models:

- the k x k stride-k stem becomes space-to-depth (reshape, 4-D transpose, reshape to 3k^2
  channels, order dy*3k + dx*3 + c) + a 1x1 conv: Vela splits a stride-4 conv into one op
  per output row or pixel (768 ops, 1.7 M of the encoder's 2.0 M cycles on U55);
- the input normalisation and every BatchNorm are folded into the convs, the target
  de-normalisation into the last Linear;
- the squeeze + flatten runs in NHWC order (the first FC's columns permuted to match);
- the LSTM is written as cells: gates = FC_x(x) + FC_h(h) (two FCs and an ADD, no concat of
  differently scaled tensors), slices, LOGISTIC / TANH, MUL, ADD; in the step FC_x runs
  once on the new frame's feature and the ADD broadcasts it over the n runs;
- every op sees batch 1: the window runs the encoder once per frame;
- the pair stem (model.stem = "pair") concatenates the frame and the previous one on the
  channels (a CONCATENATION of two int8 inputs of one scale, on the NPU) before the same
  space-to-depth, so its 1x1 conv has 6k^2 input channels; the step takes the previous frame
  as an input.
"""

from __future__ import annotations

import contextlib
import copy
from typing import NamedTuple

import torch
from torch import nn

from edgetraj.errors import EdgetrajError
from edgetraj.export.torch_wrappers import _gate_order


class NpuModules(NamedTuple):
    encoder: nn.Module   # frame (1, H, W, 3) float pixels [, previous_frame] -> feature (1, F)
    step: nn.Module      # frame [, previous_frame], state_h, state_c -> trajectory, states
    window: nn.Module    # frames (n [+ 1], H, W, 3) -> trajectory (1, 2H)


def check_npu_config(cfg) -> None:
    """What the NPU modules do not cover yet: one line naming the config field."""
    m, d = cfg.model, cfg.data
    if m.odometry:
        raise EdgetrajError("model.odometry = true: the Ethos-U export does not take "
                            "odometry yet (export with --target host)")
    if m.prior != "none":
        raise EdgetrajError(f"model.prior = {m.prior}: the kinematic prior's SIN/POW ops "
                            "have no NPU form; the Ethos-U export needs prior = none")
    k = 4  # FrameEncoder's patchify stem
    if d.image_width % k or d.image_height % k:
        raise EdgetrajError(f"data.image_width/height = {d.image_width}x{d.image_height}: "
                            f"the space-to-depth stem needs multiples of {k}")


def npu_modules(net, cfg) -> NpuModules:
    """The three NPU modules of a (copied) trained TrajectoryNet, in eval mode."""
    check_npu_config(cfg)
    net = copy.deepcopy(net).eval()
    net.encoder.fold_normalisation_()
    net.fold_denormalisation_()
    enc = NpuEncoder(net.encoder, cfg.data.image_height, cfg.data.image_width).eval()
    n = cfg.data.n_past
    step = (NpuPairStep if enc.pair else NpuStep)(net.temporal, enc, n)
    return NpuModules(NpuPairEncoder(enc).eval() if enc.pair else enc, step.eval(),
                      NpuWindow(net.temporal, enc, n).eval())


def _fold_bn(weight, bias, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    b = bias if bias is not None else torch.zeros_like(bn.running_mean)
    return weight * s[:, None, None, None], (b - bn.running_mean) * s + bn.bias


def _conv(weight, bias, stride, padding) -> nn.Conv2d:
    c = nn.Conv2d(weight.shape[1], weight.shape[0], weight.shape[2:], stride, padding)
    c.weight.data.copy_(weight)
    c.bias.data.copy_(bias)
    return c


class NpuEncoder(nn.Module):
    """(1, H, W, 3) pixels (float 0..255; int8 pixel - 128 in the TFLite) -> (1, F)."""

    def __init__(self, enc, height: int, width: int):
        super().__init__()
        if not enc.normalisation_folded:
            raise RuntimeError("fold the input normalisation into the stem first")
        self.k = enc.stem.kernel_size[0]
        self.h, self.w = height, width
        self.pair, self.channels = enc.pair, enc.stem.in_channels  # 3, or 6 for the pair stem
        with torch.no_grad():
            w, b = _fold_bn(enc.stem.weight, enc.stem.bias, enc.stem_act[0])
            # (cout, c, dy, dx) -> (cout, dy*Ck + dx*C + c): the space-to-depth order
            self.stem = _conv(w.permute(0, 2, 3, 1).reshape(w.shape[0], -1, 1, 1), b, 1, 0)
            self.convs = nn.ModuleList(
                _conv(*_fold_bn(blk[0].weight, blk[0].bias, blk[1]), blk[0].stride,
                      blk[0].padding) for blk in enc.convs)
            self.squeeze = None
            fc0 = enc.fc[0]
            self.fc0 = nn.Linear(fc0.in_features, fc0.out_features)
            self.fc0.bias.data.copy_(fc0.bias)
            if isinstance(enc.pool[0], nn.Conv2d):  # squeeze conv, flattened in NHWC order
                sq = enc.pool[0]
                self.squeeze = _conv(sq.weight, sq.bias, 1, 0)
                c = sq.out_channels
                self.fc0.weight.data.copy_(fc0.weight.view(fc0.out_features, c, -1)
                                           .transpose(1, 2).reshape(fc0.out_features, -1))
            else:  # global average pool: a MEAN over H and W
                self.fc0.weight.data.copy_(fc0.weight)
        self.fc1 = enc.fc[3]

    def forward(self, frame, previous_frame=None):
        h, w, k, c = self.h, self.w, self.k, self.channels
        if self.pair:
            frame = torch.cat([frame, previous_frame], dim=-1)
        x = frame.reshape(h // k, k, w // k, c * k).permute(0, 2, 1, 3)   # 4-D transpose
        x = x.reshape(1, h // k, w // k, c * k * k).permute(0, 3, 1, 2)   # NCHW for torch
        x = torch.relu(self.stem(x))
        for conv in self.convs:
            x = torch.relu(conv(x))
        if self.squeeze is not None:
            x = torch.relu(self.squeeze(x)).permute(0, 2, 3, 1).reshape(1, -1)
        else:
            x = x.mean(dim=(2, 3))
        return torch.relu(self.fc1(torch.relu(self.fc0(x))))


class NpuPairEncoder(nn.Module):
    """The pair stem's encoder as exported: both frames are required inputs."""

    def __init__(self, enc: NpuEncoder):
        super().__init__()
        self.enc = enc

    def forward(self, frame, previous_frame):
        return self.enc(frame, previous_frame)


class NpuCell(nn.Module):
    """One LSTM layer's time step: gates = FC_x(x) + FC_h(h), order i, f, o | g. With
    `track_cell_state` on, it records max |c| (the fixed cell-state scale comes from it)."""

    def __init__(self, lstm: nn.LSTM, layer: int):
        super().__init__()
        hid = self.hid = lstm.hidden_size
        order = _gate_order(hid)
        w_ih = getattr(lstm, f"weight_ih_l{layer}").detach()[order]
        w_hh = getattr(lstm, f"weight_hh_l{layer}").detach()[order]
        bias = (getattr(lstm, f"bias_ih_l{layer}") + getattr(lstm, f"bias_hh_l{layer}")).detach()
        self.fc_x = nn.Linear(w_ih.shape[1], 4 * hid)
        self.fc_h = nn.Linear(hid, 4 * hid, bias=False)
        with torch.no_grad():
            self.fc_x.weight.copy_(w_ih)
            self.fc_x.bias.copy_(bias[order])
            self.fc_h.weight.copy_(w_hh)
        self.tracking, self.c_absmax = False, 0.0

    def forward(self, x, h0, c0):
        hid = self.hid
        z = self.fc_x(x) + self.fc_h(h0)          # x may have 1 row: the ADD broadcasts
        s = torch.sigmoid(z[:, :3 * hid])
        g = torch.tanh(z[:, 3 * hid:])
        i, f, o = s[:, :hid], s[:, hid:2 * hid], s[:, 2 * hid:]
        c = f * c0 + i * g
        if self.tracking:
            self.c_absmax = max(self.c_absmax, float(c.abs().max()), float(c0.abs().max()))
        return o * torch.tanh(c), c


@contextlib.contextmanager
def track_cell_state(module: nn.Module):
    """Within the block every NpuCell of `module` records max |c|; yields a function that
    returns the largest so far."""
    cells = [m for m in module.modules() if isinstance(m, NpuCell)]
    for c in cells:
        c.tracking, c.c_absmax = True, 0.0
    try:
        yield lambda: max(c.c_absmax for c in cells)
    finally:
        for c in cells:
            c.tracking = False


class NpuHead(nn.Module):
    """The TemporalHead's FC head (de-normalisation already folded into its last layer)."""

    def __init__(self, head: nn.Sequential):
        super().__init__()
        linears = [m for m in head if isinstance(m, nn.Linear)]
        self.fc0, self.fc1, self.fc2 = linears

    def forward(self, h):
        return self.fc2(torch.relu(self.fc1(torch.relu(self.fc0(h)))))


class NpuStep(nn.Module):
    """frame (1, H, W, 3), state_h / state_c (layers, n-1, hid) -> trajectory (1, 2H) and the
    next states: the streaming scheme of torch_wrappers.Step (n runs; the newest starts from
    zero; the one with n steps after this frame is the window ending here)."""

    def __init__(self, temporal, encoder: NpuEncoder, n: int):
        super().__init__()
        lstm = temporal.lstm
        self.n, self.hid = n, lstm.hidden_size
        self.encoder = encoder
        self.cells = nn.ModuleList(NpuCell(lstm, k) for k in range(lstm.num_layers))
        self.head = NpuHead(temporal.head)
        self.register_buffer("zero", torch.zeros(1, self.hid))

    def forward(self, frame, state_h, state_c):
        return self.advance(self.encoder(frame), state_h, state_c)

    def advance(self, x, state_h, state_c):
        """The new frame's feature x (1, F) through the n runs and the head."""
        hs, cs = [], []
        for k, cell in enumerate(self.cells):
            h0 = torch.cat([self.zero, state_h[k]], 0)   # (n, hid)
            c0 = torch.cat([self.zero, state_c[k]], 0)
            x, c = cell(x, h0, c0)
            hs.append(x[:self.n - 1])
            cs.append(c[:self.n - 1])
        return self.head(x[self.n - 1:]), torch.stack(hs), torch.stack(cs)


class NpuPairStep(NpuStep):
    """The pair stem's step: the previous frame is an input (the caller keeps it)."""

    def forward(self, frame, previous_frame, state_h, state_c):
        return self.advance(self.encoder(frame, previous_frame), state_h, state_c)


class NpuWindow(nn.Module):
    """frames (n, H, W, 3) -> trajectory (1, 2H): n encoder runs, the unrolled cells, head.
    The pair stem's window has n + 1 frames: run t reads frame t + 1 and frame t."""

    def __init__(self, temporal, encoder: NpuEncoder, n: int):
        super().__init__()
        lstm = temporal.lstm
        self.n = n
        self.encoder = encoder
        self.cells = nn.ModuleList(NpuCell(lstm, k) for k in range(lstm.num_layers))
        self.head = NpuHead(temporal.head)
        self.register_buffer("zero", torch.zeros(1, lstm.hidden_size))

    def forward(self, frames):
        if self.encoder.pair:
            xs = [self.encoder(frames[t + 1:t + 2], frames[t:t + 1]) for t in range(self.n)]
        else:
            xs = [self.encoder(frames[t:t + 1]) for t in range(self.n)]
        for cell in self.cells:
            h, c, out = self.zero, self.zero, []
            for x in xs:
                h, c = cell(x, h, c)
                out.append(h)
            xs = out
        return self.head(xs[-1])
