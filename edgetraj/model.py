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
"""

from __future__ import annotations

import torch
from torch import nn

from edgetraj.config import Config, ModelConfig

# ImageNet-style per-channel statistics; any fixed affine map works, it only centres inputs.
RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)


def conv_bn_relu(cin: int, cout: int, k: int, stride: int, padding: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, padding, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class FrameEncoder(nn.Module):
    """One uint8 RGB frame (B, H, W, 3) -> a feature vector (B, enc_fc2)."""

    def __init__(self, m: ModelConfig, width: int, height: int):
        super().__init__()
        mean = torch.tensor(RGB_MEAN).view(1, 3, 1, 1)
        std = torch.tensor(RGB_STD).view(1, 3, 1, 1)
        # x_normalised = x_uint8 * scale + shift, per channel
        self.register_buffer("in_scale", 1.0 / (255.0 * std))
        self.register_buffer("in_shift", -mean / std)
        self.normalisation_folded = False
        self.stem = nn.Conv2d(3, m.stem_channels, 4, 4, 0, bias=True)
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

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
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
        w = self.stem.weight  # (cout, 3, 4, 4)
        self.stem.bias += (w * self.in_shift.view(1, 3, 1, 1)).sum(dim=(1, 2, 3))
        w *= self.in_scale.view(1, 3, 1, 1)
        self.normalisation_folded = True


class TemporalHead(nn.Module):
    """n frame features (B, n, F) [+ odometry (B, n, 2)] -> 2H outputs (normalised units)."""

    def __init__(self, m: ModelConfig, in_features: int, horizon: int):
        super().__init__()
        self.odometry = m.odometry
        self.lstm = nn.LSTM(in_features + (2 if m.odometry else 0), m.lstm_hidden,
                            num_layers=m.lstm_layers, batch_first=True,
                            dropout=m.lstm_dropout if m.lstm_layers > 1 else 0.0)
        self.head = nn.Sequential(
            nn.Linear(m.lstm_hidden, m.head_fc1), nn.ReLU(inplace=True), nn.Dropout(m.fc_dropout),
            nn.Linear(m.head_fc1, m.head_fc2), nn.ReLU(inplace=True), nn.Dropout(m.fc_dropout),
            nn.Linear(m.head_fc2, 2 * horizon),
        )

    def forward(self, features: torch.Tensor, odometry: torch.Tensor | None = None):
        if self.odometry:
            features = torch.cat([features, odometry], dim=-1)
        out, _ = self.lstm(features)
        return self.head(out[:, -1])


class TrajectoryNet(nn.Module):
    """frames (B, n, H, W, 3) uint8 [, odometry (B, n, 2)] -> (B, 2H) in *metres*.

    The network predicts normalised targets; the de-normalisation (per-output mean/std of the
    training split) is a fixed affine layer at the end so every exported model outputs metres.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        d, m = cfg.data, cfg.model
        self.n_past, self.horizon = d.n_past, d.horizon
        self.encoder = FrameEncoder(m, d.image_width, d.image_height)
        self.temporal = TemporalHead(m, self.encoder.out_features, d.horizon)
        self.register_buffer("target_mean", torch.zeros(2 * d.horizon))
        self.register_buffer("target_std", torch.ones(2 * d.horizon))

    def forward_normalised(self, frames: torch.Tensor, odometry: torch.Tensor | None = None):
        b, n = frames.shape[:2]
        feats = self.encoder(frames.reshape(b * n, *frames.shape[2:])).reshape(b, n, -1)
        return self.temporal(feats, odometry)

    def forward(self, frames: torch.Tensor, odometry: torch.Tensor | None = None):
        return self.forward_normalised(frames, odometry) * self.target_std + self.target_mean

    def forward_shared(self, unique_frames: torch.Tensor, index: torch.Tensor,
                       odometry: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised outputs for windows that share frames: the encoder runs once per unique
        frame (U, H, W, 3) and `index` (B, n) picks each window's features. Overlapping
        windows share n-1 of their n frames, so this is what makes training affordable on a
        CPU; the result equals forward_normalised on the gathered frames (in eval mode)."""
        return self.temporal(self.encoder(unique_frames)[index], odometry)


def build_model(cfg: Config) -> TrajectoryNet:
    return TrajectoryNet(cfg)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
