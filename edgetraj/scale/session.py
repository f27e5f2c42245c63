"""Connecting to Ray: embedded on this machine by default, a cluster when given an address.

Ray is an optional extra (`pip install 'edgetraj[scale]'`): it is imported here, inside the
functions, so edgetraj without it works as before and says in one line what is missing when
asked for a Ray feature.

Without an address (and without RAY_ADDRESS) Ray starts embedded in this process on this
machine's cores (`address="local"`: a fresh instance, never a cluster someone else started
on the same machine) and stops with the session. With `address=` or RAY_ADDRESS
("HOST:PORT" of a head node, "ray://HOST:PORT" for Ray Client, or "auto") it joins that
cluster; an unreachable host:port fails in seconds with one line, not after Ray's minute of
retries.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass

from edgetraj.errors import EdgetrajError

SCALE_HINT = "pip install 'edgetraj[scale]'"
# The embedded instance moves only small results (drive summaries) through its object store;
# Ray's default (30 % of RAM in /dev/shm) would claim memory a shared machine needs.
LOCAL_OBJECT_STORE_BYTES = 256 * 1024**2
CONNECT_TIMEOUT_S = 5.0


def import_ray(what: str):
    """The ray module, or a one-line EdgetrajError naming `what` needed it."""
    try:
        import ray
    except ImportError:
        raise EdgetrajError(f"{what} needs the scale extra: {SCALE_HINT}") from None
    return ray


def _has_module(name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(name) is not None


def ray_available() -> bool:
    return _has_module("ray")


@dataclass
class RaySession:
    ray: object          # the ray module, connected
    address: str         # "local" or the cluster's address as given
    start_s: float       # seconds ray.init took (the start-up cost benchmarks report)
    cpus: int            # CPUs the session can schedule on


def _host_port(address: str) -> tuple[str, int] | None:
    """(host, port) of "HOST:PORT" or "ray://HOST:PORT"; None for "auto" and the like."""
    rest = address.removeprefix("ray://")
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit():
        return None
    return host.strip("[]") or "127.0.0.1", int(port)


def check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """A one-line EdgetrajError unless something accepts TCP connections at `address`."""
    hp = _host_port(address)
    if hp is None:
        return
    try:
        with socket.create_connection(hp, timeout=timeout_s):
            pass
    except OSError as e:
        reason = e.strerror or type(e).__name__
        raise EdgetrajError(f"ray cluster at {address}: not reachable ({reason}); start its "
                            "head with `ray start --head`, or give no address to run on "
                            "this machine") from None


def describe_cause(e: BaseException) -> str:
    """The cause's type and the first line of its message (Ray wraps a task's error: the
    type says what failed)."""
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0] if text else ''}".rstrip(": ")


@contextlib.contextmanager
def ray_session(address: str | None = None, workers: int | None = None,
                what: str = "this") -> Iterator[RaySession]:
    """Ray, connected for the block: embedded with `workers` CPUs (default: all of this
    machine's) or on the cluster at `address`/RAY_ADDRESS. A Ray already initialised in this
    process (a caller's own cluster session) is used as it is and left running."""
    ray = import_ray(what)
    if ray.is_initialized():
        yield RaySession(ray, "existing", 0.0, int(ray.cluster_resources().get("CPU", 1)))
        return
    address = address or os.environ.get("RAY_ADDRESS") or "local"
    if address == "local":
        kwargs = {"num_cpus": workers or os.cpu_count() or 1, "include_dashboard": False,
                  "object_store_memory": LOCAL_OBJECT_STORE_BYTES}
    else:
        check_reachable(address)
        if address.startswith("ray://") and not _has_module("grpc"):
            raise EdgetrajError(f"ray cluster at {address}: Ray Client (ray://) needs grpcio: "
                                "pip install 'ray[client]==2.60.0', or give the head's "
                                "HOST:PORT from a machine of the cluster")
        kwargs = {}
    t0 = time.perf_counter()
    try:
        # worker output stays in Ray's session logs: on the terminal it would break the bar
        ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING, **kwargs)
    except Exception as e:  # Ray raises ConnectionError, RuntimeError, ValueError...
        raise EdgetrajError(f"ray cluster at {address}: cannot connect ({describe_cause(e)})"
                            ) from None
    try:
        start_s = time.perf_counter() - t0
        yield RaySession(ray, address, start_s, int(ray.cluster_resources().get("CPU", 1)))
    finally:
        ray.shutdown()
