"""The peers at their best (issue 24): ORT and OpenVINO on every model, each set up as well
as it can be, and bench's OpenVINO figure checked against OpenVINO's own benchmark_app.

    .venv/bin/python benchmarks/bench_peers.py [--runs 300] [--repeats 2] [--app-repeats 3]
        [--export DIR] [--out benchmarks/results]

1. exports a fresh default-architecture model (one epoch on the synthetic drive) unless
   --export names an export folder;
2. times, interleaved round by round on 2 pinned cores with frames of the recording, the
   FP32 and INT8 window and step models on ORT (`sess.run` and IO binding), on OpenVINO
   (bench/ov_runner.py) and, for the window models, on the old OpenVINO runner (ONNX file
   compiled as it is, a dict per call, no pinning) for the record; `--repeats` times, and
   names the fastest runtime per model;
3. times each model alone beside its IO-binding twin (`--io-runs` rounds, `--repeats`
   times): the per-round ratio decides, per kind of model, whether bench feeds ORT through
   IO binding (edgetraj.bench.runners.ORT_IO_BINDING);
4. cross-checks each model's OpenVINO p50 with benchmark_app (`-hint none -nstreams 1
   -nthreads N`, batch reshaped to 1, same pinned cores), alternating the two tools
   `--app-repeats` times: the median of bench p50 / benchmark_app median must be within
   10 % of 1;
5. writes peers.md and peers.json to --out.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _fixtures  # noqa: E402

MODELS = ("model.fp32.onnx", "model.int8.onnx", "step.fp32.onnx", "step.int8.onnx")
AGREEMENT = 0.10  # bench's OpenVINO p50 within 10 % of benchmark_app's median


def old_openvino_runner(path):
    """The OpenVINO runner as it was before issue 24, for the record: the ONNX file compiled
    with its dynamic batch, the LATENCY hint, no explicit pinning, a dict per call."""
    def make(threads, batch, pool):
        import openvino as ov

        from edgetraj.bench.runners import window_feeds
        from edgetraj.bench.timing import Runner
        from edgetraj.runtime.session import make_session

        _, _, feeds = window_feeds(path, make_session(path, threads=1), batch, pool)
        req = ov.Core().compile_model(str(path), "CPU", {
            "INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY",
            "NUM_STREAMS": 1}).create_infer_request()
        return Runner(f"openvino (old runner) {Path(path).name}", "openvino-old",
                      lambda i: req.infer(feeds[i]), {"path": str(path)}, settle_s=0.001)
    return make


def io_binding_runner(path):
    def make(threads, batch, pool):
        from edgetraj.bench.runners import window_runner

        return window_runner(path, threads, batch, pool, False, io_binding=True)
    return make


def comparison(paths: list[Path], rec: Path, args) -> list[dict]:
    """Every model on every runtime setting, interleaved, `args.repeats` times."""
    from edgetraj.bench.harness import format_table, run_bench

    out = []
    for k in range(args.repeats):
        print(f"bench_peers: comparison {k + 1}/{args.repeats}", file=sys.stderr, flush=True)
        r = run_bench(paths, threads=args.threads, warmup=args.warmup, runs=args.runs,
                      data=rec, openvino=paths, io_binding=False,
                      extra=[io_binding_runner(p) for p in paths]
                      + [old_openvino_runner(p) for p in paths[:2]])
        print(format_table(r), flush=True)
        out.append(r)
    return out


def io_binding_pass(paths: list[Path], rec: Path, args) -> list[dict]:
    """Each model alone with its IO-binding twin, interleaved, `args.repeats` times: the
    median per-round ratio IO binding / sess.run decides edgetraj.bench.harness's
    ORT_IO_BINDING default."""
    from edgetraj.bench.harness import run_bench

    out = []
    for path in paths:
        name, reps = path.name, []
        for k in range(args.repeats):
            print(f"bench_peers: {name} io binding vs run {k + 1}/{args.repeats}",
                  file=sys.stderr, flush=True)
            r = run_bench([path], threads=args.threads, warmup=args.warmup,
                          runs=args.io_runs, data=rec, io_binding=False,
                          extra=[io_binding_runner(path)])
            plain, bound = r["models"]
            reps.append({"run_p50_ms": plain["p50_ms"], "io_binding_p50_ms": bound["p50_ms"],
                         "round_ratio": bound["ratio_per_round_median"],
                         "load_1m": r["environment"]["load_average_1m"]})
        out.append({"model": name, "repeats": reps,
                    "median_round_ratio": float(np.median([x["round_ratio"] for x in reps]))})
    return out


def openvino_recipe_models(folder: Path | None, work: Path) -> list[Path]:
    """The INT8 window and step models of an `export --runtime openvino` folder, copied to
    distinct names (the tables name models by file name)."""
    import shutil

    if folder is None:
        return []
    out = []
    for name in ("model.int8.onnx", "step.int8.onnx"):
        dst = work / name.replace(".int8.", ".int8-openvino.")
        shutil.copyfile(folder / name, dst)
        out.append(dst)
    return out


def _per_repeat(reps: list[dict], key: str, fmt: str) -> str:
    return " / ".join(format(x[key], fmt) for x in reps)


def io_binding_lines(passes: list[dict]) -> list[str]:
    lines = ["| model | sess.run p50 ms per repeat | IO binding p50 ms per repeat | IO binding / "
             "run, per-round median per repeat | median |", "|---|---|---|---|---:|"]
    for p in passes:
        reps = p["repeats"]
        lines.append(f"| {p['model']} | {_per_repeat(reps, 'run_p50_ms', '.3f')} | "
                     f"{_per_repeat(reps, 'io_binding_p50_ms', '.3f')} | "
                     f"{_per_repeat(reps, 'round_ratio', '.3f')} | "
                     f"{p['median_round_ratio']:.3f} |")
    return lines


def benchmark_app_ms(model: Path, shapes: dict, threads: int, runs: int,
                     cores: list[int]) -> tuple[dict, str]:
    """benchmark_app's median and min latency (ms) on `model`, pinned to `cores`, and the
    command."""
    shape = ",".join(f"{k}[{','.join(map(str, v))}]" for k, v in shapes.items())
    # the wheel's benchmark_app entry point, run by this interpreter (its module has no
    # __main__ guard, so `python -m` would import it and exit without measuring)
    cmd = [sys.executable, "-c", "import sys; from openvino.tools.benchmark.main import main; "
           "sys.argv[0] = 'benchmark_app'; sys.exit(main())", "-m", str(model), "-d", "CPU",
           "-hint", "none", "-nstreams", "1", "-nthreads", str(threads), "-niter", str(runs),
           "-api", "sync", "-shape", shape]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False,
                         preexec_fn=lambda: os.sched_setaffinity(0, cores))
    found = {k: re.search(rf"{k}:\s+([\d.]+)\s*(ms|us)", res.stdout)  # us below 1 ms
             for k in ("Median", "Min")}
    if res.returncode != 0 or not all(found.values()):
        tail = (res.stderr or res.stdout).strip().splitlines()[-1:]
        raise RuntimeError(f"benchmark_app failed on {model}: {tail}")
    ms = {k.lower(): float(m.group(1)) * (1e-3 if m.group(2) == "us" else 1.0)
          for k, m in found.items()}
    return ms, "benchmark_app " + " ".join(cmd[3:])


def _bench_alone(model: Path, args) -> dict:
    """bench's OpenVINO runner timed alone (as benchmark_app times it): its result row."""
    from edgetraj.bench.harness import run_bench

    r = run_bench([], threads=args.threads, warmup=args.warmup, runs=args.runs,
                  openvino=[model])
    return {**r["models"][0], "load_1m": r["environment"]["load_average_1m"],
            "environment": r["environment"]}


