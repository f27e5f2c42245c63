"""Core pinning: the process runs on the first `threads` allowed cores while it is timed,
and every thread's affinity is put back afterwards."""

from __future__ import annotations

import os

from edgetraj.errors import EdgetrajError


def pin_cores(threads) -> list[int]:
    """The first `threads` cores of those this process may use (raises on a bad count)."""
    allowed = sorted(os.sched_getaffinity(0))
    if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
        raise EdgetrajError(f"--threads {threads}: must be at least 1")
    if threads > len(allowed):
        raise EdgetrajError(f"--threads {threads}: only {len(allowed)} core(s) available to "
                            f"this process ({','.join(map(str, allowed))})")
    return allowed[:threads]


def _tids() -> list[int]:
    return [int(t) for t in os.listdir("/proc/self/task")]


def pin_process(cores: list[int]) -> dict[int, set]:
    """Pin every thread of the process (not just the caller: a torch or BLAS pool made
    earlier would stay free) to `cores`; new threads inherit it. Returns what to restore."""
    before = {}
    for tid in _tids():
        try:
            before[tid] = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, cores)
        except OSError:  # the thread ended meanwhile
            pass
    return before


def restore_affinity(before: dict[int, set]) -> None:
    for tid, cpus in before.items():
        try:
            os.sched_setaffinity(tid, cpus)
        except OSError:
            pass


def threads_on(cores: list[int]) -> dict:
    """How many of the process's threads may run only on `cores` (all of them, normally)."""
    tids, ok = _tids(), 0
    for tid in tids:
        try:
            ok += os.sched_getaffinity(tid) <= set(cores)
        except OSError:
            pass
    return {"process_threads": len(tids), "threads_pinned": ok}
