"""A run folder's life cycle: new, unfinished or resumable, and the epoch checkpoint.

A run folder is always one of:
- resumable: state.json names the last finished epoch. It is written last in each epoch,
  atomically, after that epoch's model/last/optimizer weights and metrics.csv, so whatever
  it names is on disk whole (a kill between two writes leaves the previous epoch's state);
- unfinished: no state.json, only our own files (a run killed before its first epoch ended
  leaves config.json). Nothing in it is worth keeping, so a re-run or --resume starts it
  again without asking the user to delete it;
- gone: a run that fails or is interrupted before its first epoch ends removes what it wrote
  (and the folder, if it made it).

state.json also holds the random state at the end of the epoch (torch's CPU generator, which
draws the dropout masks, and the numpy Generator that shuffles and augments), so a resumed
run draws exactly what the uninterrupted run would have: resume equals no interruption.
"""

from __future__ import annotations

import base64
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from edgetraj.config import Config, config_from_json
from edgetraj.errors import EdgetrajError

STATE = "state.json"
RUN_FILES = frozenset({"config.json", "run.json", "model.safetensors", "metrics.csv",
                       "last.safetensors", "optimizer.safetensors", STATE})


def _ours(name: str) -> bool:
    """A file a run writes, or the temporary name of one (edgetraj.atomic's naming)."""
    return name in RUN_FILES or (name.startswith(".") and ".edgetraj-" in name
                                 and name.endswith(".tmp"))


@dataclass
class RunFolder:
    path: Path
    created: bool   # this invocation made the folder
    resuming: bool  # state.json holds a finished epoch to continue from

    def discard_if_unfinished(self) -> None:
        """After a failure: remove what a run with no finished epoch wrote, and the folder
        if this invocation made it. A resumable folder is left as it is."""
        if not self.path.is_dir() or (self.path / STATE).exists():
            return
        for entry in self.path.iterdir():
            if _ours(entry.name):
                _remove(entry)
        if self.created:
            try:
                self.path.rmdir()
            except OSError:
                pass  # someone put a file of their own in it meanwhile: leave it


def _remove(entry: Path) -> None:
    try:
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()
    except OSError:
        pass  # cleaning up after a failure must not hide the failure


def open_run_folder(out: Path, cfg: Config, resume: bool, log) -> tuple[RunFolder, Config]:
    """Decide what `out` is (see the module docstring) and make it; the config to train
    with: `cfg`, or the run's own when it continues or restarts a run."""
    if out.exists() and not out.is_dir():
        raise EdgetrajError(f"{out}: exists and is not a folder (choose another --out)")
    entries = sorted(out.iterdir()) if out.is_dir() else []
    if (out / STATE).exists():
        if not resume:
            raise EdgetrajError(f"{out}: run folder is not empty (pass --resume to continue "
                                "it, or choose another --out)")
        return RunFolder(out, False, True), _saved_config(out, cfg, log)
    strangers = [e.name for e in entries if not _ours(e.name)]
    if strangers:
        if resume:
            raise EdgetrajError(f"{out}: nothing to resume (no {STATE}; the folder holds "
                                f"{strangers[0]}, not a run)")
        raise EdgetrajError(f"{out}: folder is not empty ({strangers[0]}, ...; choose another "
                            "--out)")
    if not entries and resume:
        raise EdgetrajError(f"{out}: nothing to resume (no run folder here)")
    if entries:  # a run killed before its first epoch ended: start it again
        if resume:
            cfg = _saved_config(out, cfg, log)
        log(f"{out}: the earlier run finished no epoch: starting it again")
        for e in entries:
            _remove(e)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    return RunFolder(out, created, False), cfg


def _saved_config(out: Path, cfg: Config, log) -> Config:
    """The run's own config.json (a resumed run continues with what it started with)."""
    path = out / "config.json"
    if not path.is_file():
        return cfg
    saved = config_from_json(path)
    if saved.to_dict() != cfg.to_dict():
        log(f"resuming with the run's own config ({path})")
    return saved


# ---- the checkpoint's random state --------------------------------------------------------

def rng_state(rng: np.random.Generator) -> dict:
    """What a resume must restore to draw what the uninterrupted run draws next (strict
    JSON: the numpy state's 128-bit integers travel inside a string)."""
    return {"torch_cpu": base64.b64encode(torch.get_rng_state().numpy().tobytes()).decode(),
            "numpy": json.dumps(rng.bit_generator.state)}


def restore_rng(state: dict, rng: np.random.Generator) -> None:
    raw = np.frombuffer(base64.b64decode(state["torch_cpu"]), dtype=np.uint8)
    torch.set_rng_state(torch.from_numpy(raw.copy()))
    rng.bit_generator.state = json.loads(state["numpy"])


def read_state(out: Path) -> dict:
    """state.json as a dict, or one line saying why it cannot be resumed from."""
    path = out / STATE
    try:
        st = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise EdgetrajError(f"{path}: corrupt ({getattr(e, 'msg', e)}); the run cannot be "
                            "resumed (train again into a new --out)") from None
    keys = ("epoch", "best_val", "best_epoch", "stale", "optimizer")
    if not isinstance(st, dict) or any(k not in st for k in keys) \
            or not isinstance(st["epoch"], int) or st["epoch"] < 1:
        raise EdgetrajError(f"{path}: not a run state (missing {', '.join(keys)}); the run "
                            "cannot be resumed (train again into a new --out)")
    return st


def data_identity(sources: list[dict]) -> list[dict]:
    """What must not change across a resume: each recording (its table's path and content:
    the hash alone does not see the frames) and its role."""
    return [{"table": s["table"], "sha256": s["sha256"], "mined": bool(s.get("mined"))}
            for s in sources]


def check_same_data(out: Path, st: dict, sources: list[dict]) -> None:
    """Refuse to resume a run on other recordings than it was trained on."""
    saved = st.get("data")
    if saved is None and (out / "run.json").is_file():  # a state.json from before "data"
        try:
            saved = data_identity(json.loads((out / "run.json").read_text())["sources"])
        except (ValueError, KeyError, TypeError):
            saved = None
    if saved is None:
        return
    now = data_identity(sources)

    def same(a: dict, b: dict) -> bool:  # a relative path (older runs) cannot be compared
        paths_known = Path(a["table"]).is_absolute() and Path(b["table"]).is_absolute()
        return (a["sha256"], a["mined"]) == (b["sha256"], b["mined"]) and (
            not paths_known or Path(a["table"]) == Path(b["table"]))

    if len(saved) != len(now) or not all(same(a, b) for a, b in zip(saved, now, strict=True)):
        raise EdgetrajError(
            f"{out}: --resume with other --data ({', '.join(s['table'] for s in now)}) than "
            f"the run was trained on ({', '.join(str(s['table']) for s in saved)}); give the "
            "same recordings, or train into a new --out")
