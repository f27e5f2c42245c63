"""`edgetraj sweep`: a hyperparameter search on Ray Tune, judged on a device (docs/sweep.md).

Ray Tune runs the trials (edgetraj.scale.trial: check, train, export INT8, budget) at most
`max_concurrent` at a time, on this machine or a cluster. Its own parts do what a home-made
grid would not: Optuna's TPE (OptunaSearch, seeded) proposes the configs from the results so
far, ASHA stops a trial whose val ADE per epoch falls behind the others at the same epoch,
and Tune's experiment state lets `resume=True` continue a killed sweep without re-running a
finished trial.

Everything a user can get wrong (the space file, the device, the data, the options) is
checked before Ray starts, as one line. Ray Tune and Optuna are the `sweep` extra.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from pathlib import Path

from edgetraj import __version__
from edgetraj.atomic import write_json
from edgetraj.errors import EdgetrajError
from edgetraj.scale.space import Space, load_space
from edgetraj.scale.sweep_results import (
    best_trial,
    evaluate_best,
    pareto_plot,
    trial_row,
    write_best,
    write_table,
)
from edgetraj.scale.trial import TrialSettings, run_trial

SWEEP_HINT = "pip install 'edgetraj[sweep]'"
TUNE_DIR = "tune"      # Ray Tune's experiment state (what Tuner.restore reads)
TRIALS_DIR = "trials"  # one folder per trial: run/, export/, error.txt


def run_sweep(data, space: str | Path, trials: int, device: str, fps: float = 10.0,
              out: str | Path = "sweep", address: str | None = None, resume: bool = False,
              max_concurrent: int = 2, seed: int = 0, epochs: int | None = None, *,
              cpus_per_trial: int = 1, grace_epochs: int = 1, reduction_factor: int = 2,
              calib_samples: int = 16, first_trials: list[dict] | None = None,
              workers_per_trial: int = 1, log=print) -> dict:
    """Search `space` (`paper` or a space TOML) with `trials` trials on the train/val
    splits of `data` (recordings or datasets) for the best val ADE among the configs whose
    INT8 model fits `device` at `fps`; writes the table, the plot, best.toml and the best
    config's test figures into `out` (sweep_results). `epochs` fixes train.epochs (for a
    quick pass over the paper's space). ASHA stops trials from epoch `grace_epochs` on,
    keeping 1/`reduction_factor` at each rung. `workers_per_trial` > 1 trains each trial on
    that many DDP processes of `cpus_per_trial` threads (edgetraj.scale.ddp_train). Returns
    the summary (sweep.json's results)."""
    t0 = time.perf_counter()
    out = Path(out).resolve()
    settings, meta = _prepare(data, space, trials, device, fps, seed, epochs, max_concurrent,
                              cpus_per_trial, grace_epochs, reduction_factor, calib_samples,
                              workers_per_trial)
    meta["first_trials"] = [settings.space.encode_point(p) for p in first_trials or []]
    _check_out(out, meta, resume)
    _import_tune()  # the extra's absence is one line before Ray starts, too
    write_json(out / "sweep.json", meta)
    from edgetraj.scale.session import ray_session

    with ray_session(address, what="edgetraj sweep") as session:
        log(f"sweep {out}: {trials} trials of {settings.space.source} on {meta['device']} at "
            f"{fps:g} fps, {max_concurrent} at a time (ray {session.address}, "
            f"{session.cpus} CPUs)")
        grid = _fit(out, settings, meta, resume, log)
        unfinished = _unfinished(out / TUNE_DIR, trials)
    if unfinished:
        log(f"sweep {out}: interrupted with {unfinished} of {trials} trials unfinished; "
            "continue it with resume=True (edgetraj sweep --resume)")
        raise KeyboardInterrupt
    rows = sorted((trial_row(_trial_id(r), r.config, r.metrics, _error_line(r.error),
                             settings.space) for r in grid),
                  key=lambda row: (row["started"] is None, row["started"] or 0, row["trial"]))
    return _finish(out, rows, settings, meta, time.perf_counter() - t0, log)


def _prepare(data, space, trials, device, fps, seed, epochs, max_concurrent, cpus_per_trial,
             grace_epochs, reduction_factor, calib_samples,
             workers_per_trial: int = 1) -> tuple[TrialSettings, dict]:
    """The trials' shared settings and sweep.json's head, every input checked."""
    from edgetraj.budget import load_device

    for name, value, low in (("--trials", trials, 1), ("--max-concurrent", max_concurrent, 1),
                             ("cpus_per_trial", cpus_per_trial, 1),
                             ("grace_epochs", grace_epochs, 1),
                             ("reduction_factor", reduction_factor, 2),
                             ("calib_samples", calib_samples, 1),
                             ("workers_per_trial", workers_per_trial, 1)):
        if not isinstance(value, int) or value < low:
            raise EdgetrajError(f"{name}: must be an integer >= {low}, got {value!r}")
    if epochs is not None and (not isinstance(epochs, int) or epochs < 1):
        raise EdgetrajError(f"--epochs: must be an integer >= 1, got {epochs!r}")
    if not fps > 0:
        raise EdgetrajError(f"--fps: must be positive, got {fps}")
    space = _trial_space(load_space(space), epochs, seed, cpus_per_trial)
    dev = load_device(device)
    paths = _check_data(data, space)
    # the profile's file by absolute path: the workers may run in other folders
    settings = TrialSettings(paths, space, str(Path(dev.source).resolve()), float(fps),
                             calib_samples, cpus_per_trial, workers_per_trial)
    meta = {"edgetraj_version": __version__, "data": list(paths), "space": space.to_dict(),
            "trials": trials, "device": dev.name, "device_source": dev.source,
            "device_profile": dev.summary(), "fps": float(fps), "seed": seed, "epochs": epochs,
            "max_concurrent": max_concurrent, "cpus_per_trial": cpus_per_trial,
            "grace_epochs": grace_epochs, "reduction_factor": reduction_factor,
            "calib_samples": calib_samples}
    if workers_per_trial > 1:  # absent otherwise: sweep.json as before
        meta["workers_per_trial"] = workers_per_trial
    return settings, meta


def _trial_space(space: Space, epochs, seed: int, cpus_per_trial: int) -> Space:
    """The space with what the sweep's options fix: train.epochs (`epochs`), and unless the
    space says otherwise the training seed and one torch thread per CPU of a trial."""
    if epochs is not None:
        space = space.with_fixed({"train.epochs": epochs})
    searched = {f for p in space.params for f in p.fields} | set(space.fixed)
    defaults = {"train.seed": seed, "train.threads": cpus_per_trial}
    return space.with_fixed({k: v for k, v in defaults.items() if k not in searched})


def _check_data(data, space: Space) -> tuple[str, ...]:
    """Absolute paths of `data`, checked to give windows in every split (with the space's
    fixed data settings), so that a typo is one line and not N failed trials."""
    from edgetraj.data.dataset import load_dataset

    paths = [data] if isinstance(data, str | os.PathLike) else list(data)
    if not paths:
        raise EdgetrajError("--data: no recording or dataset given")
    for p in paths:
        if not Path(p).exists():
            raise EdgetrajError(f"--data {p}: no such recording or dataset")
    ds = load_dataset(paths, space.config().data, with_frames=False)
    sizes = {s: len(ds.split(s)) for s in ("train", "val", "test")}
    if sizes["train"] < 2 or min(sizes["val"], sizes["test"]) < 1:
        raise EdgetrajError(f"--data: too few windows for a sweep ({sizes}); record more "
                            "frames")
    return tuple(str(Path(p).resolve()) for p in paths)


_SAME_SWEEP = ("data", "space", "trials", "device_source", "fps", "seed", "epochs",
               "grace_epochs", "reduction_factor", "calib_samples", "cpus_per_trial",
               "first_trials")


def _check_out(out: Path, meta: dict, resume: bool) -> None:
    import json

    if not resume:
        if out.exists() and any(out.iterdir()):
            raise EdgetrajError(f"{out}: sweep folder is not empty (pass --resume to continue "
                                "it, or choose another --out)")
        return
    state = out / "sweep.json"
    if not state.is_file() or not (out / TUNE_DIR).is_dir():
        raise EdgetrajError(f"{out}: nothing to resume (no sweep.json and {TUNE_DIR}/)")
    before = json.loads(state.read_text())
    for key in _SAME_SWEEP:
        if json.loads(json.dumps(meta[key])) != before.get(key):
            raise EdgetrajError(f"{out}: the sweep was started with another {key} "
                                f"({before.get(key)!r}); resume it with the same options")


def _import_tune():
    try:
        import optuna
        from ray import tune
        from ray.tune.schedulers import ASHAScheduler
        from ray.tune.search.optuna import OptunaSearch
    except ImportError:
        raise EdgetrajError(f"edgetraj sweep needs the sweep extra: {SWEEP_HINT}") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)  # its per-trial lines: ours say it
    return tune, ASHAScheduler, OptunaSearch


