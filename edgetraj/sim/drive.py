"""`simulate`: one recording from a level and a seed (see docs/simulator.md).

Data flow: network.build_network (netconvert) -> demand.write_demand -> traffic.TrafficRun
(libsumo in a child process, streams frames) -> bev_renderer (in threads, PNG encoded there)
-> sensors + tags -> recording.write_recording, all inside atomic_directory.
"""

from __future__ import annotations

import contextlib
import importlib.util
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from edgetraj.atomic import atomic_directory, temp_directory, write_json
from edgetraj.data.recording import write_recording
from edgetraj.errors import EdgetrajError
from edgetraj.sim import bev_renderer, demand, levels, sensors, tags, traffic
from edgetraj.sim import network as netmod
from edgetraj.sim.levels import Level

EPOCH = 1_700_000_000.0  # Timestamp of simulation time 0: fixed, so the seed alone decides
# PNG: zlib level 1 without PNG row filters encodes our flat-coloured frames several times
# faster than OpenCV's default (adaptive filters) at about the same size (~27 kB a frame);
# measured against the "sub"/"up" filters too, which cost 15-20 % more time here.
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
# A textured road does not compress like flat colours (~400 kB a frame unfiltered); the "sub"
# filter brings it to ~320 kB at the same encoding time (docs/simulator.md, "The road texture").
PNG_PARAMS_TEXTURED = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER,
                       cv2.IMWRITE_PNG_FILTER_SUB]


def simulate(out: str | Path, level: int | Level = 1, seed: int = 0, frames: int | None = None,
             frame_interval: float = 0.5, network: str = "ring", osm: str | Path | None = None,
             overwrite: bool = False, image_size: tuple[int, int] = (800, 600),
             sensor_noise: bool = False, camera_ahead_m: float = 0.0, workers: int = 3,
             on_frame: Callable[[int, int], None] | None = None,
             road_texture: bool = True) -> dict:
    """Simulate one recording into `out`; returns a summary (also saved as simulation.json,
    without the timings).

    `level` is 1 or 2 (levels.LEVELS) or a custom `levels.Level`. `frames` defaults to the
    level's (1000 / 5000). `image_size` other than 800x600 keeps the
    camera's field of view (for quick tests). `camera_ahead_m` moves the camera forward along
    the ego's axis (0: the paper's camera, centred on the ego; see edgetraj.data.camera).
    `on_frame(done, total)` reports progress. `road_texture` draws the seeded road surface
    (sim/road_texture.py, seeded by `seed`); False gives the flat colours of older recordings.
    """
    for mod in ("libsumo", "sumolib"):  # fail here in one line, not in the child process
        if importlib.util.find_spec(mod) is None:
            raise EdgetrajError(f"simulate needs SUMO ({mod} is missing): "
                                "pip install -e '.[sim]'")
    lvl = level if isinstance(level, Level) else levels.get_level(level)
    n_frames = lvl.frames if frames is None else int(frames)
    steps_per_frame = _check_arguments(n_frames, frames, frame_interval, image_size,
                                       camera_ahead_m, network, osm)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    with atomic_directory(out, overwrite=overwrite) as tmp, _work_directory() as work:
        info = netmod.build_network(work, name=network, osm=osm)
        routes = demand.write_demand(info, lvl, seed, (n_frames - 1) * frame_interval, work)
        cfg = traffic.TrafficConfig(
            net_file=str(info.net_file), routes_file=str(routes), seed=seed, frames=n_frames,
            steps_per_frame=steps_per_frame, warmup_s=lvl.warmup_s, osm=osm is not None,
            bend_edges=info.bend_edges)
        if cfg.osm:
            import sumolib

            cfg.ego_targets = demand.ego_targets(sumolib.net.readNet(str(info.net_file)))
        run = traffic.TrafficRun(cfg)
        run.start()  # SUMO loads and warms up in its process while we draw the static map
        t0 = time.perf_counter()
        renderer = _renderer(run, info.net_file, image_size, camera_ahead_m,
                             road_texture, seed)
        timings["static_map_s"] = time.perf_counter() - t0
        png = PNG_PARAMS_TEXTURED if road_texture else PNG_PARAMS
        recorded = _record(run, renderer, tmp, n_frames, workers, on_frame, png)
        timings["simulate_and_render_s"] = time.perf_counter() - t0
        columns, frame_tags = _annotations(run.trace, recorded, seed, sensor_noise)
        write_recording(tmp, columns)
        tag_counts = Counter(t for ft in frame_tags for t in ft)
        summary = {
            "level": lvl.level, "seed": seed, "frames": n_frames, "frame_interval_s": frame_interval,
            "network": info.name, "osm": str(osm) if osm is not None else None,
            "image_size": list(image_size), "camera_ahead_m": float(camera_ahead_m),
            "sensor_noise": bool(sensor_noise),
            "road_texture": renderer.static.road_texture,  # None: flat colours
            "traffic": {k: v for k, v in run.summary.items() if k != "pass_events"},
            "tags": {t: tag_counts.get(t, 0) for t in sorted(tag_counts)},
        }
        write_json(tmp / "simulation.json", summary)
    timings["total_s"] = time.perf_counter() - t_start
    return summary | {"out": str(out), "timings": timings,
                      "pass_events": run.summary.get("pass_events", [])}


