"""Many drives on Ray: one simulation per Ray task, written into one dataset folder.

    simulate_many("DATA", level=2, seeds=range(32), workers=2)

Each drive is one Ray task (num_cpus=1; SUMO already runs in a process of its own per
simulation) writing DATA/drive-SEED-levelL with `edgetraj.sim.simulate`, which builds it in a
temporary sibling and renames it when whole: DATA never holds half a drive. A task whose
worker dies (killed, out of memory, a node lost) or that raises an unexpected error is
retried by Ray (`max_retries`); a user error (EdgetrajError: a bad option) is not, it would
fail the same way again. After every finished drive the manifest DATA/dataset.json
(edgetraj.data.manifest) is rewritten atomically, so killing the run loses only the drives in
flight; running it again skips every drive whose manifest entry and table hash still match,
and simulates the rest (a drive folder the manifest does not vouch for is simulated again).

With `frame_store_size=(W, H)` each task also builds the drive's frame store entry
(edgetraj.data.frame_store) right after simulating it, so training starts with no PNG to
decode. `build_frame_stores` does the same for existing recordings or datasets.

On a cluster (`address=`), every node needs edgetraj with the sim and scale extras at the
same version, and DATA (and EDGETRAJ_CACHE for the store) on a file system all nodes share
at the same path: tasks write there, this process reads it back.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from edgetraj.data.manifest import (
    SETTING_KEYS,
    drive_entry,
    drive_name,
    drive_problem,
    read_manifest,
    write_manifest,
)
from edgetraj.errors import EdgetrajError

# simulate() options a dataset's drives share (the rest are per drive or per run).
DRIVE_OPTIONS = ("frame_interval", "network", "osm", "image_size", "sensor_noise",
                 "camera_ahead_m", "road_texture")
MAX_SEEDS = 100_000


def parse_seeds(text: str) -> list[int]:
    """ "0-31", "3", "0-3,8,10-11" -> sorted distinct seeds; a one-line error otherwise."""
    seeds: set[int] = set()
    for part in str(text).replace(" ", "").split(","):
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise EdgetrajError(f"--seeds {text}: expected seeds like 0-31 or 0-3,8,10-11")
        first, last = int(lo), int(hi) if sep else int(lo)
        if last < first:
            raise EdgetrajError(f"--seeds {text}: range {part} runs backwards")
        if last - first >= MAX_SEEDS:
            raise EdgetrajError(f"--seeds {text}: more than {MAX_SEEDS} seeds")
        seeds.update(range(first, last + 1))
    return sorted(seeds)


def dataset_settings(level: int, frames: int | None, options: dict) -> dict:
    """What every drive of the dataset shares, with simulate()'s defaults filled in (the
    keys of simulation.json, so they compare with each drive's own record)."""
    import inspect

    from edgetraj.sim import simulate
    from edgetraj.sim.levels import get_level

    unknown = sorted(set(options) - set(DRIVE_OPTIONS))
    if unknown:
        raise TypeError(f"simulate_many: unexpected simulate options {unknown} "
                        f"(accepted: {', '.join(DRIVE_OPTIONS)})")
    defaults = {k: p.default for k, p in inspect.signature(simulate).parameters.items()}
    o = {k: defaults[k] for k in DRIVE_OPTIONS} | options
    lvl = get_level(int(level))
    n_frames = lvl.frames if frames is None else int(frames)
    if n_frames < 2:
        raise EdgetrajError(f"--frames {frames}: need at least 2 frames")
    return {"level": lvl.level, "frames": n_frames,
            "frame_interval_s": float(o["frame_interval"]), "network": o["network"],
            "osm": str(Path(o["osm"]).resolve()) if o["osm"] is not None else None,
            "image_size": [int(v) for v in o["image_size"]],
            "camera_ahead_m": float(o["camera_ahead_m"]), "sensor_noise": bool(o["sensor_noise"]),
            "road_texture": bool(o["road_texture"])}