def _fit(out: Path, settings: TrialSettings, meta: dict, resume: bool, log):
    """Run (or continue) the Tuner; its ResultGrid. Tune's own console output goes to
    stderr, so that stdout holds only the result (the CLI's --json)."""
    tune, ASHAScheduler, _ = _import_tune()
    # a DDP trial's training reserves its workers' CPUs itself (Ray Train): the trial's own
    # process takes none, or its trainer could never be placed beside it (Tune wants some
    # resource in a request: 1 MiB of memory)
    resources = ({"cpu": meta["cpus_per_trial"]} if settings.workers == 1
                 else {"cpu": 0, "memory": 1024**2})
    trainable = tune.with_resources(_trainable(settings, str(out / TRIALS_DIR)), resources)
    path = out / TUNE_DIR
    if resume and tune.Tuner.can_restore(str(path)):
        tuner = tune.Tuner.restore(str(path), trainable=trainable, resume_unfinished=True,
                                   resume_errored=False, restart_errored=False)
    else:
        scheduler = ASHAScheduler(
            time_attr="epoch", metric="val_ade_m", mode="min",
            max_t=int(settings.space.max_of("train.epochs")),
            grace_period=meta["grace_epochs"], reduction_factor=meta["reduction_factor"],
            stop_last_trials=False)  # a trial's last epoch is followed by its export
        searcher = make_searcher(settings.space, meta["seed"], meta["first_trials"])
        tuner = tune.Tuner(trainable, tune_config=tune.TuneConfig(
            search_alg=searcher, scheduler=scheduler, num_samples=meta["trials"],
            max_concurrent_trials=meta["max_concurrent"],
            trial_dirname_creator=lambda trial: trial.trial_id),
            run_config=tune.RunConfig(
                storage_path=str(out), name=TUNE_DIR, verbose=0,
                callbacks=[_progress_callback(tune, meta, log)],
                failure_config=tune.FailureConfig(max_failures=0)))
    with contextlib.redirect_stdout(sys.stderr):
        return tuner.fit()


