"""The paper's network: a lightweight CNN encoder per frame, an LSTM over the n frames, and a
fully connected head to the 2H future coordinates (x1, y1, ..., xH, yH).

Designed for an INT8 device (see docs/model.md and the export issue's measurements):
- the input is the uint8 frame itself, channels-last (batch, n, H, W, 3), with the
  normalisation inside the model (and folded into the stem for export), so nothing float
  happens before the first quantized layer;
- a 4x4 stride-4 patchify stem replaces the 3-channel 3x3 conv + MaxPool that int8 kernels
  do not speed up; strided 3x3 convs downsample; ~97 % of the MACs sit in 3x3 convs with
  >= 32 input channels, where int8 pays off;
- default: 44 M MACs per 128x96 frame (<= 60 M budget).

`model.stem = "pair"` (issue 22: the image-only model cannot see speed in one frame) feeds
the stem the frame and the one before it stacked on channels, (H, W, 6): the feature of
frame t is enc(f_t, f_t-1), so a window of n features reads n + 1 frames, and a frame with
no predecessor (a recording's first row, a stream's first push) is paired with itself.
Still one plain conv, and one encoder call per new frame when streaming (docs/model.md).
"""

from __future__ import annotations

import torch
from torch import nn

from edgetraj.config import Config, ModelConfig
from edgetraj.data.windows import CCA_MIN_SPEED

# ImageNet-style per-channel statistics; any fixed affine map works, it only centres inputs.
RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)


def conv_bn_relu(cin: int, cout: int, k: int, stride: int, padding: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, padding, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def stem_frames(stem: str) -> int:
    """Frames stacked on the stem's channels: 1 for "single", 2 for "pair" (f_t, f_t-1)."""
    return 2 if stem == "pair" else 1


class FrameEncoder(nn.Module):
    """One uint8 RGB frame (B, H, W, 3) [and the one before it, for the pair stem] -> a
    feature vector (B, enc_fc2)."""

    def __init__(self, m: ModelConfig, width: int, height: int):
        super().__init__()
        self.pair = stem_frames(m.stem) == 2
        channels = 3 * stem_frames(m.stem)
        mean = torch.tensor(RGB_MEAN * stem_frames(m.stem)).view(1, channels, 1, 1)
        std = torch.tensor(RGB_STD * stem_frames(m.stem)).view(1, channels, 1, 1)
        # x_normalised = x_uint8 * scale + shift, per channel
        self.register_buffer("in_scale", 1.0 / (255.0 * std))
        self.register_buffer("in_shift", -mean / std)
        self.normalisation_folded = False
        self.stem = nn.Conv2d(channels, m.stem_channels, 4, 4, 0, bias=True)
        self.stem_act = nn.Sequential(nn.BatchNorm2d(m.stem_channels), nn.ReLU(inplace=True))
        layers, cin = [], m.stem_channels
        for cout, s in zip(m.conv_channels, m.conv_strides, strict=True):
            layers.append(conv_bn_relu(cin, cout, 3, s, 1))
            cin = cout
        self.convs = nn.Sequential(*layers)
        h, w = height // 4, width // 4
        for s in m.conv_strides:
            h, w = (h + 2 - 3) // s + 1, (w + 2 - 3) // s + 1
        if m.squeeze_channels:
            self.pool = nn.Sequential(nn.Conv2d(cin, m.squeeze_channels, 1), nn.ReLU(inplace=True),
                                      nn.Flatten())
            flat = m.squeeze_channels * h * w
        else:
            self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten())
            flat = cin
        self.fc = nn.Sequential(
            nn.Linear(flat, m.enc_fc1), nn.ReLU(inplace=True), nn.Dropout(m.fc_dropout),
            nn.Linear(m.enc_fc1, m.enc_fc2), nn.ReLU(inplace=True),
        )
        self.out_features = m.enc_fc2

    def forward(self, frames: torch.Tensor, previous: torch.Tensor | None = None) -> torch.Tensor:
        if previous is not None:  # the pair stem's (B, H, W, 6): [RGB of f_t, RGB of f_t-1]
            frames = torch.cat([frames, previous], dim=-1)
        x = frames.permute(0, 3, 1, 2).float()
        if not self.normalisation_folded:
            x = x * self.in_scale + self.in_shift
        x = self.stem_act(self.stem(x))
        return self.fc(self.pool(self.convs(x)))

    @torch.no_grad()
    def fold_normalisation_(self) -> None:
        """Fold the input affine map into the stem: the exported model takes raw uint8 values
        straight into its first conv (no float Sub/Div on the input)."""
        if self.normalisation_folded:
            return
        w = self.stem.weight  # (cout, 3 or 6, 4, 4)
        self.stem.bias += (w * self.in_shift).sum(dim=(1, 2, 3))
        w *= self.in_scale
        self.normalisation_folded = True


