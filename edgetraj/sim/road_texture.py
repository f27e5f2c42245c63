"""Road surface texture for the BEV static map: seeded, deterministic, world-fixed.

Why (issue 22): on flat grey asphalt the only thing that moves under the ego at the model's
128x96 input (about 4.3 px/m) is the lane dashes, ~1 px thick and periodic, so the frames
hardly show speed. This texture is drawn once into `StaticMap`'s world-aligned image, so it
slides by with the ego at no per-frame cost, and its features are sized (0.3-4 m) and
contrasted to survive the 6x INTER_AREA downscale of `edgetraj.data.frames.preprocess_frame`:

- mottling: value noise on 0.45, 1.1 and 2.7 m cells (aggregate and wear), on every surface
  with a gain per surface;
- along the lanes, at random (Poisson) places, so nothing is periodic: repair patches and
  trench cuts, cracks, manhole and utility covers, gully gratings at the kerb, tyre marks and
  oil stains;
- soft shadows of roadside trees (the trees stand beyond the road and are not drawn), one sun
  direction per seed;
- grain on ~0.1 m cells, for the full-size frame's look (it averages out at 128x96).

`StaticMap` draws a surface label image beside its colours (GROUND, ASPHALT, CONCRETE,
PAINT); the lane features land on ASPHALT only, so markings and zebras stay on top. Shadows
fall on every static surface, markings included. Every random draw comes from a generator
seeded by (seed, what it draws), so the same seed gives bit-identical maps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

# Bumped whenever the same seed would draw a different texture: recorded in simulation.json,
# so a recording says which texture its frames have.
TEXTURE_VERSION = 1

# surface labels of StaticMap.surface (uint8); GROUND is 0, the map's background
GROUND, ASPHALT, CONCRETE, PAINT = 0, 1, 2, 3
# per label: how strongly the mottling and the grain show (grass varies most, paint least)
SURFACE_GAIN = np.array([1.1, 1.0, 0.5, 0.3], np.float32)
# value-noise octaves: (cell in metres, amplitude in grey levels); incommensurate with each
# other and with the 12 m dash period
MOTTLE_OCTAVES = ((0.45, 5.0), (1.1, 6.0), (2.7, 6.0))
# grain: white noise on the smooth fields' ~0.1 m cells (grey levels); averaged away at 128x96.
# Not per pixel: a per-pixel grain of 3.5 levels made the PNG frames 480 kB (340 kB without
# grain, 400 kB with this) and their encoding twice as slow, for nothing the model sees
GRAIN_STD = 3.0
SHADOW_DEPTH = 0.38     # a full shadow keeps 62 % of the light
FEATURE_ZERO = 128      # the features layer is uint8 grey-level offsets around this
STRIP_ROWS = 512        # the map is composed in strips of rows (bounded memory)
SHIFT = 3               # sub-pixel bits for cv2 drawing
_F = 1 << SHIFT

# random streams, one per kind of draw (adding a kind never changes the others)
_MOTTLE, _PATCHES, _CRACKS, _COVERS, _TYRES, _STAINS, _SHADOWS = range(7)


@dataclass(frozen=True)
class Lane:
    """A road lane: centre line (world metres, in the driving direction) and width."""

    shape: np.ndarray
    width: float
    kerb_right: bool  # the road's edge (a kerb or a verge) is on its right


@dataclass(frozen=True)
class _Places:
    """Random places along lanes: arc length s, point, unit tangent, lane width and index."""

    s: np.ndarray
    xy: np.ndarray
    tangent: np.ndarray
    width: np.ndarray
    lane: np.ndarray

    @property
    def normal(self) -> np.ndarray:  # to the lane's left
        return np.stack([-self.tangent[:, 1], self.tangent[:, 0]], axis=1)


class _Layer:
    """A single-channel image drawn in world metres (anti-aliased, sub-pixel)."""

    def __init__(self, image: np.ndarray, to_px, scale: float, shrink: int = 1):
        self.image, self._to_px, self.scale, self._shrink = image, to_px, scale / shrink, shrink

    def _fixed(self, pts) -> np.ndarray:
        return np.round(self._to_px(np.asarray(pts, np.float64)) / self._shrink * _F
                        ).astype(np.int32)

    def fill(self, pts, value: float) -> None:
        cv2.fillPoly(self.image, [self._fixed(pts)], _value(value), cv2.LINE_AA, SHIFT)

    def stroke(self, pts, value: float, width_m: float, closed: bool = False) -> None:
        cv2.polylines(self.image, [self._fixed(pts)], closed, _value(value),
                      max(1, round(width_m * self.scale)), cv2.LINE_AA, SHIFT)

    def disc(self, centre, radius_m: float, value: float) -> None:
        c = self._fixed(centre)
        cv2.circle(self.image, (int(c[0]), int(c[1])), int(round(radius_m * self.scale * _F)),
                   _value(value), -1, cv2.LINE_AA, SHIFT)


def _value(v: float) -> tuple[int]:
    return (int(np.clip(round(v), 0, 255)),)


def _rect(centre, along, half_len: float, half_wid: float) -> np.ndarray:
    """Corners of a rectangle half_len along the unit vector `along`, half_wid across."""
    across = np.array([-along[1], along[0]])
    return np.array([centre + along * half_len + across * half_wid,
                     centre + along * half_len - across * half_wid,
                     centre - along * half_len - across * half_wid,
                     centre - along * half_len + across * half_wid])


def _rotate(v, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def _along(shape: np.ndarray, s) -> tuple[np.ndarray, np.ndarray]:
    """Points and unit tangents of a polyline at arc lengths s (clipped to its length)."""
    seg = np.diff(shape, axis=0)
    length = np.hypot(*seg.T)
    cum = np.concatenate([[0.0], np.cumsum(length)])
    s = np.clip(np.asarray(s, np.float64), 0.0, cum[-1])
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    t = (s - cum[i]) / length[i]
    return shape[i] + seg[i] * t[:, None], seg[i] / length[i][:, None]


def clean_polyline(shape) -> np.ndarray | None:
    """The polyline without repeated points (zero-length segments have no direction)."""
    pts = np.asarray(shape, np.float64)[:, :2]
    if len(pts) < 2:
        return None
    keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-6])
    pts = pts[keep]
    return pts if len(pts) >= 2 else None


def _places(rng, lanes: list[Lane], per_m: float, kerb_only: bool = False) -> _Places:
    """A Poisson process along the lanes, `per_m` places per metre of lane on average."""
    parts = []
    for k, lane in enumerate(lanes):
        if kerb_only and not lane.kerb_right:
            continue
        length = float(np.hypot(*np.diff(lane.shape, axis=0).T).sum())
        s = np.sort(rng.uniform(0.0, length, rng.poisson(length * per_m)))
        xy, tangent = _along(lane.shape, s)
        parts.append((s, xy, tangent, np.full(len(s), lane.width), np.full(len(s), k)))
    if not parts:
        return _Places(np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0),
                       np.zeros(0, int))
    return _Places(*(np.concatenate(p) for p in zip(*parts, strict=True)))


def _patches(layer: _Layer, rng, lanes: list[Lane]) -> None:
    """Repairs: rectangles of fresh (darker) or worn (lighter) asphalt with a sealed seam;
    a quarter are trench cuts across the whole lane (sharp edges across the motion)."""
    pl = _places(rng, lanes, 1 / 24)
    for i in range(len(pl.s)):
        w = pl.width[i]
        if rng.random() < 0.25:
            half_len, half_wid, lateral = rng.uniform(0.25, 0.6), w / 2 + 0.05, 0.0
        else:
            half_len = rng.uniform(0.4, 2.0)
            half_wid = rng.uniform(0.3, max(0.35, min(1.3, w / 2 - 0.15)))
            lateral = rng.uniform(-1, 1) * max(0.0, w / 2 - half_wid)
        tone = rng.uniform(-26, -12) if rng.random() < 0.6 else rng.uniform(8, 18)
        along = _rotate(pl.tangent[i], rng.normal(0, math.radians(4)))
        corners = _rect(pl.xy[i] + pl.normal[i] * lateral, along, half_len, half_wid)
        layer.fill(corners, FEATURE_ZERO + tone)
        layer.stroke(corners, FEATURE_ZERO + min(tone, 0) - 14, 0.05, closed=True)


def _cracks(layer: _Layer, rng, lanes: list[Lane]) -> None:
    """Random-walk cracks, mostly along the lane, some across: hairlines and sealed ones."""
    pl = _places(rng, lanes, 1 / 16)
    for i in range(len(pl.s)):
        heading = math.atan2(*pl.tangent[i][::-1]) + (0.0 if rng.random() < 0.6 else math.pi / 2)
        p = pl.xy[i] + pl.normal[i] * rng.uniform(-0.5, 0.5) * pl.width[i]
        pts = [p]
        for _ in range(rng.integers(6, 24)):
            heading += rng.normal(0, 0.35)
            p = p + 0.25 * np.array([math.cos(heading), math.sin(heading)])
            pts.append(p)
        sealed = rng.random() < 0.4
        layer.stroke(np.array(pts), FEATURE_ZERO - (20 if sealed else 24),
                     0.07 if sealed else 0.035)


def _covers(layer: _Layer, rng, lanes: list[Lane]) -> None:
    """Manholes (iron disc in a concrete collar) and square utility covers in the lanes; gully
    gratings at the kerb."""
    pl = _places(rng, lanes, 1 / 45)
    for i in range(len(pl.s)):
        c = pl.xy[i] + pl.normal[i] * np.clip(rng.normal(0, 0.6), -1, 1) * (pl.width[i] / 2 - 0.5)
        if rng.random() < 0.7:
            layer.disc(c, 0.42, FEATURE_ZERO + 14)
            layer.disc(c, 0.32, FEATURE_ZERO - 34)
            layer.stroke(c + 0.2 * np.array([[math.cos(a), math.sin(a)]
                                             for a in np.linspace(0, 2 * math.pi, 25)]),
                         FEATURE_ZERO - 16, 0.035)
        else:
            half = rng.uniform(0.25, 0.35)
            along = _rotate(pl.tangent[i], rng.normal(0, math.radians(3)))
            layer.fill(_rect(c, along, half + 0.07, half + 0.07), FEATURE_ZERO + 12)
            layer.fill(_rect(c, along, half, half), FEATURE_ZERO - 28)
    kerb = _places(rng, lanes, 1 / 30, kerb_only=True)
    for i in range(len(kerb.s)):
        c = kerb.xy[i] - kerb.normal[i] * (kerb.width[i] / 2 - 0.25)
        layer.fill(_rect(c, kerb.tangent[i], 0.32, 0.2), FEATURE_ZERO - 44)
        for x in np.linspace(-0.24, 0.24, 7):  # the bars, across the water's way to it
            p = c + kerb.tangent[i] * x
            layer.stroke(np.array([p - kerb.normal[i] * 0.16, p + kerb.normal[i] * 0.16]),
                         FEATURE_ZERO - 14, 0.03)


def _tyre_marks(layer: _Layer, rng, lanes: list[Lane]) -> None:
    """Dark skid marks in pairs (1.6 m track), 3-12 m long, drifting a little across."""
    pl = _places(rng, lanes, 1 / 35)
    for i in range(len(pl.s)):
        lane = lanes[pl.lane[i]]
        length = rng.uniform(3.0, 12.0)
        s = pl.s[i] + np.arange(0.0, length, 0.5)
        xy, tangent = _along(lane.shape, s)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        centre = rng.normal(0, 0.25)
        drift = rng.uniform(-0.4, 0.4) * np.linspace(0, 1, len(s))
        depth = rng.uniform(12, 24)
        fade = np.sqrt(np.sin(np.linspace(0, math.pi, len(s))))  # rubber thins out at the ends
        for wheel in (-0.8, 0.8) if rng.random() < 0.8 else (rng.choice([-0.8, 0.8]),):
            mark = xy + normal * (centre + wheel + drift)[:, None]
            for j in range(len(s) - 1):
                layer.stroke(mark[j:j + 2], FEATURE_ZERO - depth * fade[j:j + 2].mean(), 0.2)


def _stains(layer: _Layer, rng, lanes: list[Lane]) -> None:
    """Oil drips in the middle of the lane, where cars' engines stand over it."""
    pl = _places(rng, lanes, 1 / 10)
    for i in range(len(pl.s)):
        c = pl.xy[i] + pl.normal[i] * rng.normal(0, 0.25)
        a, b = rng.uniform(0.15, 0.5), rng.uniform(0.1, 0.3)
        ang = rng.uniform(0, 2 * math.pi)
        ring = np.array([c + _rotate((a * math.cos(t), b * math.sin(t)), ang)
                         for t in np.linspace(0, 2 * math.pi, 17)[:-1]])
        layer.fill(ring, FEATURE_ZERO - rng.uniform(8, 18))


