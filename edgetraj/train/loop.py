"""Training: MSE on normalised targets, Adam or NAdam, early stopping on validation.

A run folder holds everything needed to use or resume the run, none of it pickle:
    config.json        the resolved config
    run.json           edgetraj version, data sources and hashes, split sizes, best epoch
    model.safetensors  best weights (incl. the target normalisation buffers)
    metrics.csv        one row per epoch
    last.safetensors, optimizer.safetensors, state.json   to resume (--resume)
state.json is written last in each epoch, with the random state; a resumed run equals the
uninterrupted one bit for bit (edgetraj.train.run_folder).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from edgetraj import __version__
from edgetraj.atomic import write_json, write_text
from edgetraj.config import Config, config_from_json, save_config
from edgetraj.data.dataset import Dataset, check_finite, load_dataset
from edgetraj.data.stops import stopping_windows
from edgetraj.data.windows import Windows
from edgetraj.errors import EdgetrajError, first_line
from edgetraj.train.checkpoint import (
    load_tensors,
    optimizer_from_tensors,
    optimizer_to_tensors,
    save_state_dict,
)
from edgetraj.train.ddp import DataParallel
from edgetraj.train.model import TrajectoryNet, build_model, count_parameters
from edgetraj.train.run_folder import (
    STATE,
    RunFolder,
    check_same_data,
    data_identity,
    open_run_folder,
    read_state,
    restore_rng,
    rng_state,
)

# encoder_passes and elapsed_s count from the run's start (frames encoded in training, and
# seconds): what a comparison at equal cost reads (docs/results.md, "Window groups")
METRICS_FIELDS = ("epoch", "train_loss", "val_loss", "val_ade_m", "lr", "seconds",
                  "encoder_passes", "elapsed_s")


def set_determinism(seed: int, threads: int) -> None:
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True, warn_only=True)


def batch_tensors(ds: Dataset, w: Windows, idx: np.ndarray, shift_px: int = 0,
                  rng: np.random.Generator | None = None, pair: bool = False):
    """The unique frames of windows `idx` (U, H, W, 3), each window's index into them (B, n),
    odometry and flat targets. Frames shared by overlapping windows are decoded once. With
    `pair` (the pair stem) each unique frame comes with its predecessor on the channels
    (U, H, W, 6), the pair encoder's input."""
    frame_ids, index = np.unique(w.frame_idx[idx], return_inverse=True)
    frames = ds.frames[frame_ids]
    if pair:
        frames = np.concatenate([frames, ds.frames[ds.previous(frame_ids)]], axis=-1)
    if shift_px and rng is not None:
        # one random translation per batch (frames of a window must move alike, and
        # windows share frames)
        dy, dx = rng.integers(-shift_px, shift_px + 1, size=2)
        frames = np.roll(frames, (dy, dx), axis=(1, 2))
    return (torch.from_numpy(frames), torch.from_numpy(index.reshape(len(idx), -1)),
            torch.from_numpy(w.odometry[idx]), torch.from_numpy(w.target[idx].reshape(len(idx), -1)))


@torch.no_grad()
def predict(model: TrajectoryNet, ds: Dataset, w: Windows, batch_size: int = 100) -> np.ndarray:
    """(N, H, 2) predicted positions in metres."""
    model.eval()
    out = []
    std, mean = model.target_std, model.target_mean
    for start in range(0, len(w), batch_size):
        idx = np.arange(start, min(start + batch_size, len(w)))
        frames, index, odo, _ = batch_tensors(ds, w, idx, pair=model.encoder.pair)
        out.append((model.forward_shared(frames, index, odo) * std + mean).numpy())
    if not out:
        return np.zeros((0, model.horizon, 2), np.float32)
    return np.concatenate(out).reshape(len(w), -1, 2)