def cross_check(paths: list[Path], args) -> list[dict]:
    """bench's OpenVINO runner alone vs benchmark_app per model, alternating which tool
    runs first (the first repeat is bench's: it resolves the shapes benchmark_app gets).
    Like is compared with like: benchmark_app reports each call's request.latency
    (openvino/tools/benchmark/benchmark.py, `times.append(request.latency)`), the time
    inside OpenVINO, so bench's figure checked is the same property of its own calls
    (`runtime_own_p50_ms`); its wall-clock p50, which adds the Python call, is beside it."""
    from edgetraj.bench.pinning import pin_cores

    cores = pin_cores(args.threads)
    out = []
    for path in paths:
        name, reps, shapes = path.name, [], None
        for k in range(args.app_repeats):
            print(f"bench_peers: {name} vs benchmark_app {k + 1}/{args.app_repeats}",
                  file=sys.stderr, flush=True)
            if k % 2 == 1:
                app, cmd = benchmark_app_ms(path, shapes, args.threads, args.runs, cores)
                m = _bench_alone(path, args)
            else:
                m = _bench_alone(path, args)
                shapes = m["input_shapes"]
                app, cmd = benchmark_app_ms(path, shapes, args.threads, args.runs, cores)
            reps.append({"bench_own_p50_ms": m["runtime_own_p50_ms"],
                         "bench_p50_ms": m["p50_ms"], "app_median_ms": app["median"],
                         "ratio": m["runtime_own_p50_ms"] / app["median"],
                         "wall_ratio": m["p50_ms"] / app["median"],
                         "call_overhead_ms": m["call_overhead_p50_ms"],
                         "bench_min_ms": m["min_ms"],
                         "app_min_ms": app["min"], "min_ratio": m["min_ms"] / app["min"],
                         "load_1m": m["load_1m"], "command": cmd,
                         "first": "benchmark_app" if k % 2 == 1 else "bench"})
        ratio = float(np.median([x["ratio"] for x in reps]))
        out.append({"model": name, "repeats": reps, "median_ratio": ratio,
                    "median_wall_ratio": float(np.median([x["wall_ratio"] for x in reps])),
                    "median_call_overhead_ms": float(np.median([x["call_overhead_ms"]
                                                                for x in reps])),
                    "environment": m["environment"],
                    "median_min_ratio": float(np.median([x["min_ratio"] for x in reps])),
                    "agrees_within_10_percent": abs(ratio - 1) <= AGREEMENT})
    return out


