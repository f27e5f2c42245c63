"""Where the time goes, per operator, in ONNX Runtime and in OpenVINO on the same model
(issue 24: "where ORT stays behind, say which kernels, from a profile of both").

    .venv/bin/python benchmarks/profile_peers.py MODEL.onnx [MODEL2.onnx ...] [--runs 300]
        [--threads 2] [--out benchmarks/results/profile_peers.md]

Each model gets the same fixed-seed inputs on both runtimes (bench/runners.py's feeds; a
step model runs from the zero state). ORT: its own profiler (`enable_profiling`), the
kernel time of every node summed per operator type. OpenVINO: the CPU plugin's performance
counters (`PERF_COUNT`), the real time of every executed node summed per layer type, with
the kernel it chose (`exec_type`: e.g. jit_avx2_I8 or ref_any). The two runtimes fuse
differently (OpenVINO folds a QDQ pair, a bias or an activation into the conv), so compare
totals per stage of the network, not row for row. Profiled runs are slower than timed ones:
use `edgetraj bench` for latency, this for the split.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

from edgetraj.atomic import write_text
from edgetraj.bench.environment import cpu_info
from edgetraj.bench.inputs import InputPool
from edgetraj.bench.model_info import metadata
from edgetraj.bench.runners import step_feeds, window_feeds
from edgetraj.runtime.session import make_session, session_options

WARMUP = 20


def _feed(path: str) -> dict[str, np.ndarray]:
    sess = make_session(path, threads=1, optimization="disable")
    pool = InputPool(batch=1)
    if metadata(sess).get("edgetraj.kind") == "step":
        _, _, _, feeds, state = step_feeds(path, sess, 1, pool)
        return {**feeds[0], **state}
    return window_feeds(path, sess, 1, pool)[2][0]


def ort_profile(path: str, feed: dict, runs: int, threads: int) -> dict[str, float]:
    """Microseconds per run, summed per ONNX operator type, from ORT's own trace."""
    import onnxruntime as ort

    so = session_options(threads, True, "all", None)
    so.enable_profiling = True
    with tempfile.TemporaryDirectory() as tmp:
        so.profile_file_prefix = os.path.join(tmp, "ort")
        sess = ort.InferenceSession(path, sess_options=so, providers=["CPUExecutionProvider"])
        for _ in range(WARMUP + runs):
            sess.run(None, feed)
        trace = json.loads(Path(sess.end_profiling()).read_text())
    per_op: dict[str, float] = defaultdict(float)
    # The trace holds the warm-up too; node events are per run, so keep the last `runs`
    # runs' worth by counting model_run events from the end.
    starts = [e["ts"] for e in trace if e.get("name") == "model_run"]
    first_ts = starts[-runs] if len(starts) >= runs else 0
    for e in trace:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time") and e["ts"] >= first_ts:
            per_op[e["args"].get("op_name", "?")] += e["dur"]
    return {k: v / runs for k, v in per_op.items()}


def openvino_profile(path: str, feed: dict, runs: int, threads: int) -> dict[str, float]:
    """Microseconds per run, summed per (layer type, kernel), from OpenVINO's counters."""
    import openvino as ov

    from edgetraj.runtime.openvino_session import OpenVINORequest, compile_config

    core = ov.Core()
    model = core.read_model(path)
    model.reshape({k: list(v.shape) for k, v in feed.items()})
    compiled = core.compile_model(model, "CPU", {**compile_config(threads, "latency"),
                                                 "PERF_COUNT": True})
    req = OpenVINORequest(compiled, feed)
    per_op: dict[str, float] = defaultdict(float)
    for r in range(WARMUP + runs):
        req.run(feed)
        if r >= WARMUP:
            for info in req.request.profiling_info:
                if info.status == info.Status.EXECUTED:
                    per_op[f"{info.node_type} ({info.exec_type})"] += \
                        info.real_time.total_seconds() * 1e6
    return {k: v / runs for k, v in per_op.items()}


def table(name: str, per_op: dict[str, float]) -> list[str]:
    total = sum(per_op.values())
    rows = [f"| {name} | total | {total:.1f} | 100 % |"]
    for op, us in sorted(per_op.items(), key=lambda kv: -kv[1]):
        if us >= 0.01 * total:
            rows.append(f"| | {op} | {us:.1f} | {100 * us / total:.0f} % |")
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+")
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/profile_peers.md")
    args = ap.parse_args()
    cpu = cpu_info()
    lines = ["# Per-operator profile: ONNX Runtime vs OpenVINO", "",
             f"Made by `python benchmarks/profile_peers.py {' '.join(sys.argv[1:])}`. "
             f"Host: {cpu['model']}, flags {', '.join(k for k, v in cpu['flags'].items() if v)}; "
             f"{args.threads} threads; load average {os.getloadavg()[0]:.2f}. "
             "Microseconds per run from each runtime's own profiler (profiled runs are "
             "slower than timed ones).", ""]
    for path in args.models:
        feed = _feed(path)
        lines += [f"## {Path(path).name}", "", "| runtime | operator (kernel) | µs per run | share |",
                  "|---|---|---:|---:|"]
        lines += table("ORT", ort_profile(path, feed, args.runs, args.threads))
        lines += table("OpenVINO", openvino_profile(path, feed, args.runs, args.threads))
        lines.append("")
    write_text(args.out, "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