def batch_order(n_windows: int, batch_size: int, group: int, rng: np.random.Generator):
    """Shuffled batches made of `group` consecutive windows each (consecutive windows share
    n-1 frames, so a batch costs ~group-fold fewer encoder passes); group 1 is a plain
    shuffle."""
    starts = rng.permutation(np.arange(0, n_windows, group))
    order = np.concatenate([np.arange(s, min(s + group, n_windows)) for s in starts])
    return [order[s:s + batch_size] for s in range(0, len(order), batch_size)]


def make_optimizer(model, cfg: Config):
    cls = {"adam": torch.optim.Adam, "nadam": torch.optim.NAdam}[cfg.train.optimizer]
    return cls(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay,
               decoupled_weight_decay=cfg.train.decoupled_weight_decay)


def epoch_lr(cfg: Config, epoch: int) -> float:
    """Learning rate of `epoch` (1-based)."""
    t = cfg.train
    if t.lr_schedule == "constant" or t.epochs == 1:
        return t.lr
    lo = t.lr / 100
    return lo + 0.5 * (t.lr - lo) * (1 + math.cos(math.pi * (epoch - 1) / (t.epochs - 1)))


@dataclass
class _Progress:
    """Where a run stands between epochs (what state.json and metrics.csv keep)."""

    start_epoch: int = 1
    best_val: float = float("inf")
    best_epoch: int = 0
    stale: int = 0  # epochs since the best one
    rows: list = field(default_factory=list)  # metrics.csv rows so far


def train(data_paths, out: str | Path, cfg: Config, resume: bool = False,
          progress: bool = True, log=print, mine=(),
          on_epoch: Callable[[dict], None] | None = None) -> dict:
    """Train a model on the recordings' train split; returns the run summary (run.json).
    `mine`: more recordings, of which only the zebra-approach windows are trained on
    (edgetraj.data.dataset.zebra_approach). `on_epoch(row)`: called after each epoch's
    checkpoint is written, with its metrics as numbers (a sweep's scheduler reads them). The
    run folder is resumable after every epoch, or removed when this call fails before one
    ended (edgetraj.train.run_folder)."""
    folder, cfg = open_run_folder(Path(out), cfg, resume, log)
    try:
        return train_in_folder(folder, data_paths, cfg, progress, log, mine, on_epoch)
    except BaseException:
        folder.discard_if_unfinished()
        raise


