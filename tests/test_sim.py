"""The scenario engine on short seeded runs of the real thing (SUMO via libsumo, the renderer).

Each simulation runs SUMO in its own spawned process, so one pytest process runs many.
Evidence the scenes are right: the ego stops for a pedestrian on a zebra and drives on; a
vehicle changes lanes to pass another; yaw rate and lateral acceleration on a bend match v/R
and v^2/R; nothing jumps; same seed gives the same bytes, another seed other bytes; the output
passes `edgetraj inspect`.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("libsumo")

from click.testing import CliRunner  # noqa: E402

from edgetraj.cli import cli  # noqa: E402
from edgetraj.data.camera import IMAGE_HEIGHT, IMAGE_WIDTH  # noqa: E402
from edgetraj.data.inspect_recording import inspect_recording  # noqa: E402
from edgetraj.data.recording import TAGS, heading_from_motion, load_recording  # noqa: E402
from edgetraj.errors import EdgetrajError  # noqa: E402
from edgetraj.sim import simulate  # noqa: E402
from edgetraj.sim.levels import LEVELS  # noqa: E402
from edgetraj.sim.network import RING_BEND_RADIUS_M  # noqa: E402

SMALL = (160, 120)  # same field of view, 5x fewer pixels: for the behaviour tests
# Level 1 with people crossing often, so a short run surely has the ego wait at a zebra.
BUSY = replace(LEVELS[1], pedestrians_per_hour=1800, vehicles_per_hour=700)


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.iterdir()):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def busy(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "busy"
    summary = simulate(out, level=BUSY, seed=4, frames=400, image_size=SMALL)
    return out, summary


@pytest.fixture(scope="module")
def full_size(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "full"
    summary = simulate(out, level=1, seed=0, frames=40)
    return out, summary


def test_full_size_output_is_a_usable_recording(full_size):
    out, summary = full_size
    report = inspect_recording(out)
    assert report["usable"], report["fatal"]
    assert report["problems"] == []
    assert report["frames"] == 40 and report["images_present"] == 40
    assert report["heading_source"] == "yaw_deg column"
    rec = load_recording(out)
    img = cv2.imread(str(rec.image_path(0)))
    assert img.shape == (IMAGE_HEIGHT, IMAGE_WIDTH, 3)
    assert np.allclose(np.diff(rec.t), 0.5)
    assert rec.t[0] > 1.6e9  # unix-like seconds
    assert np.allclose(rec.imu[:, 2], 9.81)
    for t in rec.tags:
        assert t and t <= set(TAGS)
    assert (out / "simulation.json").is_file()
    assert summary["traffic"]["teleports"] == 0


def test_ego_is_drawn_at_the_image_centre_facing_right(full_size):
    out, _ = full_size
    rec = load_recording(out)
    img = cv2.imread(str(rec.image_path(10))).astype(int)
    ego_bgr = np.array([200, 90, 20])
    mask = np.all(np.abs(img - ego_bgr) < 8, axis=2)
    vs, us = np.nonzero(mask)
    assert len(us) > 500
    # centred, and longer along the image's long side (the car drives towards the right)
    assert abs(us.mean() - IMAGE_WIDTH / 2) < 12 and abs(vs.mean() - IMAGE_HEIGHT / 2) < 8
    assert np.ptp(us) > 2 * np.ptp(vs)


def test_heading_round_trips_through_the_reader(busy):
    out, _ = busy
    rec = load_recording(out)
    moving = rec.speed_kmh > 10
    assert moving.sum() > 100
    # yaw_deg column (CARLA, clockwise) -> reader's heading (right-handed, CCW) agrees with
    # the heading of the motion of the recorded positions
    def wrap_deg(a):
        return np.degrees((a + np.pi) % (2 * np.pi) - np.pi)

    xy = rec.map_xy
    # direction of the motion through each frame (centred: from the frame before to the one
    # after), against the heading the reader takes from yaw_deg
    centred = np.arctan2(xy[2:, 1] - xy[:-2, 1], xy[2:, 0] - xy[:-2, 0])
    d = np.abs(wrap_deg(rec.heading[1:-1] - centred))[moving[1:-1]]
    assert np.percentile(d, 99) < 2.0 and d.max() < 10.0
    # the reader's own fallback (heading of the last step into a frame) lags on the bends by
    # half a step of yaw (~4 deg at 16 deg/s) but agrees on the rest
    d = np.abs(wrap_deg(rec.heading - heading_from_motion(xy)))[moving]
    assert np.median(d) < 0.5 and d.max() < 8.0
    # CARLA convention: the ring is driven counter-clockwise (left turns), so the yaw in the
    # file decreases and the gyro reads negative on the bends (a "bend" tag is any yaw rate
    # above 3 deg/s, so lane changes to the right read positive: most, not all)
    bend = np.array(["bend" in t for t in rec.tags])
    assert bend.sum() > 30
    assert (rec.gyro[bend, 2] < 0).mean() > 0.8
    assert (np.diff(np.unwrap(np.radians(rec.yaw_deg)))[bend[1:]] < 0).mean() > 0.8
    assert (rec.gyro[bend, 2] * rec.imu[bend, 1] > 0).all()  # yaw rate and lateral accel agree


def test_ego_stops_for_a_pedestrian_on_the_zebra_and_drives_on(busy):
    out, _ = busy
    rec = load_recording(out)
    waiting = [i for i, t in enumerate(rec.tags)
               if {"stopped", "stopping_for_pedestrian", "ped_on_crossing_ahead"} <= t]
    assert waiting, "the ego never waited for a pedestrian"
    i = waiting[0]
    assert rec.speed_kmh[i] < 0.5
    # it was moving before and moves on afterwards
    assert rec.speed_kmh[:i].max() > 25
    after = rec.speed_kmh[i:]
    assert after.max() > 25
    # and while it stands, the position does not drift
    standing = np.flatnonzero(rec.speed_kmh < 0.1)
    steps = np.hypot(*np.diff(rec.map_xy, axis=0).T)
    inner = [j for j in standing if j + 1 in set(standing)]
    assert np.all(steps[inner] < 0.05)


def test_a_vehicle_changes_lanes_to_pass_another(busy):
    _, summary = busy
    assert summary["traffic"]["lane_changes"] > 0
    passes = summary["pass_events"]
    with_change = [p for p in passes if p["passer_changed_lane_s_ago"] is not None
                   and p["passer_changed_lane_s_ago"] < 30 and p["passer_lane"] != p["passed_lane"]]
    assert with_change, passes[:5]
    # the trap: no lane changes on the bends, where lanes share one length
    assert summary["traffic"]["lane_changes_on_bends"] == 0


def test_bend_yaw_rate_and_lateral_acceleration_match_v2_over_r(busy):
    out, _ = busy
    rec = load_recording(out)
    v = rec.speed_kmh / 3.6
    xy = rec.map_xy
    checked = 0
    for i in range(2, len(rec) - 2):
        if not all("bend" in rec.tags[j] for j in range(i - 2, i + 3)) or v[i] < 6:
            continue
        if abs(rec.imu[i, 0]) > 0.3:  # steady speed through the bend
            continue
        # radius of the circle through three recorded positions, independent of the sensors
        a, b, c = xy[i - 2], xy[i], xy[i + 2]
        ab, bc, ca = np.hypot(*(b - a)), np.hypot(*(c - b)), np.hypot(*(a - c))
        area2 = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
        if area2 < 1e-6:
            continue
        r = ab * bc * ca / (2 * area2)
        if not (RING_BEND_RADIUS_M <= r <= RING_BEND_RADIUS_M + 6):
            continue  # entering or leaving the arc
        yaw_rate = -rec.gyro[i, 2]    # file: + clockwise; the ring turns left
        lat = -rec.imu[i, 1]          # file: + to the right
        assert yaw_rate == pytest.approx(v[i] / r, rel=0.1)
        assert lat == pytest.approx(v[i] ** 2 / r, rel=0.12)
        assert rec.steering[i] < 0   # steering left is negative (CARLA)
        checked += 1
    assert checked >= 5


def test_no_teleports_and_no_jumps(busy):
    out, summary = busy
    assert summary["traffic"]["teleports"] == 0
    rec = load_recording(out)
    steps = np.hypot(*np.diff(rec.map_xy, axis=0).T)
    dt = np.diff(rec.t)
    # never faster than 45 km/h between frames (speed limit 30, the ego keeps it)
    assert (steps / dt).max() < 45 / 3.6
    # and speed, as the recorded column says, agrees with the motion
    motion = steps / dt * 3.6
    mid = (rec.speed_kmh[1:] + rec.speed_kmh[:-1]) / 2
    assert np.abs(motion - mid).max() < 3.0
    assert not [p for p in load_recording(out).problems if p.kind == "position jump"]


def test_every_other_vehicle_moves_physically(tmp_path):
    # the state the renderer draws: no actor jumps between frames either
    from edgetraj.sim.demand import write_demand
    from edgetraj.sim.levels import get_level
    from edgetraj.sim.network import build_network
    from edgetraj.sim.traffic import TrafficConfig, TrafficRun

    lvl = get_level(2)
    info = build_network(tmp_path)
    routes = write_demand(info, lvl, 5, 100.0, tmp_path)
    run = TrafficRun(TrafficConfig(str(info.net_file), str(routes), 5, 201, 5, lvl.warmup_s,
                                   bend_edges=info.bend_edges))
    last: dict[str, np.ndarray] = {}
    worst = 0.0
    seen = 0
    for frame in run:
        now = {vid: row[:2] for vid, row in zip(frame.vehicle_ids, frame.vehicles, strict=True)}
        for vid, p in now.items():
            if vid in last:
                worst = max(worst, float(np.hypot(*(p - last[vid]))))
                seen += 1
        last = now
    assert seen > 500
    # 0.5 s at up to 1.4 x 30 km/h is 5.8 m
    assert worst < 6.5
    assert run.summary["teleports"] == 0 and run.summary["collisions"] == 0


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    kw = dict(level=1, frames=30, image_size=SMALL)
    simulate(tmp_path / "a", seed=11, **kw)
    simulate(tmp_path / "b", seed=11, **kw)
    simulate(tmp_path / "c", seed=12, **kw)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    ta = (tmp_path / "a" / "annotations.tsv").read_bytes()
    tc = (tmp_path / "c" / "annotations.tsv").read_bytes()
    assert ta != tc


def test_sensor_noise_is_seeded(tmp_path):
    kw = dict(level=1, frames=20, image_size=SMALL, sensor_noise=True)
    simulate(tmp_path / "a", seed=2, **kw)
    simulate(tmp_path / "b", seed=2, **kw)
    a, b = load_recording(tmp_path / "a"), load_recording(tmp_path / "b")
    assert np.array_equal(a.imu, b.imu)
    assert np.std(a.imu[:, 2] - 9.81) > 0.01  # there is noise on it


def test_refuses_a_non_empty_folder_and_keeps_it(tmp_path):
    out = tmp_path / "rec"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    with pytest.raises(EdgetrajError, match="not empty"):
        simulate(out, frames=5, image_size=SMALL)
    assert [p.name for p in out.iterdir()] == ["mine.txt"]
    simulate(out, frames=5, image_size=SMALL, overwrite=True)
    assert not (out / "mine.txt").exists() and (out / "annotations.tsv").is_file()


def test_a_failed_run_leaves_nothing(tmp_path):
    bad = tmp_path / "bad.osm"
    bad.write_text("<osm><this is not xml")
    with pytest.raises(EdgetrajError):
        simulate(tmp_path / "rec", osm=bad, frames=5, image_size=SMALL)
    assert not (tmp_path / "rec").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["bad.osm"]


def test_an_interrupted_run_leaves_nothing(tmp_path):
    def give_up(done, total):
        if done == 10:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        simulate(tmp_path / "rec", frames=50, image_size=SMALL, on_frame=give_up)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("kwargs, match", [
    (dict(frame_interval=0.25), "multiple"),
    (dict(frames=1), "at least 2"),
    (dict(level=3), "unknown level"),
    (dict(network="nowhere"), "unknown network"),
    (dict(camera_ahead_m=15.0), "camera-ahead"),
    (dict(camera_ahead_m=-1.0), "camera-ahead"),
    (dict(image_size=(15, 12)), "too small"),
    (dict(network="grid", osm="town.osm"), "give one of them"),
])
def test_bad_arguments_are_one_line_errors(tmp_path, kwargs, match):
    with pytest.raises(EdgetrajError, match=match):
        simulate(tmp_path / "rec", **({"frames": 5} | kwargs))
    assert not (tmp_path / "rec").exists()


def test_cli_simulate_then_inspect(tmp_path):
    out = tmp_path / "rec"
    r = CliRunner().invoke(cli, ["simulate", "--level", "1", "--out", str(out), "--frames", "12",
                                 "--seed", "4", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "12 frames" in r.output
    r = CliRunner().invoke(cli, ["inspect", "--data", str(out)])
    assert r.exit_code == 0 and "usable      yes" in r.output
    r = CliRunner().invoke(cli, ["simulate", "--out", str(out), "--frames", "12", "--quiet"])
    assert r.exit_code == 2
    assert "not empty" in r.output and "Traceback" not in r.output


def test_camera_ahead_changes_the_frames_not_the_drive(tmp_path):
    simulate(tmp_path / "centred", frames=12, seed=4, image_size=SMALL)
    r = CliRunner().invoke(cli, ["simulate", "--out", str(tmp_path / "ahead"), "--frames", "12",
                                 "--seed", "4", "--camera-ahead", "6", "--quiet"])
    assert r.exit_code == 0, r.output
    a, b = tmp_path / "centred", tmp_path / "ahead"
    assert (a / "annotations.tsv").read_bytes() == (b / "annotations.tsv").read_bytes()
    assert json.loads((a / "simulation.json").read_text())["camera_ahead_m"] == 0.0
    assert json.loads((b / "simulation.json").read_text())["camera_ahead_m"] == 6.0
    # the ego (its colour) sits 6 m behind the image centre: 160 px at 800 px wide
    ego = np.array([200, 90, 20])
    us = np.nonzero(np.all(np.abs(cv2.imread(str(b / "5.png")).astype(int) - ego) < 8,
                           axis=2))[1]
    assert us.mean() == pytest.approx(400 - 6 * 26.67 * 15 / (15 - 1.5), abs=6)


def test_frame_interval_sets_the_spacing(tmp_path):
    simulate(tmp_path / "rec", frames=8, frame_interval=1.0, image_size=SMALL)
    rec = load_recording(tmp_path / "rec")
    assert np.allclose(np.diff(rec.t), 1.0) and np.all(np.diff(rec.frame) == 10)


TINY_OSM = """<?xml version="1.0" encoding="UTF-8"?>
<osm version="0.6" generator="hand">
  <node id="1" lat="48.1000" lon="11.5000"/>
  <node id="2" lat="48.1000" lon="11.5030"/>
  <node id="3" lat="48.1020" lon="11.5030"/>
  <node id="4" lat="48.1020" lon="11.5000"/>
  <node id="5" lat="48.1000" lon="11.5015"><tag k="highway" v="crossing"/>
    <tag k="crossing" v="zebra"/></node>
  <node id="6" lat="48.0990" lon="11.5015"/>
  <node id="7" lat="48.1010" lon="11.5015"/>
  <way id="10">
    <nd ref="1"/><nd ref="5"/><nd ref="2"/><nd ref="3"/><nd ref="4"/><nd ref="1"/>
    <tag k="highway" v="residential"/><tag k="maxspeed" v="30"/><tag k="sidewalk" v="both"/>
  </way>
  <way id="11">
    <nd ref="6"/><nd ref="5"/><nd ref="7"/>
    <tag k="highway" v="footway"/><tag k="footway" v="crossing"/>
  </way>
