"""Small real inputs that tests and benchmarks make for themselves: a synthetic drive in the
paper's format, and hand-built ONNX graphs. Torch-free; never used on the runtime path."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_synthetic_recording(out: Path, n_frames: int = 80, seed: int = 0, dt: float = 0.5,
                              image_size: tuple[int, int] = (800, 600)) -> Path:
    """A drive along a gentle S-curve with a stop in the middle, in the paper's format.

    The frames are a crude BEV drawing through the real camera model (world-fixed landmarks
    that slide by with the ego's motion, and a 'pedestrian' block ahead while the ego is about
    to stop) so the images carry the signal a model can learn from. Positions are written in
    CARLA's left-handed convention.
    """
    import cv2

    from edgetraj.data.recording import write_recording

    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    t = 1_658_834_923.0 + np.cumsum(dt + rng.uniform(-0.05, 0.1, n_frames))
    # speed profile (m/s): cruise at ~8.3 (30 km/h), stop around the middle, go again
    tt = t - t[0]
    mid = tt[n_frames // 2]
    speed = 8.3 * np.clip(np.abs(tt - mid) / 6.0, 0, 1) * (0.6 + 0.4 * np.sin(tt / 7.0))
    yaw_rate = 0.08 * np.sin(tt / 8.0)  # rad/s, right-handed (CCW +)
    heading = np.concatenate([[0.0], np.cumsum(yaw_rate[1:] * np.diff(tt))])
    step = speed[1:] * np.diff(tt)
    x = np.concatenate([[100.0], 100.0 + np.cumsum(step * np.cos(heading[1:]))])
    y_rh = np.concatenate([[50.0], 50.0 + np.cumsum(step * np.sin(heading[1:]))])
    w, h = image_size
    # world-fixed landmarks beside the road (every 6 m, 4-9 m to either side): the BEV
    # camera sees them slide by as the ego moves, which is the signal a model learns from
    from edgetraj.data.camera import ego_to_pixel
    from edgetraj.data.windows import to_ego

    path_len = np.concatenate([[0.0], np.cumsum(step)])
    marks_s = np.arange(-20.0, path_len[-1] + 40.0, 6.0)
    mx = np.interp(marks_s, path_len, x, left=np.nan, right=np.nan)
    my = np.interp(marks_s, path_len, y_rh, left=np.nan, right=np.nan)
    head_at = np.interp(marks_s, path_len, heading)
    ok = np.isfinite(mx)
    mx, my, head_at = mx[ok], my[ok], head_at[ok]
    side = rng.choice([-1.0, 1.0], len(mx)) * rng.uniform(4.0, 9.0, len(mx))
    marks = np.stack([mx - side * np.sin(head_at), my + side * np.cos(head_at)], 1)
    colours = rng.integers(60, 255, (len(marks), 3))
    names = []
    for i in range(n_frames):
        img = np.full((h, w, 3), 90, np.uint8)
        cv2.rectangle(img, (0, h // 2 - 100), (w, h // 2 + 100), (60, 60, 60), -1)
        px = ego_to_pixel(to_ego(marks, np.array([x[i], y_rh[i]]), heading[i]), w, h)
        for (u, v), col in zip(px, colours, strict=True):
            if -40 < u < w + 40 and -40 < v < h + 40:
                cv2.circle(img, (int(u), int(v)), max(6, w // 16), tuple(int(c) for c in col), -1)
        if 0 < mid - tt[i] < 6.0:  # a pedestrian ahead while the ego slows for it
            u = int(w / 2 + (mid - tt[i]) * 4.0 * 26.67 / 2)
            cv2.rectangle(img, (min(u, w - 20), h // 2 - 40), (min(u + 20, w), h // 2 + 40),
                          (0, 0, 255), -1)
        cv2.rectangle(img, (w // 2 - 60, h // 2 - 25), (w // 2 + 60, h // 2 + 25), (200, 80, 0), -1)
        name = f"{i}.png"
        cv2.imwrite(str(out / name), img)
        names.append(name)
    cols = {
        "Frame": np.arange(3587, 3587 + n_frames),
        "Timestamp": t,
        "x_vehicle_coordinates": x,
        "y_vehicle_coordinates": -y_rh,  # CARLA is left-handed
        "z_vehicle_coordinates": np.zeros(n_frames),
        "speed_vehicle": speed * 3.6,
        "steering_angle": np.zeros(n_frames),
        "imu_X": np.zeros(n_frames), "imu_Y": np.zeros(n_frames), "imu_Z": np.full(n_frames, 9.81),
        "gyr_X": np.zeros(n_frames), "gyr_Y": np.zeros(n_frames), "gyr_Z": -yaw_rate,
        "ImageName": names,
    }
    return write_recording(out, cols)


def save_graph(path: Path, nodes, inputs, outputs, inits=(), opset: int = 17, domains=(),
               check: bool = False) -> Path:
    """Write a one-graph ONNX model (IR 8, default domain at `opset`, each custom domain at 1)."""
    import onnx
    from onnx import helper

    graph = helper.make_graph(nodes, "g", inputs, outputs, list(inits))
    ops = [helper.make_opsetid("", opset)] + [helper.make_opsetid(d, 1) for d in domains]
    model = helper.make_model(graph, opset_imports=ops)
    model.ir_version = 8
    if check:
        onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def random_weight(name: str, *shape: int, seed: int = 0):
    """A float32 initializer of standard-normal values."""
    from onnx import numpy_helper

    return numpy_helper.from_array(
        np.random.default_rng(seed).standard_normal(shape).astype(np.float32), name)
