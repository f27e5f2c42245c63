"""The PyTorch eager model as a bench runner: `run_bench(extra=[torch_runner_for(run)])`.
It lives on the torch side so that the bench harness itself never imports torch."""

from __future__ import annotations

import os
import sys
from functools import partial
from pathlib import Path

from edgetraj.bench.inputs import InputPool
from edgetraj.bench.timing import Runner


def torch_runner(run, threads: int, batch: int, pool: InputPool) -> Runner:
    """The PyTorch eager FP32 model of a run folder (the baseline a user starts from).

    libgomp's workers spin after every parallel region by default; interleaved with other
    runtimes on the same cores that spinning slowed torch itself 5-10x (p50 52 -> 6 ms on
    a loaded machine) and the next ORT run 2x. OMP_WAIT_POLICY=PASSIVE (unless the user set
    it) is therefore set before torch is first imported; it cannot change afterwards.
    """
    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    from edgetraj.train.loop import load_run

    model, cfg, _ = load_run(run)
    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # can only be set once per process, before any parallel work
        pass
    d = cfg.data
    shape = (batch, d.n_past, d.image_height, d.image_width, 3)
    frames = [torch.from_numpy(a) for a in pool.windows(shape)]
    odo = ([torch.from_numpy(a) for a in pool.floats((batch, d.n_past, 2), 0)]
           if cfg.model.odometry else [None] * pool.size)

    def step(i: int):
        with torch.inference_mode():
            return model(frames[i], odo[i])

    return Runner(f"torch eager {Path(run).name}", "torch", step, {
        "run": str(run), "input_shape": list(shape), "precision": "fp32",
        "torch_threads": torch.get_num_threads(), "torch_interop_threads":
            torch.get_num_interop_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default (set before torch)")})




def torch_runner_for(run):
    """A runner factory for `run_bench(extra=...)`."""
    return partial(torch_runner, run)
