"""Full-resolution overlays for `edgetraj predict`: where the car will be, on the BEV frame.

As in the paper's Fig. 4, every future position is drawn as the ego's own footprint (a
4.5 x 1.9 m box, turned to the direction of travel there): ground truth blue, prediction red,
with the path lines through the box centres. The frame is padded on the right because a car
at 30 km/h covers ~21 m in 2.5 s while the camera sees only 15 m ahead; the padding keeps the
same scale, with a tick every 5 m, so a prediction past the image edge is still in place.
Below the picture, one panel line says what is shown (frame, time, speed, errors, legend).

OpenCV and numpy only: this runs in the torch-free runtime image. viz.py keeps the small
figures of `evaluate`; this module draws the full-size pictures and video frames.
"""

from __future__ import annotations

import numpy as np

from edgetraj.data.camera import IMAGE_WIDTH, PX_PER_M, ego_to_pixel

# BGR, the paper's colours; the same blue and red as viz.COLOURS.
TRUTH = (255, 80, 0)
PREDICTED = (0, 0, 255)
EGO = (255, 255, 255)
EGO_LENGTH_M = 4.5
EGO_WIDTH_M = 1.9
PANEL_HEIGHT = 64
TICK_EVERY_M = 5.0
_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX, without importing cv2 at module import


def path_headings(xy: np.ndarray, min_step_m: float = 0.2) -> np.ndarray:
    """Direction of travel (rad, ego frame) at each future point, from the step into it.

    A step shorter than `min_step_m` (a standing or creeping car) keeps the previous
    direction, starting from the ego's own heading (0): a stopped car's box does not spin.
    """
    xy = np.asarray(xy, dtype=np.float64)
    out = np.zeros(len(xy))
    prev_pt, prev_h = np.zeros(2), 0.0
    for k, p in enumerate(xy):
        d = p - prev_pt
        if np.hypot(*d) >= min_step_m:
            prev_h = float(np.arctan2(d[1], d[0]))
            prev_pt = p
        out[k] = prev_h
    return out


def box_corners(centre: np.ndarray, heading: float, length: float = EGO_LENGTH_M,
                width: float = EGO_WIDTH_M) -> np.ndarray:
    """The four corners (4, 2) in metres of a car footprint at `centre` facing `heading`."""
    c, s = np.cos(heading), np.sin(heading)
    half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
    rot = np.array([[c, -s], [s, c]])
    return np.asarray(centre, dtype=np.float64) + half @ rot.T


def _pix(xy, w: int, h: int, ahead_m: float = 0.0) -> np.ndarray:
    return np.round(ego_to_pixel(xy, w, h, ahead_m=ahead_m)).astype(np.int32)


def draw_footprints(img: np.ndarray, xy: np.ndarray, colour, frame_w: int, frame_h: int,
                    label: str | None = None, weight: int = 2, ahead_m: float = 0.0) -> None:
    """Boxes, centre dots and the path line for future positions (H, 2) in metres.

    `weight` is the line width at 800 px; the truth is drawn wider than the prediction on
    top of it, so where the two agree the blue still shows around the red."""
    import cv2

    xy = np.asarray(xy, dtype=np.float64)
    scale = frame_w / IMAGE_WIDTH
    thick = max(1, round(weight * scale))
    heads = path_headings(xy)
    # The last box filled translucent: the final position is the one a reader looks for.
    last = _pix(box_corners(xy[-1], heads[-1]), frame_w, frame_h, ahead_m)
    tint = img.copy()
    cv2.fillPoly(tint, [last], colour, cv2.LINE_AA)
    cv2.addWeighted(tint, 0.35, img, 0.65, 0, dst=img)
    for p, hd in zip(xy, heads, strict=True):
        cv2.polylines(img, [_pix(box_corners(p, hd), frame_w, frame_h, ahead_m)], True, colour, thick,
                      cv2.LINE_AA)
    line = _pix(np.vstack([[0.0, 0.0], xy]), frame_w, frame_h, ahead_m)
    cv2.polylines(img, [line], False, colour, thick + 1, cv2.LINE_AA)
    for q in line[1:]:
        cv2.circle(img, (int(q[0]), int(q[1])), thick + 2, colour, -1, cv2.LINE_AA)
    if label:
        q = line[-1]
        cv2.putText(img, label, (int(q[0]) + 8, int(q[1]) + 48), _FONT, 0.5 * max(scale, 0.6),
                    colour, max(1, thick - 1), cv2.LINE_AA)