class TemporalHead(nn.Module):
    """n frame features (B, n, F) [+ odometry (B, n, 2)] -> 2H outputs (normalised units).

    With `model.prior = "ctrv"` the network learns a correction to a constant-turn-rate
    extrapolation of the last odometry sample (speed, yaw rate) instead of the whole
    trajectory: kinematics is exact for cruising and bends, so the images only have to
    explain what kinematics cannot (braking for a pedestrian, moving off, a car ahead).
    `model.prior = "cca"` also holds the last acceleration, so a car that has begun to
    brake is already predicted to stop; the images then only have to say when it will.
    """

    def __init__(self, m: ModelConfig, in_features: int, horizon: int, dt: float = 0.5):
        super().__init__()
        self.odometry = m.odometry
        self.prior = m.prior
        self.lstm = nn.LSTM(in_features + (2 if m.odometry else 0), m.lstm_hidden,
                            num_layers=m.lstm_layers, batch_first=True,
                            dropout=m.lstm_dropout if m.lstm_layers > 1 else 0.0)
        self.head = nn.Sequential(
            nn.Linear(m.lstm_hidden, m.head_fc1), nn.ReLU(inplace=True), nn.Dropout(m.fc_dropout),
            nn.Linear(m.head_fc1, m.head_fc2), nn.ReLU(inplace=True), nn.Dropout(m.fc_dropout),
            nn.Linear(m.head_fc2, 2 * horizon),
        )
        self.dt = dt  # the past frames' spacing too (consecutive recording rows, dt apart)
        if self.prior != "none":
            self.register_buffer("offsets", dt * torch.arange(1, horizon + 1, dtype=torch.float32))
            # the prior (metres) enters in the head's normalised units: 1 / target_std while
            # training, 1 once the de-normalisation is folded into the last layer
            self.register_buffer("prior_scale", torch.ones(2 * horizon))
        self.standstill_speed = m.standstill_speed
        if self.prior != "none" and m.standstill_speed > 0:
            self.register_buffer("mean_scaled", torch.zeros(2 * horizon))

    def kinematic_prior(self, odometry: torch.Tensor) -> torch.Tensor:
        """(B, n, 2) [speed m/s, yaw rate rad/s] -> (B, 2H) positions in the ego frame of the
        last past frame (x forward, y left), metres, along a circle: x = s sin(a)/a,
        y = s (1 - cos a)/a for path length s and heading change a at each offset.

        "ctrv": s = v t, a = w t (the last frame's speed and yaw rate held).
        "cca": constant curvature and acceleration (as baselines.py): the acceleration is
        the last two speeds' difference over dt, the car stops rather than reverses
        (t is capped at the stop time v / -a), and a = (w / v) s keeps the curvature, so
        a braking car keeps its line instead of turning tighter as it slows.
        """
        v, w = odometry[:, -1, 0:1], odometry[:, -1, 1:2]
        t = self.offsets
        if self.prior == "cca":
            acc = (v - odometry[:, -2, 0:1]) / self.dt
            # for acc >= 0 the stop time is ~v / 1e-6: never reached
            tc = torch.minimum(t, v / torch.clamp(-acc, min=1e-6))
            s = v * tc + 0.5 * acc * tc * tc
            a = w * s / torch.clamp(v, min=CCA_MIN_SPEED)
        else:
            s = v * t
            a = w * t  # heading change at each offset, (B, H)
        small = a.abs() < 1e-3
        a_safe = torch.where(small, torch.ones_like(a), a)
        # sin(a)/a and (1 - cos a)/a, with their series where a is ~0 (straight driving)
        sx = torch.where(small, 1 - a * a / 6, torch.sin(a) / a_safe)
        sy = torch.where(small, a / 2, (1 - torch.cos(a)) / a_safe)
        return torch.stack([s * sx, s * sy], dim=-1).flatten(1)  # x1, y1, x2, ...

    def forward(self, features: torch.Tensor, odometry: torch.Tensor | None = None):
        if self.odometry:
            features = torch.cat([features, odometry], dim=-1)
        out, _ = self.lstm(features)
        return self.output(out[:, -1], odometry)

    def output(self, hidden: torch.Tensor, odometry: torch.Tensor | None) -> torch.Tensor:
        """Last LSTM hidden state (B, hidden) -> 2H outputs: the head, plus the prior, with
        the correction switched off at standstill. The one place the streaming step model
        (export/torch_wrappers.py, Step) shares with forward()."""
        y = self.head(hidden)
        if self.prior == "none":
            return y
        if self.standstill_speed > 0:
            # below standstill_speed the car stands and the output is the prior (zero motion):
            # in metres, prior + moving * correction; in normalised units the correction's
            # mean term needs the same switch (mean_scaled = target_mean / target_std, 0 once
            # the de-normalisation is folded into the last layer)
            moving = (odometry[:, -1, 0:1] >= self.standstill_speed).to(y.dtype)
            y = moving * y + (moving - 1) * self.mean_scaled
        return y + self.kinematic_prior(odometry) * self.prior_scale


