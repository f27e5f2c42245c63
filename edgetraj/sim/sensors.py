"""IMU, gyroscope, speed and steering of the ego, derived from its motion (0.1 s steps).

Everything comes from the ego's body pose (centre and heading, see traffic.py) at every SUMO
step, so the sensors agree with the positions a reader sees. Conventions of the file (CARLA,
left-handed; see edgetraj.data.recording):

- speed_vehicle: km/h, the centre's velocity along the heading;
- imu_X: longitudinal acceleration (m/s^2, + speeding up); imu_Y: lateral acceleration,
  + to the RIGHT (CARLA); imu_Z: +9.81 (gravity, a level road);
- gyr_Z: yaw rate (rad/s), + turning RIGHT (clockwise seen from above) = -(CCW yaw rate);
  gyr_X = gyr_Y = 0 (no roll or pitch on a flat network);
- steering_angle: CARLA-style normalised steer in [-1, 1], + = right, from a kinematic bicycle
  model: wheel angle = atan(wheelbase * yaw rate / speed), divided by MAX_WHEEL_ANGLE_DEG.
  While the car stands (< 0.5 m/s) the last steer is held.

The derivatives are smoothed over SMOOTH_S (a real IMU is low-pass filtered too), which also
removes SUMO's step-wise acceleration changes.
"""

from __future__ import annotations

import math

import numpy as np

GRAVITY = 9.81
WHEELBASE_M = 2.875        # a mid-size car (the paper's CARLA ego is a Tesla Model 3)
MAX_WHEEL_ANGLE_DEG = 70.0  # assumed road-wheel angle at steer = +-1 (CARLA's car default)
SMOOTH_S = 0.5
STANDING_MS = 0.5           # below this speed the steering angle is held, not computed
NOISE = {"imu": 0.05, "gyro": 0.002}  # std devs (m/s^2, rad/s) of the optional sensor noise


def _smooth(a: np.ndarray, n: int) -> np.ndarray:
    if n <= 1 or len(a) < n:
        return a
    pad = n // 2
    p = np.concatenate([np.full(pad, a[0]), a, np.full(n - 1 - pad, a[-1])])
    return np.convolve(p, np.ones(n) / n, mode="valid")


def ego_motion(trace: dict, step_s: float) -> dict[str, np.ndarray]:
    """Per-step speed (m/s), yaw rate (rad/s, CCW +), longitudinal and lateral acceleration
    (m/s^2, lateral + to the LEFT) in the right-handed frame, from the pose trace."""
    x, y, h = trace["x"], trace["y"], np.unwrap(trace["heading"])
    n = max(1, int(round(SMOOTH_S / step_s)))
    if len(x) < 2:
        z = np.zeros(len(x))
        return {"speed": z, "yaw_rate": z, "a_long": z, "a_lat": z}
    vx, vy = np.gradient(x, step_s), np.gradient(y, step_s)
    speed = _smooth(vx * np.cos(h) + vy * np.sin(h), n)
    yaw_rate = _smooth(np.gradient(h, step_s), n)
    a_long = _smooth(np.gradient(speed, step_s), n)
    return {"speed": speed, "yaw_rate": yaw_rate, "a_long": a_long, "a_lat": speed * yaw_rate}


def sensor_columns(trace: dict, steps: np.ndarray, step_s: float, noise_seed: int | None = None
                   ) -> dict[str, np.ndarray]:
    """The recording's sensor columns at the recorded steps (CARLA conventions, see above)."""
    m = ego_motion(trace, step_s)
    speed = m["speed"][steps]
    yaw_rate = m["yaw_rate"][steps]
    steer = np.zeros(len(steps))
    last = 0.0
    for i, (v, w) in enumerate(zip(speed, yaw_rate, strict=True)):
        if v > STANDING_MS:
            last = -math.atan(WHEELBASE_M * w / v) / math.radians(MAX_WHEEL_ANGLE_DEG)
        steer[i] = last
    cols = {
        "speed_vehicle": np.maximum(speed, 0.0) * 3.6,
        "steering_angle": np.clip(steer, -1.0, 1.0),
        "imu_X": m["a_long"][steps].copy(),
        "imu_Y": -m["a_lat"][steps],
        "imu_Z": np.full(len(steps), GRAVITY),
        "gyr_X": np.zeros(len(steps)),
        "gyr_Y": np.zeros(len(steps)),
        "gyr_Z": -yaw_rate,
    }
    if noise_seed is not None:
        rng = np.random.default_rng(noise_seed)
        for c in ("imu_X", "imu_Y", "imu_Z"):
            cols[c] = cols[c] + rng.normal(0.0, NOISE["imu"], len(steps))
        for c in ("gyr_X", "gyr_Y", "gyr_Z"):
            cols[c] = cols[c] + rng.normal(0.0, NOISE["gyro"], len(steps))
    cols["_yaw_rate"] = yaw_rate       # right-handed, for the tags
    cols["_a_long"] = m["a_long"][steps]
    return cols
