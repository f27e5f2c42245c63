"""A second training run on a many-drive dataset: how long until the first epoch starts, and
how much memory training holds (issue 20's goals: <= 10 s, RSS < 4 GB for 32 Level 2 drives).

    edgetraj simulate --level 2 --seeds 0-31 --out DATA --frame-store     # once
    .venv/bin/python benchmarks/bench_train_start.py DATA [--data-drive seed_0000]
        [--train-seconds 60] [--runs 2] [--out benchmarks/results]

Runs `edgetraj train` as a user would, with the best Level 2 recipe's shape: one drive as
--data and every other drive of the dataset as --mine. It times launch -> the line
"training on ... windows" (the data is loaded and split, the model built: what follows is
the first epoch), samples the process's RSS from /proc every 0.2 s while it trains for
--train-seconds, then interrupts it (ctrl-C: exit 130). The first run may build frame-store
entries that are missing; the later runs are the "second run" the goal is about.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import _fixtures

from edgetraj.bench.environment import cpu_info
from edgetraj.data.frames import cache_dir

EDGETRAJ = str(Path(sys.executable).with_name("edgetraj"))
READY = "training on "


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def one_run(data: Path, mine: list[Path], train_seconds: float) -> dict:
    out = Path(tempfile.mkdtemp(prefix="bench_train_start_")) / "run"
    cmd = [EDGETRAJ, "train", "--data", str(data), "--out", str(out), "--quiet",
           *[a for m in mine for a in ("--mine", str(m))]]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ready_s, peak, lines = None, 0.0, []
    done = threading.Event()

    def sample():
        nonlocal peak
        while not done.is_set():
            peak = max(peak, _rss_mb(proc.pid))
            time.sleep(0.2)

    threading.Thread(target=sample, daemon=True).start()
    for line in proc.stderr:
        lines.append(line.rstrip())
        if line.startswith(READY) and ready_s is None:
            ready_s = time.perf_counter() - t0
            break
    rss_at_ready = _rss_mb(proc.pid)
    if ready_s is not None:
        time.sleep(train_seconds)
        proc.send_signal(signal.SIGINT)
    rest = proc.communicate(timeout=600)[1]
    done.set()
    if ready_s is None:
        sys.exit(f"bench_train_start: train exited {proc.returncode} before training:\n"
                 + "\n".join(lines) + rest)
    return {"ready_s": round(ready_s, 2), "rss_at_ready_mb": round(rss_at_ready),
            "peak_rss_mb": round(peak), "trained_s": train_seconds, "line": lines[-1]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--data-drive", default=None, help="the --data drive (default: the first)")
    ap.add_argument("--train-seconds", type=float, default=60)
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=_fixtures.ROOT / "benchmarks" / "results")
    args = ap.parse_args()
    manifest = json.loads((args.dataset / "dataset.json").read_text())
    drives = sorted(p for p in args.dataset.iterdir() if p.is_dir())
    data = args.dataset / args.data_drive if args.data_drive else drives[0]
    mine = [d for d in drives if d != data]
    runs = [one_run(data, mine, args.train_seconds) for _ in range(args.runs)]
    store = cache_dir() / "frame-store"  # every entry there, this dataset's and others'
    store_mb = sum(f.stat().st_size for f in store.rglob("*") if f.is_file()) / 2**20
    result = {"dataset": str(args.dataset), "drives": len(drives),
              "manifest_drives": len(manifest.get("drives", [])), "data": data.name,
              "runs": runs, "cpu": cpu_info(), "cores": len(os.sched_getaffinity(0)), "loadavg": os.getloadavg()[0],
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "train_start.json").write_text(json.dumps(result, indent=1) + "\n")
    rows = "\n".join(f"| {i + 1} | {r['ready_s']} | {r['rss_at_ready_mb']} | "
                     f"{r['peak_rss_mb']} | {r['trained_s']:.0f} |" for i, r in enumerate(runs))
    md = (f"# bench_train_start ({result['date']})\n\n"
          f"CPU: {result['cpu']['model']}, {result['cores']} cores; flags: "
          f"{' '.join(k for k, v in result['cpu']['flags'].items() if v) or 'none'}; "
          f"load {result['loadavg']:.2f}\n\n"
          f"{len(drives)} drives in {args.dataset.name}: --data {data.name}, --mine the "
          f"other {len(mine)}; frame store ({store}) {store_mb:.0f} MB in all; "
          f"`{runs[-1]['line']}`\n\n"
          "| run | launch -> first epoch s (goal <= 10) | RSS then MB | peak RSS training MB "
          "(goal < 4096) | trained s |\n| --- | --- | --- | --- | --- |\n" + rows + "\n")
    (args.out / "train_start.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
