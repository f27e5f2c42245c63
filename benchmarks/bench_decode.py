"""Decoding a drive's frames into the model's input: a loop over `read_frame` (what the frame
store did before) against `frame_store.decode_frames` (the same frames on decode_threads()
threads), interleaved in one run; ratio threaded / loop per round.

    .venv/bin/python benchmarks/bench_decode.py [--data REC] [--frames 400] [--rounds 3]
        [--out benchmarks/results]

Without --data it decodes the test suite's synthetic 800x600 drive. Writes decode.md/.json.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import _fixtures
import numpy as np

from edgetraj.atomic import write_json, write_text
from edgetraj.bench.environment import cpu_info
from edgetraj.data.frame_store import decode_frames
from edgetraj.data.frames import decode_threads, read_frame
from edgetraj.data.recording import load_recording

W, H = 128, 96


class FirstFrames:
    """The first `n` frames of a recording, as decode_frames reads one."""

    def __init__(self, rec, n: int):
        self.rec, self.n, self.root = rec, min(n, len(rec)), rec.root

    def __len__(self) -> int:
        return self.n

    def image_path(self, i: int) -> Path:
        return self.rec.image_path(i)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path)
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=_fixtures.ROOT / "benchmarks" / "results")
    a = ap.parse_args()
    data = a.data or _fixtures.synthetic_recording(Path(tempfile.mkdtemp()) / "rec", a.frames)
    rec = FirstFrames(load_recording(data), a.frames)
    loop_s, threaded_s, ratios = [], [], []
    for _ in range(a.rounds):
        t0 = time.perf_counter()
        loop = np.stack([read_frame(rec.image_path(i), W, H, row=i) for i in range(len(rec))])
        t1 = time.perf_counter()
        threaded = decode_frames(rec, W, H)
        t2 = time.perf_counter()
        if not np.array_equal(loop, threaded):
            sys.exit("bench_decode: the threaded decode differs from the loop")
        loop_s.append(t1 - t0)
        threaded_s.append(t2 - t1)
        ratios.append((t2 - t1) / (t1 - t0))
    cpu = cpu_info()
    result = {"data": str(data), "frames": len(rec), "threads": decode_threads(),
              "cpu": cpu["model"], "flags": [k for k, v in cpu["flags"].items() if v],
              "loop_ms_per_frame": [1e3 * s / len(rec) for s in loop_s],
              "threaded_ms_per_frame": [1e3 * s / len(rec) for s in threaded_s],
              "ratio_threaded_loop": ratios, "ratio_median": statistics.median(ratios)}
    a.out.mkdir(parents=True, exist_ok=True)
    write_json(a.out / "decode.json", result)
    lines = [f"# Decoding {len(rec)} frames of {data} to {W}x{H}",
             f"{result['cpu']} ({', '.join(result['flags'])}); {result['threads']} threads",
             "", "| round | loop ms/frame | threaded ms/frame | threaded / loop |",
             "|---|---|---|---|"]
    lines += [f"| {i + 1} | {lo:.2f} | {th:.2f} | {r:.2f} |" for i, (lo, th, r) in
              enumerate(zip(result["loop_ms_per_frame"], result["threaded_ms_per_frame"],
                            ratios, strict=True))]
    lines += ["", f"median threaded / loop: {result['ratio_median']:.2f}"]
    write_text(a.out / "decode.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
