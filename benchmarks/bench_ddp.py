"""Data-parallel training: 2 workers (`train --workers 2`, Ray Train DDP) vs 1, same run.

    .venv/bin/python benchmarks/bench_ddp.py [--frames 600] [--epochs 4] [--repeats 2]
                                             [--workers 2] [--json OUT.json] [--md OUT.md]

The default model and input size (128x96) at the default global batch (50), 1 torch thread
per worker, on the synthetic drive (edgetraj/testing.py), its frame store warm. Each repeat
trains the plain single-process loop (what `--workers 1` runs) and then `--workers` DDP
workers on an embedded Ray, alternately, so both see the same machine load. Throughput is
train windows per second of epoch time (an epoch's training and its validation, from
metrics.csv), the first epoch left out as warm-up; the ratio is the goal (>= 1.6x with 2
workers). CPU per window (the training processes' CPU time over epochs 2..E-1, from /proc
for the Ray workers) tells the parallel efficiency apart from the share of a loaded CPU
each run got. Ray's start-up and the workers' set-up are reported on their own.

What else limits the ratio is printed beside it: the frames that both ranks of a batch
encode (windows share frames, and a rank encodes every frame its windows use), and the load
average, since a second worker only helps with an idle core to run on.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
GOAL_RATIO = 1.6
FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_tile", "amx_int8")


def _cpu() -> dict:
    from _fixtures import cpu_model

    words = set(Path("/proc/cpuinfo").read_text().split()) if Path("/proc/cpuinfo").is_file() else set()
    return {"cpu": cpu_model(), "cores": len(os.sched_getaffinity(0)),
            "flags": {f: f in words for f in FLAGS}}


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _epoch_seconds(run: Path) -> list[float]:
    with open(run / "metrics.csv") as f:
        return [float(r["seconds"]) for r in csv.DictReader(f)]


def _train_worker_cpu_s() -> float:
    """CPU seconds so far of the Ray Train worker processes on this machine (/proc)."""
    total, tick = 0.0, os.sysconf("SC_CLK_TCK")
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            if not Path(f"/proc/{pid}/cmdline").read_bytes().startswith(b"ray::RayTrainWorker"):
                continue
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone meanwhile
        total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    return total


def _one(rec: Path, out: Path, overrides: list[str], workers: int) -> dict:
    from edgetraj.config import load_config

    cfg = load_config(None, overrides)
    marks: dict = {}  # epoch -> (wall, CPU s of the training processes) as it ended

    def on_epoch(row: dict) -> None:
        cpu = time.process_time() if workers == 1 else _train_worker_cpu_s()
        marks[row["epoch"]] = (time.perf_counter(), cpu)

    t0 = time.perf_counter()
    if workers == 1:
        from edgetraj.train.loop import train

        run = train([rec], out, cfg, progress=False, log=lambda m: None, on_epoch=on_epoch)
    else:
        from edgetraj.scale.ddp_train import train_ddp

        run = train_ddp([rec], out, cfg, workers=workers, log=lambda m: None,
                        on_epoch=on_epoch)
    wall = time.perf_counter() - t0
    seconds = _epoch_seconds(out)
    steady = statistics.median(seconds[1:] if len(seconds) > 1 else seconds)
    # epochs 2..E-1: the CPU the training processes used per train window (DDP: all
    # ranks'), and the cores they got (CPU s per wall s). Not epoch E: the driver sees a DDP
    # epoch end up to POLL_S late, after the last one the workers may be gone
    last = max(marks) - 1 if len(marks) > 2 else max(marks)
    (w1, c1), (w2, c2) = marks[min(marks)], marks[last]
    epochs = last - min(marks)
    cpu_per_window = (c2 - c1) / max(epochs, 1) / run["windows"]["train"]
    return {"workers": workers, "wall_s": round(wall, 1),
            "cpu_ms_per_window": round(1e3 * cpu_per_window, 1),
            "cores_got": round((c2 - c1) / max(w2 - w1, 1e-9), 2),
            "epoch_s": [round(s, 2) for s in seconds], "steady_epoch_s": round(steady, 2),
            "windows_per_s": round(run["windows"]["train"] / steady, 1),
            "set_up_s": round(wall - sum(seconds), 1)}


def _independent(rec: Path, work: Path, overrides: list[str], n: int) -> dict:
    """The control: `n` plain single-process trainings at once, each a fresh `edgetraj
    train` process on its own run folder. With n = 2 their summed throughput is what any
    2-process scheme can reach on this machine, all-reduces and duplicated frames aside;
    n = 1 is the baseline in the same kind of process (the in-process run above shares the
    benchmark's interpreter)."""
    import subprocess

    outs = [work / f"independent-{n}-{k}" for k in range(n)]
    cmd = [sys.executable, "-m", "edgetraj.cli", "train", "--data", str(rec), "--quiet"]
    for o in overrides:
        cmd += ["--set", o]
    procs = [subprocess.Popen(cmd + ["--out", str(o)], stdout=subprocess.DEVNULL)
             for o in outs]
    if any(p.wait() != 0 for p in procs):
        raise RuntimeError("bench_ddp: an independent training failed")
    steady = [statistics.median(_epoch_seconds(o)[1:]) for o in outs]
    windows = json.loads((outs[0] / "run.json").read_text())["windows"]["train"]
    return {"workers": " + ".join(["1"] * n) + " fresh process" + ("es" if n > 1 else ""),
            "steady_epoch_s": [round(x, 2) for x in steady],
            "windows_per_s": round(sum(windows / x for x in steady), 1)}


def duplicated_frames(rec: Path, overrides: list[str], workers: int) -> dict:
    """Encoder passes of one epoch's batches: one process encodes each batch's unique frames
    once; `workers` ranks encode every frame their own windows use."""
    from edgetraj.config import load_config
    from edgetraj.data.dataset import load_dataset
    from edgetraj.train.ddp import split_batch
    from edgetraj.train.loop import _epoch_batches

    cfg = load_config(None, overrides)
    tr = load_dataset([rec], cfg.data, progress=False).split("train")
    one = ranks = 0
    for idx in _epoch_batches(tr, cfg, np.random.default_rng(cfg.train.seed)):
        one += len(np.unique(tr.frame_idx[idx]))
        ranks += sum(len(np.unique(tr.frame_idx[s]))
                     for s in split_batch(tr.frame_idx, idx, workers))
    return {"frames_one_process": one, "frames_all_ranks": ranks,
            "encoder_work_per_rank": round(ranks / workers / one, 3)}


def to_markdown(r: dict) -> str:
    cpu = r["machine"]
    flags = ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in cpu["flags"].items())
    w = r["workers"]
    lines = [f"CPU: {cpu['cpu']}, {cpu['cores']} cores; flags: {flags}", "",
             f"{r['frames']} frames, {r['train_windows']} train windows, batch "
             f"{r['batch_size']}, {r['epochs']} epochs, 1 torch thread per worker"
             + (f"; --set {' '.join(r['overrides'])}" if r.get("overrides") else ""), "",
             "| repeat | workers | windows/s | epoch s | cores got | CPU ms per window | "
             "ratio | set-up s (Ray, workers) | load before / after |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for i, pair in enumerate(r["pairs"], 1):
        for x in pair:
            lines.append(f"| {i} | {x['workers']} | {x['windows_per_s']} | "
                         f"{x['steady_epoch_s']} | {x.get('cores_got', '')} | "
                         f"{x.get('cpu_ms_per_window', '')} | {x.get('ratio', '')} | "
                         f"{x.get('set_up_s', '')} | {x['load_before']} / {x['load_after']} |")
    d = r["duplication"]
    eff = r["cpu_efficiency"]
    lines += ["", f"**ratio {w} workers / 1 (goal >= {GOAL_RATIO}): {r['ratio']}** (median "
              f"of the repeats)", "",
              f"CPU per window, 1 worker / {w} workers' sum: {eff} (median). On a loaded "
              f"machine {w} processes get more of the CPU than one, so the ratio above mixes "
              f"that in; with {w} idle cores the ratio is at most {w} x {eff} = "
              f"{round(w * eff, 2)} (the waits for the all-reduces use no CPU and come on top).",
              "",
              f"Frames encoded per epoch: {d['frames_one_process']} by one process, "
              f"{d['frames_all_ranks']} by the {w} ranks together (a frame that windows on "
              f"two ranks use is encoded on both; each rank encodes "
              f"{d['encoder_work_per_rank']} of the one process's frames)."]
    if r.get("control_ratio") is not None:
        lines += ["", f"Control: two fresh single-process trainings at once reach "
                  f"{r['control_ratio']}x one fresh process alone (median of the repeats): "
                  f"the most any 2-process scheme gets on this machine, before DDP's "
                  f"all-reduces and duplicated frames. Against that fresh process, "
                  f"{w} workers reach {r['ratio_vs_fresh']}x."]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=50)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--md", type=Path, default=None)
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="SECTION.FIELD=VALUE", help="a config override for every run, "
                    "e.g. train.ddp_batchnorm=local (repeatable)")
    ap.add_argument("--control", action="store_true",
                    help="also time two independent single-process trainings at once")
    args = ap.parse_args(argv)
    from _fixtures import synthetic_recording

    overrides = [f"train.epochs={args.epochs}", f"train.batch_size={args.batch_size}",
                 "train.threads=1", "train.patience=1000", *args.overrides]
    pairs = []
    with tempfile.TemporaryDirectory(prefix="edgetraj-bench-ddp-") as tmp:
        work = Path(tmp)
        os.environ.setdefault("EDGETRAJ_CACHE", str(work / "cache"))  # the workers inherit it
        rec = synthetic_recording(work / "rec", n_frames=args.frames)
        dup = duplicated_frames(rec, overrides, args.workers)  # also warms the frame store
        for i in range(args.repeats):
            pair = []
            for workers in (1, args.workers):
                load0 = _load()
                row = _one(rec, work / f"run-{i}-{workers}", overrides, workers)
                pair.append(row | {"load_before": load0, "load_after": _load()})
                print(f"repeat {i + 1}, {workers} worker(s): {row}", file=sys.stderr, flush=True)
            pair[1]["ratio"] = round(pair[1]["windows_per_s"] / pair[0]["windows_per_s"], 2)
            pair[1]["cpu_efficiency"] = round(pair[0]["cpu_ms_per_window"]
                                              / pair[1]["cpu_ms_per_window"], 3)
            if args.control:
                for n in (1, 2):
                    load0 = _load()
                    c = _independent(rec, work / f"control-{i}", overrides, n)
                    c["load_before"], c["load_after"] = load0, _load()
                    pair.append(c)
                    print(f"repeat {i + 1}, control: {c}", file=sys.stderr, flush=True)
                fresh = pair[2]["windows_per_s"]
                pair[3]["ratio"] = round(pair[3]["windows_per_s"] / fresh, 2)
                pair[1]["ratio_vs_fresh"] = round(pair[1]["windows_per_s"] / fresh, 2)
            pairs.append(pair)
        from edgetraj.config import load_config
        from edgetraj.data.dataset import load_dataset

        windows = len(load_dataset([rec], load_config(None, overrides).data,
                                   progress=False).split("train"))
    result = {"frames": args.frames, "epochs": args.epochs, "batch_size": args.batch_size,
              "overrides": args.overrides,
              "workers": args.workers, "train_windows": windows, "pairs": pairs,
              "ratio": round(statistics.median(p[1]["ratio"] for p in pairs), 2),
              "cpu_efficiency": round(statistics.median(p[1]["cpu_efficiency"]
                                                        for p in pairs), 3),
              "control_ratio": round(statistics.median(p[3]["ratio"] for p in pairs), 2)
              if args.control else None,
              "ratio_vs_fresh": round(statistics.median(p[1]["ratio_vs_fresh"]
                                                        for p in pairs), 2)
              if args.control else None,
              "goal_ratio": GOAL_RATIO, "duplication": dup, "machine": _cpu(),
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    md = to_markdown(result)
    print(md)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    if args.md:
        args.md.write_text(f"# bench_ddp ({result['date']})\n\n{md}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
