"""Configuration as plain dataclasses: defaults here, a TOML file on top, `--set` on top of that.

    [data]                      [model]                     [train]
    n_past = 5                  lstm_layers = 2             epochs = 20
    ...                         ...                         ...

Every field can be overridden on the command line with `--set section.field=value`. The
resolved config is saved with each run (config.json) so a run is reproducible on its own.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from edgetraj.data.frames import DEFAULT_RESIZE, RESIZES
from edgetraj.errors import EdgetrajError


@dataclass
class DataConfig:
    # n past frames in, H future positions out at fixed offsets dt, 2*dt, ..., H*dt seconds.
    # At 30 km/h the ego covers 4.2 m per 0.5 s, so H=5 (2.5 s, ~21 m) reaches just past the
    # 15 m the camera sees ahead: the last offsets are where the image still says something
    # (a pedestrian on the zebra ahead) that odometry cannot.
    n_past: int = 5
    horizon: int = 5
    dt: float = 0.5
    # Model input: frames resized once from 800x600, keeping 4:3.
    image_width: int = 128
    image_height: int = 96
    # How: "bilinear" (one bilinear step, a quarter of the averaging resize's cost on a
    # camera frame) or "halvings" (area halvings, then one bilinear step): data/frames.py;
    # the trade-off, within seed noise on both levels, in docs/results.md ("Preprocessing").
    resize: str = DEFAULT_RESIZE
    # 60/20/20 by contiguous time blocks; the recording is cut into `split_blocks` chunks,
    # each split 60/20/20 in time order, so every split sees the whole route while no window
    # straddles a boundary (windows that would are dropped: no leakage).
    split: tuple[float, float, float] = (0.6, 0.2, 0.2)
    split_blocks: int = 5


@dataclass
class ModelConfig:
    # Encoder: 4x4 stride-4 patchify stem, then strided 3x3 convs (no MaxPool), a 1x1
    # squeeze and a flatten (keeps *where* things are, which a global pool would discard:
    # the ego's own motion is only visible as the scene shifting between frames).
    stem_channels: int = 32
    conv_channels: tuple[int, ...] = (64, 128, 256)
    conv_strides: tuple[int, ...] = (1, 2, 2)
    squeeze_channels: int = 32  # 0: global average pool instead of squeeze + flatten
    enc_fc1: int = 512   # paper: 256-1024
    enc_fc2: int = 256   # paper: 256-1024
    lstm_hidden: int = 128  # paper: 100-200
    lstm_layers: int = 2    # paper: 1-4
    lstm_dropout: float = 0.3  # paper: 0.25-0.4 (between LSTM layers)
    head_fc1: int = 256  # paper: 64-512
    head_fc2: int = 128  # paper: 64-512
    fc_dropout: float = 0.1  # paper: 0.05-0.25
    # Optional odometry (speed m/s, yaw rate rad/s per past frame) fused before the LSTM.
    # Off by default: the paper's claim is images only.
    odometry: bool = False
    # "ctrv": learn a correction to a constant-turn-rate extrapolation of the last odometry
    # sample (needs odometry); "cca": to a constant curvature and acceleration one (the last
    # two speeds give the acceleration; a braking car is predicted to stop); "none": learn
    # the whole trajectory (the paper's setting).
    prior: str = "none"
    # With the prior: below this last-frame speed (m/s) the output is the prior itself (the
    # car stays put) and the correction is off; 0 disables. The correction otherwise
    # predicts creep while standing (docs/results.md, "Predict standstill at standstill").
    standstill_speed: float = 0.0
    # The encoder's stem: "single" sees one frame (the paper's); "pair" the frame and the
    # one before it stacked on channels, so the first conv can see the scene shift between
    # them, i.e. speed (issue 22; a window then reads n_past + 1 frames, train/model.py).
    stem: str = "single"


@dataclass
class TrainConfig:
    batch_size: int = 50  # paper: 50/75/100
    epochs: int = 20      # paper: 10-40
    optimizer: str = "adam"  # adam | nadam
    lr: float = 1e-3
    # "cosine": the learning rate falls from lr to lr/100 over the epochs (set per epoch, so
    # a resumed run follows the same curve); "constant": lr throughout.
    lr_schedule: str = "constant"
    weight_decay: float = 1e-4
    # Adam's weight_decay adds wd * w to the gradient, and Adam divides every gradient by its
    # own running size: for a weight whose loss gradient is ~0 the update becomes -lr * sign(w),
    # a shrink of ~0.06 per epoch at lr 1e-3. A correction to the cca prior starts with
    # gradients that small, and its encoder's features were shrunk to nothing that way (the
    # "plateau", docs/results.md). True: decoupled decay (AdamW / NAdamW), w -= lr * wd * w.
    decoupled_weight_decay: bool = False
    patience: int = 6     # early stopping on the selection score below
    # What picks the kept checkpoint and drives early stopping: "val_loss" (MSE of the
    # normalised outputs) or "val_ade" (mean Euclidean error in metres on the val split).
    # With the kinematic prior the loss is dominated by the few braking windows and picks
    # checkpoints that are worse on average ADE (docs/results.md).
    select: str = "val_loss"
    # Loss weight of the training windows in which the ego comes to a stop within the horizon
    # (data/stops.py; ~2 % of Level 2's windows), relative to 1 for the others: the
    # plain MSE barely sees the stops that the missed-stop rate is about. 1 = the plain MSE.
    stop_weight: float = 1.0
    # The first epoch whose training loss uses stop_weight (1 before it). A correction to the
    # cca prior often sits on a plateau at the start, and a stop-weighted loss, dominated by
    # the few windows before braking that nothing predicts yet, rarely leaves it: learn the
    # rest first. Validation is weighted in every epoch, so selection compares like with like.
    stop_weight_from_epoch: int = 1
    # Loss weight of the offsets at which the prediction lies further from the ego than the
    # truth (it runs on past where the ego gets to), relative to 1 for those short of it:
    # w > 1 makes the loss an expectile one, shortening the prediction where the futures
    # spread (the MSE's mean of them runs on past a stop). It did not pay off (docs/results.md,
    # "A cautious loss: weighting the overshoot"); kept for experiments; 1 = the plain MSE.
    overshoot_weight: float = 1.0
    # How the loss scales what the network learns (the target, or the correction to the
    # prior): "per_output" divides each of the 2H coordinates by its own std over the training
    # split, so x1 (std ~4 cm for a correction) weighs as much as x5 (~1.5 m); "shared"
    # divides all by one std, so the loss is the MSE in metres (scaled) and the far offsets,
    # where a stop is missed or not, weigh what they do in ADE and FDE.
    target_norm: str = "per_output"
    seed: int = 0
    threads: int = 2
    # Small random shifts of the whole window's frames (pixels at model resolution); helps
    # a model trained on a few hundred windows. 0 disables.
    augment_shift_px: int = 0
    # Batches made of groups of this many consecutive windows share frames, so the encoder
    # runs ~group-fold fewer times per batch. Measured on a Level 1 run (8 epochs): group 5
    # made epochs ~2.5x cheaper but learned so much less per epoch (test ADE 1.90 m vs
    # 1.10 m) that it lost overall; 1 = a plain shuffle of windows (shared frames within a
    # batch are still encoded once).
    window_group: int = 1
    # Stop after the epoch in which the frames encoded in training (metrics.csv's
    # encoder_passes, host-independent) reach this many: runs of different settings compared
    # at equal cost (docs/results.md, "Window groups"). 0 = no budget (epochs and patience).
    encoder_pass_budget: int = 0
    # With `train --workers N` (DDP): "synced" normalises each BatchNorm with the global
    # batch's statistics, so the gradients are the one process's; "local" uses each rank's
    # own batch (torch DDP's default), rank 0's running statistics broadcast before each
    # forward: faster on 2 cores, but no longer one process's curve (docs/scale.md).
    ddp_batchnorm: str = "synced"
    # The training step's arithmetic: "fp32", or "bf16" (torch's CPU autocast: convs, linear
    # layers and the LSTM in bfloat16, weights, optimizer and loss in fp32). bf16 pays on CPUs
    # with AMX or AVX512-BF16; elsewhere torch emulates it: a step 11x an fp32 one on an AVX2
    # EPYC (benchmarks/results/window_group-epyc-avx2.md; train warns). Validation,
    # evaluation and export stay fp32 (docs/results.md, "Training in bf16").
    precision: str = "fp32"


@dataclass
class Config:
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str = "config") -> Config:
        cfg = cls()
        apply_dict(cfg, d, source)
        return cfg


def _section(cfg: Config, name: str, source: str):
    if name not in {f.name for f in dataclasses.fields(cfg)}:
        raise EdgetrajError(f"{source}: unknown section [{name}] (expected data, model, train)")
    return getattr(cfg, name)


def _coerce(value, current, where: str):
    """Convert `value` to the type of the field's current value (tuples from lists too)."""
    typ = type(current)
    try:
        if isinstance(current, bool):
            if isinstance(value, str):
                if value.lower() in ("1", "true", "yes", "on"):
                    return True
                if value.lower() in ("0", "false", "no", "off"):
                    return False
                raise ValueError(value)
            if not isinstance(value, bool):
                raise ValueError(value)
            return value
        if isinstance(current, tuple):
            if isinstance(value, str):
                value = [v for v in value.strip("()[] ").split(",") if v.strip()]
            elem = type(current[0]) if current else float
            return tuple(elem(v) for v in value)
        if isinstance(current, int) and isinstance(value, float) and not value.is_integer():
            raise ValueError(value)
        return typ(value)
    except (TypeError, ValueError):
        raise EdgetrajError(f"{where}: {value!r} is not a valid {typ.__name__}") from None


