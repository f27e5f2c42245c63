"""The libsumo run: demand, the ego, and the state of the world at every recorded frame.

SUMO does all behaviour (car following, lane changes, yielding at zebras, pedestrians); this
module only writes the demand, steps the simulation and reads state. libsumo allows one
simulation per process, so `TrafficRun` runs it in a spawned child process and streams the
recorded frames back over a pipe while the parent renders them.

Ego pose. SUMO reports a vehicle's *front bumper* position and the direction of its lane. We
keep the ego's front-bumper path (every 0.1 s step) and put its rear on that same path one car
length behind: the body is the chord between the two, its centre the chord's middle, its
heading the chord's direction. Then the centre's motion is parallel to the heading, on bends
too, which keeps heading-from-yaw and heading-from-motion in agreement (what a reader checks).
"""

from __future__ import annotations

import bisect
import math
import multiprocessing as mp
import re
import xml.sax.saxutils as su
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edgetraj.errors import EdgetrajError
from edgetraj.sim.levels import Level
from edgetraj.sim.network import RING_CCW, NetworkInfo, drivable_edges

STEP_S = 0.1
EGO_ID = "ego"
EGO_LENGTH_M = 4.7
EGO_WIDTH_M = 1.9
EGO_HEIGHT_M = 1.5
LAT_FACTOR = 0.1       # sideways speed <= 0.1 x forward speed: at most 5.7 deg off the lane
VIEW_RADIUS_M = 35.0   # actors further than this from the ego are not in the camera's view
_CROSSING = re.compile(r"^:.*_c\d+$")

# Vehicle types: (id, vClass, length, width, height, speedFactor, colour). The speed limit is
# 30 km/h; speedFactor > 1 drives above it (these overtake the ego), the vans and buses below.
VTYPES = (
    ("car", "passenger", 4.5, 1.8, 1.5, "normc(1.0,0.08,0.85,1.1)", "0.75,0.75,0.78"),
    ("fast", "passenger", 4.4, 1.8, 1.4, "normc(1.3,0.05,1.2,1.4)", "0.80,0.10,0.10"),
    ("van", "delivery", 6.0, 2.1, 2.5, "normc(0.55,0.05,0.45,0.65)", "0.95,0.95,0.95"),
    ("bus", "bus", 11.0, 2.5, 3.1, "normc(0.7,0.05,0.6,0.8)", "0.95,0.75,0.10"),
)
KIND = {name: i for i, (name, *_r) in enumerate(VTYPES)}


@dataclass
class Frame:
    """What the camera and the tags need at one recorded instant (SUMO frame, metres)."""

    step: int                      # simulation step since the ego started
    time_s: float                  # simulation time
    ego: np.ndarray                # (4,) centre x, y, heading (rad, CCW from east), speed m/s
    leader_gap_m: float            # gap to the vehicle ahead in the ego's lane (inf: none)
    vehicles: np.ndarray           # (N, 9) cx, cy, heading, length, width, height, speed,
    #                                braking (0/1), kind (index into VTYPES; -1 other)
    vehicle_ids: list[str]
    persons: np.ndarray            # (M, 4) x, y, heading, on_crossing (0/1)
    person_ids: list[str]


@dataclass
class TrafficConfig:
    net_file: str
    routes_file: str
    seed: int
    frames: int
    steps_per_frame: int
    warmup_s: float
    osm: bool = False
    bend_edges: tuple[str, ...] = ()
    ego_targets: list[str] = field(default_factory=list)  # OSM: where the ego may drive to


# ---------------------------------------------------------------------------------- demand


def _ring_path(start: str, end: str, laps: int, direction: tuple[str, ...]) -> list[str]:
    """Edges along the ring from `start` to `end` going round `laps` extra times."""
    i = direction.index(start)
    path = []
    passes = 0
    while True:
        e = direction[i % len(direction)]
        path.append(e)
        if e == end and passes >= laps:
            return path
        if e == end:
            passes += 1
        i += 1