</osm>
"""


def test_osm_import_drives_on_a_real_extract(tmp_path):
    osm = tmp_path / "tiny.osm"
    osm.write_text(TINY_OSM)
    out = tmp_path / "rec"
    summary = simulate(out, osm=osm, frames=60, image_size=SMALL, seed=1)
    report = inspect_recording(out)
    assert report["usable"], report["fatal"]
    assert summary["network"] == "tiny"
    assert report["path_length_m"] > 50  # the ego drove
    rec = load_recording(out)
    assert np.abs(np.diff(np.unwrap(rec.heading))).sum() > math.pi / 2  # round a corner
    # every frame shows the road the ego is on (the static map covers the whole network)
    assert min(_asphalt_share(rec.image_path(i)) for i in range(len(rec))) > 0.1


def _asphalt_share(png: Path) -> float:
    """The share of grey, darkish pixels: asphalt, flat or textured (grass and sidewalks are
    coloured or bright)."""
    img = cv2.imread(str(png)).astype(int)
    return float(((np.ptp(img, axis=2) <= 8) & (img.mean(axis=2) < 125)).mean())


def test_every_frame_shows_the_road(busy):
    out, _ = busy
    rec = load_recording(out)
    assert min(_asphalt_share(rec.image_path(i)) for i in range(0, len(rec), 5)) > 0.1


def _grid_osm() -> str:
    """Four by four streets, a signalised junction and a zebra: a small town grid."""
    rows = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="hand">']
    for i in range(4):
        for j in range(4):
            tag = ('<tag k="highway" v="traffic_signals"/>' if (i, j) == (1, 1) else
                   '<tag k="highway" v="crossing"/><tag k="crossing" v="zebra"/>'
                   if (i, j) == (2, 1) else "")
            rows.append(f'<node id="{1 + 4 * i + j}" lat="{48.1 + i * 0.0015:.4f}" '
                        f'lon="{11.5 + j * 0.002:.4f}">{tag}</node>')
    for k in range(8):
        refs = [(k, j) for j in range(4)] if k < 4 else [(i, k - 4) for i in range(4)]
        nds = "".join(f'<nd ref="{1 + 4 * i + j}"/>' for i, j in refs)
        rows.append(f'<way id="{100 + k}">{nds}<tag k="highway" v="residential"/>'
                    '<tag k="sidewalk" v="both"/></way>')
    return "\n".join(rows + ["</osm>"]) + "\n"


def test_osm_traffic_lights_are_simulated_and_drawn(tmp_path):
    from edgetraj.sim.bev_renderer import SIGNAL_COLOURS

    osm = tmp_path / "grid.osm"
    osm.write_text(_grid_osm())
    out = tmp_path / "rec"
    simulate(out, osm=osm, frames=240, image_size=SMALL, seed=1)
    assert inspect_recording(out)["usable"]
    rec = load_recording(out)
    shown = set()
    for i in range(len(rec)):
        img = cv2.imread(str(rec.image_path(i)))
        for k, colour in enumerate(SIGNAL_COLOURS):
            if np.all(img == colour, axis=2).sum() >= 6:
                shown.add(k)
    assert {0, 2} <= shown  # red and green stop-line bars appear



# --- held-out real maps: OSM extracts and city networks that ship with SUMO ----------------

def _sumo_map(relative: str) -> Path:
    import sumo

    path = Path(sumo.SUMO_HOME) / "tools" / "game" / relative
    if not path.is_file():
        pytest.skip(f"{path}: not in this SUMO wheel")
    return path


@pytest.mark.parametrize("level", [1, 2])
@pytest.mark.parametrize("relative, frames", [
    ("racing/spreewaldring.osm", 300),   # an OSM extract: the ego stood 201 of 300 frames
    ("DRT/osm.net.xml", 120),            # SUMO networks imported from OSM: cities
    ("fkk_in/ingolstadt.net.xml.gz", 120),
    ("bs3d/bs.net.xml", 120),
])
def test_the_ego_drives_on_real_maps_for_most_of_the_frames(tmp_path, relative, frames, level):
    """A dead end at a map's border (no turnaround: the queue behind waited for ever), a
    route into a road that ends (the ego left the simulation), a jam the ego cannot leave:
    on each real map, Level 1 and 2, the ego moves in most frames and the drive is usable."""
    out = tmp_path / "rec"
    summary = simulate(out, level=level, seed=3, frames=frames, image_size=SMALL,
                       osm=_sumo_map(relative), road_texture=False)
    rec = load_recording(out)
    speed = np.hypot(*np.diff(rec.map_xy, axis=0).T) / np.diff(rec.t)
    assert np.mean(speed > 0.1) > 0.75, (relative, summary["traffic"])
    report = inspect_recording(out, quick=True)
    assert report["usable"], report["fatal"]
    assert summary["network"] == Path(relative).name.split(".")[0]
