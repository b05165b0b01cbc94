"""Ray tasks for ``cropnav collect --ray`` and ``cropnav eval nav --ray``: the one home of the Ray plumbing.

Each unit of work (one world's episodes, one trial) is one Ray task with its
resources declared (CPUs, memory; one simulator per task), so Ray, not this
module, decides where and when it runs. A task that raises, or whose worker
process or machine is lost, is run once more (Ray's ``max_retries`` and
``retry_exceptions``); what fails again is handed back as a :class:`Failure`,
never dropped. A progress actor (the pattern of Ray's docs) hears each
attempt start and whatever the task emits before it returns (an episode
written), so the caller can rewrite its index or journal as results arrive
and show tasks done, running and failed.

Addresses (``--ray``): ``local`` starts a one-machine cluster inside the
command (``--jobs`` CPUs, every server on 127.0.0.1, no dashboard, no usage
statistics) and stops it at the end; ``auto`` joins the cluster that
``ray start`` runs on this machine (or ``$RAY_ADDRESS``); anything else is
the head's address (``HOST:PORT``, or ``ray://HOST:10001`` for Ray Client).
Workers write their files themselves, so the output folder must be a path
every worker sees (shared storage): :func:`run` checks that before any work.

Ray is optional at run time: it is imported here, and only when ``--ray``
is given (``pip install 'cropnav[ray]'``).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

__all__ = ["Resources", "Failure", "Status", "add_arguments", "cluster", "run", "MISSING_RAY"]

MISSING_RAY = "--ray needs Ray, which is not installed: pip install 'cropnav[ray]'"
# Ray takes loopback as this node's address (what it does on macOS) and, since 2.5x, binds every
# server to the node's address: a local cluster then listens on 127.0.0.1 only
_LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
_QUIET_ENV = {"RAY_USAGE_STATS_ENABLED": "0"}  # no usage report to anyscale
_WORKER_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "CROPNAV_DEBUG")  # what the simulator's workers must see
_started_here = False  # a local cluster started by cluster(): its workers inherit this process's environment


@dataclasses.dataclass(frozen=True, kw_only=True)
class Resources:
    """What one task reserves on its node: Ray starts no more tasks on a node than these fit."""

    cpus: float = 1.0
    memory_mb: int | None = None  # a reservation for scheduling, not a limit


@dataclasses.dataclass(frozen=True, kw_only=True)
class Failure:
    """A task that failed on every attempt."""

    key: str
    attempts: int
    error: str  # what the last attempt raised, or why it was lost, in one line


@dataclasses.dataclass(frozen=True, kw_only=True)
class Status:
    done: int
    running: int
    failed: int
    retried: int
    total: int

    def __str__(self) -> str:
        text = f"tasks {self.done}/{self.total} done, {self.running} running, {self.failed} failed"
        return text + (f", {self.retried} retried" if self.retried else "")


def add_arguments(parser: argparse.ArgumentParser, *, memory_mb: int) -> None:
    """``--ray`` and ``--task-memory``, the same for every command that runs Ray tasks."""
    from cropnav.planner.cli_args import positive_int

    parser.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS",
        help="run the tasks on Ray: local (a one-machine cluster on 127.0.0.1, --jobs CPUs), auto (the "
        "cluster `ray start` runs here) or the head's HOST:PORT / ray://HOST:PORT; outputs must be on a "
        "path every worker sees (docs/SCALE.md)",
    )
    parser.add_argument(
        "--task-memory",
        type=positive_int,
        default=memory_mb,
        metavar="MB",
        help="memory each Ray task reserves (scheduling only)",
    )


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise RuntimeError(MISSING_RAY) from None
    return ray


@contextlib.contextmanager
def cluster(address: str, *, local_cpus: int | None = None) -> Iterator[Any]:
    """Connect to (or, for ``local``, start) a Ray cluster; yields the ``ray`` module.

    A Ray session this process already holds is used as it is and left
    running (tests start one cluster for many commands)."""
    for k, v in _QUIET_ENV.items():
        os.environ.setdefault(k, v)
    if address == "local" and "ray" not in sys.modules:
        for k, v in _LOOPBACK_ENV.items():
            os.environ.setdefault(k, v)  # read when ray is imported, inherited by its servers and workers
    ray = _import_ray()
    if ray.is_initialized():
        yield ray
        return
    if address == "local" and getattr(ray._private.ray_constants, "ENABLE_RAY_CLUSTER", False):
        raise RuntimeError(
            "--ray local: ray was imported before it could be kept on 127.0.0.1; "
            "set RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 before importing it"
        )
    import logging

    global _started_here
    common: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": True}
    if address == "local":
        ray.init(
            num_cpus=local_cpus or os.cpu_count() or 1,
            include_dashboard=False,
            object_store_memory=128 * 2**20,  # results are small dicts; files go to the shared folder
            **common,
        )
        _started_here = True
    else:
        try:
            ray.init(address=address, **common)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            raise RuntimeError(f"--ray {address}: cannot join the cluster: {exc}") from None
    try:
        yield ray
    finally:
        ray.shutdown()  # local: stops the cluster; an address: disconnects, the cluster stays
        _started_here = False


class _Tracker:
    """The progress actor: how many times each task started, and what tasks emitted, until drained."""

    def __init__(self) -> None:
        self.attempts: dict[str, int] = {}
        self.items: list[tuple[str, Any]] = []

    def started(self, key: str) -> None:
        self.attempts[key] = self.attempts.get(key, 0) + 1

    def emit(self, key: str, item: Any) -> None:
        self.items.append((key, item))

    def ping(self) -> None:
        return None

    def drain(self) -> tuple[dict[str, int], list[tuple[str, Any]]]:
        items, self.items = self.items, []
        return dict(self.attempts), items


def _call(fn: Callable[..., Any], key: str, args: tuple, tracker: Any, check: tuple[str, str] | None) -> Any:
    """One task on a worker: say it started, check the shared folder, run ``fn(*args, emit=...)``."""
    import ray

    with contextlib.suppress(Exception):  # waited for: an attempt that dies at once is still counted
        ray.get(tracker.started.remote(key), timeout=30)
    if check is not None:
        path, token = check
        try:
            seen = Path(path).read_text()
        except OSError:
            seen = None
        if seen != token:
            raise RuntimeError(
                f"{Path(path).parent} is not the driver's folder on this worker ({ray.util.get_node_ip_address()}): "
                "put the outputs on storage every worker sees (docs/SCALE.md)"
            )

    def emit(item: Any) -> None:
        tracker.emit.remote(key, item)

    result = fn(*args, emit=emit)
    with contextlib.suppress(Exception):  # the actor's calls run in order: every emit arrived
        ray.get(tracker.ping.remote(), timeout=30)
    return result


def _one_line(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None)  # RayTaskError: the task's own exception, without Ray's traceback
    if isinstance(cause, BaseException):
        first = next((line.strip() for line in str(cause).splitlines() if line.strip()), "")
        return f"{type(cause).__name__}: {first}" if first else type(cause).__name__
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]  # a lost worker or node
    return f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__


def run(
    fn: Callable[..., Any],
    items: Sequence[tuple[str, tuple]],
    *,
    resources: Resources,
    on_result: Callable[[str, Any], None],
    on_emit: Callable[[str, Any], None] | None = None,
    on_status: Callable[[Status], None] | None = None,
    shared_dir: str | os.PathLike | None = None,
    retries: int = 1,
    env: dict[str, str] | None = None,
    poll: float = 0.5,
) -> list[Failure]:
    """Run ``fn(*args, emit=...)`` for each ``(key, args)`` of ``items`` as a Ray task (keys unique).

    Needs a session (:func:`cluster`). ``fn`` must be importable on the
    workers (a module-level function of this package). On the caller's
    thread: ``on_emit(key, item)`` for what a task emits while it runs (an
    attempt that fails may have emitted; a retry emits again),
    ``on_result(key, value)`` when a task returns, ``on_status`` whenever the
    counts change. Returns the tasks that failed every attempt.
    """
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    keys = [k for k, _ in items]
    if len(set(keys)) != len(keys):
        raise ValueError("task keys must be unique")
    # a cluster elsewhere gets the variables the simulator needs (a runtime env: new workers, seconds each);
    # a local one's workers have them already
    passed = {} if _started_here else {k: os.environ[k] for k in _WORKER_ENV if k in os.environ}
    runtime_env = {"env_vars": {**passed, **(env or {})}}
    check = marker = None
    if shared_dir is not None:
        Path(shared_dir).mkdir(parents=True, exist_ok=True)
        marker = Path(shared_dir).resolve() / f".ray-shared-{uuid.uuid4().hex}"
        token = uuid.uuid4().hex
        marker.write_text(token)
        check = (str(marker), token)
    # the tracker lives beside the caller, so losing a worker's machine loses no progress
    here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=True)
    tracker = ray.remote(num_cpus=0)(_Tracker).options(scheduling_strategy=here).remote()
    task = ray.remote(_call).options(
        num_cpus=resources.cpus,
        memory=None if resources.memory_mb is None else int(resources.memory_mb) * 2**20,
        max_retries=retries,
        retry_exceptions=True,
        runtime_env=runtime_env if runtime_env["env_vars"] else None,
    )
    pending = {task.remote(fn, key, args, tracker, check): key for key, args in items}
    failures: list[Failure] = []
    attempts: dict[str, int] = {}
    done = 0
    last: Status | None = None

    def drain() -> None:
        nonlocal attempts
        try:
            attempts, emitted = ray.get(tracker.drain.remote(), timeout=60)
        except ray.exceptions.RayError:
            return  # progress only: the results still come back with the tasks
        for key, item in emitted:
            if on_emit is not None:
                on_emit(key, item)

    def status() -> None:
        nonlocal last
        running = sum(1 for k in pending.values() if attempts.get(k, 0) > 0)
        retried = sum(1 for k in keys if attempts.get(k, 0) > 1)
        s = Status(done=done, running=running, failed=len(failures), retried=retried, total=len(keys))
        if s != last and on_status is not None:
            on_status(s)
        last = s

    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=poll, fetch_local=True)
            drain()
            for ref in ready:
                key = pending.pop(ref)
                try:
                    value = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    failures.append(Failure(key=key, attempts=max(attempts.get(key, 0), 1), error=_one_line(exc)))
                    continue
                done += 1
                on_result(key, value)
            status()
    finally:
        for ref in pending:  # interrupted: nothing of this run keeps the cluster busy
            with contextlib.suppress(Exception):
                ray.cancel(ref, force=True)
        with contextlib.suppress(Exception):
            ray.kill(tracker)
        if marker is not None:
            marker.unlink(missing_ok=True)
    return failures
