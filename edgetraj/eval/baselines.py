"""Kinematic baselines from odometry (numpy only), on the same windows as the model.

All use only what the car knew at the last past frame, in its own ego frame:
- constant velocity (CV): the velocity of the last past step (past positions, finite
  difference), held for the whole horizon;
- constant turn rate and velocity (CTRV): the same speed, and the yaw rate of the last past
  step (heading change over time), held.
Velocity comes from the positions rather than the speed column because in the paper's data
the speed column disagrees with the motion (16.8 km/h where positions move 1.4 km/h).

- CTRV from odometry: the speed column and the yaw rate of the last past frame (what a car's
  CAN bus gives), held. Where the speed column is right (our engine's recordings) this is
  the stronger baseline: the last frame's speed, not the mean over the last 0.5 s step. It
  is also exactly the prior a `model.prior = "ctrv"` network corrects
  (TemporalHead.kinematic_prior), so it says what the images add.
- CCA from odometry (constant curvature and acceleration; Schubert et al. 2008 compare it
  with CV, CTRV and CTRA): the last speed, the acceleration from the last two speeds, and
  the last frame's curvature (yaw rate / speed), held; the car stops instead of reversing.
  A car that has begun to brake for a pedestrian is predicted to stop, roughly where it
  does: this is the kinematics a learned model has to beat on stopping windows (the prior
  of `model.prior = "cca"`). Curvature, not yaw rate, is held because a car that brakes on
  a bend keeps its line; CTRA's constant yaw rate would spiral inwards as it slows.
"""

from __future__ import annotations

import numpy as np

from edgetraj.data.windows import CCA_MIN_SPEED


def _last_step(past: np.ndarray, t_past: np.ndarray):
    """Speed (m/s) and yaw rate (rad/s) from the last two steps of each window's past."""
    d1 = past[:, -1] - past[:, -2]
    dt1 = np.maximum(t_past[:, -1] - t_past[:, -2], 1e-3)
    speed = np.linalg.norm(d1, axis=-1) / dt1
    if past.shape[1] >= 3:
        d0 = past[:, -2] - past[:, -3]
        dt0 = np.maximum(t_past[:, -2] - t_past[:, -3], 1e-3)
        moving = (np.linalg.norm(d0, axis=-1) > 0.05) & (np.linalg.norm(d1, axis=-1) > 0.05)
        dh = np.arctan2(d1[:, 1], d1[:, 0]) - np.arctan2(d0[:, 1], d0[:, 0])
        dh = (dh + np.pi) % (2 * np.pi) - np.pi
        yaw_rate = np.where(moving, dh / (0.5 * (dt0 + dt1)), 0.0)
    else:
        yaw_rate = np.zeros(len(past))
    # direction of travel in the ego frame (the ego frame's heading is the motion's already,
    # up to noise); a standing car keeps heading 0
    heading = np.where(np.linalg.norm(d1, axis=-1) > 0.05, np.arctan2(d1[:, 1], d1[:, 0]), 0.0)
    return speed, yaw_rate, heading


def constant_velocity(past, t_past, offsets) -> np.ndarray:
    speed, _, heading = _last_step(past, t_past)
    s = speed[:, None] * offsets[None, :]
    return np.stack([s * np.cos(heading)[:, None], s * np.sin(heading)[:, None]], axis=-1)


def constant_turn_rate(past, t_past, offsets) -> np.ndarray:
    speed, w, heading = _last_step(past, t_past)
    # the last chord points along the heading half-way through the last step; at the last
    # frame the car has turned a further yaw_rate * dt / 2
    heading = heading + w * 0.5 * np.maximum(t_past[:, -1] - t_past[:, -2], 0.0)
    tt = offsets[None, :]
    w = w[:, None]
    v = speed[:, None]
    h0 = heading[:, None]
    small = np.abs(w) < 1e-4
    wsafe = np.where(small, 1.0, w)
    x = np.where(small, v * tt * np.cos(h0), v / wsafe * (np.sin(h0 + wsafe * tt) - np.sin(h0)))
    y = np.where(small, v * tt * np.sin(h0), -v / wsafe * (np.cos(h0 + wsafe * tt) - np.cos(h0)))
    return np.stack([x, y], axis=-1)


def _along_circle(s: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Path length s and heading change a (N, H) -> (N, H, 2) positions on the circle from
    the origin heading +x: x = s sin(a)/a, y = s (1 - cos a)/a, with their series where a
    is ~0 (straight driving)."""
    small = np.abs(a) < 1e-3
    a_safe = np.where(small, 1.0, a)
    sx = np.where(small, 1 - a * a / 6, np.sin(a) / a_safe)
    sy = np.where(small, a / 2, (1 - np.cos(a)) / a_safe)
    return np.stack([s * sx, s * sy], axis=-1)


def constant_turn_rate_odometry(odometry, offsets) -> np.ndarray:
    """(N, n, 2) [speed m/s, yaw rate rad/s] -> (N, H, 2): x = v sin(wt)/w, y = v (1-cos wt)/w."""
    v = odometry[:, -1, 0, None].astype(np.float64)
    w = odometry[:, -1, 1, None].astype(np.float64)
    return _along_circle(v * offsets[None, :], w * offsets[None, :])


def constant_curvature_acceleration_odometry(odometry, offsets, t_past=None) -> np.ndarray:
    """(N, n, 2) [speed m/s, yaw rate rad/s] -> (N, H, 2). Path length s(t) = v t + a t^2 / 2
    up to the stop time v / -a (then the car stands), heading change k s with curvature
    k = w / v; x = s sin(ks)/(ks), y = s (1 - cos ks)/(ks). The acceleration is the last two
    speeds' difference over their time step (t_past, seconds; else the offsets' step)."""
    v = odometry[:, -1, 0, None].astype(np.float64)
    w = odometry[:, -1, 1, None].astype(np.float64)
    step = (t_past[:, -1] - t_past[:, -2])[:, None] if t_past is not None else offsets[0]
    acc = (v - odometry[:, -2, 0, None]) / np.maximum(step, 1e-3)
    t = offsets[None, :]
    tc = np.minimum(t, v / np.maximum(-acc, 1e-6))
    s = v * tc + 0.5 * acc * tc * tc
    return _along_circle(s, w * s / np.maximum(v, CCA_MIN_SPEED))


# From the past positions (the paper's data, where the speed column is unreliable).
BASELINES = {"constant_velocity": constant_velocity, "constant_turn_rate": constant_turn_rate}
# Short names for tables and charts.
SHORT_NAMES = {"constant_velocity": "CV", "constant_turn_rate": "CTRV",
               "constant_turn_rate_odometry": "CTRV-odo",
               "constant_curvature_acceleration_odometry": "CCA-odo"}


def all_baselines(w) -> dict[str, np.ndarray]:
    """Every baseline's predictions on windows `w` (N, H, 2)."""
    out = {name: fn(w.past.astype(np.float64), w.t_past, w.offsets)
           for name, fn in BASELINES.items()}
    out["constant_turn_rate_odometry"] = constant_turn_rate_odometry(w.odometry, w.offsets)
    if w.odometry.shape[1] >= 2:  # needs two speeds for the acceleration
        out["constant_curvature_acceleration_odometry"] = \
            constant_curvature_acceleration_odometry(w.odometry, w.offsets, w.t_past)
    return out
