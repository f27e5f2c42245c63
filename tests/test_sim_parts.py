"""The simulator's parts on inputs the tests make: sensors on a known path, tags on a made-up
frame, and the renderer's geometry against edgetraj.data.camera (what every overlay uses)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edgetraj.data.camera import PX_PER_M, ego_to_pixel, px_per_m_at_height
from edgetraj.sim import sensors, tags
from edgetraj.sim.traffic import Frame


def _circle_trace(v=8.0, r=30.0, n=400, dt=0.1, ccw=True):
    t = np.arange(n) * dt
    a, sign = v * t / r, (1 if ccw else -1)
    x, y = r * np.sin(a), sign * r * (1 - np.cos(a))
    return {"t": t, "x": x, "y": y, "heading": sign * a, "s": v * t}


@pytest.mark.parametrize("ccw", [True, False])
def test_sensors_on_a_circle_read_v2_over_r_with_carla_signs(ccw):
    v, r = 8.0, 30.0
    steps = np.arange(50, 350, 5)
    cols = sensors.sensor_columns(_circle_trace(v, r, ccw=ccw), steps, 0.1)
    sign = 1 if ccw else -1  # left turn (CCW) reads negative in CARLA's convention
    assert cols["speed_vehicle"] == pytest.approx(np.full(len(steps), v * 3.6), rel=1e-3)
    assert cols["gyr_Z"] == pytest.approx(np.full(len(steps), -sign * v / r), rel=1e-3)
    assert cols["imu_Y"] == pytest.approx(np.full(len(steps), -sign * v * v / r), rel=1e-3)
    assert cols["imu_X"] == pytest.approx(np.zeros(len(steps)), abs=1e-6)
    assert cols["imu_Z"] == pytest.approx(np.full(len(steps), 9.81))
    wheel = math.atan(sensors.WHEELBASE_M / r)
    assert cols["steering_angle"] == pytest.approx(
        np.full(len(steps), -sign * wheel / math.radians(sensors.MAX_WHEEL_ANGLE_DEG)), rel=1e-3)


def test_sensors_on_a_straight_read_the_acceleration_and_hold_steering_when_standing():
    dt, n, acc = 0.1, 300, 1.5
    t = np.arange(n) * dt
    v = np.minimum(acc * t, 8.0)
    x = np.concatenate([[0], np.cumsum(v[1:] * dt)])
    trace = {"t": t, "x": x, "y": np.zeros(n), "heading": np.zeros(n), "s": x}
    cols = sensors.sensor_columns(trace, np.array([20, 30, 40, 200]), dt)
    assert cols["imu_X"][:3] == pytest.approx([acc] * 3, rel=0.02)
    assert cols["imu_X"][3] == pytest.approx(0.0, abs=1e-6)
    assert np.all(cols["steering_angle"] == 0) and np.all(cols["gyr_Z"] == 0)


def _frame(persons=(), vehicles=(), ego=(0.0, 0.0, 0.0, 0.0), gap=math.inf):
    return Frame(step=0, time_s=0.0, ego=np.array(ego, dtype=float), leader_gap_m=gap,
                 vehicles=np.array(vehicles, dtype=float).reshape(-1, 9),
                 vehicle_ids=[f"v{i}" for i in range(len(vehicles))],
                 persons=np.array(persons, dtype=float).reshape(-1, 4),
                 person_ids=[f"p{i}" for i in range(len(persons))])


def test_tags_of_made_up_frames():
    # heading north (pi/2): "ahead" is +y in the world
    north = (0.0, 0.0, math.pi / 2, 0.0)
    on_zebra_ahead = [(1.0, 12.0, 0.0, 1.0)]
    assert tags.frame_tags(_frame(on_zebra_ahead, ego=north), 0.0, 0.0, 0.0) == {
        "ped_on_crossing_ahead", "stopping_for_pedestrian", "stopped"}
    # behind the ego, or on the sidewalk: not ahead
    assert tags.frame_tags(_frame([(1.0, -12.0, 0.0, 1.0)], ego=north), 8.0, 0.0, 0.0) == {
        "cruising"}
    assert tags.frame_tags(_frame([(1.0, 12.0, 0.0, 0.0)], ego=north), 8.0, 0.0, 0.0) == {
        "cruising"}
    # a car in front is what the ego waits for: not stopping for the pedestrian
    assert "stopping_for_pedestrian" not in tags.frame_tags(
        _frame(on_zebra_ahead, ego=north, gap=4.0), 0.0, 0.0, 0.0)
    # a faster car level with the ego on the left lane overtakes it; a slower one is overtaken
    fast = [(-3.2, 1.0, math.pi / 2, 4.5, 1.8, 1.5, 10.0, 0, 0)]
    slow = [(-3.2, 1.0, math.pi / 2, 4.5, 1.8, 1.5, 4.0, 0, 0)]
    oncoming = [(-3.2, 1.0, -math.pi / 2, 4.5, 1.8, 1.5, 10.0, 0, 0)]
    assert tags.frame_tags(_frame(vehicles=fast, ego=north), 8.0, 0.0, 0.0) == {"overtaken"}
    assert tags.frame_tags(_frame(vehicles=slow, ego=north), 8.0, 0.0, 0.0) == {"overtaking"}
    assert tags.frame_tags(_frame(vehicles=oncoming, ego=north), 8.0, 0.0, 0.0) == {"cruising"}
    assert tags.frame_tags(_frame(), 8.0, -1.0, math.radians(10)) == {"braking", "bend"}


@pytest.fixture(scope="module")
def ring_map(tmp_path_factory):
    pytest.importorskip("sumolib")
    from edgetraj.sim.bev_renderer import StaticMap
    from edgetraj.sim.network import build_network

    info = build_network(tmp_path_factory.mktemp("net"))
    return StaticMap(info.net_file)


@pytest.mark.parametrize("heading_deg, ahead", [(0.0, 0.0), (37.0, 0.0), (-120.0, 0.0),
                                                (37.0, 8.0)])
def test_renderer_maps_the_world_exactly_as_the_camera_model(ring_map, heading_deg, ahead):
    """`ahead` > 0: the camera centred that far ahead of the ego (simulate --camera-ahead)."""
    from edgetraj.sim.bev_renderer import Renderer

    st = ring_map
    assert st.scale == pytest.approx(PX_PER_M)
    rng = np.random.default_rng(0)
    ego = np.array([100.0, 50.0, math.radians(heading_deg), 0.0])  # on the ring, near SZ
    # a vehicle 8 m ahead and 3.2 m to the left, same heading, roof at 1.5 m
    c, s = math.cos(ego[2]), math.sin(ego[2])
    vx, vy = ego[0] + 8 * c - 3.2 * s, ego[1] + 8 * s + 3.2 * c
    frame = _frame(vehicles=[(vx, vy, ego[2], 4.5, 1.8, 1.5, 0, 0, 3)], ego=ego)
    img = Renderer(st, ahead_m=ahead).render(frame)
    # the static ground: the image pixel at (u, v) shows the map where the inverse of
    # camera.ego_to_pixel puts it (bilinear between the 4 map pixels around that point)
    u = rng.integers(0, 800, 2000)
    v = rng.integers(0, 600, 2000)
    pts = np.stack([(u - 400) / PX_PER_M + ahead, (300 - v) / PX_PER_M], axis=1)  # ego frame
    assert np.allclose(ego_to_pixel(pts, ahead_m=ahead), np.stack([u, v], axis=1))
    world = np.stack([ego[0] + c * pts[:, 0] - s * pts[:, 1],
                      ego[1] + s * pts[:, 0] + c * pts[:, 1]], axis=1)
    XY = st.to_px(world)
    x0, y0 = np.floor(XY[:, 0]).astype(int), np.floor(XY[:, 1]).astype(int)
    around = np.stack([st.image[y0 + dy, x0 + dx] for dy in (0, 1) for dx in (0, 1)]).astype(int)
    got = img[v, u].astype(int)
    inside = np.all((got >= around.min(axis=0) - 1) & (got <= around.max(axis=0) + 1), axis=1)
    # (away from the two cars; the ego's roof, 1.5 m up, is seen ~1 m behind its footprint
    # when the camera is ahead of it: a pinhole's parallax)
    ego_seen_x = ahead * (1 - px_per_m_at_height(1.5) / PX_PER_M)
    keep = (np.hypot(pts[:, 0] - 8, pts[:, 1] - 3.2) > 4) & (np.hypot(pts[:, 0] - ego_seen_x,
                                                                      pts[:, 1]) > 3.5)
    assert inside[keep].all()
    # and a map a few pixels off would not pass (on the edges of markings and kerbs)
    shifted = np.stack([st.image[y0 + dy, x0 + dx + 2] for dy in (0, 1) for dx in (0, 1)])
    off = np.all((got >= shifted.min(axis=0) - 1) & (got <= shifted.max(axis=0) + 1), axis=1)
    assert not off[keep].all()
    # the vehicle (kind 3: a bus colour) spans exactly its box at roof height (pinhole scale)
    mask = np.all(img.astype(int) == (30, 170, 235), axis=2)
    vs, us = np.nonzero(mask)
    assert len(us) > 200
    cu, cv = ego_to_pixel(np.array([8.0, 3.2]), z_m=1.5, ahead_m=ahead)
    k = px_per_m_at_height(1.5)
    assert us.min() == pytest.approx(cu - 2.25 * k, abs=2.5)
    assert us.max() == pytest.approx(cu + 2.25 * k, abs=2.5)
    assert vs.min() == pytest.approx(cv - 0.9 * k, abs=2.5)
    assert vs.max() == pytest.approx(cv + 0.9 * k, abs=2.5)
    # the ego itself: at the centre for the paper's camera, `ahead` m left of it otherwise
    from edgetraj.sim.bev_renderer import EGO, EGO_HEIGHT_M

    ev, eu = np.nonzero(np.all(img.astype(int) == EGO, axis=2))
    assert len(eu) > 500
    assert eu.mean() == pytest.approx(400 - ahead * px_per_m_at_height(EGO_HEIGHT_M), abs=3)
    assert ev.mean() == pytest.approx(300, abs=3)


# --- jams on imported maps (traffic._unjam_ego) and the ego's reachable core --------------

class _FakeTraci:
    """What _unjam_ego asks of libsumo: the ego waits `wait` s behind `queue`, a light ahead
    is `light` ('' for none); removals and retargets are recorded."""

    class TraCIException(Exception):
        pass

    def __init__(self, wait: float, queue: dict[str, float], light: str = ""):
        outer = self
        self.removed, self.targets = [], []
        order = ["ego", *queue]
        waits = {"ego": wait, **queue}

        class Vehicle:
            def getWaitingTime(self, v):
                return waits[v]

            def getNextTLS(self, v):
                return [("tls", 0, 10.0, light)] if light else []

            def getRoute(self, v):
                return ("a", "b", "c")

            def getRouteIndex(self, v):
                return 0

            def getLeader(self, v, dist):
                i = order.index(v)
                return (order[i + 1], 1.0) if i + 1 < len(order) else None

            def getPosition(self, v):
                return (float(order.index(v)) * 8.0, 0.0)

            def getIDList(self):
                return list(order)

            def getRoadID(self, v):
                return "a"

            def remove(self, v):
                outer.removed.append(v)

            def changeTarget(self, v, goal):
                outer.targets.append(goal)

        class Person:
            def getIDList(self):
                return []

        class Simulation:
            def getTime(self):
                return 100.0

        self.vehicle, self.person, self.simulation = Vehicle(), Person(), Simulation()


def _unjam(fake):
    from edgetraj.sim import traffic

    cfg = traffic.TrafficConfig("n", "r", 0, 10, 5, 0.0, osm=True, ego_targets=["x", "y"])
    counts = traffic._Counts()
    traffic._unjam_ego(fake, cfg, np.random.default_rng(0), {}, counts)
    return counts


def test_an_ego_standing_in_a_jam_has_the_queue_taken_out_and_is_sent_elsewhere():
    fake = _FakeTraci(wait=25.0, queue={"f1": 30.0, "f2": 40.0, "f3": 2.0})
    counts = _unjam(fake)
    assert fake.removed == ["f1", "f2"]  # f3 moves: not part of the jam
    assert fake.targets and counts.jams == 1 and counts.jam_removed == 2


@pytest.mark.parametrize("wait, light, acts", [
    (10.0, "", False),   # a short stand is traffic
    (25.0, "r", False),  # waiting at a red light
    (95.0, "r", True),   # no light stays red that long: a signal that never turns green
])
def test_standing_with_a_reason_is_not_a_jam_until_no_reason_can_last_that_long(wait, light,
                                                                                 acts):
    fake = _FakeTraci(wait=wait, queue={"f1": wait}, light=light)
    assert (_unjam(fake).jams == 1) is acts


def test_a_jam_that_outlasts_clearing_stops_the_run_in_one_line():
    from edgetraj.errors import EdgetrajError

    with pytest.raises(EdgetrajError, match=r"the ego has stood 200 s in a jam it cannot leave "
                                            r"\(edge a, t = 100 s\)"):
        _unjam(_FakeTraci(wait=200.0, queue={}))


def test_ego_targets_keep_only_the_strongly_connected_core():
    """A road that leaves the core and ends (at the map's border) is never an ego target:
    routed into it, the ego would leave the simulation."""
    from edgetraj.sim.demand import _strongly_connected_core

    class Lane:
        def allows(self, vclass):
            return True

    class Conn:
        def getFromLane(self):
            return Lane()

        def getToLane(self):
            return Lane()

    class Edge:
        def __init__(self, name, outs):
            self.name, self.outs = name, outs

        def getID(self):
            return self.name

        def getOutgoing(self):
            return {edges[o]: [Conn()] for o in self.outs}

    # a loop a -> b -> c -> a, a spur c -> d -> e (dead end), and f -> a (no way back to f)
    spec = {"a": ["b"], "b": ["c"], "c": ["a", "d"], "d": ["e"], "e": [], "f": ["a"]}
    edges = {n: Edge(n, outs) for n, outs in spec.items()}
    assert _strongly_connected_core(list(edges.values())) == {"a", "b", "c"}
