"""What SUMO is asked to simulate: vehicle types, the ego, and flows of vehicles and people.

`write_demand` writes one SUMO routes file for a network and a level: vehicle flows (SUMO
draws the arrivals with its seed), pedestrians one by one (drawn here with the seed), and the
ego. On the shipped ring the routes are fixed laps between the side roads; on an imported OSM
network they are random pairs of roads and footways.
"""

from __future__ import annotations

import xml.sax.saxutils as su
from pathlib import Path

import numpy as np

from edgetraj.sim.levels import Level
from edgetraj.sim.network import RING_CCW, NetworkInfo, drivable_edges

EGO_ID = "ego"
EGO_LENGTH_M = 4.7
EGO_WIDTH_M = 1.9
EGO_HEIGHT_M = 1.5
LAT_FACTOR = 0.1  # sideways speed <= 0.1 x forward speed: at most 5.7 deg off the lane

# Vehicle types: (id, vClass, length, width, height, speedFactor, colour). The speed limit is
# 30 km/h; speedFactor > 1 drives above it (these overtake the ego), the vans and buses below.
VTYPES = (
    ("car", "passenger", 4.5, 1.8, 1.5, "normc(1.0,0.08,0.85,1.1)", "0.75,0.75,0.78"),
    ("fast", "passenger", 4.4, 1.8, 1.4, "normc(1.3,0.05,1.2,1.4)", "0.80,0.10,0.10"),
    ("van", "delivery", 6.0, 2.1, 2.5, "normc(0.55,0.05,0.45,0.65)", "0.95,0.95,0.95"),
    ("bus", "bus", 11.0, 2.5, 3.1, "normc(0.7,0.05,0.6,0.8)", "0.95,0.75,0.10"),
)
KIND = {name: i for i, (name, *_r) in enumerate(VTYPES)}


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
    """OSM: candidate edges for the ego (long enough to insert on), sorted for determinism;
    only edges of the largest strongly connected part of the road network, so that from
    wherever the ego is sent it can always be sent on (any route between two edges of that
    part stays in it): an imported map has roads that end at its border, and an ego routed
    into one left the simulation."""
    core = _strongly_connected_core(drivable_edges(net))
    edges = [e for e in drivable_edges(net) if e.getLength() > EGO_LENGTH_M + 2
             and e.getID() in core]
    return [e.getID() for e in sorted(edges, key=lambda e: (-e.getLength(), e.getID()))]


def _passenger_successors(edge) -> list[str]:
    return sorted(to.getID() for to, conns in edge.getOutgoing().items()
                  if any(c.getFromLane().allows("passenger") and c.getToLane().allows("passenger")
                         for c in conns))


def _strongly_connected_core(edges) -> set[str]:
    """The ids of the largest strongly connected set of `edges` (Kosaraju, iterative: an
    imported city has thousands of edges, deeper than Python's recursion limit)."""
    ids = {e.getID() for e in edges}
    succ = {e.getID(): [t for t in _passenger_successors(e) if t in ids] for e in edges}
    pred: dict[str, list[str]] = {i: [] for i in ids}
    for a, outs in succ.items():
        for b in outs:
            pred[b].append(a)
    order, seen = [], set()
    for start in sorted(ids):  # first pass: finishing order on the graph
        if start in seen:
            continue
        seen.add(start)
        stack = [(start, iter(succ[start]))]
        while stack:
            node, it = stack[-1]
            nxt = next((n for n in it if n not in seen), None)
            if nxt is None:
                order.append(node)
                stack.pop()
            else:
                seen.add(nxt)
                stack.append((nxt, iter(succ[nxt])))
    best, assigned = set(), set()
    for start in reversed(order):  # second pass, on the reversed graph
        if start in assigned:
            continue
        part, todo = set(), [start]
        assigned.add(start)
        while todo:
            node = todo.pop()
            part.add(node)
            for n in pred[node]:
                if n not in assigned:
                    assigned.add(n)
                    todo.append(n)
        if len(part) > len(best):
            best = part
    return best