def apply_dict(cfg: Config, d: dict, source: str) -> None:
    for sec_name, values in d.items():
        sec = _section(cfg, sec_name, source)
        if not isinstance(values, dict):
            raise EdgetrajError(f"{source}: [{sec_name}] must be a table")
        known = {f.name for f in dataclasses.fields(sec)}
        for key, value in values.items():
            if key not in known:
                raise EdgetrajError(f"{source}: unknown field {sec_name}.{key}")
            setattr(sec, key, _coerce(value, getattr(sec, key), f"{source}: {sec_name}.{key}"))


def apply_overrides(cfg: Config, overrides: list[str]) -> None:
    """`section.field=value` strings, as given with --set."""
    for item in overrides:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise EdgetrajError(f"--set {item!r}: expected section.field=value")
        key, value = item.split("=", 1)
        sec_name, fld = key.strip().split(".", 1)
        apply_dict(cfg, {sec_name: {fld: value.strip()}}, "--set")


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    cfg = Config()
    if path is not None:
        path = Path(path)
        try:
            d = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise EdgetrajError(f"{path}: no such config file") from None
        except IsADirectoryError:
            raise EdgetrajError(f"{path}: is a folder, not a config file") from None
        except UnicodeDecodeError as e:
            raise EdgetrajError(f"{path}: not UTF-8 text (byte {e.start})") from None
        except OSError as e:
            raise EdgetrajError(f"{path}: cannot read ({e.strerror or e})") from None
        except tomllib.TOMLDecodeError as e:
            raise EdgetrajError(f"{path}: not valid TOML ({e})") from None
        apply_dict(cfg, d, str(path))
    apply_overrides(cfg, overrides or [])
    validate(cfg)
    return cfg