def write_demand(info: NetworkInfo, level: Level, seed: int, duration_s: float,
                 out: Path) -> Path:
    """Vehicles (flows), pedestrians (one person each, drawn with the seed) and the ego."""
    import sumolib

    rng = np.random.default_rng(seed)
    net = sumolib.net.readNet(str(info.net_file))
    end = level.warmup_s + duration_s + 30.0
    lines = ['<routes>']
    car_share = max(0.0, 1.0 - level.slow_share - level.fast_share)
    shares = {"car": car_share, "fast": level.fast_share, "van": level.slow_share * 0.6,
              "bus": level.slow_share * 0.4}
    lines.append('    <vTypeDistribution id="mix">')
    for name, vclass, length, width, height, sf, color in VTYPES:
        # lcMaxSpeedLatStanding=0: with --lanechange.duration a car stopped mid-change would
        # otherwise keep drifting sideways and rotate; lcMaxSpeedLatFactor caps the sideways
        # speed at a share of the forward speed, so a slow car changing lanes does not turn
        # across the road (SUMO's angle follows the lateral speed).
        lines.append(
            f'        <vType id="{name}" vClass="{vclass}" length="{length}" width="{width}" '
            f'height="{height}" speedFactor="{sf}" color="{color}" lcMaxSpeedLatStanding="0" '
            f'lcMaxSpeedLatFactor="{LAT_FACTOR}" probability="{shares[name]:.3f}"/>')
    lines.append('    </vTypeDistribution>')
    lines.append(f'    <vType id="ego_t" vClass="passenger" length="{EGO_LENGTH_M}" '
                 f'width="{EGO_WIDTH_M}" height="{EGO_HEIGHT_M}" speedFactor="1" speedDev="0" '
                 'sigma="0" color="0.1,0.3,0.9" lcMaxSpeedLatStanding="0" '
                 f'lcMaxSpeedLatFactor="{LAT_FACTOR}"/>')
    lines.append('    <vType id="ped" vClass="pedestrian" speedFactor="normc(1,0.12,0.7,1.3)" '
                 'width="0.5" length="0.3"/>')
    persons: list[tuple[float, str]] = []
    if info.ego_loop:
        lines += _ring_vehicle_flows(level, end)
        persons += _ring_persons(net, level, end, rng)
        laps = int(duration_s * 12.0 / 700.0) + 3  # 12 m/s upper bound, lap ~790 m
        lines.append(f'    <route id="ego_route" edges="{" ".join(RING_CCW)}" repeat="{laps}"/>')
        persons.append((level.warmup_s, f'    <vehicle id="{EGO_ID}" type="ego_t" '
                        f'route="ego_route" depart="{level.warmup_s:.1f}" departPos="5" '
                        'departLane="1" departSpeed="0"/>'))
    else:
        lines += _random_vehicle_flows(net, level, end, rng)
        persons += _random_persons(net, level, end, rng)
    # SUMO reads the file ahead in time: everything with a depart time must come sorted
    lines += [p for _, p in sorted(persons, key=lambda tp: tp[0])]
    lines.append("</routes>")
    path = out / "demand.rou.xml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _ring_vehicle_flows(level: Level, end: float) -> list[str]:
    ccw, cw = RING_CCW, tuple("-" + e for e in reversed(RING_CCW))
    routes = {
        # entering from a side road, half a lap, leaving by the other side road
        "sn_ccw": ["sd_in"] + _ring_path("s2", "n1", 0, ccw) + ["nd_out"],
        "sn_cw": ["sd_in"] + _ring_path("-s1", "-n2", 0, cw) + ["nd_out"],
        "ns_ccw": ["nd_in"] + _ring_path("n2", "s1", 0, ccw) + ["sd_out"],
        "ns_cw": ["nd_in"] + _ring_path("-n1", "-s2", 0, cw) + ["sd_out"],
        # a full lap or more
        "ss_ccw": ["sd_in"] + _ring_path("s2", "s1", 1, ccw) + ["sd_out"],
        "nn_cw": ["nd_in"] + _ring_path("-n1", "-n2", 1, cw) + ["nd_out"],
        # starting on the ring (the far sides, away from the junctions)
        "e_ccw": _ring_path("east", "n1", 1, ccw) + ["nd_out"],
        "w_cw": _ring_path("-west", "-s2", 1, cw) + ["sd_out"],
    }
    per_route = level.vehicles_per_hour / len(routes) / 3600.0
    out = []
    for rid, edges in routes.items():
        out.append(f'    <route id="{rid}" edges="{" ".join(edges)}"/>')
    for rid in routes:
        out.append(f'    <flow id="f_{rid}" type="mix" route="{rid}" begin="0" end="{end:.1f}" '
                   f'period="exp({per_route:.6f})" departLane="best" departSpeed="max" '
                   'departPos="base"/>')
    return out