def make_searcher(space: Space, seed: int, first_trials: list[dict] | None = None):
    """Optuna's TPE through Ray Tune, minimising the trials' `objective` (trial.objective).
    Seeded: the same seed proposes the same configs in the same order, as long as the
    results it learns from are the same (its first 10 proposals are random draws)."""
    _, _, OptunaSearch = _import_tune()
    return OptunaSearch(space=space.distributions(), metric="objective", mode="min",
                        seed=seed, points_to_evaluate=first_trials or None)


def _unfinished(path: Path, trials: int) -> int:
    """How many trials the saved experiment state has not finished. Tune ends a run on
    ctrl-C as if it were done; its saved state still says which trials will resume."""
    from ray.tune import ExperimentAnalysis

    saved = ExperimentAnalysis(str(path)).trials
    return trials - sum(t.status in ("TERMINATED", "ERROR") for t in saved)


def _trainable(settings: TrialSettings, trials_dir: str):
    def trainable(config: dict) -> None:
        from ray import tune

        trial_id = tune.get_context().get_trial_id()
        run_trial(settings, config, Path(trials_dir) / trial_id, tune.report)

    return trainable


def _progress_callback(tune, meta: dict, log):
    """A Tune callback logging one line per finished trial and the best feasible so far."""

    class Progress(tune.Callback):
        def __init__(self):
            self.done, self.best = 0, None

        def on_trial_complete(self, iteration, trials, trial, **info):
            self._line(trial, None)

        def on_trial_error(self, iteration, trials, trial, **info):
            self._line(trial, "failed (Ray lost the trial; its row has the error)")

        def _line(self, trial, lost: str | None) -> None:
            self.done += 1
            r = trial.last_result or {}
            what = lost or describe(r)
            if r.get("final") and r.get("status") == "completed" and r.get("feasible") and (
                    self.best is None or r["val_ade_m"] < self.best[1]):
                self.best = (trial.trial_id, r["val_ade_m"])
            best = (f"best feasible {self.best[1]:.3f} m ({self.best[0]})" if self.best
                    else "no feasible trial yet")
            log(f"trial {self.done}/{meta['trials']} {trial.trial_id}: {what}; {best}")

    def describe(r: dict) -> str:
        if not r.get("final"):
            return f"stopped by ASHA at epoch {r.get('epoch')} (val ADE {r.get('val_ade_m'):.3f} m)"
        status = r.get("status")
        if status == "failed":
            return f"failed: {r.get('error')}"
        if status == "pruned":
            return f"pruned before training ({r.get('over_budget')})"
        fits = "feasible" if r.get("feasible") else f"over budget: {r.get('over_budget')}"
        stops = r.get("missed_stop_rate")
        return (f"val ADE {r['val_ade_m']:.3f} m, missed stops "
                f"{'-' if stops is None else f'{stops:.2f}'}, {r['device_time_ms']:.3g} ms "
                f"on {meta['device']} at {meta['fps']:g} fps: {fits}")

    return Progress()


