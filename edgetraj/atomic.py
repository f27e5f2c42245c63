"""Atomic writes: an artefact is either whole or absent, never half-written.

Every file edgetraj writes goes to a temporary name in the same folder and is renamed into
place (rename is atomic on POSIX within one file system). Whole output folders (a recording,
a run) are built in a sibling temporary folder and renamed at the end.

Temporary names carry our marker and the writer's PID (`.NAME.edgetraj-PID-XXXX.tmp`), so a
killed run's leftovers are recognised and removed by the next write to the same place, once
that PID is gone; nobody else's files match.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _temp_prefix(path: Path) -> str:
    return f".{path.name}.edgetraj-{os.getpid()}-"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


@contextlib.contextmanager
def _naming(target: Path, within: Path | None = None) -> Iterator[None]:
    """A file-system error reports the target the user gave, not our hidden temporary name:
    every error (within None: while making the temporary), or one that names no file (a
    write() on a full disk) or a file inside `within` (the temporary being written)."""
    try:
        yield
    except OSError as e:
        if within is None or e.filename is None or str(e.filename).startswith(str(within)):
            raise OSError(e.errno, e.strerror, str(target)) from None
        raise


def sweep_stale_temps(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files and folders that killed edgetraj processes left beside
    `path` (ours by name, their PID no longer running). Returns what was removed."""
    path = Path(path)
    pattern = re.compile(re.escape(f".{path.name}.edgetraj-") + r"(\d+)-[^/]*\.tmp$")
    removed = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        m = pattern.match(entry.name)
        if not m or int(m.group(1)) == os.getpid() or _alive(int(m.group(1))):
            continue
        try:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            removed.append(entry)
        except OSError:
            pass  # not ours to force: a leftover we cannot remove is left as it is
    return removed


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success rename it to `path`, else delete it."""
    path = Path(path)
    with _naming(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        sweep_stale_temps(path)
        fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(path), suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    tmp.chmod(0o666 & ~_umask())  # mkstemp makes 0600; artefacts get the usual permissions
    try:
        with _naming(path, within=tmp):
            yield tmp
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj) -> None:
    write_text(path, to_json(obj) + "\n")


def to_json(obj, indent: int | None = 2) -> str:
    """`obj` as strict JSON (RFC 8259), the one serializer of the files and of `--json`.

    Python's json writes NaN and Infinity, which are not JSON: jq, JavaScript and most other
    parsers reject the whole document. A non-finite float becomes null (a metric that could
    not be computed), numpy scalars and arrays their Python values, paths their strings.
    """
    return json.dumps(_plain(obj), indent=indent, allow_nan=False)


def _plain(o):
    """`o` with every value a type json writes as strict JSON (see to_json)."""
    if isinstance(o, float):  # also numpy.float64, a float subclass
        return float(o) if math.isfinite(o) else None
    if o is None or isinstance(o, (str, int, bool)):
        return o
    if isinstance(o, dict):
        return {_plain_key(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if hasattr(o, "tolist"):  # numpy scalars and arrays; their values may be NaN too
        return _plain(o.tolist())
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _plain_key(k):
    # json accepts str, int, float, bool and None keys; a numpy integer key becomes an int
    return k.item() if hasattr(k, "item") else k


def temp_directory(beside: str | os.PathLike) -> Path:
    """A new temporary folder named for `beside` (swept like the others once its writer is
    gone); the caller renames or removes it."""
    beside = Path(beside)
    with _naming(beside):
        beside.parent.mkdir(parents=True, exist_ok=True)
        sweep_stale_temps(beside)
        tmp = Path(tempfile.mkdtemp(prefix=_temp_prefix(beside), suffix=".tmp",
                                    dir=beside.parent))
    tmp.chmod(0o777 & ~_umask())  # mkdtemp makes 0700
    return tmp


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Build a folder in a temporary sibling and move it to `path` when the block succeeds.

    Refuses a non-empty `path` unless `overwrite`; with `overwrite`, the old folder is
    replaced only after the new one is complete.
    """
    from edgetraj.errors import EdgetrajError

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise EdgetrajError(f"{path}: exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise EdgetrajError(f"{path}: folder is not empty (pass --overwrite to replace it)")
    tmp = temp_directory(path)
    try:
        with _naming(path, within=tmp):  # a full disk while building: name `path`
            yield tmp
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
