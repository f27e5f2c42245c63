"""What the paper's BEV camera sees, drawn from simulation state (never steps the simulation).

The camera model is `edgetraj.data.camera`: 15 m above the ego, looking down, FOV 90 deg, 800x600,
PX_PER_M = 26.67 px/m on the ground, the ego at the image centre driving towards the right edge,
the ego's left at the top. Overlays of other modules use the same model, so they line up.

Speed: the static map (asphalt, junctions, sidewalks, markings, zebras, and by default the
seeded road texture of `road_texture`) is drawn once into a large world-aligned image at the
camera's ground scale; a frame is one `cv2.warpAffine` of the ego-aligned crop plus the dynamic
actors (vehicles as rotated boxes scaled for their roof height by the pinhole model,
pedestrians, the ego).
"""

from __future__ import annotations

import math
import zlib

import cv2
import numpy as np

from edgetraj.data.camera import IMAGE_HEIGHT, IMAGE_WIDTH, PX_PER_M, px_per_m_at_height
from edgetraj.sim import road_texture
from edgetraj.sim.demand import EGO_HEIGHT_M, EGO_LENGTH_M, EGO_WIDTH_M

# BGR colours
GRASS = (72, 118, 84)
ASPHALT = (78, 78, 80)
SIDEWALK = (165, 170, 172)
CURB = (120, 122, 124)
MARKING = (235, 235, 235)
ZEBRA = (245, 245, 245)
EGO = (200, 90, 20)
CAR_COLOURS = ((190, 190, 195), (40, 40, 45), (30, 30, 160), (90, 60, 140), (60, 120, 60),
               (200, 200, 200), (100, 100, 110), (40, 90, 170))
KIND_COLOURS = {1: None, 2: (235, 235, 235), 3: (30, 170, 235)}  # fast: car palette
PERSON_COLOURS = ((40, 40, 200), (200, 60, 60), (40, 160, 200), (160, 40, 160), (30, 30, 30),
                  (60, 160, 60))
SIGNAL_COLOURS = ((40, 40, 230), (30, 200, 240), (60, 200, 60))  # red, yellow, green
PERSON_HEIGHT_M = 1.7
PERSON_RADIUS_M = 0.3
# which road_texture surface each colour of the static map is
SURFACE_OF_COLOUR = {GRASS: road_texture.GROUND, ASPHALT: road_texture.ASPHALT,
                     SIDEWALK: road_texture.CONCRETE, CURB: road_texture.CONCRETE,
                     MARKING: road_texture.PAINT, ZEBRA: road_texture.PAINT}
MAX_MAP_PIXELS = 120_000_000  # beyond this (large OSM extracts) the map is drawn coarser
SHIFT = 3                      # sub-pixel bits for cv2 drawing
_F = 1 << SHIFT


def _offset(pts: np.ndarray, d: float) -> np.ndarray:
    """The polyline moved d metres to its left (miter joins, limited)."""
    pts = np.asarray(pts, dtype=np.float64)
    if len(pts) < 2:
        return pts.copy()
    seg = np.diff(pts, axis=0)
    seg /= np.maximum(np.hypot(*seg.T), 1e-9)[:, None]
    nrm = np.stack([-seg[:, 1], seg[:, 0]], axis=1)
    vn = np.empty_like(pts)
    vn[0], vn[-1] = nrm[0], nrm[-1]
    if len(pts) > 2:
        m = nrm[:-1] + nrm[1:]
        m /= np.maximum(np.hypot(*m.T), 1e-9)[:, None]
        cos = np.clip(np.sum(m * nrm[1:], axis=1), 0.5, 1.0)
        vn[1:-1] = m / cos[:, None]
    return pts + d * vn


def _ribbon(pts, width: float) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    return np.concatenate([_offset(pts, width / 2), _offset(pts, -width / 2)[::-1]])


def _dashes(pts, dash: float, gap: float):
    """Pieces of the polyline: dash metres drawn, gap metres left out."""
    pts = np.asarray(pts, dtype=np.float64)
    s = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    out = []
    a = gap / 2
    while a < s[-1]:
        b = min(a + dash, s[-1])
        t = np.concatenate([[a], s[(s > a) & (s < b)], [b]])
        out.append(np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1))
        a = b + gap
    return out


def _is_sidewalk(lane) -> bool:
    return lane.allows("pedestrian") and not lane.allows("passenger") \
        and not lane.allows("bus") and not lane.allows("delivery")