def _tree_shadows(layer: _Layer, rng, lanes: list[Lane]) -> None:
    """Crowns of trees 3-8 m beyond the road's edge, cast along one sun direction: clusters
    of ellipses, blurred for the penumbra. The layer is 255 where fully shaded."""
    sun = rng.uniform(0, 2 * math.pi)
    cast = np.array([math.cos(sun), math.sin(sun)])
    pl = _places(rng, lanes, 1 / 25, kerb_only=True)
    for i in range(len(pl.s)):
        tree = pl.xy[i] - pl.normal[i] * (pl.width[i] / 2 + rng.uniform(3.0, 8.0))
        centre = tree + cast * rng.uniform(2.0, 6.0)
        radius = rng.uniform(1.5, 3.2)
        for _ in range(rng.integers(4, 8)):
            c = centre + rng.normal(0, 0.35 * radius, 2)
            a, b = radius * rng.uniform(0.4, 0.8), radius * rng.uniform(0.4, 0.8)
            ang = rng.uniform(0, 2 * math.pi)
            layer.fill(np.array([c + _rotate((a * math.cos(t), b * math.sin(t)), ang)
                                 for t in np.linspace(0, 2 * math.pi, 21)[:-1]]), 255)
        layer.stroke(np.array([tree, centre]), 255, 0.3)  # the trunk's shadow
    sigma = max(0.5, 0.25 * layer.scale)
    cv2.GaussianBlur(layer.image, (0, 0), sigma, dst=layer.image)


