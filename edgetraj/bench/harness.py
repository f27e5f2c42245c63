"""`edgetraj bench`: latency of ONNX models on pinned CPU cores, measured side by side.

How it measures (and why):
- the process is pinned to the first `threads` allowed cores and every runtime gets that many
  intra-op threads, so figures mean "on N cores of this machine", not "on whatever was free";
- the models run interleaved, round by round (A B C A B C ...), so drift on a shared machine
  (turbo, a neighbour's job, thermal) hits all of them alike; besides the p50 ratio we report
  the median of the per-round ratios, which is what CI judges;
- every model of a round gets the same input (real windows of a recording with `data`, else
  a small pool of fixed-seed tensors of the declared shape: latency does not depend on the
  pixel values, but cycling a pool keeps caches honest);
- the garbage collector is paused while timing (collections run between chunks instead) so a
  GC pass does not land in one model's sample;
- current RSS is sampled between chunks: a soak run (`--runs 100000`) shows whether memory
  grows after warm-up.

Never imports torch (the eager baseline is an `extra` runner from train/torch_bench.py);
OpenVINO only when asked for.

This module is the entry point (`run_bench`, and the formatters the CLI prints with); the
parts live beside it: stats.py (percentiles, per-round ratios), timing.py (Runner and the
interleaved loop), inputs.py (the shared input pool), model_info.py (metadata and input
shapes), runners.py (one ORT factory per kind of model), ov_runner.py (OpenVINO), e2e.py
(Predictor.push and preprocess_frame), summary.py (e2e ratios, fastest runtime per model),
pinning.py, environment.py, format.py.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from edgetraj.bench.e2e import e2e_runner, preprocess_runner
from edgetraj.bench.environment import environment
from edgetraj.bench.format import format_markdown, format_table
from edgetraj.bench.inputs import SEED, InputPool
from edgetraj.bench.ov_runner import HINTS, openvino_runner
from edgetraj.bench.pinning import pin_cores, pin_process, restore_affinity, threads_on
from edgetraj.bench.runners import ORT_IO_BINDING, streaming_runner, window_runner
from edgetraj.bench.stats import latency_stats, per_round_ratio_median
from edgetraj.bench.summary import e2e_summary, fastest_runtimes
from edgetraj.bench.timing import Runner, interleave
from edgetraj.errors import EdgetrajError
from edgetraj.runtime.openvino_session import import_openvino
from edgetraj.runtime.predictor import RUNTIMES

# run_bench's callers format its result and write `extra` factories (pool -> Runner)
__all__ = ["InputPool", "Runner", "format_markdown", "format_table", "run_bench"]


def _streaming_pairs(streaming) -> list[tuple]:
    if not streaming:
        return []
    if isinstance(streaming[0], (str, os.PathLike)):
        streaming = [streaming]
    pairs = []
    for p in streaming:
        if len(p) != 2:
            raise EdgetrajError(f"--streaming: expected ENCODER TEMPORAL, got {list(p)}")
        pairs.append(tuple(p))
    return pairs


def run_bench(models: Sequence[str | os.PathLike] = (), threads: int = 2, warmup: int = 50,
              runs: int = 500, batch: int = 1, streaming=None, extra=(), data=None,
              progress: bool = False, openvino: Sequence[str | os.PathLike] = (),
              spinning: bool | None = None, e2e: Sequence = (),
              openvino_hint: str = "auto", io_binding: bool | None = None,
              runtime: str = "ort") -> dict:
    """Benchmark window and step models (and optionally streaming pairs, OpenVINO on ONNX
    files, the Predictor end to end, and `extra` runner factories, each
    `f(threads, batch, pool) -> Runner`: the torch eager model is one,
    train/torch_bench.py, so this module never imports torch) interleaved on `threads`
    pinned cores.

    `streaming` is one (encoder, temporal) pair or a list of pairs. `spinning` None means
    the Predictor's default, ORT thread spinning off (spinning bought ~20 % p50 only on an
    idle machine and cost a 3x longer p90, and under load even the p50, see docs/bench.md).
    `e2e` lists models (a path, or an (encoder, temporal) pair) to time through
    `Predictor.push` on camera-size frames, each beside the model alone and
    `preprocess_frame` alone (bench/e2e.py). `openvino_hint` is "auto" (the faster of
    LATENCY and none), "latency" or "none" (bench/ov_runner.py); `io_binding` runs the ORT
    window and step models through IO binding (True) or `sess.run` (False); None: the
    faster for each kind, runners.ORT_IO_BINDING (IO binding for step models only).
    `runtime` "openvino" times `models` on OpenVINO instead of ORT (its numbers first, the
    reference) and the e2e pushes through `Predictor(..., runtime="openvino")` beside the
    model alone on OpenVINO; OpenVINO missing is then an error, not a skip.
    Returns a JSON-ready dict (see docs/bench.md for the keys).
    """
    for name, v, lo in (("--warmup", warmup, 0), ("--runs", runs, 1), ("--batch", batch, 1)):
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            raise EdgetrajError(f"{name} {v}: must be a whole number >= {lo}")
    if openvino_hint not in HINTS:
        raise EdgetrajError(f"--openvino-hint {openvino_hint}: one of {', '.join(HINTS)}")
    models, openvino = [os.fspath(m) for m in models], [os.fspath(m) for m in openvino]
    if runtime not in RUNTIMES:
        raise EdgetrajError(f"--runtime {runtime}: one of {', '.join(RUNTIMES)}")
    if runtime == "openvino":
        import_openvino()  # asked for by name: one line if it is not installed
        models, openvino = [], list(dict.fromkeys(models + openvino))
    pairs = _streaming_pairs(streaming)
    e2e = [os.fspath(m) if isinstance(m, (str, os.PathLike)) else tuple(m) for m in e2e]
    if not (models or pairs or extra or openvino or e2e):
        raise EdgetrajError("nothing to benchmark: give MODEL.onnx, --streaming, --e2e or "
                            "--torch")
    cores = pin_cores(threads)
    if spinning is None:
        spinning = False
    before = pin_process(cores)
    pool = InputPool(batch, data)
    ort = {"threads": threads, "batch": batch, "pool": pool, "spinning": spinning,
           "io_binding": io_binding}
    try:
        runners, skipped = _make_runners(models, openvino, pairs, extra, ort, openvino_hint)
        triples = _add_e2e_runners(runners, e2e, ort, runtime, openvino_hint)
        _unique_names(runners)
        pinned = threads_on(cores)  # after the runtimes made their pools: all on our cores?
        times, memory = interleave(runners, warmup, runs, pool.size, progress)
    finally:
        restore_affinity(before)
    stats = [latency_stats(times[:, j], batch) for j in range(len(runners))]
    results = [{"name": r.name, "kind": r.kind, **r.info, **s, **_own_time(r, s, runs),
                "ratio_p50": s["p50_ms"] / stats[0]["p50_ms"],
                "ratio_per_round_median": per_round_ratio_median(times, j)}
               for j, (r, s) in enumerate(zip(runners, stats, strict=True))]
    inputs = f"recording {data}" if data is not None else \
        f"fixed-seed uint8 noise (seed {SEED}, pool of {pool.size})"
    return {
        "models": results, "reference": runners[0].name, "skipped": skipped,
        "e2e": e2e_summary(results, times, triples),
        "fastest_runtime": fastest_runtimes(results),
        "settings": {"threads": threads, "warmup": warmup, "runs": runs, "batch": batch,
                     "order": "interleaved round by round: " + " ".join(r.name for r in runners),
                     "inputs": inputs, "ort_spinning": bool(spinning),
                     "ort_io_binding": ORT_IO_BINDING if io_binding is None else io_binding,
                     "openvino_hint": openvino_hint, "runtime": runtime,
                     "gc": "paused while timing, collected between chunks"},
        "memory": memory,
        "environment": {**environment(cores, threads), **pinned},
    }


def _own_time(r: Runner, s: dict, runs: int) -> dict:
    """The runtime's own p50 of the timed calls (OpenVINO: request.latency, what its
    benchmark_app reports) and what the call around it adds to bench's p50."""
    if not r.own_ms:
        return {}
    own = float(np.median(r.own_ms[-runs:]))
    return {"runtime_own_p50_ms": own, "call_overhead_p50_ms": s["p50_ms"] - own}


