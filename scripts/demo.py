"""The main job end to end on the embedded default data, as a user would type it.

    simulate (Level 1) -> inspect -> train (the recommended model, and the paper's
    image-only one beside it) -> evaluate both -> export the recommended one (FP32 + INT8)
    -> budget -> bench -> predict (the first drive)

The recommended model fuses the car's own speed and yaw rate and predicts a correction to a
constant-curvature-and-acceleration extrapolation (docs/results.md): it is what we deploy.
The paper's model sees images only; the demo shows it beside the other, on the same split.
The default data is four Level 1 drives (seeds 0-3; 2,220 training windows): on one drive's
555 the correction learns nothing that holds on validation and loses to kinematics from
odometry; on four it beats every baseline (docs/results.md, "The demo as it ships").
EDGETRAJ_DEMO_DRIVES=1 is the quick version (about 2 minutes), with that loss to show.

Each stage is the real `edgetraj` command in a subprocess. A user error or a crash (exit 2
or 1) stops the script with that command's exit code; a failed verdict (exit 3: the INT8
accuracy gate, over budget) is a result to show, so the script goes on, says so in the
summary and exits 3 at the end. The summary is for a person to read.
Everything goes under demo/ (recreated on every run). Takes about 5½ minutes on 2 cores.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = Path(os.environ.get("EDGETRAJ_DEMO_DIR", ROOT / "demo"))
EDGETRAJ = str(Path(sys.executable).with_name("edgetraj"))
# Demo-sized training (the paper's ranges allow 10-40 epochs). Batches made of runs of 3
# consecutive windows encode their shared frames once: an epoch costs about half a plain
# shuffle's, which is what fits four drives into the demo's time (docs/results.md).
TRAIN_SETTINGS = ["--set", "train.window_group=3", "--set", "train.patience=3"]
# The model to deploy on a car with speed and yaw rate on its bus (README, docs/results.md).
# Decoupled weight decay: with Adam's coupled decay its correction to the prior stays on a
# plateau for the first epochs (config.py says why).
RECOMMENDED = ["--set", "model.odometry=true", "--set", "model.prior=cca",
               "--set", "model.standstill_speed=0.1", "--set", "train.target_norm=shared",
               "--set", "train.decoupled_weight_decay=true", "--set", "train.epochs=10"]
# The paper's model, as the paper trains it (Adam); its best epoch on four drives is the 3rd.
PAPER = ["--set", "train.epochs=4"]
EXIT_VERDICT_FAILED = 3  # edgetraj's exit code for a failed verdict (`edgetraj --help`)


def run(stage: str, args: list[str], timings: dict, capture_json: bool = False):
    cmd = [EDGETRAJ, *args]
    print(f"\n=== {stage}: edgetraj {' '.join(args)}", flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, stdout=subprocess.PIPE if capture_json else None, text=True)
    timings[stage] = time.perf_counter() - t0
    if proc.returncode not in (0, EXIT_VERDICT_FAILED):
        print(f"\ndemo: stage '{stage}' failed with exit code {proc.returncode}", file=sys.stderr)
        sys.exit(proc.returncode)
    if proc.returncode == EXIT_VERDICT_FAILED:
        print(f"demo: stage '{stage}': the verdict failed; going on to show the rest",
              file=sys.stderr)
    if capture_json:
        return json.loads(proc.stdout)
    return None


def drive_seeds() -> tuple[int, ...]:
    """One Level 1 drive per seed, 0..EDGETRAJ_DEMO_DRIVES-1 (1000 frames and ~10 s of
    simulation each; the training time grows with them)."""
    raw = os.environ.get("EDGETRAJ_DEMO_DRIVES", "4")
    if not raw.isdigit() or not 1 <= int(raw) <= 32:
        print(f"demo: EDGETRAJ_DEMO_DRIVES={raw!r}: expected a number of drives from 1 to 32",
              file=sys.stderr)
        sys.exit(2)
    return tuple(range(int(raw)))


def main() -> None:
    seeds = drive_seeds()
    if OUT.exists():
        shutil.rmtree(OUT)
    OUT.mkdir(parents=True)
    # the first drive keeps the name the README's commands use
    recs = [OUT / ("level1" if s == 0 else f"level1-seed{s}") for s in seeds]
    rec, run_dir, export, pred_dir = recs[0], OUT / "run", OUT / "export", OUT / "predict"
    data = [a for r in recs for a in ("--data", str(r))]
    paper_dir = OUT / "run-paper"
    timings: dict[str, float] = {}
    t_start = time.perf_counter()

    for s, r in zip(seeds, recs, strict=True):
        run(f"simulate {s}", ["simulate", "--level", "1", "--out", str(r), "--seed", str(s)],
            timings)
    timings = {"simulate": sum(timings.values())}
    insp = run("inspect", ["inspect", *data, "--json"], timings, capture_json=True)
    insp = insp if isinstance(insp, list) else [insp]  # one drive: one report
    run("train", ["train", *data, "--out", str(run_dir), *TRAIN_SETTINGS, *RECOMMENDED],
        timings)
    ev = run("evaluate", ["evaluate", "--run", str(run_dir), *data, "--json",
                          "--plot", str(OUT / "test_paths.png")], timings, capture_json=True)
    run("train paper", ["train", *data, "--out", str(paper_dir), *TRAIN_SETTINGS, *PAPER], timings)
    ev_paper = run("evaluate paper", ["evaluate", "--run", str(paper_dir), *data, "--json"],
                   timings, capture_json=True)

    exp = run("export", ["export", "--run", str(run_dir), "--out", str(export), "--json"],
              timings, capture_json=True)
    budget = run("budget", ["budget", "--model", str(export / "model.int8.onnx"), "--fps", "10",
                            "--json", "--streaming", str(export / "encoder.int8.onnx"),
                            str(export / "temporal.int8.onnx")], timings, capture_json=True)
    bench = run("bench", ["bench", "--model", str(export / "model.fp32.onnx"),
                          "--model", str(export / "model.int8.onnx"),
                          "--model", str(export / "step.int8.onnx"), "--runs", "300",
                          "--warmup", "30", "--json"], timings, capture_json=True)
    pr = run("predict", ["predict", "--model", str(export / "model.int8.onnx"), "--data", str(rec),
                         "--out", str(pred_dir), "--video", "--every", "50", "--json"], timings,
             capture_json=True)

    total = time.perf_counter() - t_start
    print("\n" + "=" * 72)
    print("edgetraj demo summary")
    print("=" * 72)
    tags: dict[str, int] = {}
    for i in insp:
        for k, v in (i.get("tags") or {}).items():
            tags[k] = tags.get(k, 0) + v
    print(f"data      {len(insp)} drive{'s' * (len(insp) > 1)}, {sum(i['frames'] for i in insp)} frames, "
          f"{sum(i['duration_s'] for i in insp):.0f} s, "
          f"{sum(i['path_length_m'] for i in insp):.0f} m driven, "
          f"{sum(i['stops'] for i in insp)} stops  ({OUT}/level1*)")
    if tags:
        print("          tags: " + ", ".join(f"{k} {v}" for k, v in tags.items() if v))
    print(f"model     {run_dir}: images + speed and yaw rate, a correction to the CCA "
          f"extrapolation (test windows: {ev['windows']})")
    print(f"          {'':40s} {'ADE m':>7s} {'FDE m':>7s} {'ARMSE m':>8s} {'AMAPE %':>8s}")
    rows = [("CNN-LSTM recommended (FP32)", ev), ("CNN-LSTM paper, images only", ev_paper)] \
        + list(ev["baselines"].items())
    for name, m in rows:
        print(f"          {name:40s} {m['ade_m']:7.3f} {m['fde_m']:7.3f} {m['armse']:8.3f} "
              f"{m['amape']:8.1f}")
    best = min(ev["baselines"].items(), key=lambda kv: kv[1]["ade_m"])
    print(f"          the recommended model's ADE is {ev['ade_m'] / best[1]['ade_m']:.2f}x the best "
          f"baseline's ({best[0]}); the image-only model's "
          f"{ev_paper['ade_m'] / best[1]['ade_m']:.2f}x")
    acc = exp["accuracy"]
    print(f"          {'INT8 (ONNX Runtime)':40s} {acc['int8']['ade_m']:7.3f} "
          f"{acc['int8']['fde_m']:7.3f}   (INT8 ADE {100 * acc['ade_increase_rel']:+.2f} % vs FP32, "
          f"gate {'passed' if acc['passed'] else 'FAILED'})")
    print(f"plot      {OUT / 'test_paths.png'}")
    print(f"export    {export}: INT8 model {exp['size_ratio_int8_fp32']:.2f}x the FP32 bytes")
    verdict = "WITHIN BUDGET" if budget["within_budget_overall"] else "OVER BUDGET"
    print(f"budget    {budget['total_macs'] / 1e6:.1f} M MACs per window "
          f"({100 * budget['int8_coverage']:.1f} % int8), {budget['required_tops']:.4f} TOPS "
          f"needed at {budget['fps']:g} fps on {budget['device']}: {verdict}")
    print("latency   2 threads, batch 1, interleaved, p50 (ratio to FP32):")
    for m in bench["models"]:
        print(f"          {m['name']:50s} {m['p50_ms']:7.2f} ms  {m['ratio_p50']:.2f}x")
    print(f"predict   {rec.name}: {pr['predicted']} frames, INT8 ADE {pr['metrics']['ade_m']:.3f} m; "
          f"video {pred_dir / 'predictions.mp4'}")
    print("time      " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items())
          + f"; total {total:.0f} s")
    if exp["status"] != "ok" or not budget["within_budget_overall"]:
        sys.exit(EXIT_VERDICT_FAILED)


if __name__ == "__main__":
    main()