def _mottle(rng, shape: tuple[int, int], scale: float) -> np.ndarray:
    """Value noise (float32 grey levels) over the whole map, at `scale` px per metre."""
    h, w = shape
    out = np.zeros(shape, np.float32)
    for cell_m, amplitude in MOTTLE_OCTAVES:
        grid = rng.standard_normal((math.ceil(h / scale / cell_m) + 2,
                                    math.ceil(w / scale / cell_m) + 2)).astype(np.float32)
        out += amplitude * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
    out += GRAIN_STD * rng.standard_normal(shape, dtype=np.float32)
    return out


def texture_map(image: np.ndarray, surface: np.ndarray, to_px, scale: float,
                lanes: list[Lane], seed: int) -> None:
    """Texture the static map `image` (BGR uint8, drawn; changed in place) whose pixels have
    the labels `surface`; `to_px` maps world metres to its pixels at `scale` px/m."""
    def rng(kind: int):
        return np.random.default_rng([int(seed), kind])

    h, w = surface.shape
    shrink = max(1, round(scale / 10))  # smooth fields at ~0.1 m: 9x fewer pixels
    small = (math.ceil(h / shrink), math.ceil(w / shrink))
    features = _Layer(np.full((h, w), FEATURE_ZERO, np.uint8), to_px, scale)
    for kind, draw in ((_PATCHES, _patches), (_STAINS, _stains), (_TYRES, _tyre_marks),
                       (_CRACKS, _cracks), (_COVERS, _covers)):
        draw(features, rng(kind), lanes)
    shade = _Layer(np.zeros(small, np.uint8), to_px, scale, shrink)
    _tree_shadows(shade, rng(_SHADOWS), lanes)
    mottle = _mottle(rng(_MOTTLE), small, scale / shrink)
    _compose(image, surface, features.image, mottle, shade.image, shrink)