def _p50(r: dict, name: str) -> float | None:
    return next((m["p50_ms"] for m in r["models"] if m["name"] == name), None)


def comparison_lines(results: list[dict]) -> list[str]:
    lines = ["| model | ORT run p50 ms | ORT IO binding p50 ms | OpenVINO p50 ms | old "
             "OpenVINO runner p50 ms | OpenVINO / ORT | fastest |",
             "|---|---|---|---|---|---|---|"]
    for name in [Path(p).name for p in results[0]["fastest_runtime"]]:
        ort_name = f"step {name}" if name.startswith("step") else name
        ov_name = f"openvino {'step ' if name.startswith('step') else ''}{name}"
        cols = []
        for runner in (ort_name, f"{ort_name} (io binding)", ov_name,
                       f"openvino (old runner) {name}"):
            vals = [_p50(r, runner) for r in results]
            cols.append(" / ".join("-" if v is None else f"{v:.3f}" for v in vals))
        ratio = " / ".join(f"{_p50(r, ov_name) / _p50(r, ort_name):.2f}" for r in results)
        fastest = " / ".join(next(f["runtime"] + (" (io binding)" if "io binding" in
                                                   f["runner"] else "")
                                  for p, f in r["fastest_runtime"].items()
                                  if Path(p).name == name) for r in results)
        lines.append(f"| {name} | {' | '.join(cols)} | {ratio} | {fastest} |")
    return lines