def _trial_id(result) -> str:
    return (result.metrics or {}).get("trial_id") or Path(result.path).name


def _error_line(error) -> str | None:
    """One line of a trial error Ray reports (its cause: the worker's own exception)."""
    if error is None:
        return None
    from edgetraj.scale.session import describe_cause

    return describe_cause(getattr(error, "cause", None) or error)


def _finish(out: Path, rows: list[dict], settings: TrialSettings, meta: dict, seconds: float,
            log) -> dict:
    write_table(out, rows, settings.space)
    pareto_plot(out / "pareto.png", rows, meta["device"], meta["fps"])
    counts = {s: sum(r["status"] == s for r in rows)
              for s in ("completed", "pruned", "stopped", "failed", "not run")}
    summary = {"out": str(out), "trials": len(rows), "by_status": counts,
               "feasible": sum(bool(r["feasible"]) for r in rows), "seconds": seconds,
               "best": None, "test": None,
               "files": ["trials.csv", "trials.json", "pareto.png", "sweep.json"]}
    best = best_trial(rows)
    if best is None:
        log(f"sweep {out}: no completed trial fits {meta['device']} at {meta['fps']:g} fps")
    else:
        summary["best"] = {k: best[k] for k in ("trial", "val_ade_m", "missed_stop_rate",
                                                 "device_time_ms", "macs", "params")}
        summary["best"]["config_toml"] = str(write_best(out, best, meta["device"],
                                                        meta["fps"]))
        summary["test"] = evaluate_best(out, best, settings.data)
        summary["files"] += ["best.toml", "test.json"]
    write_json(out / "sweep.json", meta | {"results": summary})
    return summary


def format_summary(s: dict) -> str:
    """The CLI's text form of run_sweep's summary."""
    counts = ", ".join(f"{n} {k}" for k, n in s["by_status"].items() if n)
    lines = [f"sweep {s['out']}: {s['trials']} trials ({counts}), {s['feasible']} feasible, "
             f"{s['seconds']:.0f} s"]
    if s["best"]:
        b, t = s["best"], s["test"]
        lines.append(f"best feasible: trial {b['trial']}, val ADE {b['val_ade_m']:.3f} m, "
                     f"{b['device_time_ms']:.3g} ms per frame -> {b['config_toml']}")
        lines.append(f"its test split ({t['windows']} windows): ADE {t['fp32']['ade_m']:.3f} m "
                     f"FP32, {t['int8']['ade_m']:.3f} m INT8")
    return "\n".join(lines)