@contextlib.contextmanager
def _work_directory():
    """SUMO's network and route files, in the system's temporary folder under edgetraj's
    temporary naming (edgetraj.atomic): a killed simulate's folder is swept by the next."""
    work = temp_directory(Path(tempfile.gettempdir()) / "edgetraj-sim")
    try:
        yield work
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _check_arguments(n_frames: int, frames, frame_interval: float, image_size,
                     camera_ahead_m: float, network: str, osm) -> int:
    """Refuse what cannot make a recording (one line each); the SUMO steps per frame."""
    if n_frames < 2:
        raise EdgetrajError(f"--frames {frames}: need at least 2 frames")
    steps = frame_interval / traffic.STEP_S
    if frame_interval <= 0 or abs(steps - round(steps)) > 1e-6:
        raise EdgetrajError(f"--frame-interval {frame_interval}: must be a positive multiple of "
                            f"the simulation step ({traffic.STEP_S} s)")
    w, h = image_size
    if w < 16 or h < 12:
        raise EdgetrajError(f"image size {w}x{h}: too small")
    if not 0.0 <= camera_ahead_m < 15.0:
        raise EdgetrajError(f"--camera-ahead {camera_ahead_m}: must be in [0, 15) m (the ego "
                            "must stay in the frame)")
    if osm is not None and network != "ring":
        raise EdgetrajError("--network and --osm: give one of them, not both")
    return int(round(steps))


def _renderer(run: traffic.TrafficRun, net_file, image_size, camera_ahead_m: float,
              road_texture: bool, seed: int):
    """The frame renderer over the network's static map; stops the started `run` if the map
    cannot be drawn (nothing else would)."""
    w, _ = image_size
    try:
        # at the frames' own scale: a 160x120 test frame needs a map 25x smaller
        static = bev_renderer.StaticMap(
            net_file, scale=bev_renderer.PX_PER_M * min(1.0, w / bev_renderer.IMAGE_WIDTH),
            texture=road_texture, texture_seed=seed)
    except BaseException:
        run.close()
        raise
    return bev_renderer.Renderer(static, tuple(image_size), ahead_m=camera_ahead_m)


def _record(run: traffic.TrafficRun, renderer, tmp: Path, n_frames: int, workers: int,
            on_frame, png_params: list[int]) -> list[traffic.Frame]:
    """Iterate the run, drawing and writing each frame's PNG in `workers` threads; the frames."""
    def draw(i: int, frame) -> None:
        img = renderer.render(frame)
        ok, buf = cv2.imencode(".png", img, png_params)
        if not ok:
            raise RuntimeError(f"PNG encoding failed for frame {i}")
        (tmp / f"{i}.png").write_bytes(buf.tobytes())

    recorded, pending = [], []
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        for i, frame in enumerate(run):
            recorded.append(frame)
            pending.append(pool.submit(draw, i, frame))
            if len(pending) > 4 * max(1, workers):  # bound the frames held in memory
                pending.pop(0).result()
            if on_frame is not None:
                on_frame(i + 1, n_frames)
        for f in pending:
            f.result()
    if len(recorded) != n_frames:
        raise EdgetrajError(f"simulation: {len(recorded)} frames recorded, {n_frames} asked")
    return recorded


def _annotations(trace: dict, recorded: list[traffic.Frame], seed: int,
                 sensor_noise: bool) -> tuple[dict, list[set[str]]]:
    """The recording's columns (annotations.tsv, the paper's CARLA convention) and each
    frame's tags, from the recorded frames and the ego's 0.1 s trace."""
    n_frames = len(recorded)
    step_idx = np.array([f.step for f in recorded])
    cols = sensors.sensor_columns(trace, step_idx, traffic.STEP_S,
                                  noise_seed=seed + 104729 if sensor_noise else None)
    frame_tags = [tags.frame_tags(f, cols["speed_vehicle"][i] / 3.6, cols["_a_long"][i],
                                  cols["_yaw_rate"][i]) for i, f in enumerate(recorded)]
    ego = np.array([f.ego for f in recorded])
    sim_t = np.array([f.time_s for f in recorded])
    yaw_deg = -np.degrees(ego[:, 2])
    yaw_deg = (yaw_deg + 180.0) % 360.0 - 180.0
    columns = {
        "Frame": np.round(sim_t / traffic.STEP_S).astype(np.int64),
        "Timestamp": np.round(EPOCH + sim_t, 3),
        # CARLA is left-handed: y to the right. SUMO is right-handed (y north).
        "x_vehicle_coordinates": ego[:, 0],
        "y_vehicle_coordinates": -ego[:, 1] + 0.0,
        "z_vehicle_coordinates": np.zeros(n_frames),
        # (+ 0.0 turns the -0.0 of negated zeros into 0.0 in the file)
        **{k: v + 0.0 for k, v in cols.items() if not k.startswith("_")},
        "ImageName": [f"{i}.png" for i in range(n_frames)],
        "yaw_deg": yaw_deg + 0.0,
        "tags": [sorted(t) for t in frame_tags],
    }
    return columns, frame_tags
