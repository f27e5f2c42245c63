"""Shared fixtures: small recordings in the paper's format that the tests write themselves."""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

REFERENCE = Path(__file__).resolve().parents[1].parent / "shared" / "reference"
REFERENCE_TABLE = REFERENCE / "carla_level1_annotations_head60.tsv"


def write_synthetic_recording(out: Path, n_frames: int = 80, seed: int = 0, dt: float = 0.5,
                              image_size: tuple[int, int] = (800, 600)) -> Path:
    """A drive along a gentle S-curve with a stop in the middle, in the paper's format.

    The frames are a crude BEV drawing through the real camera model (world-fixed landmarks
    that slide by with the ego's motion, and a 'pedestrian' block ahead while the ego is about
    to stop) so the images carry the signal a model can learn from. Positions are written in
    CARLA's left-handed convention.
    """
    import cv2

    from edgetraj.recording import write_recording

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
    from edgetraj.camera import ego_to_pixel
    from edgetraj.windows import to_ego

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


@pytest.fixture(scope="session")
def synthetic_recording(tmp_path_factory) -> Path:
    """A read-only 80-frame recording shared by the tests (copy it before changing it)."""
    out = tmp_path_factory.mktemp("rec") / "synthetic"
    write_synthetic_recording(out, n_frames=80, seed=0)
    return out


@pytest.fixture
def recording_copy(synthetic_recording, tmp_path) -> Path:
    dst = tmp_path / "rec"
    shutil.copytree(synthetic_recording, dst)
    return dst


@pytest.fixture
def reference_table() -> Path:
    if not REFERENCE_TABLE.is_file():
        # CI always has ../shared beside the checkout: there the real sample must be read
        if os.environ.get("CI"):
            pytest.fail(f"reference sample not found at {REFERENCE_TABLE} (CI must have it)")
        pytest.skip(f"reference sample not found at {REFERENCE_TABLE}")
    return REFERENCE_TABLE


__all__ = ["write_synthetic_recording", "REFERENCE_TABLE", "TINY_OVERRIDES", "tiny_config", "math"]


# A tiny but complete configuration: every stage runs for real, in seconds.
TINY_OVERRIDES = [
    "data.n_past=3", "data.horizon=3", "data.image_width=64", "data.image_height=48",
    "model.stem_channels=16", "model.conv_channels=32,32,64", "model.squeeze_channels=8",
    "model.enc_fc1=64", "model.enc_fc2=32", "model.lstm_hidden=32", "model.head_fc1=32",
    "model.head_fc2=32", "train.epochs=3", "train.batch_size=16", "train.patience=10",
]


def tiny_config(*extra: str):
    from edgetraj.config import load_config

    return load_config(None, TINY_OVERRIDES + list(extra))


@pytest.fixture(scope="session")
def trained_run(synthetic_recording, tmp_path_factory) -> Path:
    """A run folder trained for 3 epochs with the tiny config (read-only: copy to change)."""
    from edgetraj.train import train

    out = tmp_path_factory.mktemp("run") / "run"
    train([synthetic_recording], out, tiny_config(), progress=False, log=lambda m: None)
    return out


# --- export (owned by the export engineer): the tiny run exported once per session ---------
@pytest.fixture(scope="session")
def exported_dir(trained_run, tmp_path_factory) -> Path:
    """`export_run(trained_run, ...)` with INT8 and streaming models (read-only: copy it
    before changing it). Holds model/encoder/temporal .{fp32,int8}.onnx and export.json."""
    from edgetraj.export import export_run

    out = tmp_path_factory.mktemp("export") / "export"
    export_run(trained_run, out, int8=True, streaming=True, calib_samples=16)
    return out
