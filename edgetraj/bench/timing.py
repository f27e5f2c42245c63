"""The timing loop: every runner once per round, in order, with the GC paused and RSS
sampled between chunks (never inside a timed call)."""

from __future__ import annotations

import gc
import os
import resource
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Runner:
    """One thing to time: `step(i)` runs it once on input number i of the shared pool and
    returns its (first) output; through IO binding or OpenVINO that is a buffer the next
    step overwrites (copy it to keep it)."""

    name: str
    # onnxruntime | step | streaming (bench/runners.py) | openvino (bench/ov_runner.py) |
    # e2e | preprocess (bench/e2e.py) | torch (an `extra` runner from
    # train/torch_bench.py); other extra runners name their own kind
    kind: str
    step: Callable[[int], object]
    info: dict = field(default_factory=dict)
    # untimed pause after each step, before the next runner (see ov_runner.OPENVINO_SETTLE_S)
    settle_s: float = 0.0
    # the runtime object behind `step` (a session, an infer request, a Predictor), for
    # tests and callers that inspect how it runs; never used by the timing loop
    handle: object = None
    # the runtime's own time of each call, if it measures one (OpenVINO's request.latency,
    # what its benchmark_app reports), appended by `step`: ms, warm-up calls included
    own_ms: list | None = None


def current_rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def interleave(runners: Sequence[Runner], warmup: int, runs: int, pool_size: int,
               progress: bool = False) -> tuple[np.ndarray, dict]:
    """Run every runner once per round, in order, for `warmup` untimed then `runs` timed
    rounds. Returns (times_ns of shape (runs, len(runners)), memory figures)."""
    total = warmup + runs
    # np.full writes every page now: a lazily mapped np.zeros would grow RSS as it fills
    # (0.8 MB per 100k runs) and look like a leak in the soak figures.
    times = np.full((runs, len(runners)), np.nan, dtype=np.float64)
    chunk = max(1, min(1000, total // 25))  # ~25 progress updates, GC passes, RSS samples
    bar = _progress_bar(total, progress)
    samples: list[float] = []
    rss_after_warmup = None
    # a settle pause protects the *next* runner from this one's spinning workers; a runner
    # timed alone has no next runner, and benchmark_app (its cross-check) has no pause
    settle = [r.settle_s if len(runners) > 1 else 0.0 for r in runners]
    clock = time.perf_counter_ns
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        r = 0
        while r < total:
            end = min(total, r + chunk, warmup if r < warmup else total)
            for k in range(r, end):
                i = k % pool_size
                row = k - warmup
                for j, runner in enumerate(runners):
                    t0 = clock()
                    runner.step(i)
                    t1 = clock()
                    if row >= 0:
                        times[row, j] = t1 - t0
                    if settle[j]:
                        time.sleep(settle[j])
            gc.collect(1)  # young generations only: a full pass costs ~0.1 s with torch loaded
            if end == warmup:
                rss_after_warmup = current_rss_mb()
            elif end > warmup:
                samples.append(current_rss_mb())
            if bar is not None:
                bar.update(end - r)
            r = end
    finally:
        if gc_was_enabled:
            gc.enable()
        if bar is not None:
            bar.close()
    return times, _memory_figures(rss_after_warmup, samples)


def _memory_figures(rss_after_warmup: float | None, samples: list[float]) -> dict:
    """The `memory` block from the RSS sampled after warm-up and after each timed chunk."""
    if rss_after_warmup is None:  # warmup == 0
        rss_after_warmup = samples[0] if samples else current_rss_mb()
    end_rss = samples[-1] if samples else current_rss_mb()
    return {
        "peak_rss_mb": round(max([peak_rss_mb(), rss_after_warmup] + samples), 1),
        "rss_after_warmup_mb": round(rss_after_warmup, 1),
        "rss_end_mb": round(end_rss, 1),
        "rss_max_after_warmup_mb": round(max(samples + [rss_after_warmup]), 1),
        "rss_growth_after_warmup_mb": round(end_rss - rss_after_warmup, 1),
        "rss_samples": len(samples),
        # a one-off step early on (an allocator arena) is not a leak; growth in the second half is
        "rss_growth_second_half_mb": round(end_rss - samples[len(samples) // 2], 2) if samples
        else 0.0,
        # up to 20 evenly spaced samples: growth that keeps climbing is a leak, a step is not
        "rss_trace_mb": [round(samples[int(k)], 2) for k in
                         np.linspace(0, len(samples) - 1, min(20, len(samples)))] if samples
        else [],
    }


def _progress_bar(total: int, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is in the train extra; the runtime image may lack it
        return None
    return tqdm(total=total, desc="bench", unit="round", file=sys.stderr, leave=False,
                mininterval=1.0)