def train_in_folder(folder: RunFolder, data_paths, cfg: Config, progress: bool, log, mine,
                    on_epoch, ddp: DataParallel | None = None) -> dict:
    """train() in a folder open_run_folder opened. With `ddp`, this process is one rank of
    data-parallel training (edgetraj.train.ddp): it trains its shard of every global batch,
    and only rank 0 writes the folder (edgetraj.scale.ddp_train launches the ranks)."""
    out = folder.path
    writes = ddp is None or ddp.writes
    set_determinism(cfg.train.seed, cfg.train.threads)
    ds = load_dataset(data_paths, cfg.data, progress=progress, mine=mine)
    tr, va = trainable_splits(ds, cfg)
    model = build_model(cfg)
    _normalise_targets(model, tr, cfg)
    opt = make_optimizer(model, cfg)
    rng = np.random.default_rng(cfg.train.seed)
    if writes:
        save_config(cfg, out / "config.json")
    state = _Progress()
    if folder.resuming:
        state = _resume_state(out, model, opt, rng, ds.sources, log,
                              lambda: _epoch_batches(tr, cfg, rng))
    net = model if ddp is None else ddp.wrap(model, cfg.train.ddp_batchnorm)
    run = {
        "edgetraj_version": __version__, "torch_version": torch.__version__,
        # where each table sits from the run folder too: found again if both moved together
        "sources": [s | {"table_from_run": os.path.relpath(s["table"], out.resolve())}
                    for s in ds.sources],
        "windows": {"train": len(tr), "val": len(va), "test": len(ds.split("test"))},
        "parameters": count_parameters(model),
    } | ({} if ddp is None else {"workers": ddp.world})
    # per-window loss weights (all 1 unless train.stop_weight says otherwise)
    weights = _stop_weights(tr, cfg.train.stop_weight).astype(np.float32)
    val_weights = _stop_weights(va, cfg.train.stop_weight)
    if writes:  # the data is ready: what a user waits for before the first epoch
        if cfg.train.precision == "bf16" and not cpu_has_bf16():
            log("train.precision=bf16: this CPU has neither AMX nor AVX512-BF16, so torch "
                "emulates bf16 (a step measured 11x an fp32 one on an AVX2 CPU); fp32 is faster")
        log(f"training on {len(tr)} train / {len(va)} val windows of {len(ds.sources)} "
            f"recording(s)")
    bar, epochs = _epoch_range(state.start_epoch, cfg.train.epochs, progress)
    for epoch in epochs:
        t0 = time.perf_counter()
        lr = epoch_lr(cfg, epoch)
        if ddp is not None:
            ddp.seed_epoch(cfg.train.seed, epoch)
        train_loss, passes = _train_epoch(model, opt, ds, tr, cfg, epoch, lr, rng, weights, net,
                                          ddp)
        val_loss, val_ade = _validate(model, ds, va, cfg.train.overshoot_weight, val_weights,
                                      ddp)
        _check_losses(epoch, train_loss, val_loss, ds)
        seconds = time.perf_counter() - t0
        state.rows.append({
            "epoch": epoch, "train_loss": f"{train_loss:.6f}", "val_loss": f"{val_loss:.6f}",
            "val_ade_m": f"{val_ade:.4f}", "lr": f"{lr:.3g}", "seconds": f"{seconds:.2f}",
            **_cumulative_cost(state.rows, passes, seconds)})
        _end_epoch(out, model, opt, state, epoch,
                   val_ade if cfg.train.select == "val_ade" else val_loss,
                   {"rng": rng_state(rng), "data": data_identity(ds.sources)}, writes)
        if bar is not None:
            bar.set_postfix(train=f"{train_loss:.3f}", val=f"{val_loss:.3f}", ade=f"{val_ade:.2f}m")
        else:
            log(f"epoch {epoch}: train {train_loss:.4f}  val {val_loss:.4f}  val ADE {val_ade:.3f} m")
        if on_epoch is not None:
            on_epoch({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss,
                      "val_ade_m": val_ade, "lr": lr})
        if state.stale >= cfg.train.patience:
            log(f"early stop at epoch {epoch}: no val improvement for {state.stale} epochs")
            break
        if 0 < cfg.train.encoder_pass_budget <= int(state.rows[-1]["encoder_passes"]):
            log(f"stop at epoch {epoch}: encoder pass budget reached")
            break
    run |= {"best_epoch": state.best_epoch, "selected_on": cfg.train.select,
            "best_" + cfg.train.select: state.best_val,
            "epochs_run": int(state.rows[-1]["epoch"]) if state.rows else 0}
    if writes:
        write_json(out / "run.json", run)
    return run


def trainable_splits(ds: Dataset, cfg: Config) -> tuple[Windows, Windows]:
    """The train and val windows, or one line saying why they cannot be trained on."""
    tr, va = ds.split("train"), ds.split("val")
    if len(tr) < 2 or len(va) < 1:
        raise EdgetrajError(f"too few windows to train: {len(tr)} train, {len(va)} val "
                            "(record more frames or lower data.n_past/horizon)")
    for w in (tr, va):  # a NaN in would be a NaN loss out, and a run that learns nothing
        check_finite(ds, w, odometry=cfg.model.odometry)
    return tr, va


def _cumulative_cost(rows: list[dict], passes: int, seconds: float) -> dict:
    """This epoch's encoder passes and seconds added to the previous row's totals (0 for a
    run folder written before the columns came in)."""
    last = rows[-1] if rows else {}
    return {"encoder_passes": str(int(last.get("encoder_passes") or 0) + passes),
            "elapsed_s": f"{float(last.get('elapsed_s') or 0) + seconds:.2f}"}