def _person(pid: str, depart: float, fr: str, fpos: float, to: str, tpos: float) -> str:
    return (f'    <person id="{pid}" type="ped" depart="{depart:.1f}" departPos="{fpos:.2f}">'
            f'<walk from="{fr}" to="{to}" arrivalPos="{tpos:.2f}"/></person>')


def _arrivals(rate_per_hour: float, end: float, rng) -> np.ndarray:
    n = int(rate_per_hour * end / 3600 * 1.5) + 5
    t = np.cumsum(rng.exponential(3600.0 / max(rate_per_hour, 1e-6), n))
    return t[t < end]


def _ring_persons(net, level: Level, end: float, rng) -> list[tuple[float, str]]:
    L = {e.getID(): e.getLength() for e in net.getEdges()}
    out = []
    # Over the zebras: from near the crossing on one side to near it on the other.
    # (edge, its end at the zebra?) pairs: s0 ends at SZ, s1 starts there, etc.
    zebra = {
        "SZ": [("s0", True, "-s1", True), ("-s1", True, "s0", True),
               ("-s0", False, "s1", False), ("s1", False, "-s0", False)],
        "NZ": [("n0", True, "-n1", True), ("-n1", True, "n0", True),
               ("-n0", False, "n1", False), ("n1", False, "-n0", False)],
    }
    pairs = [p for z in zebra.values() for p in z]
    for k, t in enumerate(_arrivals(level.pedestrians_per_hour, end, rng)):
        fr, fr_end, to, to_end = pairs[rng.integers(len(pairs))]
        d0, d1 = rng.uniform(3, 30), rng.uniform(3, 30)
        fpos = L[fr] - d0 if fr_end else d0
        tpos = L[to] - d1 if to_end else d1
        out.append((t, _person(f"z{k}", t, fr, fpos, to, tpos)))
    # Along the sidewalks (crossing the side roads at their zebras).
    along = [("s0", "s2"), ("s2", "s0"), ("-s0", "-s2"), ("-s2", "-s0"), ("n0", "n2"),
             ("n2", "n0"), ("-n0", "-n2"), ("-n2", "-n0"), ("east", "s2"), ("-west", "-s0"),
             ("sd_in", "s0"), ("n2", "nd_out")]
    for k, t in enumerate(_arrivals(level.walkers_per_hour, end, rng)):
        fr, to = along[rng.integers(len(along))]
        out.append((t, _person(f"w{k}", t, fr, rng.uniform(0, L[fr]), to,
                               rng.uniform(0, L[to]))))
    return out


def _random_vehicle_flows(net, level: Level, end: float, rng) -> list[str]:
    edges = [e for e in drivable_edges(net) if e.getLength() > 10]
    if len(edges) < 2:
        edges = drivable_edges(net)
    n_flows = min(20, len(edges))
    per = level.vehicles_per_hour / n_flows / 3600.0
    out = []
    for k in range(n_flows):
        a, b = rng.choice(len(edges), 2, replace=len(edges) < 2)
        out.append(f'    <flow id="f{k}" type="mix" from="{su.escape(edges[a].getID())}" '
                   f'to="{su.escape(edges[b].getID())}" begin="0" end="{end:.1f}" '
                   f'period="exp({per:.6f})" departLane="best" departSpeed="max"/>')
    return out


def _random_persons(net, level: Level, end: float, rng) -> list[tuple[float, str]]:
    walk = sorted((e for e in net.getEdges(withInternal=False) if e.allows("pedestrian")),
                  key=lambda e: e.getID())
    if len(walk) < 2:
        return []
    out = []
    rate = level.pedestrians_per_hour + level.walkers_per_hour
    for k, t in enumerate(_arrivals(rate, end, rng)):
        a, b = rng.choice(len(walk), 2, replace=False)
        ea, eb = walk[a], walk[b]
        out.append((t, _person(f"p{k}", t, su.escape(ea.getID()),
                               rng.uniform(0, ea.getLength()), su.escape(eb.getID()),
                               rng.uniform(0, eb.getLength()))))
    return out