def simulate_options(settings: dict, render_threads: int) -> dict:
    """The keyword arguments of simulate() that make a drive of `settings`."""
    return {"frame_interval": settings["frame_interval_s"], "network": settings["network"],
            "osm": settings["osm"], "image_size": tuple(settings["image_size"]),
            "sensor_noise": settings["sensor_noise"],
            "camera_ahead_m": settings["camera_ahead_m"],
            "road_texture": settings["road_texture"], "workers": render_threads}


# --- what runs in a Ray worker ----------------------------------------------------------

def _note_attempt(drive_dir: Path) -> int:
    """Count this attempt at `drive_dir` in a hidden file beside it (Ray does not tell a
    task how often it was retried; the file does, across worker deaths)."""
    marks = drive_dir.parent / f".{drive_dir.name}.attempts"
    with open(marks, "a") as f:
        f.write(f"{socket.gethostname()} {os.getpid()} {time.time():.0f}\n")
    return len(marks.read_text().splitlines())


def _attempts_file(drive_dir: Path) -> Path:
    return drive_dir.parent / f".{drive_dir.name}.attempts"


def drive_task(spec: dict, simulate_fn: Callable | None = None) -> dict:
    """One drive: simulate it into spec["out"] (unless spec["simulate"] is false), then build
    its frame store entry if spec["store"] = (root, width, height). Returns its manifest
    entry, or {"error": line} for a user error (not worth a retry); anything else raises and
    Ray retries the task."""
    out = Path(spec["out"])
    attempt = _note_attempt(out)
    t0 = time.perf_counter()
    try:
        if spec["simulate"]:
            if simulate_fn is None:
                from edgetraj.sim import simulate as simulate_fn
            simulate_fn(out, level=spec["level"], seed=spec["seed"], frames=spec["frames"],
                        overwrite=True, **spec["options"])
        entry = drive_entry(out)
        if spec["store"] is not None:
            _ensure_store(out, *spec["store"])
    except EdgetrajError as e:
        return {"seed": spec["seed"], "error": str(e), "attempt": attempt}
    _attempts_file(out).unlink(missing_ok=True)
    return {"seed": spec["seed"], "entry": entry, "attempt": attempt,
            "seconds": time.perf_counter() - t0}


def _ensure_store(recording, root: str | None, width: int, height: int) -> bool:
    from edgetraj.data.frame_store import ensure_entry
    from edgetraj.data.recording import load_recording

    return ensure_entry(load_recording(recording), width, height, root=root)[1]


def store_task(recording: str, root: str | None, width: int, height: int) -> dict:
    """Build (or find) the frame store entry of one recording: {"built": bool} or {"error"}."""
    try:
        return {"recording": recording, "built": _ensure_store(recording, root, width, height)}
    except EdgetrajError as e:
        return {"recording": recording, "error": str(e)}


# --- the driver ------------------------------------------------------------------------

def _one_line(e: BaseException) -> str:
    """The line that says what went wrong in a Ray error (its str holds a traceback)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    cause = getattr(e, "cause", None)
    if cause is not None:
        return f"{type(cause).__name__}: {cause}".splitlines()[0]
    return f"{type(e).__name__}: {lines[-1] if lines else ''}"


def run_tasks(session, remote_fn, jobs: list[tuple[object, tuple]], limit: int,
              on_result: Callable[[object, dict | None, str | None], None]) -> None:
    """Run `remote_fn.remote(*args)` for each (key, args) in `jobs`, at most `limit` at a
    time, calling on_result(key, result, None) or on_result(key, None, error line) as each
    finishes (in the order they finish)."""
    ray = session.ray
    queue, running = list(jobs), {}
    while queue or running:
        while queue and len(running) < max(1, limit):
            key, args = queue.pop(0)
            running[remote_fn.remote(*args)] = key
        ready, _ = ray.wait(list(running), num_returns=1)
        for ref in ready:
            key = running.pop(ref)
            try:
                result = ray.get(ref)
            except ray.exceptions.RayError as e:  # retries used up: the task died or raised
                on_result(key, None, _one_line(e))
            else:
                on_result(key, result, result.get("error") if isinstance(result, dict) else None)


@contextlib.contextmanager
def _dataset_lock(out_dir: Path) -> Iterator[None]:
    """One writer per dataset folder: a second simulate_many into it fails at once."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / ".dataset.lock", "a+b") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise EdgetrajError(f"{out_dir}: another run is writing this dataset; wait for it "
                                "or choose another --out") from None
        yield


