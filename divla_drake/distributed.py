"""Scale-out on Ray: evaluation episodes as Ray tasks, on a local instance or an existing cluster.

`ray_imap_unordered(fn, jobs)` runs `fn(job)` for every job as one Ray task and yields the
results as they arrive, so `eval` writes each episode's record the moment it exists. A task
whose worker process dies (SIGKILL, the out-of-memory killer, a lost node) is run once more, as
in eval's process pool (episode_pool.py); if it fails again, or raises, it yields
`on_error(job, message)` in its place: a lost worker loses only its own episode, and the
evaluation goes on.

Ray is an optional extra (`pip install 'divla_drake[ray]'`). On a cluster every node needs
this package installed, and paths in the jobs (a checkpoint, --record's MCAP directory) are
opened on the node that runs the task, so they must be on a shared filesystem.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import Any

from divla_drake.episode_pool import RECYCLE_AFTER_JOBS

# An episode's record is a few KiB, so the local instance needs little of the shared-memory
# object store; Ray's default (30% of RAM) would reserve GiBs on a shared 24 GiB machine.
LOCAL_OBJECT_STORE_BYTES = 256 * 2**20
INSTALL_HINT = "pip install 'divla_drake[ray]'"
# How often a task whose worker process died is run again before it is recorded as failed.
MAX_RETRIES = 1
# Tasks kept in flight per cluster CPU (docs/experiments/scaling.md): enough that no CPU waits
# for the driver to submit its next episode.
IN_FLIGHT_PER_CPU = 2


class RayUnavailableError(ImportError):
    """Ray is not installed; the message says how to install it."""


class RayStartError(RuntimeError):
    """A local Ray instance did not start, or the cluster at the address could not be joined."""


def import_ray():
    """Returns the `ray` module, or raises RayUnavailableError with the install command."""
    try:
        import ray
    except ImportError as e:
        raise RayUnavailableError(f"--ray needs Ray, which is not importable ({e}); install it with "
                                  f"{INSTALL_HINT}") from None
    return ray


def task_error_text(error: BaseException) -> str:
    """One line naming what went wrong in a Ray task (the task's own exception if it raised)."""
    cause = getattr(error, "cause", None)  # RayTaskError wraps the exception the task raised
    err = cause if isinstance(cause, BaseException) else error
    lines = [line for line in str(err).splitlines() if line.strip()]
    return f"{type(err).__name__}: {lines[0].strip()}" if lines else type(err).__name__


def ray_imap_unordered(fn: Callable[[Any], Any], jobs: Iterable[Any], *,
                       on_error: Callable[[Any, str], Any], address: str | None = None,
                       num_cpus: int | None = None) -> Iterator[Any]:
    """Runs `fn(job)` as one Ray task per job; the iterator yields results in order of completion.

    Ray is initialised now (so a bad address fails before anything else happens) unless it
    already is; then the caller's instance is used and left running. Without `address`, a new
    local instance with `num_cpus`; with it, a connection to the cluster there ("auto",
    "HOST:6379" or "ray://HOST:10001"). Whatever this call initialised is shut down when the
    iterator ends or is closed.

    Args:
        fn: a module-level (importable) function of one job; it runs on a Ray worker.
        jobs: picklable job descriptions.
        on_error: builds the stand-in result of a job whose task failed, from the job and a
            one-line message; the iteration goes on with the other jobs.
        address: the cluster to join, or None for a local instance.
        num_cpus: CPUs of the local instance (default: all); ignored with `address`.

    Returns:
        An iterator of fn(job) or on_error(job, message), one per job, as each finishes.

    Raises:
        RayUnavailableError: Ray is not installed.
        RayStartError: Ray did not start, or the cluster could not be joined.
    """
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        try:
            if address is None:
                ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                         object_store_memory=LOCAL_OBJECT_STORE_BYTES)
            else:
                ray.init(address=address, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError, TimeoutError) as e:
            where = "start a local Ray instance" if address is None else f"join the Ray cluster at {address!r}"
            raise RayStartError(f"could not {where} ({task_error_text(e)})") from None
    return _results(ray, fn, list(jobs), on_error, shutdown=started)


def _results(ray, fn, jobs: list, on_error, *, shutdown: bool) -> Iterator[Any]:
    try:
        # One CPU per task: an episode is single-threaded (eval's worker init pins torch to one
        # thread). max_retries=1: a task whose worker died runs once more (Ray retries system
        # failures only, never an exception the task raised), as in eval's process pool.
        # max_calls: a worker process is replaced after that many episodes, as in eval's pool (a
        # safety net against leaks, episode_pool.RECYCLE_AFTER_JOBS).
        task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES, max_calls=RECYCLE_AFTER_JOBS)(fn)
        # A bounded window of tasks in flight, refilled as each finishes: the cluster's queue and
        # each wait stay the size of the cluster, not of the run (100,000 episodes would otherwise
        # be 100,000 specs in the GCS and a quadratic number of references copied into waits).
        window = max(1, IN_FLIGHT_PER_CPU * int(ray.cluster_resources().get("CPU", 1)))
        queue = iter(jobs)
        pending = {}

        def refill():
            for job in queue:
                pending[task.remote(job)] = job
                if len(pending) >= window:
                    return

        refill()
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                job = pending.pop(ref)
                refill()
                try:
                    result = ray.get(ref)
                except Exception as e:  # noqa: BLE001 - any task failure becomes that job's record
                    result = on_error(job, task_error_text(e))
                yield result
    finally:
        if shutdown:
            ray.shutdown()
