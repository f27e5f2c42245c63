"""Compare training runs at equal cost (issue 20, docs/results.md "Window groups").

    scripts/window_group_study.py --reference RUN_DEFAULT RUN_A RUN_B ...

The target is the reference run's validation ADE at its kept checkpoint (run.json's
best_epoch); for each run: the encoder passes and seconds of the first epoch at or below it,
as a ratio to the reference's, and the val ADE each run had after the reference's passes to
its kept epoch. Reads metrics.csv and run.json only (the columns train writes).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path


def read_curve(run: Path) -> tuple[list[dict], int]:
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    curve = [{"epoch": int(r["epoch"]), "val_ade": float(r["val_ade_m"]),
              "passes": int(r["encoder_passes"]), "seconds": float(r["elapsed_s"])} for r in rows]
    best = json.loads((run / "run.json").read_text())["best_epoch"] if (run / "run.json").is_file() \
        else min(curve, key=lambda c: c["val_ade"])["epoch"]  # an unfinished run: its best ADE
    return curve, best


def first_reaching(curve: list[dict], target: float) -> dict | None:
    return next((c for c in curve if c["val_ade"] <= target + 1e-9), None)


def at_passes(curve: list[dict], passes: int) -> float:
    """The best val ADE among the epochs that ended within `passes`."""
    within = [c["val_ade"] for c in curve if c["passes"] <= passes]
    return min(within) if within else float("nan")


def compare(reference: Path, runs: list[Path]) -> list[dict]:
    ref, ref_best = read_curve(reference)
    kept = next(c for c in ref if c["epoch"] == ref_best)
    target = kept["val_ade"]
    ref_reach = first_reaching(ref, target)
    out = []
    for run in [reference, *runs]:
        curve, _ = read_curve(run)
        hit = first_reaching(curve, target)
        out.append({
            "run": run.name, "target_val_ade": round(target, 4),
            "epochs": len(curve), "best_val_ade": min(c["val_ade"] for c in curve),
            "val_ade_at_ref_passes": at_passes(curve, kept["passes"]),
            "reach_epoch": hit and hit["epoch"], "reach_passes": hit and hit["passes"],
            "reach_seconds": hit and hit["seconds"],
            "passes_ratio": hit and round(hit["passes"] / ref_reach["passes"], 3),
            "seconds_ratio": hit and round(hit["seconds"] / ref_reach["seconds"], 3),
            "passes_ratio_to_ref_end": hit and round(hit["passes"] / ref[-1]["passes"], 3),
        })
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reference", type=Path, required=True)
    ap.add_argument("runs", type=Path, nargs="*")
    args = ap.parse_args()
    for row in compare(args.reference, args.runs):
        print(json.dumps(row))


if __name__ == "__main__":
    main()