def _check_out_dir(out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise EdgetrajError(f"{out_dir}: exists and is not a folder")
    if out_dir.is_dir() and read_manifest(out_dir) is None:
        foreign = [p.name for p in out_dir.iterdir()
                   if not p.name.startswith((".", "drive-"))]
        if foreign:
            raise EdgetrajError(f"{out_dir}: folder is not empty and not a dataset (no "
                                f"dataset.json; holds {foreign[0]}); choose another --out")


def _bar(total: int, initial: int, desc: str, progress: bool):
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="drive", dynamic_ncols=True)


def _say(bar, line: str) -> None:
    if bar is not None:
        bar.write(line)  # above the bar, not through it


def simulate_many(out_dir: str | os.PathLike, level: int, seeds, frames: int | None = None,
                  address: str | None = None, workers: int | None = None, *,
                  max_retries: int = 2, frame_store_size: tuple[int, int] | None = None,
                  render_threads: int = 2, progress: bool = True,
                  simulate_fn: Callable | None = None, **simulate_options) -> dict:
    """Simulate one drive per seed on Ray into dataset folder `out_dir` (see the module
    docstring) and return a summary: "manifest", "simulated", "skipped", "retried" (seed ->
    attempts), "ray_start_s", "wall_s".

    `workers` caps the drives simulated at once (default: all CPUs of this machine, or of
    the cluster at `address`/RAY_ADDRESS). `simulate_options` are simulate()'s
    frame_interval, network, osm, image_size, sensor_noise, camera_ahead_m; `render_threads`
    its per-drive renderer threads. `simulate_fn` replaces edgetraj.sim.simulate (same
    signature; tests use it to kill a worker). Raises a one-line EdgetrajError when a drive
    still fails after its retries; the drives that finished stay in the manifest."""
    t_start = time.perf_counter()
    out_dir = Path(out_dir).resolve()  # workers do not share this process's cwd
    seeds = sorted({int(s) for s in seeds})
    if not seeds or seeds[0] < 0:
        raise EdgetrajError("simulate: give one or more seeds, each 0 or more (--seeds 0-31)")
    settings = dataset_settings(level, frames, simulate_options)
    _check_out_dir(out_dir)
    _, todo, _ = _plan(out_dir, settings, seeds)  # a look first: no Ray when all is done
    from edgetraj.scale.session import ray_session

    with contextlib.ExitStack() as stack:
        # Ray before the folder: a wrong address leaves nothing behind
        session = (stack.enter_context(ray_session(address, workers, what="simulate on Ray"))
                   if todo or frame_store_size is not None else None)
        stack.enter_context(_dataset_lock(out_dir))
        return _simulate_locked(session, out_dir, settings, seeds, workers, max_retries,
                                frame_store_size, render_threads, progress, simulate_fn,
                                t_start)


def _plan(out_dir: Path, settings: dict, seeds: list[int]) -> tuple[dict, list[int], set]:
    """(complete drives by seed, seeds to simulate, other seeds still owed) of a re-run."""
    man = read_manifest(out_dir)
    if man is not None and man.settings != settings:
        diff = [k for k in SETTING_KEYS if man.settings.get(k) != settings[k]]
        raise EdgetrajError(f"{out_dir}: a dataset of other settings ({diff[0]} "
                            f"{man.settings.get(diff[0])!r}, asked {settings[diff[0]]!r}); "
                            "choose another --out")
    complete = {d["seed"]: d for d in (man.drives if man else [])
                if drive_problem(out_dir, d) is None}
    owed = set(man.pending if man else []) | {d["seed"] for d in (man.drives if man else [])}
    todo = [s for s in seeds if s not in complete]
    return complete, todo, owed - set(complete) - set(seeds)


