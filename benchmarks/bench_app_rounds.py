"""Model files timed by OpenVINO's own benchmark_app, in rounds (issue 24: the peer measured
by its own tool). Each round runs every file once, in turn, so the machine's drift falls on
all of them alike; the figure that decides is each file's median latency over the first
file's in the same round, taken as the median over rounds.

    .venv/bin/python benchmarks/bench_app_rounds.py REF MODEL [MODEL ...] [--rounds 9]
        [--niter 1500] [--threads 2] [--ort FILE ...] [--out benchmarks/results/app_rounds.md]

A file is an ONNX model or an OpenVINO IR (.xml); a dynamic dimension is set to 1 (batch 1,
as bench and benchmark_app -shape time it). benchmark_app runs as bench_peers.py runs it
(`-hint none -nstreams 1 -nthreads N -api sync`, pinned to the cores bench pins).
`--ort FILE` also times FILE on ONNX Runtime with `edgetraj bench`'s runner, alone, in the
same rounds (its p50 is the caller's wall time, which adds the Python call that
benchmark_app's in-runtime latency leaves out: a handicap of ~0.03-0.08 ms for ORT).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _fixtures  # noqa: E402
from bench_peers import benchmark_app_ms  # noqa: E402

ORT_TAG = "ort:"  # a row key for a file timed on ORT rather than by benchmark_app


def static_shapes(path: Path) -> dict[str, list[int]]:
    """The file's input shapes with every dynamic dimension set to 1."""
    import openvino as ov

    return {i.get_any_name(): [d.get_length() if d.is_static else 1
                               for d in i.get_partial_shape()]
            for i in ov.Core().read_model(str(path)).inputs}


def ort_ms(model: Path, threads: int, niter: int) -> dict:
    """`edgetraj bench`'s ORT runner on `model` alone: p50 and min (ms), named as
    benchmark_app's figures are."""
    from edgetraj.bench.harness import run_bench

    m = run_bench([model], threads=threads, warmup=50, runs=niter)["models"][0]
    return {"median": m["p50_ms"], "min": m["min_ms"], "feed": m.get("feed")}


def rounds(paths: list[Path], n: int, niter: int, threads: int,
           ort: list[Path] = ()) -> list[dict]:
    from edgetraj.bench.pinning import pin_cores

    cores, shapes = pin_cores(threads), {p: static_shapes(p) for p in paths}
    out = []
    for k in range(n):
        row = {}
        for p in paths:
            print(f"bench_app_rounds: round {k + 1}/{n}: {p.name}", file=sys.stderr, flush=True)
            row[str(p)] = benchmark_app_ms(p, shapes[p], threads, niter, cores)[0]
        for p in ort:
            print(f"bench_app_rounds: round {k + 1}/{n}: {p.name} on ORT", file=sys.stderr,
                  flush=True)
            row[ORT_TAG + str(p)] = ort_ms(p, threads, niter)
        out.append(row)
    return out


def report(paths: list[Path], result: list[dict], argv: list[str], ort=()) -> str:
    from edgetraj.bench.environment import environment
    from edgetraj.bench.format import cpu_flags
    from edgetraj.bench.pinning import pin_cores

    env = environment(pin_cores(2), 2)
    ref = str(paths[0])
    lines = ["# benchmark_app on each file, in rounds", "",
             f"Made by `python benchmarks/bench_app_rounds.py {' '.join(argv)}`. Host: "
             f"{env['cpu']['model']} (flags: {cpu_flags(env)}), {env['machine_cores']} cores; "
             f"openvino {env.get('openvino')}; load average (1 min) at the end "
             f"{env['load_average_1m']}. Reference: {paths[0]}.", "",
             "| file | benchmark_app median ms per round | / reference, per round | median "
             "ratio | min ms |", "|---|---|---|---:|---:|"]
    for key, label in [(str(p), str(p)) for p in paths] + \
            [(ORT_TAG + str(p), f"{p} on ONNX Runtime (edgetraj bench, wall p50)") for p in ort]:
        med = [r[key]["median"] for r in result]
        ratio = [r[key]["median"] / r[ref]["median"] for r in result]
        lines.append(f"| {label} | {' / '.join(f'{v:.3f}' for v in med)} | "
                     f"{' / '.join(f'{v:.2f}' for v in ratio)} | {np.median(ratio):.3f} | "
                     f"{min(r[key]['min'] for r in result):.3f} |")
    return "\n".join(lines + [""])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", type=Path, nargs="+", help="the first is the reference")
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--niter", type=int, default=1500)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ort", type=Path, action="append", default=[], metavar="FILE",
                    help="also time FILE on ONNX Runtime (edgetraj bench), each round")
    ap.add_argument("--out", type=Path,
                    default=_fixtures.ROOT / "benchmarks" / "results" / "app_rounds.md")
    args = ap.parse_args(argv)
    from edgetraj.atomic import write_json, write_text

    result = rounds(args.models, args.rounds, args.niter, args.threads, args.ort)
    text = report(args.models, result, argv or sys.argv[1:], args.ort)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_text(args.out, text)
    write_json(args.out.with_suffix(".json"), {"models": [str(p) for p in args.models],
                                               "ort": [str(p) for p in args.ort],
                                               "rounds": result})
    return 0


if __name__ == "__main__":
    sys.exit(main())
