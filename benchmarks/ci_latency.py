"""CI latency check: INT8 must be faster than FP32 on the window model.

    .venv/bin/python benchmarks/ci_latency.py [--runs 300] [--attempts 3] [--max-ratio 1.0]

Trains the default architecture for one epoch on the synthetic recording, exports FP32 and
INT8 (`edgetraj.export.pipeline.export_run`), then runs both interleaved on 2 pinned cores and prints
the table. The verdict is the median over rounds of INT8 time / FP32 time in the same round,
which shrugs off drift and outliers on a shared machine; if it is not below --max-ratio the
bench is repeated (up to --attempts) before failing with exit code 3, edgetraj's code for a
failed verdict. Set-up problems exit 2; exit 1 is a crash (a bug), as for `edgetraj`.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _fixtures  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--attempts", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--max-ratio", type=float, default=1.0,
                    help="INT8/FP32 median per-round ratio must be below this")
    ap.add_argument("--work", type=Path, default=None, help="keep the artefacts here")
    args = ap.parse_args(argv)

    from edgetraj.bench.harness import format_table, run_bench
    from edgetraj.errors import EdgetrajError

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="edgetraj-ci-latency-") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        try:
            rec = _fixtures.synthetic_recording(work / "rec")
            run, _ = _fixtures.fresh_run(work, rec)
            exp = _fixtures.fresh_export(run, work / "export", streaming=False)
            fp32, int8 = work / "export" / "model.fp32.onnx", work / "export" / "model.int8.onnx"
            print(f"ci_latency: exported {fp32.name} and {int8.name} "
                  f"(export status {exp['status']}; accuracy is not judged here) in "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
            ratios = []
            for attempt in range(1, args.attempts + 1):
                r = run_bench([fp32, int8], threads=args.threads, warmup=args.warmup,
                              runs=args.runs)
                ratio = r["models"][1]["ratio_per_round_median"]
                ratios.append(ratio)
                print(format_table(r), flush=True)
                verdict = "PASS" if ratio < args.max_ratio else f"not below {args.max_ratio}"
                print(f"ci_latency: attempt {attempt}/{args.attempts}: INT8/FP32 median "
                      f"per-round ratio {ratio:.3f} (p50 ratio {r['models'][1]['ratio_p50']:.3f})"
                      f" -> {verdict}", flush=True)
                if ratio < args.max_ratio:
                    print(f"ci_latency: OK in {time.perf_counter() - t0:.0f} s")
                    return 0
        except EdgetrajError as e:
            print(f"ci_latency: error: {e}", file=sys.stderr)
            return 2
    print(f"ci_latency: FAIL: INT8/FP32 on the window model was not below {args.max_ratio} "
          f"(INT8 not faster enough) in {args.attempts} interleaved attempts (median per-round "
          f"ratios {', '.join(f'{x:.3f}' for x in ratios)})", file=sys.stderr)
    return 3


if __name__ == "__main__":
    sys.exit(main())
