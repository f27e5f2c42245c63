"""Many drives on Ray vs one at a time, and data readiness with the frame store.

    .venv/bin/python benchmarks/bench_scale.py [--drives 4] [--frames 200] [--workers 2]
                                               [--json OUT.json]

1. Simulation: N Level 2 drives (seeds 0..N-1, 800x600) one after another in this process
   (`edgetraj.sim.simulate`, as `edgetraj simulate` runs them today) against
   `edgetraj.scale.simulate_many` on an embedded Ray with `--workers` workers, in one run, as
   the ratio of wall times (goal: <= 0.55x serial with 2 workers), with and without Ray's
   start-up, which is reported on its own.
2. Time to the first epoch's data: `load_dataset` of those drives at the model's 128x96 with
   a cold frame store (every PNG decoded, the store built) and a warm one (memory-mapped),
   and the same drives mined (`mine=`: their zebra-approach rows, read out of the store).

Prints a markdown table and the CPU flags that matter for it; `--json` saves the figures.
On a shared machine the ratio moves with the others' load: the 1-minute load average is
recorded before and after each part.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
GOAL_RATIO = 0.55
FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_tile", "amx_int8")


def _cpu() -> dict:
    from _fixtures import cpu_model

    text = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").is_file() else ""
    words = set(text.split())
    return {"cpu": cpu_model(), "cores": _cores(),
            "flags": {f: f in words for f in FLAGS}}


def _cores() -> int:
    return len(os.sched_getaffinity(0))


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the SUMO processes)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def bench_simulation(work: Path, drives: int, frames: int, workers: int) -> dict:
    from edgetraj.scale import simulate_many
    from edgetraj.sim import simulate

    seeds = list(range(drives))
    load0 = _load()
    cpu0, t0 = _cpu_s(), time.perf_counter()
    for s in seeds:
        simulate(work / "serial" / f"drive-{s}", level=2, seed=s, frames=frames)
    serial_s = time.perf_counter() - t0
    serial_cpu_s = _cpu_s() - cpu0
    load1 = _load()
    t0 = time.perf_counter()
    r = simulate_many(work / "DATA", 2, seeds, frames=frames, workers=workers, progress=False)
    ray_s = time.perf_counter() - t0
    shutil.rmtree(work / "serial")
    return {"drives": drives, "frames": frames, "workers": workers,
            "serial_s": round(serial_s, 1), "ray_s": round(ray_s, 1),
            "ray_start_s": round(r["ray_start_s"], 1),
            "ratio": round(ray_s / serial_s, 3),
            "ratio_without_start": round((ray_s - r["ray_start_s"]) / serial_s, 3),
            "goal_ratio": GOAL_RATIO, "load_1min": [load0, load1, _load()],
            # one drive already runs SUMO in a process and renders in threads: the cores it
            # keeps busy bound what more workers can win on this machine
            "serial_cpu_s": round(serial_cpu_s, 1),
            "cores_per_drive": round(serial_cpu_s / serial_s, 2),
            "best_ratio_here": round(max(1 / workers,
                                         min(1.0, serial_cpu_s / serial_s / _cores())), 2)}


def bench_readiness(data: Path, cache: Path) -> dict:
    """Seconds until the first epoch's frames are ready: cold store, warm store, mined."""
    from edgetraj.config import DataConfig
    from edgetraj.data.dataset import load_dataset
    from edgetraj.data.manifest import load_manifest

    os.environ["EDGETRAJ_CACHE"] = str(cache)
    cfg = DataConfig()  # the model's 128x96
    out: dict = {"load_1min_before": _load()}
    for name in ("cold_store_s", "warm_store_s"):
        t0 = time.perf_counter()
        ds = load_dataset([data], cfg)
        out[name] = round(time.perf_counter() - t0, 2)
    out["frames"] = len(ds.frames)
    drives = load_manifest(data).recordings
    t0 = time.perf_counter()
    mined = load_dataset(drives[:1], cfg, mine=drives[1:])
    out["mined_warm_s"] = round(time.perf_counter() - t0, 2)
    out["mined_rows"] = int(sum(s["frames"] for s in mined.sources if s.get("mined")))
    out["mined_png_decode_s"] = round(_decode_mined_rows(drives[1:], cfg), 2)
    out["store_mb"] = round(sum(p.stat().st_size for p in cache.rglob("*.npy")) / 1e6, 1)
    out["load_1min_after"] = _load()
    return out


def _decode_mined_rows(drives: list[Path], cfg) -> float:
    """What every mined run paid before the store: decoding its rows' PNGs again."""
    from edgetraj.data.dataset import _mined_windows
    from edgetraj.data.frames import read_frame
    from edgetraj.data.recording import load_recording

    t0 = time.perf_counter()
    for d in drives:
        rec = load_recording(d)
        for i in _mined_windows(rec, cfg)[1]:
            read_frame(rec.image_path(int(i)), cfg.image_width, cfg.image_height)
    return time.perf_counter() - t0


def to_markdown(sim: dict, ready: dict, cpu: dict) -> str:
    flags = ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in cpu["flags"].items())
    return "\n".join([
        f"CPU: {cpu['cpu']}, {cpu['cores']} cores; flags: {flags}",
        "",
        "| figure | value |",
        "| --- | --- |",
        f"| drives x frames (Level 2, 800x600) | {sim['drives']} x {sim['frames']} |",
        f"| serial, one at a time | {sim['serial_s']} s |",
        f"| Ray, {sim['workers']} workers (incl. start-up) | {sim['ray_s']} s |",
        f"| Ray start-up | {sim['ray_start_s']} s |",
        f"| ratio Ray / serial (goal <= {sim['goal_ratio']}) | {sim['ratio']} "
        f"({sim['ratio_without_start']} without start-up) |",
        f"| serial CPU time (this process + SUMO) | {sim['serial_cpu_s']} s: "
        f"{sim['cores_per_drive']} cores busy per drive |",
        f"| best ratio {sim['workers']} workers can reach on {cpu['cores']} cores | "
        f"{sim['best_ratio_here']} |",
        f"| load average (1 min) before / between / after | "
        f"{' / '.join(str(v) for v in sim['load_1min'])} |",
        f"| first epoch's data, cold store (decode {ready['frames']} PNGs, build) | "
        f"{ready['cold_store_s']} s |",
        f"| first epoch's data, warm store (memory-mapped) | {ready['warm_store_s']} s |",
        f"| mined drives ({ready['mined_rows']} rows) from the warm store | "
        f"{ready['mined_warm_s']} s |",
        f"| the same rows decoded from PNG (every mined run before the store) | "
        f"{ready['mined_png_decode_s']} s |",
        f"| store on disk (128x96) | {ready['store_mb']} MB |",
    ])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drives", type=int, default=4)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="edgetraj-bench-scale-") as tmp:
        work = Path(tmp)
        sim = bench_simulation(work, args.drives, args.frames, args.workers)
        ready = bench_readiness(work / "DATA", work / "cache")
    cpu = _cpu()
    print(to_markdown(sim, ready, cpu))
    if args.json:
        args.json.write_text(json.dumps({"simulation": sim, "readiness": ready, "machine": cpu},
                                        indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
