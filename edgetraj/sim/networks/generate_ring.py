"""Writes ring.nod.xml / ring.edg.xml / ring.con.xml, the netconvert inputs of the `ring` network.

Run once by hand (`python -m edgetraj.sim.networks.generate_ring`) when the geometry changes;
the XML it writes is shipped with the package and is what `network.build_network` converts.
A script and not hand-written XML because the bends are arcs sampled every few degrees.

The ring is a rounded rectangle, 240 m x 120 m between the corner centres (bend radius 30 m),
drawn as the line between the two directions (x east, y north, metres). Each direction has a
2.5 m sidewalk (lane 0) and two 3.2 m lanes (1 = right, 2 = left, where overtaking happens).
Speed limit 30 km/h. On each long side: a mid-block zebra crossing (pedestrians have priority)
and a T-junction with a short side road (one lane each way, sidewalks, a zebra across it).

Each end of the ring (straight 45 m, bend, the 60 m short side, bend, straight 45 m) is ONE
edge on which lane changes are forbidden. SUMO gives all lanes of an edge one length, so on a
bend the outer lane's cars move faster in space than the inner lane's and a lane change there
makes a car jump along the road. A lane change started just before the bend would finish on
it, and junction-internal lanes between two edges allow changes: hence one edge, with 45 m of
straight road before each bend.
"""

from __future__ import annotations

import math
from pathlib import Path

HERE = Path(__file__).resolve().parent
SPEED = 30 / 3.6
LANE_W = 3.2
SIDEWALK_W = 2.5
CORNER_R = 30.0       # radius of the ring's centre line at the bends

NODES = {
    "S0a": (45, 0), "SZ": (70, 0), "SJ": (150, 0), "S1a": (195, 0),
    "N0a": (195, 120), "NZ": (170, 120), "NJ": (80, 120), "N1a": (45, 120),
    "SD": (150, -50), "ND": (80, 170),
}
# Ring edges in the counter-clockwise direction: id, from, to, way points in between given as
# (point, centre of the arc that ends there or None for a straight piece).
RING = [
    ("s0", "S0a", "SZ", []), ("s1", "SZ", "SJ", []), ("s2", "SJ", "S1a", []),
    ("east", "S1a", "N0a", [((240, 0), None), ((270, 30), (240, 30)), ((270, 90), None),
                            ((240, 120), (240, 90))]),
    ("n0", "N0a", "NZ", []), ("n1", "NZ", "NJ", []), ("n2", "NJ", "N1a", []),
    ("west", "N1a", "S0a", [((0, 120), None), ((-30, 90), (0, 90)), ((-30, 30), None),
                            ((0, 0), (0, 30))]),
]
NO_CHANGE = {"east", "west"}
SIDE = [("sd_in", "SD", "SJ"), ("sd_out", "SJ", "SD"), ("nd_in", "ND", "NJ"),
        ("nd_out", "NJ", "ND")]


def arc(a, b, centre, step_deg=5.0):
    """Points on the circle about `centre` from a to b (the shorter way), a excluded."""
    cx, cy = centre
    a0 = math.atan2(a[1] - cy, a[0] - cx)
    a1 = math.atan2(b[1] - cy, b[0] - cx)
    d = (a1 - a0 + math.pi) % (2 * math.pi) - math.pi
    n = max(2, int(abs(math.degrees(d)) / step_deg))
    r = math.hypot(a[0] - cx, a[1] - cy)
    return [(cx + r * math.cos(a0 + d * i / n), cy + r * math.sin(a0 + d * i / n))
            for i in range(1, n + 1)]


def lanes(no_change: bool, n: int) -> str:
    # Only the classes listed may change lanes; "ignoring" would be the empty set, which
    # netconvert reads as "no restriction", so we name a class no vehicle here has.
    ch = ' changeLeft="emergency" changeRight="emergency"' if no_change else ""
    out = [f'        <lane index="0" allow="pedestrian" width="{SIDEWALK_W}"/>']
    out += [f'        <lane index="{i}" disallow="pedestrian" width="{LANE_W}"{ch}/>'
            for i in range(1, n + 1)]
    return "\n".join(out)


def path(fr, to, way) -> tuple[list[tuple[float, float]], float]:
    """Shape from node fr to node to (counter-clockwise) and its length along the middle of
    the vehicle lanes."""
    pts, length, last = [NODES[fr]], 0.0, NODES[fr]
    for p, centre in list(way) + [(NODES[to], None)]:
        if centre is None:
            length += math.hypot(p[0] - last[0], p[1] - last[1])
            pts.append(p)
        else:
            pts += arc(last, p, centre)
            length += (CORNER_R + LANE_W) * math.pi / 2  # counter-clockwise: lanes outside
        last = p
    return pts, length


def edge(eid, fr, to, n, priority, way=(), reverse=False):
    attrs = (f'id="{eid}" from="{fr}" to="{to}" priority="{priority}" numLanes="{n + 1}" '
             f'speed="{SPEED:.4f}"')
    if way:
        pts, length = path(to, fr, way) if reverse else path(fr, to, way)
        if reverse:
            # the same road driven clockwise: lanes lie inside the centre line
            pts = pts[::-1]
            length -= sum(2 * LANE_W * math.pi / 2 for _, c in way if c is not None)
        shape = " ".join(f"{x:.3f},{y:.3f}" for x, y in pts)
        # One length for all lanes: measured halfway across the vehicle lanes, so that
        # neither lane's cars move much faster or slower in space than their speed says.
        attrs += f' shape="{shape}" length="{length:.3f}"'
    return f"    <edge {attrs}>\n{lanes(eid.lstrip('-') in NO_CHANGE, n)}\n    </edge>"


def main() -> None:
    nod = ['<nodes>']
    for nid, (x, y) in NODES.items():
        t = "dead_end" if nid in ("SD", "ND") else "priority"
        nod.append(f'    <node id="{nid}" x="{x}" y="{y}" type="{t}"/>')
    nod.append("</nodes>")
    edg = ["<edges>"]
    for eid, fr, to, way in RING:
        edg.append(edge(eid, fr, to, 2, 3, way))
        edg.append(edge("-" + eid, to, fr, 2, 3, way, reverse=True))
    for eid, fr, to in SIDE:
        edg.append(edge(eid, fr, to, 1, 1))
    edg.append("</edges>")
    # Zebras declared explicitly with priority="true": guessed crossings give pedestrians no
    # priority at unsignalised nodes.
    con = ["<connections>",
           '    <crossing node="SZ" edges="s0 -s0" priority="true" width="4"/>',
           '    <crossing node="NZ" edges="n0 -n0" priority="true" width="4"/>',
           '    <crossing node="SJ" edges="sd_in sd_out" priority="true" width="4"/>',
           '    <crossing node="NJ" edges="nd_in nd_out" priority="true" width="4"/>',
           "</connections>"]
    for name, lines in (("nod", nod), ("edg", edg), ("con", con)):
        (HERE / f"ring.{name}.xml").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
