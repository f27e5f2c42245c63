"""What a standstill rule would do to a trained kinematic-prior model (docs/results.md).

    .venv/bin/python scripts/standstill_rule.py RUN [RUN ...] --data REC [--speed 0.1]

For each run (trained with model.prior = "ctrv"): test ADE and missed-stop rate as trained,
and with the prediction replaced by the prior itself (CTRV from odometry, i.e. "stays put"
at zero speed) in every test window whose last odometry speed is below --speed m/s. An
analysis, not a model change: the rule is not in the exported graph.
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--data", action="append", required=True)
    ap.add_argument("--speed", type=float, default=0.1)
    args = ap.parse_args()

    from edgetraj.data.dataset import load_dataset
    from edgetraj.eval import metrics
    from edgetraj.eval.baselines import constant_turn_rate_odometry
    from edgetraj.eval.safety import stop_metrics
    from edgetraj.train.loop import load_run, predict

    ds = w = None
    for run in args.runs:
        model, cfg, _ = load_run(run)
        if ds is None:  # every run of an ablation shares the data config
            ds = load_dataset(args.data, cfg.data)
            w = ds.split("test")
            prior = constant_turn_rate_odometry(w.odometry, w.offsets)
            still = w.odometry[:, -1, 0] < args.speed
        pred = predict(model, ds, w)
        ruled = np.where(still[:, None, None], prior, pred)
        print(f"{run}: {int(still.sum())} of {len(w)} test windows below {args.speed} m/s; "
              f"ADE {metrics.ade(pred, w.target):.3f} -> {metrics.ade(ruled, w.target):.3f} m, "
              f"missed stops {stop_metrics(pred, w)['missed_stop_rate']:.2f} -> "
              f"{stop_metrics(ruled, w)['missed_stop_rate']:.2f}")


if __name__ == "__main__":
    main()
