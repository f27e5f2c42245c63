"""The latency comparison a user makes before choosing a runtime, from a fresh run.

    .venv/bin/python benchmarks/run_latency.py [--runs 2000] [--soak 100000] [--sim-frames 100]

1. trains the default architecture briefly on the synthetic recording (or uses --run/--data),
   recording the training throughput;
2. exports FP32 + INT8 window and streaming models (`edgetraj.export.pipeline.export_run`);
3. runs, interleaved round by round on 2 pinned cores with real frames of the recording:
   ORT FP32, ORT INT8, OpenVINO on the FP32 and INT8 window and the INT8 step model (extra
   `bench`; skipped with a note where it is not installed), streaming FP32 and INT8 (one
   new frame), `Predictor.push` on 800x600 frames beside the step model and
   `preprocess_frame` alone, torch eager FP32; the fastest runtime per model;
4. optionally soaks the INT8 model (--soak N runs) for RSS growth after warm-up, and times the
   simulator (--sim-frames, needs SUMO);
5. writes benchmarks/results/latency.md and latency.json with the command and the machine.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import io
import platform
import shlex
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import os  # noqa: E402

# Before anything imports torch (training does): libgomp's spinning workers would otherwise
# slow torch and the runtime timed after it in each interleaved round (see train/torch_bench.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import _fixtures  # noqa: E402

from edgetraj.atomic import write_json, write_text  # noqa: E402

# The export issue's goals, as (label, numerator, denominator, limit).
GOALS = [
    ("INT8 window p50 <= 0.4x ORT FP32 p50", "ort_int8", "ort_fp32", 0.4),
    ("INT8 window p50 <= 0.9x OpenVINO (default precision) on the FP32 model", "ort_int8",
     "openvino_fp32", 0.9),
    ("streaming INT8 step p50 <= 0.25x INT8 window p50", "step_int8", "ort_int8", 0.25),
]
# The two goals that compare one pair of models are also measured in their own passes, only
# the two models interleaved (the main comparison runs six runtimes in turn, and each one
# evicts the others' weights from the caches, which costs the batch-1 step model most),
# repeated --repeats times with ORT spinning off and on, for the spread.
PAIR_GOALS = [
    ("INT8 window p50 <= 0.4x ORT FP32 p50", "fp32", 0.4),
    ("streaming INT8 step p50 <= 0.25x INT8 window p50", "step", 0.25),
    ("INT8 window p50 <= 0.9x OpenVINO (default precision) on the FP32 model", "openvino", 0.9),
]


def training_figures(run: Path, seconds: float, summary: dict) -> dict:
    import json

    rows = list(csv.DictReader(io.StringIO((run / "metrics.csv").read_text())))
    batch = json.loads((run / "config.json").read_text())["train"]["batch_size"]
    n_train = summary["windows"]["train"]
    last = float(rows[-1]["seconds"])
    return {"windows_train": n_train, "epochs": len(rows), "total_s": round(seconds, 2),
            "last_epoch_s": last, "windows_per_s_last_epoch": round(n_train / last, 1),
            "note": "epoch time includes the validation pass; default architecture, batch "
                    f"{batch}, torch threads 2, OMP_WAIT_POLICY "
                    f"{os.environ.get('OMP_WAIT_POLICY', 'default')}"}


def simulator_figures(work: Path, frames: int) -> dict:
    try:
        import libsumo  # noqa: F401

        from edgetraj.sim import simulate
    except ImportError as e:
        return {"skipped": f"SUMO/libsumo not available ({e})"}
    t0 = time.perf_counter()
    s = simulate(work / "sim", level=1, seed=0, frames=frames)
    total = time.perf_counter() - t0
    timings = s.get("timings", {})
    return {"frames": frames, "total_s": round(total, 2),
            "frames_per_s": round(frames / total, 2),
            "simulate_and_render_s": round(timings.get("simulate_and_render_s", float("nan")), 2),
            "note": "Level 1, 800x600 frames, includes SUMO start-up and the static map"}


def soak_figures(model: Path, runs: int, threads: int) -> dict:
    """`edgetraj bench --model MODEL --runs N --json` in its own, torch-free process (as a
    user runs it), for the RSS after warm-up vs at the end."""
    import json
    import subprocess

    print(f"run_latency: soak, edgetraj bench --model {model.name} --runs {runs} ...",
          file=sys.stderr, flush=True)
    cmd = [sys.executable, "-c", "from edgetraj.cli import main; main()", "bench", "--model",
           str(model), "--runs", str(runs), "--threads", str(threads), "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    s = json.loads(res.stdout)
    return {"command": f"edgetraj bench --model {model.name} --runs {runs} --threads {threads}",
            "runs": runs, "memory": s["memory"], "spinning": s["settings"]["ort_spinning"],
            **{k: s["models"][0][k] for k in ("p50_ms", "p90_ms", "p99_ms")}}


def _by_role(result: dict) -> dict:
    roles = {}
    for m in result["models"]:
        k, p = m["kind"], m.get("precision")
        role = {("onnxruntime", "fp32"): "ort_fp32", ("onnxruntime", "int8"): "ort_int8",
                ("openvino", "fp32"): "openvino_fp32", ("streaming", "fp32"): "stream_fp32",
                ("streaming", "int8"): "stream_int8", ("torch", "fp32"): "torch_fp32",
                ("step", "fp32"): "step_fp32", ("step", "int8"): "step_int8"}.get((k, p))
        if role:
            roles[role] = m
    return roles


def goals(result: dict, spin: dict | None, export: dict) -> list[dict]:
    """Each goal on the main comparison (p50 ratio and median per-round ratio) and, where it
    has the models, on the spinning-on pass (the Predictor's deployed setting)."""
    out = []
    for label, num, den, limit in GOALS:
        g = {"goal": label, "limit": limit}
        for tag, res in (("", result), ("spinning_on_", spin)):
            roles = _by_role(res) if res else {}
            if num in roles and den in roles:
                v = roles[num]["p50_ms"] / roles[den]["p50_ms"]
                g[f"{tag}value"], g[f"{tag}met"] = round(v, 3), v <= limit
            else:
                g[f"{tag}value"], g[f"{tag}met"] = None, None
        roles = _by_role(result)
        if num in roles and den in roles and den == "ort_fp32":
            g["round_ratio"] = round(roles[num]["ratio_per_round_median"], 3)
        out.append(g)
    size = export.get("size_ratio_int8_fp32")
    out.append({"goal": "model.int8.onnx <= 0.3x the bytes of model.fp32.onnx", "limit": 0.3,
                "value": size, "met": None if size is None else size <= 0.3})
    return out


def pair_goal_passes(e: Path, rec: Path, threads: int, warmup: int, runs: int,
                     repeats: int) -> list[dict]:
    """PAIR_GOALS, each as its two models alone, interleaved, `repeats` times per spinning
    setting: the ratio of p50s and the median of per-round ratios of every repeat."""
    from edgetraj.bench.harness import run_bench

    out = []
    for label, what, limit in PAIR_GOALS:
        g = {"goal": label, "limit": limit, "settings": {}}
        for spin in (False, True):
            reps = []
            for k in range(repeats):
                print(f"run_latency: {what} pass, spinning {'on' if spin else 'off'}, "
                      f"{k + 1}/{repeats}", file=sys.stderr, flush=True)
                if what in ("step", "fp32"):
                    other_file = "step.int8.onnx" if what == "step" else "model.fp32.onnx"
                    r = run_bench([e / "model.int8.onnx", e / other_file], threads=threads,
                                  warmup=warmup, runs=runs, data=rec, spinning=spin)
                    win, other = r["models"]
                    if what == "step":
                        value, per_round = other["p50_ms"] / win["p50_ms"], \
                            other["ratio_per_round_median"]
                    else:
                        value, per_round = win["p50_ms"] / other["p50_ms"], \
                            1.0 / other["ratio_per_round_median"]
                else:
                    r = run_bench([e / "model.int8.onnx"], threads=threads, warmup=warmup,
                                  runs=runs, data=rec, spinning=spin,
                                  openvino=[e / "model.fp32.onnx"])
                    if len(r["models"]) < 2:
                        g["skipped"] = r["skipped"][0]["reason"] if r["skipped"] else "no OpenVINO"
                        break
                    win, other = r["models"]
                    value, per_round = win["p50_ms"] / other["p50_ms"], \
                        1.0 / other["ratio_per_round_median"]
                reps.append({"value": round(value, 3), "round_ratio": round(per_round, 3),
                             "p50_ms": [round(win["p50_ms"], 3), round(other["p50_ms"], 3)],
                             "p90_ms": [round(win["p90_ms"], 3), round(other["p90_ms"], 3)],
                             "load_1m": r["environment"]["load_average_1m"]})
            if reps:
                v = sorted(x["value"] for x in reps)
                g["settings"]["on" if spin else "off"] = {
                    "repeats": reps, "min": v[0], "median": v[len(v) // 2], "max": v[-1],
                    "met_every_repeat": v[-1] <= limit, "met_median": v[len(v) // 2] <= limit}
        out.append(g)
    return out


def pair_goal_lines(goals: list[dict]) -> list[str]:
    lines = ["| goal | ORT spinning | p50 ratio per repeat | min / median / max | per-round "
             "median ratio per repeat | p50 ms (INT8 window, other) per repeat | load (1 min) "
             "| limit | met: every repeat / median |",
             "|---|---|---|---|---|---|---|---:|---|"]
    for g in goals:
        if not g["settings"]:
            lines.append(f"| {g['goal']} | - | {g.get('skipped', 'not run')} | | | | | "
                         f"{g['limit']} | n/a |")
        for spin, st in g["settings"].items():
            reps = st["repeats"]

            def col(key, fmt=".3f", reps=reps):
                return " ".join(format(x[key], fmt) for x in reps)

            ms = "; ".join(f"{x['p50_ms'][0]:.2f}, {x['p50_ms'][1]:.2f}" for x in reps)
            lines.append(
                f"| {g['goal']} | {spin} | {col('value')} | "
                f"{st['min']:.3f} / {st['median']:.3f} / {st['max']:.3f} | "
                f"{col('round_ratio')} | {ms} | {col('load_1m', '.1f')} | {g['limit']} | "
                f"{'yes' if st['met_every_repeat'] else '**no**'} / "
                f"{'yes' if st['met_median'] else '**no**'} |")
    return lines


def markdown(report: dict) -> str:
    from edgetraj.bench.harness import format_markdown

    r = report["bench"]
    lines = [
        "# Latency: ORT FP32 / INT8, OpenVINO, streaming, torch eager", "",
        f"Made by `{report['command']}` on {report['date']} (edgetraj {report['edgetraj']}, "
        f"commit {report['commit']}).", "",
        f"Machine: {r['environment']['cpu']['model']}, {r['environment']['machine_cores']} "
        f"cores, {report['machine']}. Load average (1 min) before the bench "
        f"{report['load_before']}, after {r['environment']['load_average_1m']}: the machine "
        f"was shared with other work when these figures were taken, so absolute times are "
        f"noisy; the ratios (interleaved rounds) are the figures to compare.", "",
        f"Model: default architecture ({report['model']}), trained "
        f"{report['training'].get('epochs', '?')} epoch(s) on {report['data']}; batch 1, "
        f"inputs are real frames of that recording. Exported with "
        f"`export_run(..., int8=True, streaming=True, calib_samples=16)`.", "",
        "## Side by side (interleaved round by round)", "", format_markdown(r), "",
        "## Same ORT models (and OpenVINO) with ORT thread spinning on",
        "",
        "`make_session(spinning=True)` spins during a run and stops when it returns "
        "(`session.force_spinning_stop`). Spinning buys a lower p50 on an idle machine and, on "
        "a machine shared with other work, costs a much longer tail, which is why the "
        "Predictor and `edgetraj bench` default to off (the comparison above). Torch is not "
        "in this pass. Under load (see the load average "
        "in its last lines) spinning threads are preempted mid-run and this pass's figures, "
        "ratios included, say more about the neighbours than about the models.", "",
        format_markdown(report["bench_spinning_on"]) if report.get("bench_spinning_on")
        else "not run", "",
        "## Goals of the export issue", "",
        "| goal | spinning off: p50 ratio | (median per-round ratio) | spinning on: p50 ratio "
        "| limit | met (off / on) |", "|---|---:|---:|---:|---:|---|",
    ]

    def fmt(v):
        return "-" if v is None else f"{v:.3f}"

    def yes(m):
        return "n/a" if m is None else ("yes" if m else "**no**")

    for g in report["goals"]:
        lines.append(f"| {g['goal']} | {fmt(g['value'])} | {fmt(g.get('round_ratio'))} | "
                     f"{fmt(g.get('spinning_on_value'))} | {g['limit']} | {yes(g['met'])} / "
                     f"{yes(g.get('spinning_on_met'))} |")
    lines += ["", "### The pair goals, each pair of models alone, repeated", "",
              "Each pass interleaves only the two models of the goal (INT8 and FP32 window; "
              "INT8 window and step model; ORT INT8 window and OpenVINO on the FP32 file), "
              "round by round, with "
              "ORT thread spinning off and on; every pass is one repeat. 'p50 ratio' is "
              "numerator p50 / denominator p50 of that pass.", ""]
    lines += pair_goal_lines(report.get("pair_goals", []))
    soak = report.get("soak")
    lines += ["", "## Soak (INT8 window model)", ""]
    if soak:
        m = soak["memory"]
        lines.append(f"`{soak['command']}` (own process, no torch; ORT spinning "
                     f"{'on' if soak['spinning'] else 'off'}): RSS after warm-up {m['rss_after_warmup_mb']} MB, at the end "
                     f"{m['rss_end_mb']} MB (growth {m['rss_growth_after_warmup_mb']:+.1f} MB, "
                     f"of it in the second half {m['rss_growth_second_half_mb']:+.2f} MB; max "
                     f"after warm-up {m['rss_max_after_warmup_mb']} MB over "
                     f"{m['rss_samples']} samples); p50 {soak['p50_ms']:.3f} ms, p99 "
                     f"{soak['p99_ms']:.3f} ms.")
        lines.append("")
        lines.append(f"RSS trace (MB, evenly spaced after warm-up): "
                     f"{' '.join(f'{x:.1f}' for x in m['rss_trace_mb'])}")
    else:
        lines.append("not run (pass --soak N)")
    t, s = report["training"], report["simulator"]
    lines += ["", "## Training and simulator throughput", ""]
    if "windows_per_s_last_epoch" in t:
        lines.append(f"- training: {t['windows_per_s_last_epoch']} windows/s (last epoch "
                     f"{t['last_epoch_s']} s for {t['windows_train']} windows; {t['note']})")
    else:
        lines.append(f"- training: {t.get('skipped', 'not measured')}")
    if "frames_per_s" in s:
        lines.append(f"- simulator: {s['frames_per_s']} frames/s ({s['frames']} frames in "
                     f"{s['total_s']} s; {s['note']})")
    else:
        lines.append(f"- simulator: {s.get('skipped', 'not measured')}")
    lines += ["", "Reproduce: the command above from the repository root with the `bench` "
              "extra installed (`pip install -c constraints.txt -e '.[bench]'`) for OpenVINO.",
              ""]
    return "\n".join(lines)


def _commit() -> str:
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=_fixtures.ROOT, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, help="use this run folder instead of training one")
    ap.add_argument("--data", type=Path, help="recording (default: the synthetic drive)")
    ap.add_argument("--runs", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--soak", type=int, default=0, help="INT8 soak runs (e.g. 100000)")
    ap.add_argument("--repeats", type=int, default=5,
                    help="repeats of each pair-goal pass, per spinning setting")
    ap.add_argument("--sim-frames", type=int, default=0, help="time the simulator (0: skip)")
    ap.add_argument("--out", type=Path, default=_fixtures.ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)

    from edgetraj import __version__
    from edgetraj.bench.harness import format_table, run_bench
    from edgetraj.train.torch_bench import torch_runner_for

    command = "python benchmarks/run_latency.py " + " ".join(shlex.quote(a) for a in
                                                             (argv or sys.argv[1:]))
    load_before = round(os.getloadavg()[0], 2)
    with tempfile.TemporaryDirectory(prefix="edgetraj-latency-") as tmp:
        work = Path(tmp)
        rec = args.data or _fixtures.synthetic_recording(work / "rec")
        if args.run:
            run, training = args.run, {"skipped": f"used the existing run {args.run}"}
        else:
            print("run_latency: training ...", file=sys.stderr, flush=True)
            run, fig = _fixtures.fresh_run(work, rec, [f"train.epochs={args.epochs}"])
            training = training_figures(run, fig["seconds"], fig["summary"])
        print("run_latency: exporting ...", file=sys.stderr, flush=True)
        exp = _fixtures.fresh_export(run, work / "export")
        e = work / "export"
        print("run_latency: benchmarking ...", file=sys.stderr, flush=True)
        r = run_bench([e / "model.fp32.onnx", e / "model.int8.onnx", e / "step.fp32.onnx",
                       e / "step.int8.onnx"], threads=args.threads,
                      warmup=args.warmup, runs=args.runs, data=rec,
                      openvino=[e / "model.fp32.onnx", e / "model.int8.onnx",
                                e / "step.int8.onnx"],
                      streaming=[(e / "encoder.fp32.onnx", e / "temporal.fp32.onnx"),
                                 (e / "encoder.int8.onnx", e / "temporal.int8.onnx")],
                      e2e=[e / "step.int8.onnx"],  # issue 23: push vs the step model alone
                      extra=[torch_runner_for(run)], progress=True)
        print(format_table(r), flush=True)
        print("run_latency: the ORT models again with spinning on ...", file=sys.stderr,
              flush=True)
        r_spin = run_bench([e / "model.fp32.onnx", e / "model.int8.onnx", e / "step.int8.onnx"],
                           threads=args.threads, warmup=args.warmup, runs=args.runs, data=rec,
                           spinning=True, openvino=[e / "model.fp32.onnx"],
                           streaming=[(e / "encoder.int8.onnx", e / "temporal.int8.onnx")],
                           progress=True)
        print(format_table(r_spin), flush=True)
        pair_goals = pair_goal_passes(e, rec, args.threads, args.warmup, args.runs,
                                      args.repeats)
        print("\n".join(pair_goal_lines(pair_goals)), flush=True)
        soak = soak_figures(e / "model.int8.onnx", args.soak, args.threads) if args.soak \
            else None
        sim = simulator_figures(work, args.sim_frames) if args.sim_frames else \
            {"skipped": "not run (pass --sim-frames N)"}
        cfg = exp["config"]["model"]
        report = {
            "command": command, "date": dt.datetime.now(dt.UTC).strftime(
                "%Y-%m-%d %H:%M UTC"), "edgetraj": __version__, "commit": _commit(),
            "machine": f"{platform.system()} {platform.machine()}, python "
                       f"{platform.python_version()}",
            "load_before": load_before,
            "data": "the synthetic drive of tests/conftest.py (80 frames)" if not args.data
                    else str(args.data),
            "model": f"stem {cfg['stem_channels']}, convs {cfg['conv_channels']}, LSTM "
                     f"{cfg['lstm_layers']}x{cfg['lstm_hidden']}, "
                     f"{exp['config']['data']['image_width']}x"
                     f"{exp['config']['data']['image_height']} input, n_past "
                     f"{exp['config']['data']['n_past']}",
            "export": {k: exp.get(k) for k in ("status", "size_ratio_int8_fp32", "quantization",
                                               "optimized_graph", "accuracy", "warnings")},
            "bench": r, "bench_spinning_on": r_spin, "goals": goals(r, r_spin, exp),
            "pair_goals": pair_goals,
            "soak": soak, "training": training,
            "simulator": sim,
        }
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "latency.json", report)
    write_text(args.out / "latency.md", markdown(report))
    print(f"run_latency: wrote {args.out / 'latency.md'} and latency.json", file=sys.stderr)
    for g in report["goals"]:
        print(f"goal: {g['goal']}: {g['value']} (spinning on: {g.get('spinning_on_value')}; "
              f"limit {g['limit']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
