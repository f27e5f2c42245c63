"""Trajectory metrics (numpy only). Definitions, with units, in docs/metrics.md.

All take `pred` and `true` of shape (N, H, 2) in metres, ego frame (x forward, y left).
- ARMSE (paper): the RMSE of each of the 2H output coordinates over the N windows, averaged
  over the coordinates. Metres.
- AMAPE (paper): mean over windows and coordinates of |pred - true| / max(|true|, eps), in %.
  The guard eps = 1 m keeps near-zero coordinates (the lateral y of a straight drive, any
  coordinate of a standing car) from dividing by ~0 and dominating the mean; without a guard
  the figure is undefined for a standing car.
- AED (paper, "average Euclidean distance"): the mean over windows and horizon steps of the
  Euclidean distance between predicted and true positions. Metres. Numerically this is ADE;
  we report both names because the paper uses AED.
- ADE / FDE: average / final displacement error in metres (FDE at the last offset).
"""

from __future__ import annotations

import numpy as np

AMAPE_EPS_M = 1.0


def _check(pred, true):
    pred = np.asarray(pred, dtype=np.float64)
    true = np.asarray(true, dtype=np.float64)
    if pred.shape != true.shape or pred.ndim != 3 or pred.shape[-1] != 2:
        raise ValueError(f"pred {pred.shape} and true {true.shape} must both be (N, H, 2)")
    return pred, true


def armse(pred, true) -> float:
    pred, true = _check(pred, true)
    err = (pred - true).reshape(len(pred), -1)
    return float(np.mean(np.sqrt(np.mean(err**2, axis=0))))


def amape(pred, true, eps: float = AMAPE_EPS_M) -> float:
    pred, true = _check(pred, true)
    return float(100.0 * np.mean(np.abs(pred - true) / np.maximum(np.abs(true), eps)))


def displacement(pred, true) -> np.ndarray:
    """(N, H) Euclidean distances in metres."""
    pred, true = _check(pred, true)
    return np.linalg.norm(pred - true, axis=-1)


def ade(pred, true) -> float:
    return float(np.mean(displacement(pred, true)))


def fde(pred, true) -> float:
    return float(np.mean(displacement(pred, true)[:, -1]))


aed = ade


def speed_rmse(pred, true, dt: float) -> float:
    """RMS error (m/s) of the speed a trajectory implies over its first step: |p_1| / dt
    (the speed profile's "implied speed", eval/report.py), against the truth's |t_1| / dt.
    Says whether a model sees how fast the ego goes (issue 22)."""
    pred, true = _check(pred, true)
    v_pred = np.linalg.norm(pred[:, 0], axis=-1) / dt
    v_true = np.linalg.norm(true[:, 0], axis=-1) / dt
    return float(np.sqrt(np.mean((v_pred - v_true) ** 2))) if len(pred) else float("nan")


def summary(pred, true) -> dict:
    """The metric set every report uses; keys are stable (JSON consumers rely on them)."""
    n = int(np.asarray(true).shape[0])
    if n == 0:
        return {"windows": 0, "armse": None, "amape": None, "aed": None, "ade_m": None,
                "fde_m": None}
    return {"windows": n, "armse": armse(pred, true), "amape": amape(pred, true),
            "aed": aed(pred, true), "ade_m": ade(pred, true), "fde_m": fde(pred, true)}