def _check_losses(epoch: int, train_loss: float, val_loss: float, ds: Dataset) -> None:
    """A non-finite loss never recovers: stop with one line instead of a run that writes
    no model and reports "train nan". The inputs were checked (check_finite), so this is
    the optimisation diverging."""
    for name, value in (("training", train_loss), ("validation", val_loss)):
        if not math.isfinite(value):
            tables = ", ".join(s["table"] for s in ds.sources)
            raise EdgetrajError(f"epoch {epoch}: the {name} loss is {value} (not finite) on "
                                f"{tables}: the optimisation diverged; lower train.lr")


def _normalise_targets(model: TrajectoryNet, tr: Windows, cfg: Config) -> None:
    """Set the model's target mean and std from the train split's targets."""
    flat = tr.target.reshape(len(tr), -1)
    if cfg.model.prior != "none":  # normalise what the network learns: the correction
        with torch.no_grad():
            flat = flat - model.temporal.kinematic_prior(torch.from_numpy(tr.odometry)).numpy()
    std = flat.std(0)
    if cfg.train.target_norm == "shared":  # one scale: the root of the mean variance
        std = np.full_like(std, np.sqrt(np.mean(std ** 2)))
    model.set_target_normalisation_(torch.from_numpy(flat.mean(0)),
                                    torch.from_numpy(np.maximum(std, 1e-2)))


def _resume_state(out: Path, model: TrajectoryNet, opt, rng: np.random.Generator,
                  sources: list[dict], log, replay_epoch) -> _Progress:
    """Load the last finished epoch's weights, optimizer and random state into `model`,
    `opt` and `rng` (refusing other data than the run's); where the run stands."""
    st = read_state(out)
    check_same_data(out, st, sources)
    what = f"cannot resume from {out / STATE}"
    try:
        model.load_state_dict(load_tensors(out / "last.safetensors", what))
        optimizer_from_tensors(opt, load_tensors(out / "optimizer.safetensors", what),
                                st["optimizer"])
    except (RuntimeError, KeyError, ValueError, TypeError) as e:
        first = first_line(e)[:200]
        raise EdgetrajError(f"{out}: last.safetensors/optimizer.safetensors do not match the "
                            f"run's config ({first}); {what}") from None
    try:
        rows = list(csv.DictReader(io.StringIO((out / "metrics.csv").read_text())))
    except (OSError, UnicodeDecodeError):
        raise EdgetrajError(f"{out / 'metrics.csv'}: missing or unreadable; {what}") from None
    # rows past the state's epoch were written by an epoch that did not finish: redone now
    rows = [r for r in rows if r.get("epoch", "").isdigit() and int(r["epoch"]) <= st["epoch"]]
    if "rng" in st:
        restore_rng(st["rng"], rng)
    else:  # a state.json from before the random state was kept: replay the shuffles only
        for _ in range(st["epoch"]):
            replay_epoch()
    best = st["best_val"]  # null in the JSON when no epoch had a finite score
    state = _Progress(st["epoch"] + 1, float("inf") if best is None else float(best),
                      st["best_epoch"], st["stale"], rows)
    log(f"resuming at epoch {state.start_epoch}")
    return state


def _epoch_range(start: int, epochs: int, progress: bool):
    """(the tqdm bar or None, the epochs to run)."""
    if not progress:
        return None, range(start, epochs + 1)
    from tqdm import tqdm

    bar = tqdm(range(start, epochs + 1), desc="train", unit="epoch")
    return bar, bar