# Every numeric field's allowed range, (low, high, low is inclusive). A value outside, or not
# finite, is refused with the field, the value and the range before anything runs: these
# are the values that passed the type check and crashed later (a 0-pixel resize, 0 threads,
# a NaN learning rate).
RANGES = {
    "data.n_past": (1, 64, True), "data.horizon": (1, 64, True), "data.dt": (0, 60, False),
    "data.image_width": (16, 4096, True), "data.image_height": (16, 4096, True),
    "data.split_blocks": (1, 1000, True),
    "model.stem_channels": (1, 4096, True), "model.conv_channels": (1, 4096, True),
    "model.conv_strides": (1, 4, True), "model.squeeze_channels": (0, 4096, True),
    "model.enc_fc1": (1, 65536, True), "model.enc_fc2": (1, 65536, True),
    "model.lstm_hidden": (1, 65536, True), "model.lstm_layers": (1, 8, True),
    "model.lstm_dropout": (0, 1, True), "model.fc_dropout": (0, 1, True),
    "model.head_fc1": (1, 65536, True), "model.head_fc2": (1, 65536, True),
    "model.standstill_speed": (0, 50, True),
    "train.batch_size": (1, 100_000, True), "train.epochs": (1, 100_000, True),
    "train.lr": (0, 10, True), "train.weight_decay": (0, 10, True),
    "train.patience": (1, 100_000, True), "train.stop_weight": (0, 1e6, False),
    "train.stop_weight_from_epoch": (1, 100_000, True), "train.overshoot_weight": (0, 1e6, False),
    "train.seed": (0, 2**32 - 1, True), "train.threads": (1, 1024, True),
    "train.augment_shift_px": (0, 256, True), "train.window_group": (1, 10_000, True),
    "train.encoder_pass_budget": (0, 10**15, True),
}
# Dropout is a probability: 1 would drop everything.
_BELOW_HIGH = {"model.lstm_dropout", "model.fc_dropout"}