def _compose(image, surface, features, mottle, shade, shrink: int) -> None:
    """image = (image + mottle * gain + features on asphalt) * light, strip by strip, the
    smooth fields upsampled from `shrink`-times smaller images. In cv2 calls: the same in
    numpy float broadcasting took 5 s for the ring's map, this about 1 s."""
    h, w = surface.shape
    gain_lut = np.zeros(256, np.uint8)  # cv2.LUT wants all 256 entries
    gain_lut[:len(SURFACE_GAIN)] = np.round(SURFACE_GAIN * 100)
    asphalt_lut = (np.arange(256) == ASPHALT).astype(np.uint8) * 255
    for r0 in range(0, h, STRIP_ROWS):
        r1 = min(h, r0 + STRIP_ROWS)
        # destination pixel centre -> source pixel centre of the smaller fields
        m = np.array([[1 / shrink, 0, 0.5 / shrink - 0.5],
                      [0, 1 / shrink, (r0 + 0.5) / shrink - 0.5]])

        def up(field, m=m, rows=r1 - r0):
            return cv2.warpAffine(field, m, (w, rows),
                                  flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_REPLICATE)

        label = surface[r0:r1]
        noise = cv2.multiply(up(mottle), cv2.LUT(label, gain_lut), scale=0.01,
                             dtype=cv2.CV_32F)
        on_asphalt = cv2.LUT(label, asphalt_lut)
        lane_marks = cv2.subtract(features[r0:r1], FEATURE_ZERO, mask=on_asphalt,
                                  dtype=cv2.CV_16S)
        delta = cv2.add(noise, lane_marks, dtype=cv2.CV_32F)
        light = cv2.convertScaleAbs(up(shade), alpha=-SHADOW_DEPTH, beta=255)
        lit = cv2.multiply(image[r0:r1], cv2.merge([light] * 3), scale=1 / 255)
        delta = cv2.multiply(delta, light, scale=1 / 255, dtype=cv2.CV_32F)
        image[r0:r1] = cv2.add(lit, cv2.merge([delta] * 3), dtype=cv2.CV_8U)
