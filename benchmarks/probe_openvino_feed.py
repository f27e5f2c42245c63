"""Does the way bench feeds OpenVINO explain why its request.latency sits above
benchmark_app's median on some models? One compiled model (bench's static shapes, hint
none, 2 pinned threads), called four ways in interleaved blocks of 300 runs, 6 rounds:

  fixed   the same input, back to back (benchmark_app's pattern)
  cycled  8 inputs copied in turn into the shared tensors (bench's pattern)
  gap     the same input with a 50 us busy wait between calls (bench's Python, exaggerated)
  sync    the same input through infer() (benchmark_app's -api sync)

One JSON line per model: the median request.latency (ms) of each way.

    python benchmarks/probe_openvino_feed.py MODEL.onnx [MODEL.onnx ...]
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from edgetraj.bench.pinning import pin_cores
from edgetraj.runtime.openvino_session import OpenVINORequest, compile_static

WAYS = ("fixed", "cycled", "gap", "sync")
BLOCK, ROUNDS, GAP_S = 300, 6, 50e-6


def probe(path: str, threads: int = 2) -> dict:
    import openvino as ov

    core = ov.Core()
    model = core.read_model(path)
    rng = np.random.default_rng(0)
    specs = {i.get_any_name(): (tuple(1 if d.is_dynamic else d.get_length()
                                      for d in i.get_partial_shape()),
                                i.get_element_type().to_dtype()) for i in model.inputs}
    feeds = [{n: (rng.integers(0, 256, s, dtype=np.uint8) if t == np.uint8
                  else rng.standard_normal(s).astype(t)) for n, (s, t) in specs.items()}
             for _ in range(8)]
    req = OpenVINORequest(compile_static(core, path, {n: s for n, (s, _) in specs.items()},
                                         threads, "none"), feeds[0])
    r = req.request

    def call(way: str, j: int) -> None:
        if way == "cycled":
            req.run(feeds[j % len(feeds)])
            return
        if way == "gap":
            end = time.perf_counter() + GAP_S
            while time.perf_counter() < end:
                pass
        if way == "sync":
            r.infer()
        else:
            r.start_async()
            r.wait()

    for j in range(50):
        call("fixed", j)
    own = {w: [] for w in WAYS}
    for _ in range(ROUNDS):
        for w in WAYS:
            for j in range(BLOCK):
                call(w, j)
                own[w].append(r.latency)
    return {"model": os.path.basename(path),
            **{w: round(float(np.median(v)), 4) for w, v in own.items()},
            "load_1m": round(os.getloadavg()[0], 2)}


def main(argv: list[str]) -> int:
    pin_cores(2)
    for path in argv:
        print(json.dumps(probe(path)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
