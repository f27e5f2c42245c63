"""The hooks train/loop.py needs to train one global batch on N processes (DDP, gloo on CPU).

The process group is started by whoever launches the ranks (Ray Train's TorchTrainer,
edgetraj.scale.ddp_train); nothing here imports Ray. Every rank draws the same global
batches from the same seeded numpy Generator and takes its contiguous 1/N of each one, so
at the same seed and global batch the averaged gradient is the one process's:

- the loss of each rank is scaled by N * (its share of the batch's loss weight), so DDP's
  mean of the ranks' gradients is the gradient of the global batch's mean loss, also for a
  last batch that does not split evenly and for stop-weighted windows;
- BatchNorm in training mode normalises with the global batch's statistics
  (`SyncedBatchNorm2d`: torch's own SyncBatchNorm runs on GPUs only). A frame that windows on two ranks share is encoded on
  both and weighted 1/(ranks holding it), so the statistics are those of the one process's
  unique frames;
- dropout cannot match: each rank draws masks for its own frames. In DDP mode torch's
  generator is seeded per (seed, epoch, rank) at the start of each epoch, so a resumed run
  draws what the uninterrupted one drew. With dropout 0 the curves agree to float rounding.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.distributed as dist
from torch import nn


@dataclass
class _FrameWeights:
    """The current batch's per-frame weights in the BN statistics (set before each forward)."""

    weights: torch.Tensor | None = None


class SyncedBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d whose training statistics are the weighted ones over all ranks; the same
    parameters and buffers (state_dict keys) as BatchNorm2d, and its eval mode unchanged."""

    frame_weights: _FrameWeights

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training:
            return super().forward(x)
        # under train.precision = bf16: batch_norm refuses a bf16 input with fp32 parameters,
        # and the statistics and their all-reduce stay fp32, as torch's BatchNorm2d keeps them
        if x.dtype in (torch.bfloat16, torch.float16):
            x = x.float()
        w = self.frame_weights.weights.to(x.dtype)
        y, mean, var, n = _SyncedBatchNorm.apply(x, self.weight, self.bias, w, self.eps)
        with torch.no_grad():
            m = self.momentum
            self.running_mean.mul_(1 - m).add_(mean, alpha=m)
            self.running_var.mul_(1 - m).add_(var * (n / (n - 1)), alpha=m)
            self.num_batches_tracked.add_(1)
        return y


class _SyncedBatchNorm(torch.autograd.Function):
    """Batch normalisation of x (N, C, H, W) with the statistics of all ranks' samples, sample
    n weighted w[n]: torch's fused kernels where they exist on CPU, one all-reduce of 2C + 1
    numbers in the forward and one of 2C in the backward (what torch's own SyncBatchNorm
    does on GPUs). The backward is BatchNorm's with the sums over all ranks:
    dx = g*invstd*(dy - w/n*(sum(dy) + xhat*sum(dy*xhat)))."""

    @staticmethod
    def forward(ctx, x, weight, bias, w, eps):
        hw = x.shape[2] * x.shape[3]
        # per sample and channel (centred: no E[x^2] - E[x]^2 cancellation; var_mean's
        # Welford kernel is ~5x slower here), then the law of total variance
        xp = _pixels(x)
        mean_s = xp.mean(1, keepdim=True)
        centred = xp - mean_s
        var_s, mean_s = (centred * centred).mean(1), mean_s[:, 0]  # (N, C)
        wc = w[:, None]
        sums = torch.cat([(wc * mean_s).sum(0), (w.sum() * hw).view(1)])
        dist.all_reduce(sums)
        n = sums[-1]
        mean = sums[:-1] * hw / n
        spread = (wc * (var_s + (mean_s - mean) ** 2)).sum(0) * hw
        dist.all_reduce(spread)
        var = spread / n
        y = torch.nn.functional.batch_norm(x, mean, var, weight, bias, False, 0.0, eps)
        invstd = torch.rsqrt(var + eps)
        ctx.save_for_backward(x, weight, mean, invstd, w, n)
        ctx.mark_non_differentiable(mean, var, n)
        return y, mean, var, n

    @staticmethod
    def backward(ctx, dy, _mean, _var, _n):
        x, weight, mean, invstd, w, n = ctx.saved_tensors
        dy_p = _pixels(dy)
        sum_dy = dy_p.sum((0, 1))
        sum_dy_xhat = ((dy_p * _pixels(x)).sum((0, 1)) - mean * sum_dy) * invstd
        grads = torch.cat([sum_dy, sum_dy_xhat])
        d_weight, d_bias = sum_dy_xhat.clone(), sum_dy.clone()  # this rank's (DDP sums them)
        dist.all_reduce(grads)
        g1, g2 = grads.chunk(2)
        a = weight * invstd
        c = a * invstd * g2 / n                  # the x term
        b = a * g1 / n - c * mean                # the constant term
        wn = w[:, None]
        dx = dy * a.view(1, -1, 1, 1)
        dx.addcmul_(x, (wn * c).view(*wn.shape[:1], -1, 1, 1), value=-1)
        dx.sub_((wn * b).view(*wn.shape[:1], -1, 1, 1))
        return dx, d_weight, d_bias, None, None


def _pixels(x: torch.Tensor) -> torch.Tensor:
    """(N, C, H, W) as (N, H*W, C), a view of a channels-last tensor (the encoder's: its input
    is channels-last frames), so that the per-channel sums read memory in order (a sum
    over dims 2, 3 of channels-last memory strides across it, ~8x slower here)."""
    n, c = x.shape[:2]
    return x.permute(0, 2, 3, 1).reshape(n, -1, c)


class _SharedForward(nn.Module):
    """DDP wraps forward(); the loop calls forward_shared (frames encoded once per batch)."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, frames, index, odometry):
        return self.net.forward_shared(frames, index, odometry)


