"""Safety metrics: errors per scenario tag, and whether a prediction sees a stop coming.

The paper's question is whether the predictor slows and stops for a pedestrian on a zebra.
For windows in which the ego comes to a stop within the horizon:
- stop position: the first true future position after which the ego moves slower than
  STOP_SPEED_MS (it stands there, or creeps);
- stop-position error: distance between the prediction's last position and the stop
  position (where the model thinks the car ends up vs where it stands);
- missed stop: the prediction travels more than MISSED_STOP_M (2 m) further along its own
  path than the ego travels to its stop. A constant-velocity extrapolation misses every stop.
A window counts as stopping when the ego was moving at the last past frame (faster than
MOVING_SPEED_MS over the last past step) and the truth comes to a stop within the horizon.

The other side of the same question (a model pushed to see stops may brake for nothing):
- false stop: on windows where the ego was moving and does not stop within the horizon, the
  prediction stops (its last step is slower than STOP_SPEED_MS) more than MISSED_STOP_M short
  of how far the ego actually travels. The rate is over those non-stopping windows.
- cut short: on the same windows, the prediction travels more than MISSED_STOP_M less than
  the ego, whether it stops or only slows (false stops are a part of these). A cautious
  predictor (train.overshoot_weight) shortens its paths where the futures spread without
  always predicting a stop, so this is where it pays.
"""

from __future__ import annotations

import numpy as np

from edgetraj.data.recording import TAGS
from edgetraj.data.stops import (
    STOP_SPEED_MS,
    moving,
    step_speeds,
    stopping_windows,
)
from edgetraj.eval import metrics

MISSED_STOP_M = 2.0


def _path_lengths(xy: np.ndarray) -> np.ndarray:
    """(N, H, 2) positions (origin = ego) -> (N, H) cumulative path length in metres."""
    full = np.concatenate([np.zeros((len(xy), 1, 2)), xy], axis=1)
    return np.cumsum(np.linalg.norm(np.diff(full, axis=1), axis=-1), axis=1)


def cut_short(pred: np.ndarray, w) -> tuple[np.ndarray, np.ndarray]:
    """Masks over `w`: the going windows (moving, and the truth does not stop), and those of
    them whose prediction travels more than MISSED_STOP_M less than the ego."""
    going = moving(w) & ~stopping_windows(w)[0]
    short = _path_lengths(pred.astype(np.float64))[:, -1] \
        < _path_lengths(w.target.astype(np.float64))[:, -1] - MISSED_STOP_M
    return going, going & short


def predicts_stop(pred: np.ndarray, w) -> np.ndarray:
    """Mask over `w`: the prediction's last step is slower than STOP_SPEED_MS."""
    return step_speeds(pred, w.offsets)[:, -1] < STOP_SPEED_MS


def stop_metrics(pred: np.ndarray, w) -> dict:
    mask, k = stopping_windows(w)
    n = int(mask.sum())
    going, short = cut_short(pred, w)
    false = short & predicts_stop(pred, w)  # cut short, and stopped there
    n_going = int(going.sum())
    out = {"going_windows": n_going,
           "false_stop_rate": float(false.sum() / n_going) if n_going else None,
           "cut_short_rate": float(short.sum() / n_going) if n_going else None}
    if n == 0:
        return out | {"stopping_windows": 0, "stop_position_error_m": None,
                      "missed_stop_rate": None, "ade_m": None, "fde_m": None}
    idx = np.flatnonzero(mask)
    true = w.target[idx].astype(np.float64)
    p = pred[idx].astype(np.float64)
    stop_pos = true[np.arange(n), k[idx]]
    d_true = _path_lengths(true)[np.arange(n), k[idx]]
    d_pred = _path_lengths(p)[:, -1]
    return out | {
        "stopping_windows": n,
        "stop_position_error_m": float(np.mean(np.linalg.norm(p[:, -1] - stop_pos, axis=-1))),
        "missed_stop_rate": float(np.mean(d_pred - d_true > MISSED_STOP_M)),
        "ade_m": metrics.ade(p, true),
        "fde_m": metrics.fde(p, true),
    }


def per_tag(pred: np.ndarray, w) -> dict:
    """ADE/FDE per scenario tag (tags at the last past frame), plus stop metrics per tag."""
    out = {}
    for tag in TAGS:
        mask = np.array([tag in t for t in w.tags], dtype=bool)
        if not mask.any():
            out[tag] = {"windows": 0}
            continue
        sub = w.select(mask)
        out[tag] = metrics.summary(pred[mask], sub.target) | {"stops": stop_metrics(pred[mask], sub)}
    return out


def safety_report(pred: np.ndarray, w, baselines: dict[str, np.ndarray] | None = None) -> dict:
    rep = {"overall": metrics.summary(pred, w.target), "stops": stop_metrics(pred, w),
           "per_tag": per_tag(pred, w)}
    if baselines:
        rep["baselines"] = {name: {"overall": metrics.summary(b, w.target),
                                   "stops": stop_metrics(b, w), "per_tag": per_tag(b, w)}
                            for name, b in baselines.items()}
    return rep