def _make_runners(models, openvino, pairs, extra, ort: dict,
                  openvino_hint: str) -> tuple[list[Runner], list[dict]]:
    """The runners in timing order (window/step models, OpenVINO, streaming pairs, extras)
    and the OpenVINO ones skipped because it is not installed."""
    threads, batch, pool, spinning = (ort[k] for k in ("threads", "batch", "pool", "spinning"))
    runners = [window_runner(m, threads, batch, pool, spinning, ort["io_binding"])
               for m in models]
    skipped = []
    for m in openvino:
        try:
            import openvino  # noqa: F401
        except ImportError:
            skipped.append({"name": f"openvino {Path(m).name}", "reason":
                            "openvino is not installed (pip install 'edgetraj[bench]')"})
            continue
        runners.append(openvino_runner(m, threads, batch, pool, openvino_hint))
    runners += [streaming_runner(e, t, threads, batch, pool, spinning) for e, t in pairs]
    runners += [make(threads, batch, pool) for make in extra]
    return runners, skipped


def _add_e2e_runners(runners: list[Runner], e2e: list, ort: dict, runtime: str = "ort",
                     openvino_hint: str = "auto") -> list[tuple[int, int, int]]:
    """Append, for each e2e model, the model alone on `runtime` (unless already timed so),
    its Predictor push on that runtime and preprocess_frame on the same frames (one per
    input size); return (push, model, preprocess) runner indices."""
    threads, batch, pool, spinning = (ort[k] for k in ("threads", "batch", "pool", "spinning"))
    if e2e and batch != 1:
        raise EdgetrajError(f"--e2e: the Predictor pushes one frame at a time; use --batch 1 "
                            f"(got {batch})")
    kinds = ("openvino",) if runtime == "openvino" else ("onnxruntime", "step")
    alone = {r.info["path"]: j for j, r in enumerate(runners) if r.kind in kinds}
    preprocess: dict[tuple, int] = {}
    triples = []
    for model in e2e:
        if isinstance(model, str) and model in alone:
            model_j = alone[model]
        else:
            if runtime == "openvino":
                if not isinstance(model, str):
                    raise EdgetrajError(f"--e2e {' '.join(model)}: with --runtime openvino, "
                                        "time a window or step model (OpenVINO has no "
                                        "streaming-pair runner)")
                runners.append(openvino_runner(model, threads, batch, pool, openvino_hint))
            elif isinstance(model, str):
                runners.append(window_runner(model, threads, batch, pool, spinning,
                                             ort["io_binding"]))
            else:
                runners.append(streaming_runner(*_streaming_pairs([model])[0], threads, batch,
                                                pool, spinning))
            model_j = len(runners) - 1
        push = e2e_runner(model, threads, pool, spinning, runtime)
        runners.append(push)
        push_j = len(runners) - 1
        pred = push.handle
        size = (pred.width, pred.height, pred.source_size, pred.resize)
        if size not in preprocess:
            runners.append(preprocess_runner(pred.width, pred.height, pred.source_size, pool,
                                             pred.resize))
            preprocess[size] = len(runners) - 1
        triples.append((push_j, model_j, preprocess[size]))
    return triples


def _unique_names(runners: list[Runner]) -> None:
    seen: dict[str, int] = {}
    for r in runners:
        if r.name in seen:
            seen[r.name] += 1
            r.name = f"{r.name} #{seen[r.name]}"
        else:
            seen[r.name] = 1