def _check_ranges(cfg: Config) -> None:
    for key, (lo, hi, lo_inclusive) in RANGES.items():
        sec, name = key.split(".")
        value = getattr(getattr(cfg, sec), name)
        for v in value if isinstance(value, tuple) else (value,):
            above = v >= lo if lo_inclusive else v > lo
            below = v < hi if key in _BELOW_HIGH else v <= hi
            if not (math.isfinite(v) and above and below):
                low = f">= {lo:g}" if lo_inclusive else f"> {lo:g}"
                high = f"< {hi:g}" if key in _BELOW_HIGH else f"<= {hi:g}"
                raise EdgetrajError(f"config: {key} must be {low} and {high} (got {v!r})")


def validate(cfg: Config) -> None:
    _check_ranges(cfg)
    d, m, t = cfg.data, cfg.model, cfg.train
    checks = [
        (d.image_width % 16 == 0 and d.image_height % 16 == 0,
         "data.image_width and image_height must be multiples of 16"),
        (d.resize in RESIZES, f"data.resize must be one of {', '.join(RESIZES)}"),
        (len(d.split) == 3 and abs(sum(d.split) - 1) < 1e-6 and min(d.split) > 0,
         "data.split must be three positive fractions summing to 1"),
        (len(m.conv_channels) == len(m.conv_strides), "model.conv_channels and conv_strides differ in length"),
        (m.prior in ("none", "ctrv", "cca"), "model.prior must be none, ctrv or cca"),
        (m.stem in ("single", "pair"), "model.stem must be single or pair"),
        (m.prior == "none" or m.odometry, f"model.prior = {m.prior} needs model.odometry = true"),
        (m.prior != "cca" or d.n_past >= 2, "model.prior = cca needs data.n_past >= 2 (two "
         "speeds give the acceleration)"),
        (m.standstill_speed >= 0 and (m.standstill_speed == 0 or m.prior != "none"),
         "model.standstill_speed needs model.prior = ctrv or cca (and must be >= 0)"),
        (t.select in ("val_loss", "val_ade"), "train.select must be val_loss or val_ade"),
        (t.target_norm in ("per_output", "shared"), "train.target_norm must be per_output or shared"),
        (t.lr_schedule in ("constant", "cosine"), "train.lr_schedule must be constant or cosine"),
        (t.optimizer in ("adam", "nadam"), "train.optimizer must be adam or nadam"),
        (t.ddp_batchnorm in ("synced", "local"), "train.ddp_batchnorm must be synced or local"),
        (t.precision in ("fp32", "bf16"), "train.precision must be fp32 or bf16"),
    ]
    for ok, msg in checks:
        if not ok:
            raise EdgetrajError(f"config: {msg}")


def save_config(cfg: Config, path: Path) -> None:
    from edgetraj.atomic import write_json

    write_json(path, cfg.to_dict())


def config_from_json(path: Path) -> Config:
    try:
        d = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise EdgetrajError(f"{path}: missing (not a run folder?)") from None
    except json.JSONDecodeError as e:
        raise EdgetrajError(f"{path}: corrupt JSON ({e.msg} at line {e.lineno})") from None
    cfg = Config.from_dict(d, str(path))
    validate(cfg)
    return cfg
