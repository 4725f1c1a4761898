"""Ray for the per-frame stages (``--ray [ADDRESS]`` of ``synth capture`` and ``recover``).

Ray does the scheduling, retries and placement; this module only connects and maps a function
over work items. Every task writes its own files atomically (:mod:`diffcap.core.atomic`) into the
same resumable folder layout a single-process run writes; the driver writes whatever marks a
unit complete once its tasks have returned, so a killed worker (Ray retries its task) or a killed
driver (rerun the command) leaves nothing half-written and the rerun gives the same bytes.

Worker processes import ``diffcap`` themselves: on a cluster it must be installed on every node
(``pip install diffcap[ray]``) and the folders the tasks read and write must be on a filesystem
all nodes share. ``docs/SCALE.md`` says how to start one.
"""
from __future__ import annotations

import os
from typing import Any, Callable, Iterable

from .errors import EnvironmentProblem, InputError

LOCAL = "local"
"""the ``--ray`` value without an address: start a Ray instance on this machine"""


def add_ray(parser) -> None:
    """Add ``--ray [ADDRESS]`` (no value: a local Ray; ``ADDRESS``: join that cluster, e.g. ``auto``
    or ``HEAD:6379``)."""
    parser.add_argument("--ray", nargs="?", const=LOCAL, default=None, metavar="ADDRESS",
                        help="farm the work out as Ray tasks: without ADDRESS on a local Ray started here, "
                             "with one (e.g. 'auto', 'HOST:6379') on that cluster (docs/SCALE.md)")
    parser.add_argument("--ray-cpus", type=_positive, default=1, metavar="N",
                        help="CPUs per Ray task, also each task's Dr.Jit thread count (default 1)")


def _positive(text: str) -> int:
    import argparse

    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return n


def _ray():
    try:
        import ray
    except ImportError:
        raise EnvironmentProblem("--ray needs the ray package: pip install 'diffcap[ray]'") from None
    return ray


def connect(address: str = LOCAL):
    """Connect to Ray (a no-op when this process is already connected); returns the ``ray`` module."""
    ray = _ray()
    if ray.is_initialized():
        return ray
    kw: dict[str, Any] = {"include_dashboard": False, "logging_level": "ERROR", "log_to_driver": False}
    if address not in (LOCAL, "auto"):
        _reachable(address)  # Ray itself retries an unreachable address for minutes
    try:
        if address == LOCAL:
            ray.init(**kw)
        else:
            ray.init(address=address, **kw)
    except (ConnectionError, ValueError, RuntimeError) as exc:
        where = "a local Ray" if address == LOCAL else f"the Ray cluster at {address!r}"
        raise InputError(f"--ray: could not connect to {where}: {str(exc).splitlines()[0]}") from None
    return ray


def _reachable(address: str, timeout_s: float = 10.0) -> None:
    """Refuse a ``HOST:PORT`` (or ``ray://HOST:PORT``) nothing listens on, in one line."""
    import socket

    host, _, port = address.split("://", 1)[-1].rpartition(":")
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout_s).close()
    except ValueError:
        raise InputError(f"--ray {address!r}: expected HOST:PORT of a Ray head node, or 'auto'") from None
    except OSError as exc:
        raise InputError(f"--ray: could not connect to the Ray cluster at {address!r}: {exc}") from None


def _set_threads(n: int) -> None:
    """Dr.Jit's thread pool matches the task's CPUs (the pool is per process and starts on first use)."""
    os.environ["DRJIT_NUM_THREADS"] = str(n)
    try:
        import drjit as dr
    except ImportError:  # a stage that does not use Dr.Jit
        return
    dr.set_thread_count(n)


def diffcap_task(fn, threads, item):
    """What a Ray worker runs (its process title reads ``ray::diffcap_task`` meanwhile)."""
    _set_threads(threads)
    return fn(item)


def map_tasks(fn: Callable[[Any], Any], items: Iterable, *, address: str = LOCAL, num_cpus: int = 1,
              on_result: Callable[[Any, Any], None] | None = None, max_retries: int = 3) -> list:
    """``[fn(item) for item in items]`` as Ray tasks of ``num_cpus`` CPUs each.

    ``fn`` must be a module-level function (workers import it by name) and its items and results
    small (paths, frame numbers, checksums): the data goes through files. ``on_result(item,
    result)`` runs in the driver as each task finishes (in completion order), e.g. to mark a frame
    complete once its last camera is back. A task whose worker dies is retried by Ray up to
    ``max_retries`` times; an exception raised by ``fn`` is re-raised here (as its original type
    Ray kept, so a DiffcapError stays one line).
    """
    if num_cpus < 1:
        raise InputError(f"--ray-cpus {num_cpus}: must be >= 1")
    ray = connect(address)
    items = list(items)
    task = ray.remote(num_cpus=num_cpus, max_retries=max_retries)(diffcap_task)
    pending = {task.remote(fn, int(num_cpus), it): i for i, it in enumerate(items)}
    results: list = [None] * len(items)
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                i = pending.pop(ref)
                try:
                    results[i] = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    cause = getattr(exc, "cause", None)
                    raise (cause if isinstance(cause, Exception) else exc) from None
                except ray.exceptions.RayError as exc:  # worker crashed past its retries, OOM, dead node, lost object
                    first = (str(exc).strip().splitlines() or [""])[0]
                    raise EnvironmentProblem(f"--ray: {type(exc).__name__}: {first}") from None
                if on_result is not None:
                    on_result(items[i], results[i])
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
    return results