def _train_epoch(model: TrajectoryNet, opt, ds: Dataset, tr: Windows, cfg: Config, epoch: int,
                 lr: float, rng: np.random.Generator, weights: np.ndarray, net=None,
                 ddp: DataParallel | None = None) -> tuple[float, int]:
    """One pass over the train split at learning rate `lr`: (the mean loss per window, the
    frames the encoder ran on, summed over the ranks with `ddp`). With `ddp`, `net` is the
    DDP module and this rank trains its shard of each global batch."""
    for group in opt.param_groups:
        group["lr"] = lr
    stop_weighted = cfg.train.stop_weight != 1.0 and epoch >= cfg.train.stop_weight_from_epoch
    model.train()
    total, count, passes = 0.0, 0, 0
    for idx in _epoch_batches(tr, cfg, rng):
        if len(idx) < (2 if ddp is None else ddp.min_batch()):
            continue  # BatchNorm needs more than one sample
        mine, scale = idx, 1.0
        if ddp is not None:
            mine, scale = ddp.prepare_batch(tr.frame_idx, idx, weights if stop_weighted else None)
        frames, index, odo, target = batch_tensors(ds, tr, mine, cfg.train.augment_shift_px, rng,
                                                   pair=model.encoder.pair)
        with step_precision(cfg.train.precision):
            if ddp is None:
                out_n = model.forward_shared(frames, index, odo)
            else:
                out_n = net(frames, index, odo)
        loss = batch_loss(model, out_n.float(), target, cfg.train.overshoot_weight,
                          torch.from_numpy(weights[mine]) if stop_weighted else None)
        opt.zero_grad()
        (loss if ddp is None else loss * scale).backward()
        opt.step()
        # with ddp: this rank's part of the global batch's mean loss, summed over the ranks below
        total += loss.item() * (len(idx) if ddp is None else scale / ddp.world * len(idx))
        count += len(idx)
        passes += len(frames)
    if ddp is not None:
        total, passes = ddp.sum([total, float(passes)])
        passes = int(round(passes))
    return total / max(count, 1), passes


def cpu_has_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether the CPU computes bf16 natively (AMX or AVX512-BF16), from its flags; True where
    they cannot be read (not Linux), so no warning is made up."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                if line.startswith("flags"):
                    return bool({"amx_bf16", "avx512_bf16"} & set(line.split(":", 1)[1].split()))
    except OSError:
        pass
    return True


def step_precision(precision: str):
    """The training forward's arithmetic (train.precision): bf16 under torch's CPU autocast,
    or fp32 as it is. The loss then takes the output as fp32."""
    return torch.autocast("cpu", torch.bfloat16, enabled=precision == "bf16")


def batch_loss(model: TrajectoryNet, out_n, target, overshoot_weight: float = 1.0,
               window_weights=None):
    """The training loss of a batch: outputs `out_n` (normalised) against `target` (B, 2H,
    metres), the offsets predicted past the truth weighted `overshoot_weight`, and the mean
    over the windows weighted `window_weights` (B,) (None: alike)."""
    target_n = (target - model.target_mean) / model.target_std
    if overshoot_weight == 1.0 and window_weights is None:
        # the plain MSE through torch's own kernel: the mean of the per-window means is the
        # same number rounded differently, and a seed's run must stay the run it was before
        # the per-window losses came in (docs/results.md numbers)
        return torch.nn.functional.mse_loss(out_n, target_n)
    if overshoot_weight != 1.0:
        shape = (len(out_n), -1, 2)
        per_window = window_losses(
            (out_n - target_n).reshape(shape),
            (out_n * model.target_std + model.target_mean).reshape(shape),
            target.reshape(shape), overshoot_weight)
    else:
        per_window = ((out_n - target_n) ** 2).mean(dim=1)
    if window_weights is None:
        return per_window.mean()
    return (per_window * window_weights).sum() / window_weights.sum()


def _validate(model: TrajectoryNet, ds: Dataset, va: Windows, overshoot_weight: float,
              val_weights: np.ndarray, ddp: DataParallel | None = None) -> tuple[float, float]:
    """(val loss, val ADE in metres). The loss is the training objective on the val split,
    weighted alike, so that selection and early stopping judge what the training optimises.
    With `ddp` each rank predicts a block of the windows and all get the whole."""
    if ddp is None:
        val_pred = predict(model, ds, va)
    else:
        val_pred = ddp.gather(predict(model, ds, va.select(ddp.shard_mask(len(va)))), len(va))
    std = model.target_std.numpy().reshape(-1, 2)
    val_err = window_losses((val_pred - va.target) / std, val_pred, va.target, overshoot_weight)
    val_loss = float(np.sum(val_err * val_weights) / np.sum(val_weights))
    val_ade = float(np.mean(np.linalg.norm(val_pred - va.target, axis=-1)))
    return val_loss, val_ade