def split_batch(frame_idx: np.ndarray, idx: np.ndarray, world: int) -> list[np.ndarray]:
    """Global batch `idx` in `world` contiguous shards, in order of the windows' first
    frames: overlapping windows land on one rank, so few frames are encoded on two (split
    in random order, each of 2 ranks encoded 0.575 of the one process's frames:
    docs/scale.md). The batch's mean loss does not depend on the order."""
    return np.array_split(idx[np.argsort(frame_idx[idx, 0], kind="stable")], world)


@dataclass
class DataParallel:
    """This process's rank among `world` ranks of an initialised gloo process group."""

    rank: int
    world: int
    _weights: _FrameWeights = field(default_factory=_FrameWeights)

    @classmethod
    def from_process_group(cls) -> DataParallel:
        return cls(dist.get_rank(), dist.get_world_size())

    @property
    def writes(self) -> bool:
        """Rank 0 writes the run folder; the others compute the same numbers."""
        return self.rank == 0

    def wrap(self, model: nn.Module, batchnorm: str = "synced") -> nn.Module:
        """A DDP module whose forward is forward_shared. batchnorm "synced": the model's
        BatchNorm2d swapped for SyncedBatchNorm2d (in place: its state_dict stays what
        build_model's loads), so the buffers (BN statistics, target normalisation) stay
        equal on every rank without a broadcast. "local": each rank normalises with its own
        batch, and rank 0's buffers are broadcast before each forward (torch's default)."""
        if batchnorm == "local":
            return nn.parallel.DistributedDataParallel(_SharedForward(model),
                                                       broadcast_buffers=True)
        for mod in model.modules():
            if type(mod) is nn.BatchNorm2d:
                mod.__class__ = SyncedBatchNorm2d
                mod.frame_weights = self._weights
        return nn.parallel.DistributedDataParallel(_SharedForward(model),
                                                   forward_sync_buffers=False)

    def seed_epoch(self, seed: int, epoch: int) -> None:
        torch.manual_seed(int(np.random.SeedSequence([seed, epoch, self.rank]).generate_state(1)[0]))

    def min_batch(self) -> int:
        """The smallest global batch trained on: every rank gets a window, BN two frames."""
        return max(2, self.world)

    def prepare_batch(self, frame_idx: np.ndarray, idx: np.ndarray,
                      window_weights: np.ndarray | None) -> tuple[np.ndarray, float]:
        """This rank's windows of global batch `idx`, and the factor its mean loss is scaled
        by. Sets the BN weights of its unique frames (sorted, as batch_tensors orders them):
        1 / the number of ranks whose windows use that frame."""
        shards = split_batch(frame_idx, idx, self.world)
        holders: dict[int, int] = {}
        for s in shards:
            for f in np.unique(frame_idx[s]):
                holders[int(f)] = holders.get(int(f), 0) + 1
        mine = shards[self.rank]
        self._weights.weights = torch.tensor(
            [1.0 / holders[int(f)] for f in np.unique(frame_idx[mine])], dtype=torch.float32)
        w = np.ones(len(idx)) if window_weights is None else window_weights[idx]
        local = np.ones(len(mine)) if window_weights is None else window_weights[mine]
        return mine, self.world * float(local.sum()) / float(w.sum())

    def sum(self, values: list[float]) -> list[float]:
        t = torch.tensor(values, dtype=torch.float64)
        dist.all_reduce(t)
        return t.tolist()

    def shard_mask(self, n: int) -> np.ndarray:
        """This rank's contiguous block of n items (validation)."""
        mask = np.zeros(n, bool)
        mask[np.array_split(np.arange(n), self.world)[self.rank]] = True
        return mask

    def gather(self, part: np.ndarray, n: int) -> np.ndarray:
        """The ranks' shard_mask(n) blocks of an array, concatenated in rank order (on every
        rank)."""
        sizes = [len(s) for s in np.array_split(np.arange(n), self.world)]
        buf = torch.zeros((max(sizes),) + part.shape[1:], dtype=torch.from_numpy(part).dtype)
        buf[:len(part)] = torch.from_numpy(part)
        parts = [torch.empty_like(buf) for _ in range(self.world)]
        dist.all_gather(parts, buf)
        return np.concatenate([p[:k].numpy() for p, k in zip(parts, sizes, strict=True)])
