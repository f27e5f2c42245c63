"""The paper's BEV camera model, shared by the renderer and every overlay.

CARLA camera 15 m above the ego, pitch -90 deg (straight down), horizontal FOV 90 deg,
800x600 pixels. A pinhole with FOV 90 deg has focal length f = (W/2) / tan(45 deg) = 400 px,
so the ground plane (15 m below) is imaged at f / 15 = 26.67 px per metre. CARLA's rotation
(-90, 0, -90) puts the car's forward axis along the image's long side: the car drives towards
the image's right edge and the camera sees 400 px / 26.67 = 15 m ahead and 11.25 m to each side.

`ahead_m` (default 0, the paper's camera) moves the camera that far forward along the car's
axis, still looking straight down: the frame then covers 15 + ahead_m m ahead and 15 - ahead_m
m behind (an option of `edgetraj simulate --camera-ahead`, recorded in simulation.json; the
paper's camera sees only 15 m ahead, less than a 2.5 s horizon covers at 30 km/h).

Ego frame: x forward, y left (metres), right-handed, origin at the ego's centre. Image: u to
the right, v down. So u = cx + x * ppm and v = cy - y * ppm (the view is from above, not
mirrored: the ego's left is the image's top).
"""

from __future__ import annotations

import math

import numpy as np

IMAGE_WIDTH = 800
IMAGE_HEIGHT = 600
CAMERA_HEIGHT_M = 15.0
FOV_DEG = 90.0
FOCAL_PX = (IMAGE_WIDTH / 2) / math.tan(math.radians(FOV_DEG / 2))
PX_PER_M = FOCAL_PX / CAMERA_HEIGHT_M  # at ground level (z = 0)


def px_per_m_at_height(z_m: float) -> float:
    """Scale of a surface z_m above the ground (a car's roof is closer to the camera)."""
    return FOCAL_PX / (CAMERA_HEIGHT_M - z_m)


def ego_to_pixel(xy: np.ndarray, width: int = IMAGE_WIDTH, height: int = IMAGE_HEIGHT,
                 z_m: float = 0.0, ahead_m: float = 0.0) -> np.ndarray:
    """Ego-frame points (..., 2) in metres -> pixel coordinates (..., 2) as float (u, v).

    `width`/`height` rescale to a resized frame (the model's 128x96 input, say) keeping the
    same field of view; `ahead_m` is the camera's offset ahead of the ego (see above).
    """
    xy = np.asarray(xy, dtype=np.float64)
    s = px_per_m_at_height(z_m) * (width / IMAGE_WIDTH)
    u = width / 2 + (xy[..., 0] - ahead_m) * s
    v = height / 2 - xy[..., 1] * s
    return np.stack([u, v], axis=-1)


def recording_camera_ahead_m(folder) -> float:
    """The camera offset a recording was made with: `camera_ahead_m` of its simulation.json;
    0 (the paper's camera) for a folder without one (the published data, older recordings)."""
    import json
    from pathlib import Path

    from edgetraj.errors import EdgetrajError

    p = Path(folder) / "simulation.json"
    if not p.is_file():
        return 0.0
    try:
        v = float(json.loads(p.read_text()).get("camera_ahead_m", 0.0))
    except (ValueError, TypeError, AttributeError) as e:
        raise EdgetrajError(f"{p}: camera_ahead_m: not readable ({e})") from None
    if not 0.0 <= v < CAMERA_HEIGHT_M:
        raise EdgetrajError(f"{p}: camera_ahead_m {v}: must be in [0, 15) m")
    return v