def _end_epoch(out: Path, model: TrajectoryNet, opt, state: _Progress, epoch: int,
               score: float, extra: dict, write: bool = True) -> None:
    """Keep the best weights and write what a resume needs: the weights, the optimizer and
    metrics.csv first, state.json (with `extra`: the random state, the data) last, so that
    the state a resume reads always has its files whole beside it. `write` False (a DDP
    rank other than 0): only update `state`."""
    if score < state.best_val - 1e-6:
        state.best_val, state.best_epoch, state.stale = score, epoch, 0
        if write:
            save_state_dict(model.state_dict(), out / "model.safetensors")
    else:
        state.stale += 1
    if not write:
        return
    save_state_dict(model.state_dict(), out / "last.safetensors")
    tensors, meta = optimizer_to_tensors(opt)
    save_state_dict(tensors, out / "optimizer.safetensors")
    _write_metrics(out / "metrics.csv", state.rows)
    write_json(out / STATE, {"epoch": epoch, "best_val": state.best_val,
                             "best_epoch": state.best_epoch, "stale": state.stale,
                             "optimizer": meta} | extra)


def window_losses(err_n, pred, target, overshoot_weight: float = 1.0):
    """Per-window loss (B,) from normalised errors (B, H, 2): the mean squared error, with the
    offsets at which the prediction `pred` lies further from the ego (the origin) than the
    truth `target` (both in metres) weighted `overshoot_weight`. Takes numpy arrays or torch
    tensors alike, so training and validation compute the same thing."""
    sq = err_n ** 2
    if overshoot_weight != 1.0:
        further = (pred ** 2).sum(-1) > (target ** 2).sum(-1)  # (B, H)
        sq = sq * (1.0 + (overshoot_weight - 1.0) * further[..., None])
    return sq.mean((1, 2))


def _stop_weights(w: Windows, stop_weight: float) -> np.ndarray:
    """Per-window loss weights: stop_weight where the ego stops within the horizon, else 1."""
    return np.where(stopping_windows(w)[0], stop_weight, 1.0)


def _epoch_batches(tr: Windows, cfg: Config, rng: np.random.Generator):
    return batch_order(len(tr), cfg.train.batch_size, cfg.train.window_group, rng)


def _write_metrics(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=METRICS_FIELDS)
    w.writeheader()
    w.writerows(rows)
    write_text(path, buf.getvalue())


def load_run(run: str | Path) -> tuple[TrajectoryNet, Config, dict]:
    """A trained run folder -> (model in eval mode, config, run.json)."""
    run = Path(run)
    if not run.is_dir():
        raise EdgetrajError(f"{run}: no such run folder")
    cfg = config_from_json(run / "config.json")
    weights = run / "model.safetensors"
    if not weights.is_file():
        raise EdgetrajError(f"{weights}: missing (the run has not finished an epoch)")
    sd = load_tensors(weights)
    model = build_model(cfg)
    try:
        model.load_state_dict(sd)
    except RuntimeError as e:
        first = [ln.strip() for ln in str(e).splitlines() if ln.strip()][1:2] or [str(e)]
        raise EdgetrajError(f"{weights}: does not match {run / 'config.json'} ({first[0][:200]})"
                            ) from None
    model.eval()
    meta = {}
    if (run / "run.json").is_file():
        try:
            meta = json.loads((run / "run.json").read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise EdgetrajError(f"{run / 'run.json'}: corrupt or truncated "
                                f"({getattr(e, 'msg', e)})") from None
        if not isinstance(meta, dict):
            raise EdgetrajError(f"{run / 'run.json'}: not a run summary (not a JSON object)")
    return model, cfg, meta
