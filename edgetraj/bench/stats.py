"""Latency statistics of the timed runs: percentiles per runner and per-round ratios."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from edgetraj.errors import EdgetrajError


def latency_stats(times_ns: Sequence[float] | np.ndarray, batch: int = 1) -> dict:
    """Per-run latencies (ns) -> p50/p90/p99/mean/std/min/max in ms, runs, samples per second."""
    t = np.asarray(times_ns, dtype=np.float64) / 1e6
    if t.size == 0:
        raise EdgetrajError("runs: no timed runs to summarise")
    mean = float(t.mean())
    return {
        "p50_ms": float(np.percentile(t, 50)), "p90_ms": float(np.percentile(t, 90)),
        "p99_ms": float(np.percentile(t, 99)), "mean_ms": mean, "std_ms": float(t.std()),
        "min_ms": float(t.min()), "max_ms": float(t.max()), "runs": int(t.size),
        "throughput_per_s": batch * 1000.0 / mean if mean > 0 else float("inf"),
    }


def per_round_ratio_median(times: np.ndarray, j: int, ref: int = 0) -> float:
    """Median over rounds of times[r, j] / times[r, ref]: robust to drift and outliers."""
    return float(np.median(times[:, j] / times[:, ref]))
