"""Wall-clock and CPU time of `edgetraj simulate` end to end, Level 1 and Level 2.

    .venv/bin/python benchmarks/bench_simulate.py [--levels 1 2] [--repeats 1]

Runs the library function `edgetraj.sim.simulate` (what the command runs: network build,
SUMO in its child process, rendering and PNG encoding in threads, sensors, table) into a
temporary folder and writes benchmarks/results/simulate.md and simulate.json with the figures
and the machine they ran on. CPU time counts this process and the SUMO child, so it is the
figure to compare when the machine is shared (the load average is recorded beside it).
Goals (issue 3): Level 1 (1000 frames) <= 10 s, Level 2 (5000 frames) <= 45 s on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
GOALS_S = {1: 10.0, 2: 45.0}


def _cpu_s() -> float:
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _machine() -> dict:
    from _fixtures import cpu_model

    cpu = cpu_model()
    import cv2
    import libsumo

    return {
        "cpu": cpu, "cores_available": len(os.sched_getaffinity(0)),
        "python": platform.python_version(), "platform": platform.platform(),
        "opencv": cv2.__version__, "libsumo": getattr(libsumo, "__version__", "?"),
    }


def run_once(level: int, work: Path) -> dict:
    from edgetraj.sim import simulate

    out = work / f"level{level}"
    load_before = os.getloadavg()[0]
    cpu0, t0 = _cpu_s(), time.perf_counter()
    summary = simulate(out, level=level, seed=0, overwrite=True)
    wall = time.perf_counter() - t0
    cpu = _cpu_s() - cpu0
    size = sum(p.stat().st_size for p in out.iterdir())
    frames = summary["frames"]
    shutil.rmtree(out)
    return {
        "level": level, "frames": frames, "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
        "frames_per_s": round(frames / wall, 1), "goal_s": GOALS_S[level],
        "meets_goal": wall <= GOALS_S[level],
        "stages_s": {k: round(v, 2) for k, v in summary["timings"].items()},
        "output_mb": round(size / 1e6, 1),
        "load_average_1min_before": round(load_before, 2),
        "load_average_1min_after": round(os.getloadavg()[0], 2),
    }


def to_markdown(rows: list[dict], machine: dict, history: list[dict] | None = None) -> str:
    lines = [
        "# `edgetraj simulate` end to end",
        "",
        "`.venv/bin/python benchmarks/bench_simulate.py` (seed 0, 800x600 PNG frames, the "
        "shipped `ring` network). Wall time is what a user waits; CPU time adds this process "
        "and the SUMO child process, the figure to compare on a shared machine (the 1-minute "
        "load average before/after each run shows how busy it was: above the core count "
        "other work competed for the CPU).",
        "",
        "| level | frames | wall s | CPU s | frames/s | goal s | met | load before/after | MB |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['level']} | {r['frames']} | {r['wall_s']} | {r['cpu_s']} | "
            f"{r['frames_per_s']} | {r['goal_s']:g} | {'yes' if r['meets_goal'] else 'no'} | "
            f"{r['load_average_1min_before']} / {r['load_average_1min_after']} | "
            f"{r['output_mb']} |")
    cores = machine.get("cores_available", 2)
    busy = [r for r in rows if r["load_average_1min_before"] > cores]
    if busy:
        lines += ["", f"The machine was shared while this ran (load above its {cores} cores), "
                  "so wall time includes waiting for the CPU. With the cores free, a lower bound "
                  "is CPU time / cores: " + ", ".join(
                      f"Level {r['level']} {r['cpu_s'] / cores:.1f} s" for r in busy)
                  + " (an estimate, not a measurement)."]
    lines += ["", "Stages (seconds): static map drawing; SUMO + rendering + PNG encoding, "
              "overlapped; total.", ""]
    for r in rows:
        lines.append(f"- Level {r['level']}: {json.dumps(r['stages_s'])}")
    lines += ["", "Machine: " + ", ".join(f"{k} {v}" for k, v in machine.items()), ""]
    if history:
        lines += ["## Earlier runs on this machine (load varies; the code changed a little between them, see git log)", "",
                  "| date | level | wall s | CPU s | load before |", "| --- | --- | --- | --- | --- |"]
        lines += [f"| {h['date']} | {h['level']} | {h['wall_s']} | {h['cpu_s']} | "
                  f"{h['load_average_1min_before']} |" for h in history]
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--no-write", action="store_true", help="Print only.")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from edgetraj.atomic import write_json, write_text

    machine = _machine()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-sim-") as work:
        for level in args.levels:
            for _ in range(args.repeats):
                r = run_once(level, Path(work))
                print(json.dumps(r), flush=True)
                rows.append(r)
    date = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    # keep earlier runs: on a shared machine one run says little about the code's speed
    history: list[dict] = []
    try:
        old = json.loads((RESULTS / "simulate.json").read_text())
        history = old.get("history", []) + [dict(r, date=old.get("date", "?"))
                                            for r in old.get("runs", [])]
    except (OSError, ValueError):
        pass
    history = history[-30:]
    md = to_markdown(rows, machine, history)
    print(md)
    if not args.no_write:
        write_json(RESULTS / "simulate.json", {"machine": machine, "runs": rows, "date": date,
                                                "history": history})
        write_text(RESULTS / "simulate.md", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