class TrajectoryNet(nn.Module):
    """frames (B, n, H, W, 3) uint8 [, odometry (B, n, 2)] -> (B, 2H) in *metres*.

    The network predicts normalised targets; the de-normalisation (per-output mean/std of the
    training split) is a fixed affine layer at the end so every exported model outputs metres.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        d, m = cfg.data, cfg.model
        self.n_past, self.horizon = d.n_past, d.horizon
        # frames in a window: n_past, and one more before them for the pair stem
        self.window_frames = d.n_past + stem_frames(m.stem) - 1
        self.encoder = FrameEncoder(m, d.image_width, d.image_height)
        self.temporal = TemporalHead(m, self.encoder.out_features, d.horizon, d.dt)
        self.register_buffer("target_mean", torch.zeros(2 * d.horizon))
        self.register_buffer("target_std", torch.ones(2 * d.horizon))

    def forward_normalised(self, frames: torch.Tensor, odometry: torch.Tensor | None = None):
        """frames (B, window_frames, H, W, 3), oldest first."""
        b, n, shape = frames.shape[0], self.n_past, frames.shape[2:]
        if self.encoder.pair:
            feats = self.encoder(frames[:, 1:].reshape(b * n, *shape),
                                 frames[:, :-1].reshape(b * n, *shape))
        else:
            feats = self.encoder(frames.reshape(b * n, *shape))
        return self.temporal(feats.reshape(b, n, -1), odometry)

    def forward(self, frames: torch.Tensor, odometry: torch.Tensor | None = None):
        return self.forward_normalised(frames, odometry) * self.target_std + self.target_mean

    def forward_shared(self, unique_frames: torch.Tensor, index: torch.Tensor,
                       odometry: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised outputs for windows that share frames: the encoder runs once per unique
        frame (U, H, W, 3) and `index` (B, n) picks each window's features. Overlapping
        windows share n-1 of their n frames, so this is what makes training affordable on a
        CPU; the result equals forward_normalised on the gathered frames (in eval mode).
        For the pair stem each unique frame carries its predecessor: (U, H, W, 6)."""
        return self.temporal(self.encoder(unique_frames)[index], odometry)

    @torch.no_grad()
    def set_target_normalisation_(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Per-output mean/std of what the network learns (the target, or the target minus
        the kinematic prior)."""
        self.target_mean.copy_(mean)
        self.target_std.copy_(std)
        if self.temporal.prior != "none":
            self.temporal.prior_scale.copy_(1.0 / std)
        if hasattr(self.temporal, "mean_scaled"):
            self.temporal.mean_scaled.copy_(mean / std)

    @torch.no_grad()
    def fold_denormalisation_(self) -> None:
        """Fold x * target_std + target_mean into the last layer (two float ops fewer in
        every exported model, which counts in the streaming head); forward() is unchanged."""
        last = self.temporal.head[-1]
        last.weight.mul_(self.target_std[:, None])
        last.bias.mul_(self.target_std).add_(self.target_mean)
        if self.temporal.prior != "none":
            self.temporal.prior_scale.fill_(1.0)
        if hasattr(self.temporal, "mean_scaled"):
            self.temporal.mean_scaled.zero_()
        self.target_std.fill_(1.0)
        self.target_mean.zero_()


def build_model(cfg: Config) -> TrajectoryNet:
    return TrajectoryNet(cfg)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
