"""The stop-labelling rule: which windows end in a stop, from the truth alone.

Data, not evaluation: training weighs these windows (train.stop_weight), `train --mine` keeps
them, and the safety metrics (eval/safety.py) score predictions on them.
A window counts as stopping when the ego was moving at the last past frame (faster than
MOVING_SPEED_MS over the last past step) and the truth comes to a stop within the horizon:
some step into a future offset is slower than STOP_SPEED_MS.
"""

from __future__ import annotations

import numpy as np

STOP_SPEED_MS = 0.3
MOVING_SPEED_MS = 1.0


def step_speeds(xy: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(N, H, 2) positions -> (N, H) speed into each offset, m/s."""
    full = np.concatenate([np.zeros((len(xy), 1, 2)), xy.astype(np.float64)], axis=1)
    return np.linalg.norm(np.diff(full, axis=1), axis=-1) / np.diff(np.concatenate([[0.0], offsets]))


def moving(w) -> np.ndarray:
    """The ego was moving over the last past step."""
    last_step = w.past[:, -1] - w.past[:, -2] if w.past.shape[1] > 1 else np.zeros((len(w), 2))
    last_dt = np.maximum(-w.t_past[:, -2], 1e-3) if w.past.shape[1] > 1 else np.ones(len(w))
    return np.linalg.norm(last_step, axis=-1) / last_dt > MOVING_SPEED_MS


def stopping_windows(w) -> tuple[np.ndarray, np.ndarray]:
    """Boolean mask of windows where the ego comes to a stop, and the stop offset index."""
    slow = step_speeds(w.target, w.offsets) < STOP_SPEED_MS
    stops = moving(w) & slow.any(axis=1)
    # speed[k] is the speed into offset k; the ego stands from the position before it
    first_slow = np.argmax(slow, axis=1)
    stop_idx = np.maximum(first_slow - 1, 0)
    return stops, stop_idx