def _simulate_locked(session, out_dir, settings, seeds, workers, max_retries, store_size,
                     render_threads, progress, simulate_fn, t_start) -> dict:
    from edgetraj.data.frame_store import store_dir

    complete, todo, owed = _plan(out_dir, settings, seeds)
    skipped = [s for s in seeds if s in complete]
    failed: dict[int, str] = {}
    retried: dict[int, int] = {}
    store = None if store_size is None else (str(store_dir()), *store_size)

    def save() -> None:
        write_manifest(out_dir, settings, list(complete.values()),
                       owed | (set(seeds) - set(complete)))

    def spec(seed: int, simulate: bool) -> dict:
        out = out_dir / drive_name(seed, settings["level"])
        if simulate:
            _attempts_file(out).unlink(missing_ok=True)  # count this run's attempts only
        return {"out": str(out), "seed": seed, "level": settings["level"],
                "frames": settings["frames"], "store": store, "simulate": simulate,
                "options": simulate_options(settings, render_threads)}

    save()  # from here on the folder says what it is and which drives it still owes
    jobs = [(s, (spec(s, True), simulate_fn)) for s in todo]
    if store is not None:  # drives made before still get their store entry
        jobs += [(s, (spec(s, False), None)) for s in skipped]
    bar = None  # opened once Ray is up: its start-up messages come before the bar

    def on_result(seed, result, error) -> None:
        if error is not None:
            failed[seed] = error
            _say(bar, f"drive seed {seed}: failed ({error})")
        else:
            complete[seed] = result["entry"]
            if result["attempt"] > 1:
                retried[seed] = result["attempt"]
                _say(bar, f"drive seed {seed}: done on attempt {result['attempt']}")
            save()
        if bar is not None and seed in todo:
            bar.update(1)

    if jobs and session is None:
        raise EdgetrajError(f"{out_dir}: changed by another run meanwhile; run again")
    if jobs:
        bar = _bar(len(seeds), len(skipped), "drives", progress)
        task = session.ray.remote(num_cpus=1)(drive_task).options(
            max_retries=max_retries, retry_exceptions=True)
        run_tasks(session, task, jobs, min(workers or session.cpus, len(jobs)), on_result)
    if bar is not None:
        bar.close()
    if failed:
        first = min(failed)
        raise EdgetrajError(f"{out_dir}: {len(failed)} of {len(jobs)} drives failed (seed "
                            f"{first}: {failed[first]}); the finished ones are in "
                            "dataset.json, run again to retry the rest")
    return {"out": str(out_dir), "manifest": str(out_dir / "dataset.json"),
            "simulated": todo, "skipped": skipped, "retried": retried,
            "ray_start_s": session.start_s if session else 0.0,
            "wall_s": time.perf_counter() - t_start}


def build_frame_stores(paths, width: int, height: int, address: str | None = None,
                       workers: int | None = None, max_retries: int = 2,
                       progress: bool = True) -> dict:
    """Build the frame store entries of recordings or datasets `paths` at width x height,
    one Ray task per recording. Returns {"built": [...], "found": [...], "ray_start_s"}."""
    from edgetraj.data.frame_store import store_dir
    from edgetraj.data.manifest import expand_recordings
    from edgetraj.scale.session import ray_session

    recordings = [str(Path(p).resolve()) for p in expand_recordings(paths)]
    built, found, failed = [], [], {}
    bar = None

    def on_result(rec, result, error) -> None:
        if error is not None:
            failed[rec] = error
            _say(bar, f"{rec}: frame store failed ({error})")
        else:
            (built if result["built"] else found).append(rec)
        if bar is not None:
            bar.update(1)

    with ray_session(address, workers, what="build frame stores on Ray") as session:
        bar = _bar(len(recordings), 0, "frame store", progress)
        task = session.ray.remote(num_cpus=1)(store_task).options(
            max_retries=max_retries, retry_exceptions=True)
        jobs = [(r, (r, str(store_dir()), width, height)) for r in recordings]
        run_tasks(session, task, jobs, min(workers or session.cpus, len(jobs) or 1), on_result)
    if bar is not None:
        bar.close()
    if failed:
        rec = sorted(failed)[0]
        raise EdgetrajError(f"{rec}: frame store entry failed ({failed[rec]})"
                            + (f" and {len(failed) - 1} more" if len(failed) > 1 else ""))
    return {"built": built, "found": found, "ray_start_s": session.start_s}
