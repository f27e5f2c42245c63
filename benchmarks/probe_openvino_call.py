"""Where bench's OpenVINO p50 exceeds benchmark_app's (issue 24): the same compiled model, run as
bench does (copy in + start_async/wait), as infer() in the calling thread (with or without
shared outputs), without the copy, and the request's own latency property (what
benchmark_app reports). Interleaved rounds; medians and minima in ms.

    .venv/bin/python benchmarks/probe_openvino_call.py MODEL.onnx [ROUNDS]
"""
import sys
import time

import numpy as np
import openvino as ov

from edgetraj.bench.inputs import InputPool
from edgetraj.bench.runners import step_feeds, window_feeds
from edgetraj.runtime.openvino_session import OpenVINORequest, compile_static
from edgetraj.runtime.session import make_session

path, rounds = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 2000
sess = make_session(path, threads=1, optimization="disable")
pool = InputPool(1)
if "step" in path:
    _, _, _, feeds, state = step_feeds(path, sess, 1, pool)
    feeds = [{**f, **state} for f in feeds]
else:
    _, _, feeds = window_feeds(path, sess, 1, pool)
shapes = {k: tuple(v.shape) for k, v in feeds[0].items()}
core = ov.Core()
reqs = {m: OpenVINORequest(compile_static(core, path, shapes, 2, "none"), feeds[0])
        for m in ("async", "infer", "infer_shared", "async_nocopy")}
t = {k: [] for k in ("async", "infer", "infer_shared", "async_nocopy", "latency_prop")}
for r in range(rounds + 100):
    f = feeds[r % len(feeds)]
    for m, q in reqs.items():
        t0 = time.perf_counter_ns()
        if m == "async":
            q.run(f)
        elif m == "infer":
            for n, v in f.items():
                np.copyto(q.inputs[n], v)
            q.request.infer()
        elif m == "infer_shared":
            for n, v in f.items():
                np.copyto(q.inputs[n], v)
            q.request.infer(share_outputs=True)
        else:
            q.request.start_async()
            q.request.wait()
        dt = time.perf_counter_ns() - t0
        if r >= 100:
            t[m].append(dt / 1e6)
            if m == "async":
                t["latency_prop"].append(q.request.latency)
print(path.split("/")[-1], {k: round(float(np.median(v)), 4) for k, v in t.items()},
      "min", {k: round(float(np.min(v)), 4) for k, v in t.items()})