def ego_targets(net) -> list[str]:
    """OSM: candidate edges for the ego (long enough to insert on), sorted for determinism."""
    edges = [e for e in drivable_edges(net) if e.getLength() > EGO_LENGTH_M + 2]
    return [e.getID() for e in sorted(edges, key=lambda e: (-e.getLength(), e.getID()))]


# ---------------------------------------------------------------------------------- the run


class TrafficRun:
    """Iterate over the recorded `Frame`s of one simulation; afterwards `.trace` holds the
    ego's path at every 0.1 s step and `.summary` the run's counters (teleports, passes...).

    The simulation runs in a spawned child process (libsumo allows one per process)."""

    def __init__(self, cfg: TrafficConfig):
        self.cfg = cfg
        self.trace: dict[str, np.ndarray] | None = None
        self.summary: dict | None = None
        self._started = None

    def start(self) -> None:
        """Start SUMO now (it loads and warms up while the caller does other work)."""
        if self._started is None:
            ctx = mp.get_context("spawn")
            parent, child = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_child_main, args=(child, self.cfg), daemon=True)
            proc.start()
            child.close()
            self._started = (parent, proc)

    def close(self) -> None:
        """Stop a started run that will not be iterated (the caller failed before)."""
        if self._started is not None:
            parent, proc = self._started
            self._started = None
            parent.close()
            proc.terminate()
            proc.join()

    def __iter__(self):
        self.start()
        parent, proc = self._started
        self._started = None
        done = False
        try:
            while True:
                try:
                    kind, payload = parent.recv()
                except EOFError:
                    raise EdgetrajError("simulation: SUMO process ended unexpectedly "
                                        f"(exit code {proc.exitcode})") from None
                if kind == "frames":
                    yield from payload
                elif kind == "done":
                    self.trace, self.summary = payload
                    done = True
                    break
                else:
                    raise EdgetrajError(f"simulation: {payload}")
        finally:
            parent.close()
            if not done:  # the consumer gave up (an error, ctrl-C): stop SUMO now
                proc.terminate()
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
                proc.join()


def _sumo_args(cfg: TrafficConfig) -> list[str]:
    return [
        "sumo", "-n", cfg.net_file, "-r", cfg.routes_file,
        "--step-length", str(STEP_S),
        "--seed", str(int(cfg.seed) % 2**31),
        "--time-to-teleport", "-1",          # a stuck car waits, it never jumps
        "--lanechange.duration", "3",        # lane changes take 3 s, not one step
        "--collision.action", "warn",
        "--ignore-route-errors", "true",
        "--no-step-log", "true", "--no-warnings", "true",
        "--pedestrian.model", "striping",
        "--threads", "1",
    ]


class _EgoPath:
    """The ego's front-bumper path and the chord body on it (see the module docstring)."""

    def __init__(self, front: tuple[float, float], angle_sumo: float):
        h = math.radians(90.0 - angle_sumo)
        rear = (front[0] - EGO_LENGTH_M * math.cos(h), front[1] - EGO_LENGTH_M * math.sin(h))
        self.s = [-EGO_LENGTH_M, 0.0]
        self.xy = [rear, front]

    def update(self, front: tuple[float, float]) -> tuple[float, float, float, float]:
        last = self.xy[-1]
        d = math.hypot(front[0] - last[0], front[1] - last[1])
        if d > 1e-6:
            self.s.append(self.s[-1] + d)
            self.xy.append(front)
        s_rear = self.s[-1] - EGO_LENGTH_M
        j = bisect.bisect_left(self.s, s_rear)
        j = min(max(j, 1), len(self.s) - 1)
        s0, s1 = self.s[j - 1], self.s[j]
        w = 0.0 if s1 == s0 else (s_rear - s0) / (s1 - s0)
        (x0, y0), (x1, y1) = self.xy[j - 1], self.xy[j]
        rx, ry = x0 + w * (x1 - x0), y0 + w * (y1 - y0)
        fx, fy = self.xy[-1]
        if len(self.s) > 4000:  # keep memory flat on long runs
            del self.s[:2000], self.xy[:2000]
        return (fx + rx) / 2, (fy + ry) / 2, math.atan2(fy - ry, fx - rx), self.s[-1]