def cross_check_lines(checks: list[dict]) -> list[str]:
    lines = ["Both columns of OpenVINO's time are request.latency, the time inside OpenVINO "
             "(what benchmark_app reports); bench's wall-clock p50 adds the Python call "
             "(copy in, infer()), shown as its own ratio and overhead.", "",
             "| model | bench request.latency p50 ms per repeat | benchmark_app median ms per "
             "repeat | ratio per repeat | median ratio | within 10 % | bench wall p50 / app, "
             "median | call overhead ms, median | min / min, median |",
             "|---|---|---|---|---:|---|---:|---:|---:|"]
    for c in checks:
        reps, agree = c["repeats"], "yes" if c["agrees_within_10_percent"] else "**no**"
        lines.append(f"| {c['model']} | {_per_repeat(reps, 'bench_own_p50_ms', '.3f')} | "
                     f"{_per_repeat(reps, 'app_median_ms', '.3f')} | "
                     f"{_per_repeat(reps, 'ratio', '.2f')} | {c['median_ratio']:.3f} | {agree} | "
                     f"{c['median_wall_ratio']:.3f} | {c['median_call_overhead_ms']:.3f} | "
                     f"{c['median_min_ratio']:.3f} |")
    return lines


def report(results: list[dict], io_passes: list[dict], checks: list[dict], argv) -> str:
    from edgetraj.bench.format import cpu_flags

    env = (results or checks)[0]["environment"]
    loads = [r["environment"]["load_average_1m"] for r in results] or \
        [x["load_1m"] for c in checks for x in c["repeats"]]
    lines = ["# The peers at their best: ORT and OpenVINO, checked against benchmark_app", "",
             f"Made by `python benchmarks/bench_peers.py {' '.join(argv)}`. Host: "
             f"{env['cpu']['model']} (flags: {cpu_flags(env)}), {env['machine_cores']} cores, "
             f"{env['threads']} threads pinned; openvino {env['openvino']}, onnxruntime "
             f"{env['onnxruntime']}. Load average (1 min) at the end of each bench run: "
             f"{min(loads)}-{max(loads)}: a shared, loaded machine, so absolute times are "
             "noisy; compare within a repeat."]
    if results:
        lines += ["", "## Side by side (p50 per repeat, interleaved round by round)", ""]
        lines += comparison_lines(results)
        lines += ["", "## ORT: IO binding vs sess.run, each model alone with its twin", ""]
        lines += io_binding_lines(io_passes)
    lines += ["", "## bench's OpenVINO runner vs benchmark_app (alternating)", ""]
    return "\n".join(lines + cross_check_lines(checks) + [""])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=2, help="of the side-by-side comparison")
    ap.add_argument("--app-repeats", type=int, default=7, help="of the benchmark_app check")
    ap.add_argument("--check-only", action="store_true", help="only the benchmark_app check")
    ap.add_argument("--io-runs", type=int, default=1000, help="rounds of each IO-binding pass")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--export", type=Path, help="an export folder (default: export afresh)")
    ap.add_argument("--openvino-export", type=Path, metavar="DIR",
                    help="an `export --runtime openvino` folder of the same run: its INT8 "
                         "window and step models are timed too (as *.int8-openvino.onnx)")
    ap.add_argument("--out", type=Path, default=_fixtures.ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)

    from edgetraj.atomic import write_json, write_text

    with tempfile.TemporaryDirectory(prefix="edgetraj-peers-") as tmp:
        work = Path(tmp)
        rec = _fixtures.synthetic_recording(work / "rec")
        e = _fixtures.export_or_fresh(work, rec, args.export, "bench_peers")
        paths = [e / m for m in MODELS] + openvino_recipe_models(args.openvino_export, work)
        results = [] if args.check_only else comparison(paths, rec, args)
        io_passes = [] if args.check_only else io_binding_pass(paths, rec, args)
        checks = cross_check(paths, args)
    text = report(results, io_passes, checks, argv or sys.argv[1:])
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "peers.json", {"comparison": results, "io_binding": io_passes,
                                         "benchmark_app": checks})
    write_text(args.out / "peers.md", text)
    return 0 if all(c["agrees_within_10_percent"] for c in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
