"""Pictures a person can check: future paths drawn on the BEV frame (OpenCV only, no torch).

Colours (BGR) follow the paper's Fig. 4: ground truth blue, prediction red; baselines grey.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from edgetraj.data.camera import IMAGE_WIDTH, PX_PER_M, ego_to_pixel

COLOURS = {"truth": (255, 80, 0), "model": (0, 0, 255), "constant_velocity": (160, 160, 160),
           "constant_turn_rate": (90, 90, 90)}


def canvas_for(frame_rgb: np.ndarray, width: int = 400, extra_ahead: int = 160) -> np.ndarray:
    """The frame as BGR at `width` (4:3), padded on the right so paths past the camera's
    15 m show too. Returns the canvas; the frame's ego centre stays at (width/2, height/2)."""
    import cv2

    height = width * 3 // 4
    img = cv2.resize(frame_rgb[:, :, ::-1], (width, height), interpolation=cv2.INTER_LINEAR)
    canvas = np.full((height, width + extra_ahead, 3), 40, np.uint8)
    canvas[:, :width] = img
    return canvas


def draw_path(canvas: np.ndarray, xy: np.ndarray, colour, frame_width: int, boxes: bool = False,
              thickness: int = 2, ahead_m: float = 0.0) -> None:
    """Ego-frame points (H, 2) in metres onto a canvas made by canvas_for."""
    import cv2

    frame_height = frame_width * 3 // 4
    pts = ego_to_pixel(np.vstack([[0.0, 0.0], xy]), frame_width, frame_height, ahead_m=ahead_m)
    pts = np.round(pts).astype(np.int32)
    cv2.polylines(canvas, [pts], False, colour, thickness, cv2.LINE_AA)
    s = PX_PER_M * frame_width / IMAGE_WIDTH  # px per metre at this width
    for p in pts[1:]:
        if boxes:  # the ego's footprint (4.5 x 1.9 m) at each future position, as in Fig. 4
            half = np.array([2.25 * s, 0.95 * s])
            cv2.rectangle(canvas, tuple((p - half).astype(int)), tuple((p + half).astype(int)),
                          colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, tuple(int(v) for v in p), 3, colour, -1, cv2.LINE_AA)


def paths_figure(ds, w, pred: np.ndarray, out: Path, baselines: dict | None = None,
                 count: int = 6, width: int = 400) -> Path:
    """A grid of `count` test windows: truth, model and baseline paths on the last frame."""
    import cv2

    from edgetraj.atomic import atomic_path

    n = len(w)
    pick = np.linspace(0, n - 1, min(count, n)).round().astype(int)
    panels = []
    for i in pick:
        c = canvas_for(ds.frames[w.frame_idx[i, -1]], width)
        for name, p in (baselines or {}).items():
            draw_path(c, p[i], COLOURS.get(name, (128, 128, 128)), width, thickness=1,
                      ahead_m=ds.camera_ahead_m)
        draw_path(c, w.target[i], COLOURS["truth"], width, boxes=True, ahead_m=ds.camera_ahead_m)
        draw_path(c, pred[i], COLOURS["model"], width, boxes=True, ahead_m=ds.camera_ahead_m)
        ade = float(np.mean(np.linalg.norm(pred[i] - w.target[i], axis=-1)))
        tags = ",".join(sorted(w.tags[i])) if w.tags[i] else ""
        cv2.putText(c, f"window {i}  ADE {ade:.2f} m {tags}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, (255, 255, 255), 1, cv2.LINE_AA)
        panels.append(c)
    while len(panels) % 2:
        panels.append(np.zeros_like(panels[0]))
    rows = [np.hstack(panels[k:k + 2]) for k in range(0, len(panels), 2)]
    grid = np.vstack(rows)
    legend = np.full((24, grid.shape[1], 3), 255, np.uint8)
    x = 8
    for name in ("truth", "model", *(baselines or {})):
        cv2.putText(legend, name, (x, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, COLOURS.get(name, (0, 0, 0)),
                    1, cv2.LINE_AA)
        x += 14 + 10 * len(name)
    grid = np.vstack([legend, grid])
    out = Path(out)
    ok, buf = cv2.imencode(".png", grid)
    with atomic_path(out) as tmp:
        tmp.write_bytes(buf.tobytes())
    return out