class _LaneDirections:
    """Direction of a lane at a position, to keep drawn vehicles aligned with their lane.

    SUMO's vehicle angle follows the lateral speed of a lane change; a car that slows down
    mid-change then points across the road. We draw the lane's direction plus that offset,
    capped at what LAT_FACTOR allows (atan 0.1 = 5.7 deg)."""

    MAX_OFFSET = math.atan(LAT_FACTOR)

    def __init__(self, traci):
        self.traci = traci
        self.cache: dict[str, tuple[list[float], list[float], float]] = {}

    def curved(self, lane_id: str, pos: float, span_m: float = 5.0) -> bool:
        """Whether the lane bends (more than 2 deg over +-span_m) at pos."""
        a = self.heading(lane_id, max(0.0, pos - span_m), math.nan)
        b = self.heading(lane_id, pos + span_m, math.nan)
        return abs((b - a + math.pi) % (2 * math.pi) - math.pi) > math.radians(2.0)

    def heading(self, lane_id: str, pos: float, sumo_heading: float) -> float:
        """Lane direction at pos plus SUMO's offset from it, capped (nan: the lane's own)."""
        if not lane_id:
            return sumo_heading
        entry = self.cache.get(lane_id)
        if entry is None:
            shape = [tuple(p) for p in self.traci.lane.getShape(lane_id)]
            cum = [0.0]
            for (x0, y0), (x1, y1) in zip(shape[:-1], shape[1:], strict=True):
                cum.append(cum[-1] + math.hypot(x1 - x0, y1 - y0))
            length = self.traci.lane.getLength(lane_id)
            dirs = [math.atan2(y1 - y0, x1 - x0)
                    for (x0, y0), (x1, y1) in zip(shape[:-1], shape[1:], strict=True)]
            entry = self.cache[lane_id] = (cum, dirs, cum[-1] / length if length > 0 else 1.0)
        cum, dirs, factor = entry
        if not dirs:
            return sumo_heading
        j = min(max(bisect.bisect_left(cum, pos * factor), 1), len(dirs))
        lane_h = dirs[j - 1]
        if math.isnan(sumo_heading):
            return lane_h
        off = (sumo_heading - lane_h + math.pi) % (2 * math.pi) - math.pi
        return lane_h + max(-self.MAX_OFFSET, min(self.MAX_OFFSET, off))


def _child_main(conn, cfg: TrafficConfig) -> None:
    try:
        import libsumo as traci

        traci.start(_sumo_args(cfg))
        try:
            _simulate(traci, conn, cfg)
        finally:
            traci.close()
    except EdgetrajError as e:
        conn.send(("error", str(e)))
    except Exception as e:  # libsumo raises its own types; the parent shows one line
        conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        conn.close()


def _insert_osm_ego(traci, cfg: TrafficConfig, rng) -> None:
    targets = cfg.ego_targets
    for start in targets[:30]:
        for _ in range(10):
            goal = targets[int(rng.integers(len(targets)))]
            if goal == start:
                continue
            r = traci.simulation.findRoute(start, goal, vType="ego_t")
            if len(r.edges) >= 2:
                traci.route.add("ego_route", list(r.edges))
                traci.vehicle.add(EGO_ID, "ego_route", typeID="ego_t", depart="now",
                                  departLane="best", departPos="base", departSpeed="0")
                return
    raise EdgetrajError("--osm: found no route for the ego (the network has no connected "
                        "roads of useful length)")


def _retarget_osm_ego(traci, cfg: TrafficConfig, rng) -> None:
    """Before the ego reaches the end of its route, send it on somewhere else."""
    route = traci.vehicle.getRoute(EGO_ID)
    idx = traci.vehicle.getRouteIndex(EGO_ID)
    if idx < len(route) - 2:
        return
    targets = cfg.ego_targets
    for _ in range(40):
        goal = targets[int(rng.integers(len(targets)))]
        if goal in route[idx:]:
            continue
        try:
            traci.vehicle.changeTarget(EGO_ID, goal)
            return
        except traci.TraCIException:
            continue


STUCK_S = 90.0


