"""`train --workers N`: data-parallel training on Ray Train's TorchTrainer (DDP, gloo on CPU).

One process per worker, each running train/loop.py's training loop on its shard of every
global batch (edgetraj.train.ddp) and reading the frame store itself; rank 0 writes the run
folder, which is the single-process format (export, evaluate and --resume read it as they
are). This process opens the run folder, checks the data before Ray starts, runs the
trainer and logs each epoch (and calls `on_epoch`) as metrics.csv gains a row.

Needs the `ddp` extra (ray[train]); Ray connects as in edgetraj.scale.session (embedded, or
the cluster at `address`/RAY_ADDRESS, an unreachable one in one line).
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

from edgetraj.config import Config, validate
from edgetraj.errors import EdgetrajError

DDP_HINT = "pip install 'edgetraj[ddp]'"
MAX_RESTARTS = 2  # of the worker group after a worker died (as simulate_many's retries)
POLL_S = 0.5


def _import_trainer(workers: int):
    try:
        from ray.train import FailureConfig, RunConfig, ScalingConfig
        from ray.train.torch import TorchConfig, TorchTrainer
    except ImportError:
        raise EdgetrajError(f"train --workers {workers} needs the ddp extra (Ray Train): "
                            f"{DDP_HINT}") from None
    return TorchTrainer, TorchConfig, ScalingConfig, RunConfig, FailureConfig


def train_ddp(data_paths, out: str | Path, cfg: Config, workers: int = 2,
              address: str | None = None, resume: bool = False, log=print, mine=(),
              on_epoch: Callable[[dict], None] | None = None) -> dict:
    """train() on `workers` processes of cfg.train.threads torch threads each; the same
    arguments and run folder (run.json also records `workers`). Returns run.json."""
    from edgetraj.data.dataset import load_dataset
    from edgetraj.scale.session import ray_session
    from edgetraj.train.loop import trainable_splits
    from edgetraj.train.run_folder import open_run_folder

    if workers < 2:
        raise EdgetrajError(f"--workers {workers}: data-parallel training needs 2 or more "
                            "(1 is train() itself)")
    trainer_cls, torch_config, scaling_config, run_config, failure_config = \
        _import_trainer(workers)
    if workers > cfg.train.batch_size:
        raise EdgetrajError(f"--workers {workers}: more than train.batch_size "
                            f"({cfg.train.batch_size}): every worker needs windows of each batch")
    # the user's mistakes in one line before Ray starts (a worker that failed on one would
    # be restarted for nothing); this also builds the frame store entries once, which the
    # workers then open
    trainable_splits(load_dataset(list(data_paths), cfg.data, progress=False,
                                  mine=list(mine)), cfg)
    folder, cfg = open_run_folder(Path(out), cfg, resume, log)
    # Ray Train's workers do not run in this process's cwd: a relative --data, --mine or
    # --out would be another folder there, or none
    data_paths = [Path(p).resolve() for p in data_paths]
    mine = [Path(p).resolve() for p in mine]
    # Ray starts its workers at nice 15 (RayConfig worker_niceness): on a shared machine the
    # training ranks then get what nice-0 jobs leave, where one process trains at nice 0.
    # An embedded Ray's raylet reads this when it starts; a cluster keeps its own setting.
    os.environ.setdefault("RAY_worker_niceness", "0")
    try:
        with ray_session(address, workers * cfg.train.threads,
                         what=f"train --workers {workers}") as session, \
                tempfile.TemporaryDirectory(prefix="edgetraj-ddp-") as storage:
            if session.cpus < workers * cfg.train.threads:
                raise EdgetrajError(
                    f"--workers {workers} x train.threads {cfg.train.threads}: the Ray cluster "
                    f"has {session.cpus} CPUs")
            trainer = trainer_cls(
                _worker_loop,
                train_loop_config={"data": [str(p) for p in data_paths],
                                   "mine": [str(p) for p in mine],
                                   "cfg": cfg.to_dict(), "out": str(folder.path.resolve())},
                torch_config=torch_config(backend="gloo"),
                scaling_config=scaling_config(num_workers=workers, use_gpu=False,
                                              resources_per_worker={"CPU": cfg.train.threads}),
                # a lost worker restarts the group, which resumes from the last epoch
                run_config=run_config(name="train", storage_path=storage,
                                      failure_config=failure_config(max_failures=MAX_RESTARTS)))
            _fit_and_follow(trainer, folder.path, log, on_epoch)
        return json.loads((folder.path / "run.json").read_text(encoding="utf-8"))
    except BaseException:
        folder.discard_if_unfinished()
        raise


def _worker_loop(config: dict) -> None:
    """One rank (in a Ray Train worker, the process group started by TorchTrainer)."""
    from edgetraj.train.ddp import DataParallel
    from edgetraj.train.loop import train_in_folder
    from edgetraj.train.run_folder import STATE, RunFolder

    cfg = Config.from_dict(config["cfg"])
    validate(cfg)
    out = Path(config["out"])
    # read here, not by the caller: a group restarted after a lost worker resumes the epochs
    # the first one finished
    folder = RunFolder(out, False, (out / STATE).is_file())
    train_in_folder(folder, config["data"], cfg, False, lambda m: None, config["mine"], None,
                    DataParallel.from_process_group())


def _fit_and_follow(trainer, out: Path, log, on_epoch) -> None:
    """trainer.fit() in a thread; here, each new metrics.csv row logged and given to
    `on_epoch` (in the caller's thread: a sweep's Tune report must come from it)."""
    done: dict = {}

    def fit() -> None:
        try:
            trainer.fit()
        except BaseException as e:  # handed to the caller's thread
            done["error"] = e
        done["finished"] = True

    thread = threading.Thread(target=fit, name="edgetraj-ddp-fit", daemon=True)
    thread.start()
    last = _last_epoch(out)  # a resumed run's rows are not news
    while True:
        finished = done.get("finished", False)  # read before the rows: none is missed
        thread.join(POLL_S)
        for row in _new_rows(out, last):
            last = row["epoch"]
            log(f"epoch {row['epoch']}: train {row['train_loss']:.4f}  val "
                f"{row['val_loss']:.4f}  val ADE {row['val_ade_m']:.3f} m")
            if on_epoch is not None:
                on_epoch(row)
        if finished:
            break
    if "error" in done:
        raise _user_error(done["error"]) from None


def _read_rows(out: Path) -> list[dict]:
    try:
        return list(csv.DictReader(io.StringIO((out / "metrics.csv").read_text())))
    except (OSError, UnicodeDecodeError):
        return []


def _last_epoch(out: Path) -> int:
    """The last finished epoch of a run folder (0: none)."""
    try:
        return int(json.loads((out / "state.json").read_text())["epoch"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def _new_rows(out: Path, last: int) -> list[dict]:
    """metrics.csv's rows after epoch `last`, as on_epoch's numbers."""
    rows = [{"epoch": int(r["epoch"]), "train_loss": float(r["train_loss"]),
             "val_loss": float(r["val_loss"]), "val_ade_m": float(r["val_ade_m"]),
             "lr": float(r["lr"])} for r in _read_rows(out)]
    return [r for r in rows if r["epoch"] > last]


def _user_error(e: BaseException) -> BaseException:
    """A worker's EdgetrajError (or OSError) as itself, not Ray's wrapper of it; workers
    lost more often than the restarts allow (killed, out of memory, a node gone) as one
    line; anything else as it came (a bug keeps its traceback)."""
    from ray.exceptions import RayActorError

    failures = list((getattr(e, "worker_failures", None) or {}).values())
    for failure in failures:
        cause = failure
        while cause is not None and not isinstance(cause, EdgetrajError | OSError):
            cause = cause.__cause__
        if cause is not None:
            return cause
    lost = [f for f in failures if isinstance(f, RayActorError)]
    if lost:
        from edgetraj.scale.session import describe_cause

        return EdgetrajError(f"train: {len(lost)} worker(s) lost after {MAX_RESTARTS} restarts "
                             f"({describe_cause(lost[0])}); the run folder keeps its last "
                             "finished epoch: continue it with --resume")
    return e