def _texture_lanes(net) -> list[road_texture.Lane]:
    """The road lanes of the normal edges (not junction-internal ones, which overlap), for
    the texture's lane features; `kerb_right` where a sidewalk or nothing is on the right."""
    out = []
    for e in net.getEdges(withInternal=False):
        lanes = e.getLanes()
        for i, lane in enumerate(lanes):
            shape = road_texture.clean_polyline(lane.getShape())
            if _is_sidewalk(lane) or shape is None:
                continue
            out.append(road_texture.Lane(shape, lane.getWidth(),
                                         kerb_right=i == 0 or _is_sidewalk(lanes[i - 1])))
    return out


class StaticMap:
    """The network drawn once, north up, at the camera's ground scale (PX_PER_M)."""

    def __init__(self, net_file, margin_m: float = 25.0, scale: float = PX_PER_M,
                 texture: bool = True, texture_seed: int = 0):
        """`texture`: the seeded road surface of `road_texture` (False: the flat colours of
        recordings made before it, pixel for pixel); `texture_seed` picks the texture."""
        import sumolib

        net = sumolib.net.readNet(str(net_file), withInternal=True,
                                  withPedestrianConnections=True)
        # from the lane shapes: sumolib's getBBoxXY spans the nodes only, and an OSM road's
        # shape can bulge far beyond its end nodes
        pts = np.array([p for e in net.getEdges(withInternal=False) for ln in e.getLanes()
                        for p in ln.getShape()] + [p for n in net.getNodes()
                                                   for p in (n.getShape() or [n.getCoord()])])
        (xmin, ymin), (xmax, ymax) = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
        w_m, h_m = xmax - xmin + 2 * margin_m, ymax - ymin + 2 * margin_m
        self.scale = scale  # frames smaller than 800x600 need less (see simulate)
        if w_m * h_m * self.scale ** 2 > MAX_MAP_PIXELS:
            self.scale = math.sqrt(MAX_MAP_PIXELS / (w_m * h_m))
        self.x0, self.y1 = xmin - margin_m, ymax + margin_m
        self.image = np.empty((int(math.ceil(h_m * self.scale)), int(math.ceil(w_m * self.scale)),
                               3), np.uint8)
        self.image[:] = GRASS
        # what each pixel is (road_texture's labels), drawn beside the colours: the texture
        # needs it, the flat map does not
        self.surface = np.zeros(self.image.shape[:2], np.uint8) if texture else None
        self._draw(net)
        # recorded in simulation.json by the orchestrator: None is the flat map
        self.road_texture = None
        if texture:
            road_texture.texture_map(self.image, self.surface, self.to_px, self.scale,
                                     _texture_lanes(net), texture_seed)
            self.road_texture = {"version": road_texture.TEXTURE_VERSION,
                                 "seed": int(texture_seed)}
        self.surface = None  # 1 byte a map pixel, not needed for frames

    def to_px(self, pts) -> np.ndarray:
        pts = np.asarray(pts, dtype=np.float64)
        return np.stack([(pts[..., 0] - self.x0) * self.scale,
                         (self.y1 - pts[..., 1]) * self.scale], axis=-1)

    def _poly(self, pts, colour) -> None:
        p = np.round(self.to_px(pts) * _F).astype(np.int32)
        cv2.fillPoly(self.image, [p], colour, cv2.LINE_AA, SHIFT)
        if self.surface is not None:
            cv2.fillPoly(self.surface, [p], SURFACE_OF_COLOUR[colour], cv2.LINE_8, SHIFT)

    def _line(self, pts, colour, width_m: float) -> None:
        p = np.round(self.to_px(pts) * _F).astype(np.int32)
        thickness = max(1, round(width_m * self.scale))
        cv2.polylines(self.image, [p], False, colour, thickness, cv2.LINE_AA, SHIFT)
        if self.surface is not None:
            cv2.polylines(self.surface, [p], False, SURFACE_OF_COLOUR[colour], thickness,
                          cv2.LINE_8, SHIFT)

    def _draw(self, net) -> None:
        edges = net.getEdges(withInternal=True)
        walkingareas = [e for e in edges if e.getFunction() == "walkingarea"]
        crossings = [e for e in edges if e.getFunction() == "crossing"]
        normal = [e for e in edges if e.getFunction() == ""]
        internal = [e for e in edges if e.getFunction() == "internal"]
        # junction areas first (their outlines include the sidewalk corners), then sidewalks,
        # then the roads' asphalt over any overlap at the kerb
        for node in net.getNodes():
            shape = node.getShape()
            if len(shape) >= 3:
                self._poly(shape, ASPHALT)
        for e in normal:
            for lane in e.getLanes():
                if _is_sidewalk(lane):
                    self._poly(_ribbon(lane.getShape(), lane.getWidth() + 0.3), SIDEWALK)
        for e in walkingareas:
            for lane in e.getLanes():
                if len(lane.getShape()) >= 3:
                    self._poly(lane.getShape(), SIDEWALK)
        for e in normal + internal:
            for lane in e.getLanes():
                if not _is_sidewalk(lane):  # car, bus, bicycle lanes: all asphalt
                    self._poly(_ribbon(lane.getShape(), lane.getWidth()), ASPHALT)
        # kerbs: the road-side edge of every sidewalk lane
        for e in normal:
            for lane in e.getLanes():
                if _is_sidewalk(lane) and lane.getIndex() < len(e.getLanes()) - 1:
                    self._line(_offset(lane.getShape(), lane.getWidth() / 2), CURB, 0.15)
        # markings: dashed between lanes of one direction, solid in the middle of the road
        for e in normal:
            road = [ln for ln in e.getLanes() if not _is_sidewalk(ln) and ln.allows("passenger")]
            for a in road[:-1]:
                # 3 m dashes, 9 m gaps (the US 10 ft / 30 ft pattern): a 12 m period is longer
                # than twice the 4.2 m the ego covers per 0.5 s frame at 30 km/h, so the dashes
                # do not alias (a 6 m period looks like the road sliding backwards)
                for piece in _dashes(_offset(a.getShape(), a.getWidth() / 2), 3.0, 9.0):
                    self._line(piece, MARKING, 0.15)
            if road and self._has_opposite(e):
                last = road[-1]
                self._line(_offset(last.getShape(), last.getWidth() / 2), MARKING, 0.15)
        for e in crossings:
            for lane in e.getLanes():
                self._zebra(lane.getShape(), lane.getWidth())

    @staticmethod
    def _has_opposite(e) -> bool:
        to, fr = e.getToNode(), e.getFromNode()
        return any(o.getToNode() is fr for o in to.getOutgoing())

    def _zebra(self, shape, width: float) -> None:
        pts = np.asarray(shape, dtype=np.float64)
        if len(pts) < 2:
            return
        a, b = pts[0], pts[-1]
        length = float(np.hypot(*(b - a)))
        if length < 0.5:
            return
        d = (b - a) / length
        n = np.array([-d[1], d[0]])
        self._poly(np.array([a + n * width / 2, b + n * width / 2, b - n * width / 2,
                             a - n * width / 2]), ASPHALT)
        # bars along the road (across the walking direction), 0.5 m wide, 0.5 m apart
        s = 0.25
        while s + 0.5 <= length:
            p0, p1 = a + d * s, a + d * (s + 0.5)
            self._poly(np.array([p0 + n * (width / 2 - 0.2), p1 + n * (width / 2 - 0.2),
                                 p1 - n * (width / 2 - 0.2), p0 - n * (width / 2 - 0.2)]), ZEBRA)
            s += 1.0


