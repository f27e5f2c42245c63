"""Writes ring.nod.xml / ring.edg.xml / ring.con.xml, the netconvert inputs of the `ring` network.

Run once by hand (`python -m edgetraj.sim.networks.generate_ring`) when the geometry changes;
the XML it writes is shipped with the package and is what `network.build_network` converts.
A script and not hand-written XML because the bends are arcs sampled every few degrees.

The ring is a rounded rectangle, 240 m x 120 m between the corner centres, drawn as the line
between the two directions (x east, y north, metres). Each direction has a 2.5 m sidewalk
(lane 0) and two 3.2 m lanes (1 = right, 2 = left, where overtaking happens). Speed limit
30 km/h. On the two long sides: a mid-block zebra crossing (pedestrians have priority) and a
T-junction with a short side road (one lane each way, sidewalks, a zebra across it).
"""

from __future__ import annotations

import math
from pathlib import Path

HERE = Path(__file__).resolve().parent
SPEED = 30 / 3.6
LANE_W = 3.2
SIDEWALK_W = 2.5
CORNER_R = 30.0       # radius of the ring's centre line at the bends
LENGTH_X, LENGTH_Y = 240.0, 60.0

NODES = {
    "S0": (0, 0), "SZ": (70, 0), "SJ": (150, 0), "S1": (240, 0),
    "E0": (270, 30), "E1": (270, 90),
    "N0": (240, 120), "NZ": (170, 120), "NJ": (80, 120), "N1": (0, 120),
    "W0": (-30, 90), "W1": (-30, 30),
    "SD": (150, -50), "ND": (80, 170),
}
# ring edges in the counter-clockwise direction: id, from, to, bend centre (None = straight)
RING = [
    ("s0", "S0", "SZ", None), ("s1", "SZ", "SJ", None), ("s2", "SJ", "S1", None),
    ("c0", "S1", "E0", (240, 30)), ("e0", "E0", "E1", None), ("c1", "E1", "N0", (240, 90)),
    ("n0", "N0", "NZ", None), ("n1", "NZ", "NJ", None), ("n2", "NJ", "N1", None),
    ("c2", "N1", "W0", (0, 90)), ("w0", "W0", "W1", None), ("c3", "W1", "S0", (0, 30)),
]
SIDE = [("sd_in", "SD", "SJ"), ("sd_out", "SJ", "SD"), ("nd_in", "ND", "NJ"),
        ("nd_out", "NJ", "ND")]


def arc(a, b, centre, step_deg=5.0):
    """Points on the circle about `centre` from a to b (the shorter way)."""
    cx, cy = centre
    a0 = math.atan2(a[1] - cy, a[0] - cx)
    a1 = math.atan2(b[1] - cy, b[0] - cx)
    d = (a1 - a0 + math.pi) % (2 * math.pi) - math.pi
    n = max(2, int(abs(math.degrees(d)) / step_deg))
    r = math.hypot(a[0] - cx, a[1] - cy)
    return [(cx + r * math.cos(a0 + d * i / n), cy + r * math.sin(a0 + d * i / n))
            for i in range(n + 1)]


def lanes(bend: bool, n: int) -> str:
    # Lanes of one curved edge share one length, so a lane change on a bend makes the car jump
    # along the road: forbid lane changes there ("ignoring" is a class no vehicle has).
    ch = ' changeLeft="ignoring" changeRight="ignoring"' if bend else ""
    out = [f'        <lane index="0" allow="pedestrian" width="{SIDEWALK_W}"/>']
    out += [f'        <lane index="{i}" disallow="pedestrian" width="{LANE_W}"{ch}/>'
            for i in range(1, n + 1)]
    return "\n".join(out)


def edge(eid, fr, to, n, priority, centre=None, reverse=False):
    attrs = f'id="{eid}" from="{fr}" to="{to}" priority="{priority}" numLanes="{n + 1}" speed="{SPEED:.4f}"'
    if centre is not None:
        pts = arc(NODES[fr], NODES[to], centre)
        shape = " ".join(f"{x:.3f},{y:.3f}" for x, y in pts)
        # One length for all lanes: take the radius halfway across the vehicle lanes so that
        # neither lane's cars move much faster or slower in space than their speed says.
        # Counter-clockwise the lanes lie outside the centre line, clockwise inside.
        r = CORNER_R + (-LANE_W if reverse else LANE_W)
        length = r * math.pi / 2
        attrs += f' shape="{shape}" length="{length:.3f}"'
    return f"    <edge {attrs}>\n{lanes(centre is not None, n)}\n    </edge>"


def main() -> None:
    nod = ['<nodes>']
    for nid, (x, y) in NODES.items():
        t = "dead_end" if nid in ("SD", "ND") else "priority"
        nod.append(f'    <node id="{nid}" x="{x}" y="{y}" type="{t}"/>')
    nod.append("</nodes>")
    edg = ["<edges>"]
    for eid, fr, to, c in RING:
        edg.append(edge(eid, fr, to, 2, 3, c))
        edg.append(edge("-" + eid, to, fr, 2, 3, c, reverse=True))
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
