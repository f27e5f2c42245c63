"""Where does bench's OpenVINO request.latency part from benchmark_app's median (issue 24)?
Each way below runs in a fresh process pinned to the same cores, so that nothing of bench's
process (ORT, numpy's threads, the other runners) is around; the ways alternate, `--rounds`
times, `--runs` calls each, and each way's figure is the median request.latency (ms):

  app          benchmark_app -hint none -nstreams 1 -nthreads N -api sync (the peer's own tool)
  sync-random  bench's compile (runtime/openvino_session.py), benchmark_app's input fill
               (uniform 0-255 in every input), request.infer() back to back
  async-random the same, start_async() + wait() (bench's call)
  sync-real    bench's compile, the recording's frames and odometry (bench's inputs), infer()

    python benchmarks/probe_openvino_gap.py MODEL.onnx [...] [--data RECORDING] [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_peers import benchmark_app_ms  # noqa: E402

WAYS = ("app", "sync-random", "async-random", "sync-real")


def child(spec: dict) -> None:
    """One way, in this fresh process: print the median request.latency in ms."""
    import openvino as ov

    from edgetraj.runtime.openvino_session import compile_static

    shapes = {k: tuple(v) for k, v in spec["shapes"].items()}
    compiled = compile_static(ov.Core(), spec["model"], shapes, spec["threads"], "none")
    req = compiled.create_infer_request()
    if spec["fill"] == "random":  # benchmark_app's inputs_filling: uniform(0, 255), seed 0
        rs = np.random.RandomState(np.random.MT19937(np.random.SeedSequence(0)))
        dtypes = {i.get_any_name(): i.get_element_type().to_dtype() for i in compiled.inputs}
        feed = {k: rs.uniform(0, 256 if dtypes[k] == np.uint8 else 255, s).astype(dtypes[k])
                for k, s in shapes.items()}
    else:
        feed = dict(np.load(spec["real"]))
    for name, value in feed.items():
        req.set_tensor(name, ov.Tensor(np.ascontiguousarray(value)))
    times = []
    for j in range(spec["runs"] + 50):
        if spec["call"] == "sync":
            req.infer()
        else:
            req.start_async()
            req.wait()
        if j >= 50:
            times.append(req.latency)
    print(json.dumps({"median_ms": float(np.median(times)), "min_ms": float(np.min(times))}))


def real_feed(model: Path, data: str | None, out: Path) -> dict:
    """bench's first pool entry for `model` (its shapes at batch 1), saved to `out`."""
    from edgetraj.bench.inputs import InputPool
    from edgetraj.bench.model_info import metadata
    from edgetraj.bench.runners import step_feeds, window_feeds
    from edgetraj.runtime.session import make_session

    sess = make_session(model, threads=1, optimization="disable")
    pool = InputPool(1, data)
    if metadata(sess).get("edgetraj.kind") == "step":
        _, _, _, feeds, state = step_feeds(model, sess, 1, pool)
        feed = {**feeds[0], **state}
    else:
        feed = window_feeds(model, sess, 1, pool)[2][0]
    np.savez(out, **feed)
    return {k: list(v.shape) for k, v in feed.items()}


def run_way(way: str, model: Path, shapes: dict, real: Path, args, cores) -> float:
    pin = dict(preexec_fn=lambda: os.sched_setaffinity(0, cores))
    if way == "app":
        return benchmark_app_ms(model, shapes, args.threads, args.runs, cores)[0]["median"]
    call, fill = way.split("-")
    spec = {"model": str(model), "shapes": shapes, "threads": args.threads, "runs": args.runs,
            "call": call, "fill": fill, "real": str(real)}
    res = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)],
                         capture_output=True, text=True, check=True, **pin)
    return json.loads(res.stdout.strip().splitlines()[-1])["median_ms"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("models", nargs="*")
    ap.add_argument("--data")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--runs", type=int, default=1500)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--child")
    args = ap.parse_args(argv)
    if args.child:
        child(json.loads(args.child))
        return 0
    from edgetraj.bench.pinning import pin_cores

    cores = pin_cores(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        for model in map(Path, args.models):
            real = Path(tmp) / f"{model.stem}.npz"
            shapes = real_feed(model, args.data, real)
            ms = {w: [] for w in WAYS}
            for r in range(args.rounds):
                order = WAYS if r % 2 == 0 else WAYS[::-1]
                for way in order:
                    ms[way].append(run_way(way, model, shapes, real, args, cores))
            med = {w: float(np.median(v)) for w, v in ms.items()}
            print(json.dumps({"model": model.name, "shapes": shapes, "rounds": ms,
                              "median_ms": med,
                              "ratio_to_app": {w: med[w] / med["app"] for w in WAYS},
                              "load_1m": round(os.getloadavg()[0], 2)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
