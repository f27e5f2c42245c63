"""The libsumo run: step the simulation and read the state of the world at every frame.

SUMO does all behaviour (car following, lane changes, yielding at zebras, pedestrians); this
module steps the simulation and reads state (the demand is demand.py's). libsumo allows one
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
from dataclasses import dataclass, field

import numpy as np

from edgetraj.errors import EdgetrajError
from edgetraj.sim.demand import EGO_ID, EGO_LENGTH_M, KIND, LAT_FACTOR

STEP_S = 0.1
VIEW_RADIUS_M = 35.0   # actors further than this from the ego are not in the camera's view
_CROSSING_EDGE = re.compile(r'<edge id="([^"]+)" function="crossing" crossingEdges="([^"]*)"')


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
    persons: np.ndarray            # (M, 4) x, y, heading, on a crossing of the ego's route
    #                                (1: on a crossing over the ego's current or next edges)
    person_ids: list[str]
    # (K, 5) stop lines of signalised lanes in view: x, y, heading, lane width, state
    # (0 red, 1 yellow, 2 green); empty on networks without traffic lights (the ring)
    signals: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))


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


def _retarget_osm_ego(traci, cfg: TrafficConfig, rng, force: bool = False) -> None:
    """Before the ego reaches the end of its route (or, with `force`, now), send it on
    somewhere else."""
    route = traci.vehicle.getRoute(EGO_ID)
    idx = traci.vehicle.getRouteIndex(EGO_ID)
    if idx < len(route) - 2 and not force:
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


class _Signals:
    """Traffic lights: where each signalised lane ends (its stop line) and its colour now."""

    STATE = {"r": 0.0, "R": 0.0, "s": 0.0, "u": 1.0, "y": 1.0, "Y": 1.0, "g": 2.0, "G": 2.0}

    def __init__(self, traci):
        self.traci = traci
        self.lanes: dict[str, list[tuple[str, list[int], float, float, float, float]]] = {}
        for tls in traci.trafficlight.getIDList():
            by_lane: dict[str, list[int]] = {}
            for i, links in enumerate(traci.trafficlight.getControlledLinks(tls)):
                for link in links:
                    if link and link[0] and not link[0].startswith(":"):
                        by_lane.setdefault(link[0], []).append(i)
            rows = []
            for lane, idx in sorted(by_lane.items()):
                shape = traci.lane.getShape(lane)
                (x0, y0), (x1, y1) = shape[-2], shape[-1]
                rows.append((lane, idx, x1, y1, math.atan2(y1 - y0, x1 - x0),
                             traci.lane.getWidth(lane)))
            self.lanes[tls] = rows

    def state_near(self, cx: float, cy: float) -> np.ndarray:
        out = []
        for tls, rows in self.lanes.items():
            near = [r for r in rows if math.hypot(r[2] - cx, r[3] - cy) < VIEW_RADIUS_M]
            if not near:
                continue
            state = self.traci.trafficlight.getRedYellowGreenState(tls)
            for _lane, idx, x, y, h, w in near:
                # a lane is as open as its most open link (a green right turn on a red lane)
                out.append((x, y, h, w, max(self.STATE.get(state[i], 0.0) for i in idx)))
        return np.array(out, dtype=np.float64).reshape(-1, 5)


def _crossings(net_file: str) -> dict[str, frozenset[str]]:
    """Pedestrian crossing edge -> the road edges it crosses (from the .net.xml)."""
    with open(net_file, encoding="utf-8") as f:
        text = f.read()
    return {cid: frozenset(edges.split()) for cid, edges in _CROSSING_EDGE.findall(text)}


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


# OSM: the ego standing this long with no reason to (a red light or a pedestrian ahead) is
# in a jam it cannot leave by itself; standing EGO_REASON_MAX_S is a jam whatever the reason
# (no light stays red that long: an imported signal whose green never comes for its lane, or
# a blocked junction behind the light); past EGO_JAM_GIVE_UP_S despite clearing, the run stops.
EGO_JAM_S = 20.0
EGO_REASON_MAX_S = 90.0
EGO_JAM_GIVE_UP_S = 180.0


def _reason_to_stand(traci, crossings: dict[str, frozenset[str]]) -> bool:
    """A red or yellow light within 50 m ahead, or a person on a crossing over the ego's
    current or next two edges: standing is traffic, not a jam."""
    for _tls, _idx, dist, state in traci.vehicle.getNextTLS(EGO_ID)[:1]:
        if dist < 50.0 and state in "rRyYu":
            return True
    route, i = traci.vehicle.getRoute(EGO_ID), traci.vehicle.getRouteIndex(EGO_ID)
    ahead = set(route[max(i, 0):i + 3])
    return any(not crossings.get(traci.person.getRoadID(p), frozenset()).isdisjoint(ahead)
               for p in traci.person.getIDList())


def _unjam_ego(traci, cfg: TrafficConfig, rng, crossings, counts: _Counts) -> None:
    """OSM: an ego standing EGO_JAM_S with no reason waits in a jam (cars waiting for each
    other, a queue at a road that leads nowhere). Take out the queue ahead of it that waits as
    long, and the long-waiting cars at the junction it is stuck at, and send it elsewhere; a
    jam that outlasts that stops the run with one line rather than record a still frame."""
    wait = traci.vehicle.getWaitingTime(EGO_ID)
    if wait < EGO_JAM_S or (wait < EGO_REASON_MAX_S and _reason_to_stand(traci, crossings)):
        return
    if wait > EGO_JAM_GIVE_UP_S:
        raise EdgetrajError(
            f"simulation: the ego has stood {wait:.0f} s in a jam it cannot leave (edge "
            f"{traci.vehicle.getRoadID(EGO_ID)}, t = {traci.simulation.getTime():.0f} s) after "
            f"{counts.jams} clearing attempts; try another --seed or map")
    queue, v = [], EGO_ID
    for _ in range(20):
        lead = traci.vehicle.getLeader(v, 100.0)
        if not lead or not lead[0] or lead[0] in queue or lead[0] == EGO_ID:
            break
        v = lead[0]
        queue.append(v)
    ex, ey = traci.vehicle.getPosition(EGO_ID)
    near = [u for u in traci.vehicle.getIDList() if u != EGO_ID and u not in queue
            and math.dist(traci.vehicle.getPosition(u), (ex, ey)) < 30.0]
    for u in queue + near:
        if traci.vehicle.getWaitingTime(u) >= EGO_JAM_S:
            traci.vehicle.remove(u)
            counts.jam_removed += 1
    _retarget_osm_ego(traci, cfg, rng, force=True)
    counts.jams += 1


def _simulate(traci, conn, cfg: TrafficConfig) -> None:
    """Step SUMO from the ego's insertion for the recording's duration; send the recorded
    frames in chunks of 20, then ("done", (the ego's 0.1 s trace, the run's counters))."""
    rng = np.random.default_rng(cfg.seed + 7919)
    counts = _Counts(teleports=_insert_ego(traci, cfg, rng))
    lanes = _LaneDirections(traci)
    crossings = _crossings(cfg.net_file)
    signals = _Signals(traci)
    watch = _LaneWatch(lanes, cfg.bend_edges)
    ego_path = _EgoPath(traci.vehicle.getPosition(EGO_ID), traci.vehicle.getAngle(EGO_ID))
    n_steps = (cfg.frames - 1) * cfg.steps_per_frame + 1
    tr = {k: np.zeros(n_steps) for k in ("t", "x", "y", "heading", "s", "speed_sumo")}
    chunk: list[Frame] = []
    for k in range(n_steps):
        t, cx, cy, heading = _ego_step(traci, cfg, rng, k, ego_path, tr, counts)
        if cfg.osm and k % 10 == 0:
            _unjam_ego(traci, cfg, rng, crossings, counts)
        if k % cfg.steps_per_frame:
            continue
        vehicles, vids = _read_vehicles(traci, lanes, watch, cx, cy, t)
        persons, pids = _read_persons(traci, crossings, cx, cy)
        leader = traci.vehicle.getLeader(EGO_ID, 60.0)
        gap = leader[1] if leader and leader[0] else math.inf
        chunk.append(Frame(
            step=k, time_s=t, ego=np.array([cx, cy, heading, tr["speed_sumo"][k]]),
            leader_gap_m=float(gap), vehicles=vehicles, vehicle_ids=vids, persons=persons,
            person_ids=pids, signals=signals.state_near(cx, cy)))
        if len(chunk) >= 20:
            conn.send(("frames", chunk))
            chunk = []
    if chunk:
        conn.send(("frames", chunk))
    passes = watch.passes
    summary = {
        "teleports": int(counts.teleports), "collisions": int(counts.collisions),
        "lane_changes": int(watch.lane_changes), "lane_changes_on_bends": int(watch.bend_lane_changes),
        "bend_lane_change_events": watch.bend_change_events[:50],
        "passes": len(passes), "removed_stuck_vehicles": int(counts.removed),
        "ego_jams_cleared": int(counts.jams), "jam_vehicles_removed": int(counts.jam_removed),
        "ego_passes": sum(1 for p in passes if EGO_ID in (p["passer"], p["passed"])),
        "pass_events": passes[:200],
        "vehicles_departed_while_recording": int(counts.departed),
        "end_time_s": float(traci.simulation.getTime()),
    }
    conn.send(("done", (tr, summary)))


@dataclass
class _Counts:
    """What the run counts step by step (simulation.json's "traffic")."""

    teleports: int = 0
    collisions: int = 0
    departed: int = 0  # vehicles departed while recording
    removed: int = 0   # OSM: stuck vehicles taken out (_clear_gridlock)
    jams: int = 0      # OSM: times the ego stood in a jam and it was cleared (_unjam_ego)
    jam_removed: int = 0  # vehicles taken out of those jams


def _insert_ego(traci, cfg: TrafficConfig, rng) -> int:
    """Step until the ego is in the simulation (OSM: warm up, then give it a route); the
    teleports counted meanwhile."""
    if cfg.osm:
        while traci.simulation.getTime() < cfg.warmup_s:
            traci.simulationStep()
        _insert_osm_ego(traci, cfg, rng)
    deadline = cfg.warmup_s + 300.0
    teleports = 0
    while EGO_ID not in traci.vehicle.getIDList():
        traci.simulationStep()
        teleports += traci.simulation.getStartingTeleportNumber()
        if traci.simulation.getTime() > deadline:
            raise EdgetrajError("the ego could not be inserted (its start is blocked)")
    return teleports


def _ego_step(traci, cfg: TrafficConfig, rng, k: int, ego_path: _EgoPath, tr: dict,
              counts: _Counts) -> tuple[float, float, float, float]:
    """Step k (0: the ego's insertion, not stepped again): advance SUMO, keep the ego on its
    way (OSM) and write its pose and speed into the trace `tr` at k; (time, centre x, y,
    heading)."""
    if k:
        traci.simulationStep()
        counts.teleports += traci.simulation.getStartingTeleportNumber()
        counts.collisions += traci.simulation.getCollidingVehiclesNumber()
        counts.departed += traci.simulation.getDepartedNumber()
    try:
        front = traci.vehicle.getPosition(EGO_ID)
    except traci.TraCIException:
        raise EdgetrajError(f"the ego left the simulation after {k * STEP_S:.1f} s "
                            "(its route ended); the network must let it drive on") from None
    if cfg.osm and k % 10 == 0:
        _retarget_osm_ego(traci, cfg, rng)
    if cfg.osm and k % 100 == 0:
        counts.removed += _clear_gridlock(traci)
    cx, cy, heading, s = ego_path.update(front)
    t = traci.simulation.getTime()
    tr["t"][k], tr["x"][k], tr["y"][k], tr["heading"][k], tr["s"][k] = t, cx, cy, heading, s
    tr["speed_sumo"][k] = v_ego = traci.vehicle.getSpeed(EGO_ID)
    # A car cannot move sideways faster than its speed allows (SUMO's continuous lane
    # change keeps a fixed lateral speed even while the car slows to a crawl): cap the
    # ego's lateral speed at LAT_FACTOR x its speed, so its path and body stay aligned.
    traci.vehicle.setMaxSpeedLat(EGO_ID, max(0.02, LAT_FACTOR * v_ego))
    return t, cx, cy, heading


class _LaneWatch:
    """Lane changes and passes, from the vehicles' edges and lanes at each recorded frame."""

    def __init__(self, lanes: _LaneDirections, bend_edges: tuple[str, ...]):
        self.lanes, self.bend_edges = lanes, bend_edges
        self.prev_order: dict[str, list[str]] = {}       # edge -> vehicle ids, back to front
        self.prev_lane: dict[str, tuple[str, int]] = {}  # vehicle -> (edge, lane index)
        self.last_change: dict[str, float] = {}          # vehicle -> time of its last change
        self.lane_changes = self.bend_lane_changes = 0
        self.bend_change_events: list[tuple] = []
        self.passes: list[dict] = []

    def seen(self, traci, vid: str, road: str, lane_idx: int, t: float) -> None:
        """Vehicle `vid` is on lane `lane_idx` of normal edge `road` at time t."""
        last = self.prev_lane.get(vid)
        if last is not None and last[0] == road and last[1] != lane_idx:
            self.lane_changes += 1
            self.last_change[vid] = t
            pos = traci.vehicle.getLanePosition(vid)
            lane_id = traci.vehicle.getLaneID(vid)
            if road in self.bend_edges and self.lanes.curved(lane_id, pos):
                self.bend_lane_changes += 1
                self.bend_change_events.append((vid, t, road, round(pos, 1)))
        self.prev_lane[vid] = (road, lane_idx)

    def end_frame(self, lanes_now: dict[str, list[tuple[float, str, int]]], t: float) -> None:
        """The frame's vehicles per edge, (lane position, id, lane index): count the passes
        since the last frame and remember where everyone is."""
        for p in _passes(self.prev_order, lanes_now, t):
            # did the passer change lanes for it (within the last 30 s)?
            p["passer_changed_lane_s_ago"] = (round(t - self.last_change[p["passer"]], 1)
                                              if p["passer"] in self.last_change else None)
            self.passes.append(p)
        self.prev_order = {road: [v for _, v, _ in sorted(vs)] for road, vs in lanes_now.items()}
        self.prev_lane = {v: self.prev_lane[v] for road in lanes_now
                          for _, v, _ in lanes_now[road]}


def _read_vehicles(traci, lanes: _LaneDirections, watch: _LaneWatch, cx: float, cy: float,
                   t: float) -> tuple[np.ndarray, list[str]]:
    """The other vehicles within VIEW_RADIUS_M of the ego centre (cx, cy) as Frame.vehicles
    rows, and their ids; every vehicle's lane goes to `watch`."""
    vehicles, vids = [], []
    lanes_now: dict[str, list[tuple[float, str, int]]] = {}
    for vid in traci.vehicle.getIDList():
        road = traci.vehicle.getRoadID(vid)
        lane_idx = traci.vehicle.getLaneIndex(vid)
        if road and not road.startswith(":"):
            lanes_now.setdefault(road, []).append(
                (traci.vehicle.getLanePosition(vid), vid, lane_idx))
            watch.seen(traci, vid, road, lane_idx, t)
        if vid == EGO_ID:
            continue
        fx, fy = traci.vehicle.getPosition(vid)
        if math.hypot(fx - cx, fy - cy) > VIEW_RADIUS_M:
            continue
        length = traci.vehicle.getLength(vid)
        h = lanes.heading(traci.vehicle.getLaneID(vid), traci.vehicle.getLanePosition(vid),
                          math.radians(90.0 - traci.vehicle.getAngle(vid)))
        kind = KIND.get(traci.vehicle.getTypeID(vid), -1)
        braking = 1.0 if traci.vehicle.getSignals(vid) & 8 else 0.0
        vehicles.append((fx - 0.5 * length * math.cos(h), fy - 0.5 * length * math.sin(h), h,
                         length, traci.vehicle.getWidth(vid), traci.vehicle.getHeight(vid),
                         traci.vehicle.getSpeed(vid), braking, kind))
        vids.append(vid)
    watch.end_frame(lanes_now, t)
    return np.array(vehicles, dtype=np.float64).reshape(-1, 9), vids


def _read_persons(traci, crossings: dict[str, frozenset[str]], cx: float,
                  cy: float) -> tuple[np.ndarray, list[str]]:
    """The people within VIEW_RADIUS_M of the ego as Frame.persons rows, and their ids."""
    route = traci.vehicle.getRoute(EGO_ID)
    idx = traci.vehicle.getRouteIndex(EGO_ID)
    ego_next = set(route[max(idx, 0):idx + 3])  # the edge it is on and the next two
    persons, pids = [], []
    for pid in traci.person.getIDList():
        px, py = traci.person.getPosition(pid)
        if math.hypot(px - cx, py - cy) > VIEW_RADIUS_M:
            continue
        crossed = crossings.get(traci.person.getRoadID(pid))
        on_path = 1.0 if crossed and not crossed.isdisjoint(ego_next) else 0.0
        persons.append((px, py, math.radians(90.0 - traci.person.getAngle(pid)), on_path))
        pids.append(pid)
    return np.array(persons, dtype=np.float64).reshape(-1, 4), pids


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