class Renderer:
    """Draws frames for one static map at `size` (w, h); same field of view at any size."""

    def __init__(self, static: StaticMap, size: tuple[int, int] = (IMAGE_WIDTH, IMAGE_HEIGHT),
                 ahead_m: float = 0.0):
        self.static = static
        self.w, self.h = size
        self.k = self.w / IMAGE_WIDTH
        self.ahead = float(ahead_m)  # camera centre this far ahead of the ego (camera.py)

    def render(self, frame) -> np.ndarray:
        st = self.static
        ex, ey, th = (float(v) for v in frame.ego[:3])
        c, s = math.cos(th), math.sin(th)
        sc, sm = PX_PER_M * self.k, st.scale
        M = np.array([
            [sc * c / sm, -sc * s / sm,
             self.w / 2 - sc * self.ahead + sc * c * (st.x0 - ex) + sc * s * (st.y1 - ey)],
            [sc * s / sm, sc * c / sm, self.h / 2 + sc * s * (st.x0 - ex) - sc * c * (st.y1 - ey)],
        ])
        img = cv2.warpAffine(st.image, M, (self.w, self.h), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=GRASS)
        ego = (ex, ey, th)
        for row in frame.signals.tolist():  # on the road surface, under the vehicles
            self._signal(img, ego, row)
        for row, vid in zip(frame.vehicles.tolist(), frame.vehicle_ids, strict=True):
            self._vehicle(img, ego, row, self._vehicle_colour(vid, int(row[8])))
        for row, pid in zip(frame.persons.tolist(), frame.person_ids, strict=True):
            self._person(img, ego, row, pid)
        self._vehicle(img, ego, (ex, ey, th, EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M, 0, 0),
                      EGO)
        return img

    @staticmethod
    def _vehicle_colour(vid: str, kind: int):
        fixed = KIND_COLOURS.get(kind)
        if fixed is not None:
            return fixed
        return CAR_COLOURS[zlib.crc32(vid.encode()) % len(CAR_COLOURS)]

    def _box(self, ego, cx, cy, h, x0, x1, half_w, z):
        """Pixel corners (cv2 fixed point) of the rectangle x0..x1 along, +-half_w across a
        body at (cx, cy) heading h, seen at height z. Plain floats: a few corners per call,
        where numpy's per-call overhead would dominate."""
        sc = px_per_m_at_height(z) * self.k
        ec, es = math.cos(ego[2]), math.sin(ego[2])
        dx, dy = cx - ego[0], cy - ego[1]
        u0 = self.w / 2 + (ec * dx + es * dy - self.ahead) * sc
        v0 = self.h / 2 - (-es * dx + ec * dy) * sc
        c, s = math.cos(h - ego[2]), math.sin(h - ego[2])
        return np.array([[round((u0 + (c * lx - s * ly) * sc) * _F),
                          round((v0 - (s * lx + c * ly) * sc) * _F)]
                         for lx, ly in ((x1, half_w), (x1, -half_w), (x0, -half_w), (x0, half_w))],
                        dtype=np.int32)

    def _vehicle(self, img, ego, row, colour) -> None:
        cx, cy, h, length, width, height, _speed, braking = (float(v) for v in row[:8])
        L2, W2 = length / 2, width / 2
        body = self._box(ego, cx, cy, h, -L2, L2, W2, height)
        if (body[:, 0].max() < 0 or body[:, 1].max() < 0 or body[:, 0].min() > self.w * _F
                or body[:, 1].min() > self.h * _F):
            return
        dark = tuple(int(v * 0.45) for v in colour)
        cv2.fillPoly(img, [body], colour, cv2.LINE_AA, SHIFT)
        # windscreen (dark band towards the front) and rear window: shows which way it faces
        cv2.fillPoly(img, [self._box(ego, cx, cy, h, L2 * 0.25, L2 * 0.6, W2 * 0.85, height)],
                     dark, cv2.LINE_AA, SHIFT)
        cv2.fillPoly(img, [self._box(ego, cx, cy, h, -L2 * 0.8, -L2 * 0.6, W2 * 0.8, height)],
                     dark, cv2.LINE_AA, SHIFT)
        cv2.polylines(img, [body], True, dark, 1, cv2.LINE_AA, SHIFT)
        if braking:  # brake lights at the two rear corners
            c, s = math.cos(h), math.sin(h)
            for side in (1, -1):
                off = side * (W2 - 0.3)
                lamp = self._box(ego, cx - s * off, cy + c * off, h, -L2, -L2 + 0.3, 0.25, height)
                cv2.fillPoly(img, [lamp], (30, 30, 255), cv2.LINE_AA, SHIFT)

    def _signal(self, img, ego, row) -> None:
        """A traffic light as a coloured bar across its lane at the stop line (on the road:
        the camera sees the light from above, the bar says what it shows)."""
        x, y, h, width, state = row
        lamp = self._box(ego, x - 0.4 * math.cos(h), y - 0.4 * math.sin(h), h, -0.4, 0.4,
                         width / 2 - 0.2, 0.0)
        cv2.fillPoly(img, [lamp], SIGNAL_COLOURS[int(state)], cv2.LINE_AA, SHIFT)

    def _person(self, img, ego, row, pid: str) -> None:
        sc = px_per_m_at_height(PERSON_HEIGHT_M) * self.k
        ec, es = math.cos(ego[2]), math.sin(ego[2])
        dx, dy = row[0] - ego[0], row[1] - ego[1]
        p = (self.w / 2 + (ec * dx + es * dy - self.ahead) * sc,
             self.h / 2 - (-es * dx + ec * dy) * sc)
        r = PERSON_RADIUS_M * sc
        if not (-r < p[0] < self.w + r and -r < p[1] < self.h + r):
            return
        colour = PERSON_COLOURS[zlib.crc32(pid.encode()) % len(PERSON_COLOURS)]
        centre = (int(round(p[0] * _F)), int(round(p[1] * _F)))
        # shoulders (an ellipse across the walking direction) and the head
        ang = -math.degrees(row[2] - ego[2])
        axes = (int(round(r * 0.6 * _F)), int(round(r * 1.1 * _F)))
        cv2.ellipse(img, centre, axes, ang, 0, 360, colour, -1, cv2.LINE_AA, SHIFT)
        cv2.circle(img, centre, int(round(r * 0.5 * _F)), (40, 60, 90), -1, cv2.LINE_AA, SHIFT)
