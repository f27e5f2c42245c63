"""`edgetraj evaluate`: the paper's metrics and ours on the test split, beside the baselines."""

from __future__ import annotations

import numpy as np

from edgetraj.eval import metrics
from edgetraj.eval.baselines import all_baselines


def evaluate_predictions(pred: np.ndarray, w) -> dict:
    """Metrics of `pred` on windows `w`, with the baselines on the same windows."""
    out = metrics.summary(pred, w.target)
    out["baselines"] = {name: metrics.summary(p, w.target)
                        for name, p in all_baselines(w).items()}
    return out


def format_evaluation(r: dict) -> str:
    rows = [("model", r)] + list(r.get("baselines", {}).items())
    head = f"{'':22s} {'ARMSE m':>9s} {'AMAPE %':>9s} {'AED m':>8s} {'ADE m':>8s} {'FDE m':>8s}"
    lines = [f"{r.get('split', 'test')} split: {r['windows']} windows", head]
    for name, m in rows:
        if m["windows"] == 0:
            lines.append(f"{name:22s} (no windows)")
            continue
        lines.append(f"{name:22s} {m['armse']:9.3f} {m['amape']:9.1f} {m['aed']:8.3f} "
                     f"{m['ade_m']:8.3f} {m['fde_m']:8.3f}")
    return "\n".join(lines)