def _clear_gridlock(traci) -> int:
    """OSM: take out cars that have waited STUCK_S (never the ego).

    Imported networks can lock up (cars waiting for each other round a small loop); with
    teleports off nothing would ever move again. A stuck car leaves the scene, it does not
    jump."""
    n = 0
    for vid in traci.vehicle.getIDList():
        if vid != EGO_ID and traci.vehicle.getWaitingTime(vid) > STUCK_S:
            traci.vehicle.remove(vid)
            n += 1
    return n


def _simulate(traci, conn, cfg: TrafficConfig) -> None:
    rng = np.random.default_rng(cfg.seed + 7919)
    vtype_kind = dict(KIND)
    if cfg.osm:
        while traci.simulation.getTime() < cfg.warmup_s:
            traci.simulationStep()
        _insert_osm_ego(traci, cfg, rng)
    deadline = cfg.warmup_s + 300.0
    teleports = collisions = 0
    while EGO_ID not in traci.vehicle.getIDList():
        traci.simulationStep()
        teleports += traci.simulation.getStartingTeleportNumber()
        if traci.simulation.getTime() > deadline:
            raise EdgetrajError("the ego could not be inserted (its start is blocked)")
    lanes = _LaneDirections(traci)
    ego_path = _EgoPath(traci.vehicle.getPosition(EGO_ID), traci.vehicle.getAngle(EGO_ID))
    n_steps = (cfg.frames - 1) * cfg.steps_per_frame + 1
    tr = {k: np.zeros(n_steps) for k in ("t", "x", "y", "heading", "s", "speed_sumo")}
    chunk: list[Frame] = []
    prev_order: dict[str, list[str]] = {}
    prev_lane: dict[str, tuple[str, int]] = {}
    lane_changes = bend_lane_changes = removed = departed = 0
    last_change: dict[str, float] = {}
    bend_change_pos: list[tuple] = []
    passes: list[dict] = []
    for k in range(n_steps):
        if k:
            traci.simulationStep()
            teleports += traci.simulation.getStartingTeleportNumber()
            collisions += traci.simulation.getCollidingVehiclesNumber()
            departed += traci.simulation.getDepartedNumber()
        try:
            front = traci.vehicle.getPosition(EGO_ID)
        except traci.TraCIException:
            raise EdgetrajError(f"the ego left the simulation after {k * STEP_S:.1f} s "
                                "(its route ended); the network must let it drive on") from None
        if cfg.osm and k % 10 == 0:
            _retarget_osm_ego(traci, cfg, rng)
        if cfg.osm and k % 100 == 0:
            removed += _clear_gridlock(traci)
        cx, cy, heading, s = ego_path.update(front)
        t = traci.simulation.getTime()
        tr["t"][k], tr["x"][k], tr["y"][k], tr["heading"][k], tr["s"][k] = t, cx, cy, heading, s
        tr["speed_sumo"][k] = v_ego = traci.vehicle.getSpeed(EGO_ID)
        # A car cannot move sideways faster than its speed allows (SUMO's continuous lane
        # change keeps a fixed lateral speed even while the car slows to a crawl): cap the
        # ego's lateral speed at LAT_FACTOR x its speed, so its path and body stay aligned.
        traci.vehicle.setMaxSpeedLat(EGO_ID, max(0.02, LAT_FACTOR * v_ego))
        if k % cfg.steps_per_frame:
            continue
        # ---- a recorded frame: read everything the camera and the tags need
        vehicles, vids = [], []
        lanes_now: dict[str, list[tuple[float, str, int]]] = {}
        for vid in traci.vehicle.getIDList():
            road = traci.vehicle.getRoadID(vid)
            lane_idx = traci.vehicle.getLaneIndex(vid)
            if road and not road.startswith(":"):
                lanes_now.setdefault(road, []).append(
                    (traci.vehicle.getLanePosition(vid), vid, lane_idx))
                last = prev_lane.get(vid)
                if last is not None and last[0] == road and last[1] != lane_idx:
                    lane_changes += 1
                    last_change[vid] = t
                    pos = traci.vehicle.getLanePosition(vid)
                    lane_id = traci.vehicle.getLaneID(vid)
                    if road in cfg.bend_edges and lanes.curved(lane_id, pos):
                        bend_lane_changes += 1
                        bend_change_pos.append((vid, t, road, round(pos, 1)))
                prev_lane[vid] = (road, lane_idx)
            if vid == EGO_ID:
                continue
            fx, fy = traci.vehicle.getPosition(vid)
            if math.hypot(fx - cx, fy - cy) > VIEW_RADIUS_M:
                continue
            length = traci.vehicle.getLength(vid)
            h = lanes.heading(traci.vehicle.getLaneID(vid), traci.vehicle.getLanePosition(vid),
                              math.radians(90.0 - traci.vehicle.getAngle(vid)))
            kind = vtype_kind.get(traci.vehicle.getTypeID(vid), -1)
            braking = 1.0 if traci.vehicle.getSignals(vid) & 8 else 0.0
            vehicles.append((fx - 0.5 * length * math.cos(h), fy - 0.5 * length * math.sin(h), h,
                             length, traci.vehicle.getWidth(vid), traci.vehicle.getHeight(vid),
                             traci.vehicle.getSpeed(vid), braking, kind))
            vids.append(vid)
        for p in _passes(prev_order, lanes_now, t):
            # did the passer change lanes for it (within the last 30 s)?
            p["passer_changed_lane_s_ago"] = (round(t - last_change[p["passer"]], 1)
                                              if p["passer"] in last_change else None)
            passes.append(p)
        prev_order = {road: [v for _, v, _ in sorted(vs)] for road, vs in lanes_now.items()}
        prev_lane = {v: prev_lane[v] for road in lanes_now for _, v, _ in lanes_now[road]}
        persons, pids = [], []
        for pid in traci.person.getIDList():
            px, py = traci.person.getPosition(pid)
            if math.hypot(px - cx, py - cy) > VIEW_RADIUS_M:
                continue
            on_crossing = 1.0 if _CROSSING.match(traci.person.getRoadID(pid)) else 0.0
            persons.append((px, py, math.radians(90.0 - traci.person.getAngle(pid)), on_crossing))
            pids.append(pid)
        leader = traci.vehicle.getLeader(EGO_ID, 60.0)
        gap = leader[1] if leader and leader[0] else math.inf
        chunk.append(Frame(
            step=k, time_s=t, ego=np.array([cx, cy, heading, tr["speed_sumo"][k]]),
            leader_gap_m=float(gap),
            vehicles=np.array(vehicles, dtype=np.float64).reshape(-1, 9), vehicle_ids=vids,
            persons=np.array(persons, dtype=np.float64).reshape(-1, 4), person_ids=pids))
        if len(chunk) >= 20:
            conn.send(("frames", chunk))
            chunk = []
    if chunk:
        conn.send(("frames", chunk))
    summary = {
        "teleports": int(teleports), "collisions": int(collisions),
        "lane_changes": int(lane_changes), "lane_changes_on_bends": int(bend_lane_changes),
        "bend_lane_change_events": bend_change_pos[:50],
        "passes": len(passes), "removed_stuck_vehicles": int(removed),
        "ego_passes": sum(1 for p in passes if EGO_ID in (p["passer"], p["passed"])),
        "pass_events": passes[:200],
        "vehicles_departed_while_recording": int(departed),
        "end_time_s": float(traci.simulation.getTime()),
    }
    conn.send(("done", (tr, summary)))


def _passes(prev_order: dict[str, list[str]], lanes_now: dict, t: float) -> list[dict]:
    """Vehicles that passed another on the same edge since the last frame, on another lane.

    A pass is a change of order along the edge between two vehicles present on it in both
    frames that are on different lanes now (so neither drove through the other)."""
    out = []
    for road, vs in lanes_now.items():
        before = prev_order.get(road)
        if not before or len(vs) < 2:
            continue
        rank_before = {v: i for i, v in enumerate(before)}
        now = sorted(vs)
        lane = {v: li for _, v, li in now}
        pos = {v: p for p, v, _ in now}
        common = [v for _, v, _ in now if v in rank_before]
        if [v for v in before if v in lane] == common:
            continue  # nobody changed places (the usual case)
        for i, a in enumerate(common):
            for b in common[i + 1:]:
                # a is behind b now; if a was ahead before, b passed a
                if rank_before[a] > rank_before[b] and lane[a] != lane[b] \
                        and pos[b] - pos[a] > 0.5:
                    out.append({"t": t, "edge": road, "passer": b, "passed": a,
                                "passer_lane": lane[b], "passed_lane": lane[a]})
    return out
