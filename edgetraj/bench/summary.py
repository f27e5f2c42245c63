"""What a run concludes beyond each runner's figures: the end-to-end ratios (push vs model
alone, with the preprocessing share) and the fastest runtime for each model file."""

from __future__ import annotations

import numpy as np

from edgetraj.bench.e2e import E2E_GOAL_RATIO
from edgetraj.bench.stats import per_round_ratio_median

# runner kinds that time one model file on one runtime as-is (e2e, preprocess, streaming
# pairs and extras time something else and never compete for "fastest")
RUNTIME_KINDS = ("onnxruntime", "step", "openvino")


def e2e_summary(results: list[dict], times: np.ndarray,
                triples: list[tuple[int, int, int]]) -> list[dict]:
    """One entry per e2e runner: push p50 / model-alone p50 (goal E2E_GOAL_RATIO), the
    median per-round ratio, and the split: preprocess p50 and the rest of the push
    (checks, copies, state: push - model - preprocess)."""
    out = []
    for push_j, model_j, pre_j in triples:
        push, model, pre = results[push_j], results[model_j], results[pre_j]
        ratio = push["p50_ms"] / model["p50_ms"]
        out.append({
            "push": push["name"], "model": model["name"], "preprocess": pre["name"],
            "push_p50_ms": push["p50_ms"], "model_p50_ms": model["p50_ms"],
            "preprocess_p50_ms": pre["p50_ms"],
            "rest_p50_ms": push["p50_ms"] - model["p50_ms"] - pre["p50_ms"],
            "ratio_p50": ratio,
            "ratio_per_round_median": per_round_ratio_median(times, push_j, model_j),
            "preprocess_to_model_p50": pre["p50_ms"] / model["p50_ms"],
            "goal_ratio": E2E_GOAL_RATIO, "met": bool(ratio <= E2E_GOAL_RATIO)})
    return out


def fastest_runtimes(results: list[dict]) -> dict[str, dict]:
    """Model file -> the runner with the lowest p50 among those timing that file as-is,
    with every candidate's p50 and how much slower the runner-up is."""
    groups: dict[str, list[dict]] = {}
    for m in results:
        if m["kind"] in RUNTIME_KINDS and isinstance(m.get("path"), str):
            groups.setdefault(m["path"], []).append(m)
    out = {}
    for path, group in groups.items():
        ranked = sorted(group, key=lambda m: m["p50_ms"])
        best = ranked[0]
        out[path] = {
            "runner": best["name"], "runtime": best.get("runtime", best["kind"]),
            "p50_ms": best["p50_ms"],
            "candidates": {m["name"]: m["p50_ms"] for m in ranked},
            "runner_up_ratio_p50": ranked[1]["p50_ms"] / best["p50_ms"] if len(ranked) > 1
            else None}
    return out
