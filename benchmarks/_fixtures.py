"""Shared set-up of the benchmark scripts: a fresh recording, run and export, in seconds.

The recording is the test suite's synthetic drive (edgetraj/testing.py), so the benchmarks need
no downloaded data; the model is the default architecture (the one that ships), trained only
briefly: latency does not depend on how well a model is trained.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# The default model and input size; only the schedule is shortened.
QUICK_TRAIN = ["train.epochs=1", "train.batch_size=16"]


def synthetic_recording(out: Path, n_frames: int = 80) -> Path:
    from edgetraj.testing import write_synthetic_recording

    return write_synthetic_recording(out, n_frames=n_frames, seed=0)


def fresh_run(work: Path, recording: Path, overrides: list[str] | None = None) -> tuple[Path, dict]:
    """Train a run folder; returns (run, figures: seconds, windows, windows per second)."""
    from edgetraj.config import load_config
    from edgetraj.train.loop import train

    run = work / "run"
    cfg = load_config(None, QUICK_TRAIN + list(overrides or []))
    t0 = time.perf_counter()
    summary = train([recording], run, cfg, progress=False, log=lambda m: None)
    seconds = time.perf_counter() - t0
    return run, {"seconds": seconds, "summary": summary}


def fresh_export(run: Path, out: Path, streaming: bool = True) -> dict:
    from edgetraj.export.pipeline import export_run

    return export_run(run, out, int8=True, streaming=streaming, calib_samples=16)


def export_or_fresh(work: Path, rec: Path, export: Path | None, who: str) -> Path:
    """`export` if given, else a fresh short run trained on `rec` and exported into `work`."""
    if export is not None:
        return export
    print(f"{who}: training and exporting ...", file=sys.stderr, flush=True)
    run, _ = fresh_run(work, rec)
    fresh_export(run, work / "export")
    return work / "export"


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo ("unknown" elsewhere), for results files."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"
