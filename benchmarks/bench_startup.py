"""Start-up time of the CLI, end to end in a fresh interpreter (goal: under 1 s for
`edgetraj --help` and `edgetraj budget --model M --json`).

    .venv/bin/python benchmarks/bench_startup.py [--repeats 10]

Times, in interleaved rounds (so a busy neighbour slows every command alike): `--help`,
`budget --json` on a small conv model, the same count in-process (what the verb does once
its imports are in), and `python -c "import onnx"` and `"import ml_dtypes"` (what the budget
no longer imports: edgetraj/budget/onnx_light.py). Reports the medians, each as a ratio to
the bare interpreter (`python -c pass`), and the host's CPU model and flags, and writes
benchmarks/results/startup.md and startup.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
GOAL_S = 1.0


def _cpu() -> dict:
    info = {"model": platform.processor() or "unknown", "flags": []}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return info
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name":
            info["model"] = value.strip()
        elif key.strip() == "flags":
            info["flags"] = value.split()
            break
    return info


def _model(folder: Path) -> Path:
    from onnx import TensorProto, helper

    from edgetraj.testing import random_weight, save_graph

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 96, 128])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, None)
    nodes = [helper.make_node("Conv", ["x", "w"], ["c"], strides=[4, 4]),
             helper.make_node("Relu", ["c"], ["y"])]
    return save_graph(folder / "conv.onnx", nodes, [x], [y], [random_weight("w", 32, 3, 4, 4)])


def _commands(model: Path) -> dict[str, list[str]]:
    py, cli = sys.executable, ["-m", "edgetraj.cli"]
    count = ("import edgetraj.budget as b, time; t = time.perf_counter(); "
             f"b.budget({str(model)!r}); print(time.perf_counter() - t)")
    return {"python -c pass": [py, "-c", "pass"],
            "edgetraj --help": [py, *cli, "--help"],
            "edgetraj budget --json": [py, *cli, "budget", "--model", str(model), "--json"],
            "import onnx": [py, "-c", "import onnx"],
            "import ml_dtypes": [py, "-c", "import ml_dtypes"],
            "budget in-process (count only)": [py, "-c", count]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    env = os.environ | {"PYTHONPATH": str(ROOT)}
    with tempfile.TemporaryDirectory() as tmp:
        commands = _commands(_model(Path(tmp)))
        times: dict[str, list[float]] = {k: [] for k in commands}
        for _ in range(args.repeats):
            for name, cmd in commands.items():
                t0 = time.perf_counter()
                r = subprocess.run(cmd, env=env, capture_output=True, text=True)
                wall = time.perf_counter() - t0
                if r.returncode != 0:
                    raise SystemExit(f"{name}: exit {r.returncode}: {r.stderr.strip()[-300:]}")
                # the in-process row is the count itself, as the process measured it
                times[name].append(float(r.stdout.strip()) if "in-process" in name else wall)
    base = statistics.median(times["python -c pass"])
    rows = {k: {"median_s": statistics.median(v), "min_s": min(v),
                "ratio_to_bare_python": statistics.median(v) / base} for k, v in times.items()}
    cpu = _cpu()
    result = {"goal_s": GOAL_S, "repeats": args.repeats, "rows": rows,
              "machine": {"cpu": cpu["model"], "cores": os.cpu_count(),
                          "python": platform.python_version(),
                          "load_average_1m": os.getloadavg()[0], "cpu_flags": cpu["flags"]}}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "startup.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"Start-up, median of {args.repeats} interleaved rounds (goal {GOAL_S:g} s for "
             f"--help and budget); {cpu['model']}, {os.cpu_count()} cores, load "
             f"{os.getloadavg()[0]:.2f}.", "", "| command | median s | min s | x bare python |",
             "|---|---|---|---|"]
    lines += [f"| {k} | {v['median_s']:.3f} | {v['min_s']:.3f} | "
              f"{v['ratio_to_bare_python']:.1f} |" for k, v in rows.items()]
    lines += ["", "CPU flags: " + " ".join(cpu["flags"])]
    (RESULTS / "startup.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:-2]))


if __name__ == "__main__":
    main()
