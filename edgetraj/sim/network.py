"""Road networks: the shipped `ring` (netconvert inputs in networks/), an OpenStreetMap file,
or a SUMO network file (.net.xml or .net.xml.gz: a map imported before, such as the city
networks the SUMO wheel ships), given as `--osm FILE` like an OpenStreetMap extract.

Both are converted with SUMO's own netconvert into a .net.xml in a work folder; the renderer
reads the same .net.xml (through sumolib) that the traffic run loads, so what is drawn is what
SUMO drives on. `NetworkInfo` carries what the demand needs to know about the network.

Coordinates are SUMO's: right-handed, x east, y north, metres (netconvert shifts the origin so
the network starts near 0, 0).
"""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from edgetraj.errors import EdgetrajError

NETWORKS_DIR = Path(__file__).resolve().parent / "networks"
SHIPPED = ("ring",)

# The ring's edges (see networks/generate_ring.py): counter-clockwise and clockwise laps.
RING_CCW = ("s0", "s1", "s2", "east", "n0", "n1", "n2", "west")
RING_CW = tuple("-" + e for e in reversed(RING_CCW))
RING_BENDS = ("east", "west", "-east", "-west")  # each: 45 m, bend, 60 m, bend, 45 m
RING_BEND_RADIUS_M = 30.0  # of the centre line; lanes lie 1.6 to 4.8 m off it
RING_ZEBRAS = ("SZ", "NZ")

_NETCONVERT_COMMON = [
    "--walkingareas", "true",
    "--junctions.corner-detail", "5",
    "--no-warnings", "true",
    "--seed", "1",
]
_NETCONVERT_OSM = [
    "--sidewalks.guess", "true",
    "--crossings.guess", "true",
    "--geometry.remove", "true",
    "--roundabouts.guess", "true",
    "--junctions.join", "true",
    "--remove-edges.isolated", "true",
    "--keep-edges.components", "1",   # only the largest connected part: the ego can always go on
    # ...except at a dead end, where an imported road just stops: without a turnaround there
    # a car routed through it waits at the end for ever and the queue behind it with it (the
    # ego stood 201 of 300 frames on spreewaldring.osm)
    "--no-turnarounds.except-deadend", "true",
    "--keep-edges.by-vclass", "passenger,pedestrian",
    "--osm.sidewalks", "true",
    "--osm.crossings", "true",
    "--default.sidewalk-width", "2.0",
]


@dataclass
class NetworkInfo:
    net_file: Path
    name: str
    # shipped ring only; for OSM the demand is drawn at random from the network's edges
    ego_loop: tuple[str, ...] = ()
    bend_edges: tuple[str, ...] = ()
    zebra_nodes: tuple[str, ...] = ()
    extra: dict = field(default_factory=dict)


def netconvert_binary() -> str:
    try:
        import sumo  # the eclipse-sumo wheel ships the binaries

        exe = Path(sumo.SUMO_HOME) / "bin" / "netconvert"
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    exe = shutil.which("netconvert")
    if exe is None:
        raise EdgetrajError("netconvert not found: install the sim extra (pip install -e '.[sim]')")
    return exe


def _run_netconvert(args: list[str], what: str) -> None:
    proc = subprocess.run([netconvert_binary(), *args, *_NETCONVERT_COMMON],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        lines = (proc.stderr or proc.stdout).strip().splitlines()
        errors = [ln for ln in lines if ln.startswith("Error:")] or lines[-1:]
        raise EdgetrajError(f"{what}: netconvert failed: "
                            f"{errors[0] if errors else f'exit code {proc.returncode}'}")


def build_network(workdir: Path, name: str = "ring", osm: str | Path | None = None) -> NetworkInfo:
    """Convert the shipped network `name`, or the OpenStreetMap file `osm`, into workdir."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    if osm is not None:
        osm = Path(osm)
        if not osm.is_file():
            raise EdgetrajError(f"{osm}: no such OpenStreetMap file")
        out = workdir / "osm.net.xml"
        # a SUMO network (netconvert's own output, e.g. a city SUMO ships) goes through the
        # same clean-up as an OSM import: sidewalks, crossings, one component, dead ends
        source = ["-s" if is_sumo_network(osm) else "--osm-files", str(osm.resolve())]
        _run_netconvert([*source, "-o", str(out), *_NETCONVERT_OSM], str(osm))
        info = NetworkInfo(out, map_name(osm))
        _check_drivable(info, str(osm))
        return info
    if name not in SHIPPED:
        raise EdgetrajError(f"--network {name}: unknown network (shipped: {', '.join(SHIPPED)})")
    out = workdir / f"{name}.net.xml"
    src = NETWORKS_DIR
    _run_netconvert(["-n", str(src / f"{name}.nod.xml"), "-e", str(src / f"{name}.edg.xml"),
                     "-x", str(src / f"{name}.con.xml"), "-o", str(out),
                     "--no-turnarounds", "true"], f"network {name}")
    return NetworkInfo(out, name, ego_loop=RING_CCW, bend_edges=RING_BENDS,
                       zebra_nodes=RING_ZEBRAS)


SUMO_NETWORK_SUFFIXES = (".net.xml", ".net.xml.gz")


def is_sumo_network(path: Path) -> bool:
    """A SUMO .net.xml(.gz), as opposed to an OpenStreetMap extract (.osm, .osm.xml, ...)."""
    return path.name.lower().endswith(SUMO_NETWORK_SUFFIXES)


def map_name(path: Path) -> str:
    """The map's name without its suffixes (bs.net.xml.gz -> bs)."""
    name = path.name
    for suffix in (*SUMO_NETWORK_SUFFIXES, ".osm.xml", ".osm"):
        if name.lower().endswith(suffix):
            return name[:-len(suffix)] or name
    return path.stem


def drivable_edges(net) -> list:
    """Normal edges a passenger car may use (sumolib edges), sorted by id for determinism."""
    return sorted((e for e in net.getEdges(withInternal=False) if e.allows("passenger")),
                  key=lambda e: e.getID())


def _check_drivable(info: NetworkInfo, what: str) -> None:
    import sumolib

    net = sumolib.net.readNet(str(info.net_file))
    if len(drivable_edges(net)) < 2:
        raise EdgetrajError(f"{what}: no roads a car can drive on after import "
                            "(need highway=* ways with at least two connected edges)")
