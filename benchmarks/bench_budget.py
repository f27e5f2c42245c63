"""How long `edgetraj budget` takes to count the default model (goal, issue 5: under 1 s).

    .venv/bin/python benchmarks/bench_budget.py [--repeats 20] [--export DIR]

Makes a fresh run and export of the default architecture (benchmarks/_fixtures.py; a short
training: counting does not depend on the weights) unless --export points at an existing
export folder, then times `edgetraj.budget.count_model` (load, validate, shape inference,
count, peak memory) and the whole verdict on every exported model, in this process, and the
CLI end to end in a fresh interpreter (Python start-up and imports included). Writes
benchmarks/results/budget.md and budget.json with the figures, the counts and the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
GOAL_S = 1.0
MODELS = ("model.fp32.onnx", "model.int8.onnx", "encoder.int8.onnx", "temporal.int8.onnx")


def _machine() -> dict:
    from _fixtures import cpu_model

    cpu = cpu_model()
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "load_average_1m": os.getloadavg()[0]}


def _times(fn, repeats: int) -> dict:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(ts), "max_s": max(ts), "min_s": min(ts)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--export", type=Path, default=None, help="Existing export folder.")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from edgetraj.budget import count_model, load_device, verdict

    with tempfile.TemporaryDirectory() as tmp:
        export = args.export
        if export is None:
            from _fixtures import fresh_export, fresh_run, synthetic_recording

            rec = synthetic_recording(Path(tmp) / "rec")
            run, _ = fresh_run(Path(tmp), rec)
            export = Path(tmp) / "export"
            fresh_export(run, export)
        rows = {}
        device = load_device("ethos-u55-256")
        for name in MODELS:
            path = export / name
            c = count_model(path)
            rows[name] = {
                "bytes": path.stat().st_size, "nodes": len(c.nodes),
                "total_macs": c.total_macs, "int8_coverage": c.int8_coverage,
                "count": _times(lambda p=path: count_model(p), args.repeats),
                "count_and_verdict": _times(
                    lambda p=path: verdict(count_model(p), device, 10), args.repeats),
            }
        cli = [str(Path(sys.executable).with_name("edgetraj")), "budget", "--model",
               str(export / "model.int8.onnx"), "--json"]
        cli_t = _times(lambda: subprocess.run(cli, capture_output=True, check=False),
                       max(3, args.repeats // 4))
    worst = max(r["count"]["median_s"] for r in rows.values())
    out = {"goal_s": GOAL_S, "met": worst < GOAL_S, "worst_median_count_s": worst,
           "models": rows, "cli_end_to_end": cli_t, "machine": _machine(),
           "repeats": args.repeats}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "budget.json").write_text(json.dumps(out, indent=2) + "\n")
    lines = ["# `edgetraj budget`: time to count the default model", "",
             f"Goal (issue 5): under {GOAL_S:g} s. Worst median count: {worst * 1e3:.1f} ms "
             f"({'met' if out['met'] else 'NOT met'}).", "",
             "| model | bytes | nodes | MACs | int8 coverage | count median / max | "
             "count + verdict median |", "|---|---:|---:|---:|---:|---:|---:|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['bytes']:,} | {r['nodes']} | {r['total_macs']:,} | "
                     f"{r['int8_coverage'] * 100:.1f} % | {r['count']['median_s'] * 1e3:.1f} / "
                     f"{r['count']['max_s'] * 1e3:.1f} ms | "
                     f"{r['count_and_verdict']['median_s'] * 1e3:.1f} ms |")
    m = out["machine"]
    lines += ["", f"CLI end to end (fresh interpreter, imports included, `--json`): median "
              f"{cli_t['median_s']:.2f} s.", "",
              f"Machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, load average "
              f"{m['load_average_1m']:.2f} (the machine is shared: compare medians)."]
    (RESULTS / "budget.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0 if out["met"] else 1


if __name__ == "__main__":
    sys.exit(main())