def _inside(uv: np.ndarray, shape) -> bool:
    return bool(np.all((uv[..., 0] >= 0) & (uv[..., 0] < shape[1]) & (uv[..., 1] >= 0)
                       & (uv[..., 1] < shape[0])))


def _ahead_padding(frame_w: int, frame_h: int, ahead_m: float = 0.0) -> np.ndarray:
    """Dark area right of the frame at the frame's scale, ticked every 5 m ahead of the ego."""
    import cv2

    pad = np.full((frame_h, frame_w // 2, 3), 45, np.uint8)
    ppm = PX_PER_M * frame_w / IMAGE_WIDTH
    # how far ahead the camera sees (15 m at any 4:3 size, plus the camera's offset)
    seen_m = (frame_w / 2) / ppm + ahead_m
    m = TICK_EVERY_M * np.ceil(seen_m / TICK_EVERY_M + 1e-9)
    while True:
        u = int(round(frame_w / 2 + (m - ahead_m) * ppm - frame_w))
        if u >= pad.shape[1]:
            break
        cv2.line(pad, (u, 0), (u, frame_h), (80, 80, 80), 1)
        cv2.putText(pad, f"{m:g} m", (u + 4, 16), _FONT, 0.45, (170, 170, 170), 1, cv2.LINE_AA)
        m += TICK_EVERY_M
    cv2.putText(pad, "beyond the camera's view (same scale)", (6, frame_h - 10), _FONT, 0.4,
                (150, 150, 150), 1, cv2.LINE_AA)
    return pad


def compose(frame_bgr: np.ndarray, pred: np.ndarray, truth: np.ndarray | None = None,
            offsets_s: np.ndarray | None = None, lines: tuple[str, ...] = (),
            ahead_m: float = 0.0) -> np.ndarray:
    """One picture: the raw BEV frame (BGR, 4:3) padded ahead, with the ego's current box,
    the true future boxes (blue, when known) and the predicted ones (red), and a text panel
    below holding `lines` and the legend. Returns a BGR uint8 image of even width/height
    (video codecs want that), the same size for every frame of one recording."""
    import cv2

    h, w = frame_bgr.shape[:2]
    img = np.hstack([frame_bgr, _ahead_padding(w, h, ahead_m)])
    cv2.line(img, (w, 0), (w, h), (120, 120, 120), 1)
    cv2.polylines(img, [_pix(box_corners([0.0, 0.0], 0.0), w, h, ahead_m)], True, EGO, 1,
                  cv2.LINE_AA)
    last = f"+{offsets_s[-1]:g} s" if offsets_s is not None else None
    if truth is not None:
        draw_footprints(img, truth, TRUTH, w, h, None, weight=5, ahead_m=ahead_m)
    draw_footprints(img, pred, PREDICTED, w, h, last, weight=2, ahead_m=ahead_m)
    far = [xy for xy in (pred, truth) if xy is not None
           and not _inside(ego_to_pixel(np.asarray(xy, np.float64), w, h, ahead_m=ahead_m),
                           img.shape)]
    if far:  # say so rather than let a path vanish off the edge unnoticed
        cv2.putText(img, "part of a path is outside this picture", (8, 22), _FONT, 0.6,
                    PREDICTED if far[0] is pred else TRUTH, 2, cv2.LINE_AA)

    panel = np.full((PANEL_HEIGHT, img.shape[1], 3), 20, np.uint8)
    y = 22
    for text in lines[:2]:
        cv2.putText(panel, text, (8, y), _FONT, 0.55, (235, 235, 235), 1, cv2.LINE_AA)
        y += 24
    legend = (("truth" if truth is not None else "truth (past end)", TRUTH),
              ("predicted", PREDICTED), ("ego now", EGO))
    widths = [28 + cv2.getTextSize(name, _FONT, 0.5, 1)[0][0] + 18 for name, _ in legend]
    x = img.shape[1] - sum(widths)  # right-aligned, whatever the labels
    for (name, colour), wd in zip(legend, widths, strict=True):
        # on the second text row, the shorter one
        cv2.rectangle(panel, (x, 34), (x + 22, 46), colour, 2)
        cv2.putText(panel, name, (x + 28, 46), _FONT, 0.5, colour, 1, cv2.LINE_AA)
        x += wd
    out = np.vstack([img, panel])
    return out[: out.shape[0] // 2 * 2, : out.shape[1] // 2 * 2]
