"""What a training step costs with train.window_group and train.precision (issue 20).

    .venv/bin/python benchmarks/bench_window_group.py [--rounds 20] [--frames 300]
        [--arms 1:fp32,5:fp32,1:bf16,2:bf16]

The default model and batch size on the test suite's synthetic drive (no downloaded data).
Each round times one training step (forward, backward, Adam) of every arm (window group:
precision; bf16 is torch's CPU autocast, as train.precision = bf16 runs it), interleaved,
so a busy neighbour slows all alike; reports the median seconds per step, the frames
encoded per step, and their ratios to the first arm. Whether the cheaper steps
learn as much is a question of the training curves (docs/results.md, "Window groups"), not
of this script. Writes benchmarks/results/window_group.md and .json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _fixtures  # noqa: E402

RESULTS = _fixtures.ROOT / "benchmarks" / "results"
ARMS = "1:fp32,5:fp32,1:bf16,2:bf16"


def _step_timer(recording: Path, threads: int):
    """(step(group, precision, rng) -> (seconds, frames encoded), train windows, batch
    size, torch version)."""
    import torch

    from edgetraj.config import load_config
    from edgetraj.data.dataset import load_dataset
    from edgetraj.train.loop import (
        batch_loss,
        batch_order,
        batch_tensors,
        make_optimizer,
        set_determinism,
        step_precision,
    )
    from edgetraj.train.model import build_model

    cfg = load_config(None, [f"train.threads={threads}"])
    set_determinism(0, threads)
    ds = load_dataset([recording], cfg.data)
    tr = ds.split("train")
    model = build_model(cfg).train()
    opt = make_optimizer(model, cfg)

    def step(group: int, precision: str, rng: np.random.Generator) -> tuple[float, int]:
        idx = batch_order(len(tr), cfg.train.batch_size, group, rng)[0]
        t0 = time.perf_counter()
        frames, index, odo, target = batch_tensors(ds, tr, idx)
        with step_precision(precision):
            out = model.forward_shared(frames, index, odo)
        loss = batch_loss(model, out.float(), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return time.perf_counter() - t0, len(frames)

    return step, len(tr), cfg.train.batch_size, torch.__version__


def main() -> None:
    from edgetraj.bench.environment import cpu_info
    from edgetraj.bench.format import cpu_flags

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--frames", type=int, default=300, help="frames of the synthetic drive")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--arms", default=ARMS, help="window_group:precision, comma-separated")
    args = ap.parse_args()
    arms = [(int(a.split(":")[0]), a.split(":")[1]) for a in args.arms.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        rec = _fixtures.synthetic_recording(Path(tmp) / "rec", n_frames=args.frames)
        step, n_train, batch, torch_version = _step_timer(rec, args.threads)
        rng = np.random.default_rng(0)
        for arm in arms:  # warm-up: first-call allocations, page-in of the frames
            step(*arm, rng)
        times: dict[tuple, list[float]] = {arm: [] for arm in arms}
        frames: dict[tuple, list[int]] = {arm: [] for arm in arms}
        for _ in range(args.rounds):
            for arm in arms:
                s, f = step(*arm, rng)
                times[arm].append(s)
                frames[arm].append(f)
    rows = {arm: {"window_group": arm[0], "precision": arm[1],
                  "step_median_s": statistics.median(times[arm]),
                  "frames_per_step": statistics.median(frames[arm]),
                  "windows_per_step": batch} for arm in arms}
    base = rows[arms[0]]
    for r in rows.values():
        r["step_ratio"] = r["step_median_s"] / base["step_median_s"]
        r["frames_ratio"] = r["frames_per_step"] / base["frames_per_step"]
    env = {"cpu": cpu_info(), "machine_cores": os.cpu_count(), "threads": args.threads,
           "load_average_1m": round(os.getloadavg()[0], 2), "torch": torch_version}
    result = {"rounds": args.rounds, "train_windows": n_train, "rows": list(rows.values()),
              "environment": env}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "window_group.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"One training step (default model, batch {batch}, {args.threads} torch "
             f"thread(s)), median of {args.rounds} interleaved rounds on a {args.frames}-frame "
             f"synthetic drive; {env['cpu']['model']} (flags: {cpu_flags(env)}), "
             f"{env['machine_cores']} cores, load average (1 min) {env['load_average_1m']}.",
             "", f"| window_group | precision | step s | frames encoded / step | step / "
             f"{arms[0][0]}:{arms[0][1]} | frames / {arms[0][0]}:{arms[0][1]} |",
             "|---|---|---:|---:|---:|---:|"]
    lines += [f"| {r['window_group']} | {r['precision']} | {r['step_median_s']:.3f} | "
              f"{r['frames_per_step']:.0f} | {r['step_ratio']:.2f} | {r['frames_ratio']:.2f} |"
              for r in rows.values()]
    (RESULTS / "window_group.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
