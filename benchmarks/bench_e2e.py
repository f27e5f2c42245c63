"""End to end (issue 23): what a deployed push costs beside the model alone, in one run.

    .venv/bin/python benchmarks/bench_e2e.py [--runs 500] [--warmup 50] [--export DIR]
        [--data REC] [--noise] [--runtime ort|openvino] [--out benchmarks/results]

Exports a fresh default-architecture model (one epoch on the synthetic drive; latency does
not depend on training) unless --export names an export folder, then runs, interleaved
round by round on 2 pinned cores (`run_bench(e2e=...)`): for the INT8 and the FP32 step
model, `Predictor.push(frame_bgr, t)` on camera-size 800x600 BGR frames (decoded PNGs of the
recording, or with --noise fixed-seed noise), the step model's own session run, and
`preprocess_frame` alone; with --runtime openvino the step models and the Predictor run on
OpenVINO (the `bench` extra) instead of ONNX Runtime. Reports push p50 / step p50 (goal <= 1.3x) and the split: the
preprocessing, the model, and the rest of the push (checks, copies, state). Writes
e2e.md and e2e.json to --out.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _fixtures  # noqa: E402


def split_lines(result: dict) -> list[str]:
    from edgetraj.bench.format import cpu_flags

    env = result["environment"]
    flags = cpu_flags(env)
    lines = [f"host: {env['cpu']['model']} (flags: {flags}), {env['threads']} pinned threads "
             f"of {env['machine_cores']} cores; load average (1 min) at the end "
             f"{env['load_average_1m']} (a shared machine: compare the ratios, measured in "
             "the same rounds)", "",
             "| push | push p50 ms | model alone p50 ms | push / model (p50) | per-round "
             "median | preprocess p50 ms | preprocess / model | rest of the push ms | goal "
             "<= 1.3x |", "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for e in result["e2e"]:
        lines.append(f"| {e['push']} | {e['push_p50_ms']:.3f} | {e['model_p50_ms']:.3f} | "
                     f"{e['ratio_p50']:.2f} | {e['ratio_per_round_median']:.2f} | "
                     f"{e['preprocess_p50_ms']:.3f} | {e['preprocess_to_model_p50']:.2f} | "
                     f"{e['rest_p50_ms']:+.3f} | {'met' if e['met'] else 'not met'} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=500)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--export", type=Path, help="an export folder (default: export afresh)")
    ap.add_argument("--data", type=Path, help="recording whose frames are pushed")
    ap.add_argument("--noise", action="store_true", help="push fixed-seed noise instead")
    ap.add_argument("--runtime", choices=["ort", "openvino"], default="ort")
    ap.add_argument("--out", type=Path, default=_fixtures.ROOT / "benchmarks" / "results")
    args = ap.parse_args(argv)

    from edgetraj.atomic import write_json, write_text
    from edgetraj.bench.harness import format_markdown, format_table, run_bench
    from edgetraj.errors import EdgetrajError

    with tempfile.TemporaryDirectory(prefix="edgetraj-e2e-") as tmp:
        work = Path(tmp)
        try:
            rec = args.data or _fixtures.synthetic_recording(work / "rec")
            e = _fixtures.export_or_fresh(work, rec, args.export, "bench_e2e")
            r = run_bench([], threads=args.threads, warmup=args.warmup, runs=args.runs,
                          data=None if args.noise else rec,
                          e2e=[e / "step.int8.onnx", e / "step.fp32.onnx"], progress=True,
                          runtime=args.runtime)
        except EdgetrajError as err:
            print(f"bench_e2e: error: {err}", file=sys.stderr)
            return 2
    print(format_table(r))
    lines = split_lines(r)
    print("\n".join(lines))
    args.out.mkdir(parents=True, exist_ok=True)
    name = "e2e" if args.runtime == "ort" else f"e2e_{args.runtime}"
    write_json(args.out / f"{name}.json", r)
    write_text(args.out / f"{name}.md", "# End to end: Predictor.push vs the step model alone "
               f"({args.runtime})\n\n"
               + "\n".join(lines) + "\n\n" + format_markdown(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
