"""Training samples: n past frames -> the ego's future positions at fixed time offsets.

Frames are unevenly spaced (0.56 s to 2.05 s in the paper's data), so the inputs are the last
n *recorded* frames while the targets are the positions at t_last + k*dt (k = 1..H),
linearly interpolated in time along the recorded track. Targets are expressed in the ego
frame of the last past frame: x forward, y left, metres (right-handed).

Split: the recording is cut into (at most) `split_blocks` chunks of equal duration; each chunk is split
60/20/20 (train/val/test) in time order. A window spans from its first past frame to its last
future offset; a window whose span crosses a segment boundary is dropped, so no frame or
future position is shared between splits (see docs/format.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgetraj.config import DataConfig
from edgetraj.data.recording import Recording
from edgetraj.errors import EdgetrajError

TRAIN, VAL, TEST, DROPPED = 0, 1, 2, -1
SPLIT_NAMES = {"train": TRAIN, "val": VAL, "test": TEST}

# Below this speed (m/s) a kinematic extrapolation takes the curvature as yaw rate /
# CCA_MIN_SPEED: a car moving off from standstill has no meaningful curvature yet (w / v
# would blow up as v -> 0). The baselines and the model's prior share it.
CCA_MIN_SPEED = 1.0


@dataclass
class Windows:
    frame_idx: np.ndarray  # (N, n) int: rows of the recording used as input
    target: np.ndarray     # (N, H, 2) float32: future positions, ego frame, metres
    past: np.ndarray       # (N, n, 2) float32: past positions in the same ego frame
    odometry: np.ndarray   # (N, n, 2) float32: speed (m/s), yaw rate (rad/s) per past frame
    t_past: np.ndarray     # (N, n) float64: past frame times relative to the last (<= 0)
    t_last: np.ndarray     # (N,) float64: time of the last past frame
    split: np.ndarray      # (N,) int: TRAIN / VAL / TEST
    tags: list             # N frozensets: scenario tags at the last past frame ({} if none)
    offsets: np.ndarray    # (H,) seconds

    def __len__(self) -> int:
        return len(self.t_last)

    def select(self, mask: np.ndarray) -> Windows:
        idx = np.flatnonzero(mask)
        return Windows(self.frame_idx[idx], self.target[idx], self.past[idx], self.odometry[idx],
                       self.t_past[idx], self.t_last[idx], self.split[idx], [self.tags[i] for i in idx],
                       self.offsets)


def to_ego(points: np.ndarray, origin: np.ndarray, heading: float | np.ndarray) -> np.ndarray:
    """Map-frame points (..., 2) -> ego frame at `origin` with `heading` (x fwd, y left)."""
    c, s = np.cos(heading), np.sin(heading)
    d = points - origin
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def interpolate_track(t: np.ndarray, xy: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """Positions at query times `tq`, linear in time between recorded frames."""
    return np.stack([np.interp(tq, t, xy[:, 0]), np.interp(tq, t, xy[:, 1])], axis=-1)


def yaw_rate_from_heading(t: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Backward-difference yaw rate (rad/s); 0 for the first frame."""
    rate = np.zeros_like(heading)
    rate[1:] = np.diff(np.unwrap(heading)) / np.diff(t)
    return rate


def split_labels(t: np.ndarray, fractions=(0.6, 0.2, 0.2), blocks: int = 5):
    """Segment boundaries: returns `edges` (sorted times) and `labels` per segment."""
    t0, t1 = float(t[0]), float(t[-1])
    chunk = (t1 - t0) / blocks
    edges, labels = [t0], []
    for b in range(blocks):
        start = t0 + b * chunk
        acc = 0.0
        for label, f in zip((TRAIN, VAL, TEST), fractions, strict=True):
            acc += f
            edges.append(start + acc * chunk)
            labels.append(label)
    edges[-1] = t1
    return np.array(edges), np.array(labels)


def make_windows(rec: Recording, cfg: DataConfig) -> Windows:
    n, H, dt = cfg.n_past, cfg.horizon, cfg.dt
    t = rec.t - rec.t[0]
    xy = rec.map_xy
    heading = rec.heading
    speed = rec.speed_kmh / 3.6
    yaw_rate = yaw_rate_from_heading(t, heading)
    offsets = dt * np.arange(1, H + 1)
    last = np.arange(n - 1, len(t))
    last = last[t[last] + offsets[-1] <= t[-1] + 1e-9]
    if len(last) == 0:
        raise EdgetrajError(
            f"{rec.table_path}: too short for n_past={n}, horizon={H} x {dt:g} s "
            f"({len(t)} frames over {t[-1]:.1f} s)")
    frame_idx = last[:, None] - np.arange(n - 1, -1, -1)[None, :]
    origin = xy[last]
    hd = heading[last]
    future = interpolate_track(t, xy, t[last][:, None] + offsets[None, :])
    target = to_ego(future, origin[:, None, :], hd[:, None])
    past = to_ego(xy[frame_idx], origin[:, None, :], hd[:, None])
    odometry = np.stack([speed[frame_idx], yaw_rate[frame_idx]], axis=-1)

    # At most `split_blocks` chunks: fewer on short recordings, so that the smallest segment
    # still holds two window spans (else val/test would come out empty).
    span = (t[frame_idx[:, -1]] - t[frame_idx[:, 0]]).mean() + offsets[-1]
    blocks = min(cfg.split_blocks, max(1, int(t[-1] * min(cfg.split) / (2 * span))))
    edges, labels = split_labels(t, cfg.split, blocks)
    span_start = t[frame_idx[:, 0]]
    span_end = t[last] + offsets[-1]
    seg_start = np.clip(np.searchsorted(edges, span_start, side="right") - 1, 0, len(labels) - 1)
    seg_end = np.clip(np.searchsorted(edges, span_end, side="left") - 1, 0, len(labels) - 1)
    split = np.where(seg_start == seg_end, labels[seg_start], DROPPED)
    tags = [rec.tags[i] if rec.tags is not None else frozenset() for i in last]
    w = Windows(frame_idx, target.astype(np.float32), past.astype(np.float32),
                odometry.astype(np.float32), t[frame_idx] - t[last][:, None], rec.t[last], split,
                tags, offsets)
    return w.select(split != DROPPED)


def concat_windows(parts: list[Windows], frame_offsets: list[int]) -> Windows:
    """Windows of several recordings as one set; frame indices shifted into one frame array."""
    return Windows(
        np.concatenate([w.frame_idx + off for w, off in zip(parts, frame_offsets, strict=True)]),
        np.concatenate([w.target for w in parts]),
        np.concatenate([w.past for w in parts]),
        np.concatenate([w.odometry for w in parts]),
        np.concatenate([w.t_past for w in parts]),
        np.concatenate([w.t_last for w in parts]),
        np.concatenate([w.split for w in parts]),
        [t for w in parts for t in w.tags],
        parts[0].offsets,
    )
