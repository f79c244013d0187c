"""Worker processes that cannot hang or lose a run: a dead or stuck worker costs one job, not all.

`imap_supervised(fn, jobs, workers=N, on_error=...)` runs `fn(job)` in N spawned processes and
yields the results as they finish. Each worker is fed one job at a time over its own pipe, and
the parent waits on the pipes and on the processes' sentinels together, so it knows which job a
dead worker held. `multiprocessing.Pool` deadlocks in `terminate()` when a worker was killed
(SIGKILL, as the out-of-memory killer does), and `ProcessPoolExecutor` breaks the whole pool
without saying which job was lost; here:

- a worker that dies has its job run once more on a fresh worker; if that one dies too, the
  job's result is `on_error(job, message)`;
- a worker still on its job `hard_timeout_s` after it started it (a hang in native code, which
  the in-process `watchdog` cannot interrupt) is killed and replaced, its result
  `on_error(job, message)`.

- a worker that has run `recycle_after` jobs is stopped and replaced by a fresh one, a safety
  net only: an episode frees its station (Station.release, systems/lifetime.py), and a worker's
  memory stays flat over hundreds of episodes (docs/evaluation.md, "Worker memory"); the net
  bounds a leak in code the project does not control (a user's policy, a new pydrake).

`watchdog(seconds)` is the in-process half: it raises `EpisodeTimeout` in the main thread when
the time is up (SIGALRM), so a stuck policy ends its own episode with an error record.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import pickle
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from multiprocessing.connection import wait
from typing import Any

# Jobs a worker runs before it is replaced (imap_supervised's recycle_after default). Episodes
# free their stations, so this is a safety net (module docstring): measured, a worker's RSS rose
# 2-3 MB from its 10th to its 200th expert episode (docs/evaluation.md, "Worker memory"); a
# respawn costs a few seconds of imports, ~1% of 200 episodes; and 200 episodes of a leak as
# large as the one fixed (~16 MB each) would still fit in ~3.5 GB.
RECYCLE_AFTER_JOBS = 200


class EpisodeTimeout(Exception):
    """An episode ran past its wall-clock limit (eval's --episode-timeout)."""


@contextlib.contextmanager
def watchdog(seconds: float | None):
    """Raises EpisodeTimeout inside the block once `seconds` of wall time have passed.

    It uses SIGALRM, so it works in the main thread of a POSIX process only (elsewhere, and with
    seconds=None, it does nothing), and Python code must run to receive it: a hang inside native
    code waits for the parent's hard timeout instead (imap_supervised).
    """
    if (seconds is None or not hasattr(signal, "setitimer")
            or threading.current_thread() is not threading.main_thread()):
        yield
        return

    def alarm(signum, frame):
        raise EpisodeTimeout(f"the episode ran past its wall-clock limit of {seconds:g} s "
                             f"(--episode-timeout)")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def hard_timeout(timeout_s: float) -> float:
    """When a worker still on its episode is killed: the in-process watchdog's limit and a grace
    period (it fires only when Python code runs; a hang in native code needs the kill)."""
    return timeout_s + 10.0 + 0.1 * timeout_s


def process_rss_mb() -> float | None:
    """This process's resident memory (VmRSS in /proc/self/status) in MiB, or None without /proc."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return round(int(line.split()[1]) / 1024, 1)
    except (OSError, ValueError, IndexError):
        pass
    return None


def _serve(conn, fn, initializer) -> None:
    """A worker's loop: one job in, one result out, until the parent sends None or goes away.

    A job that cannot be unpickled here (a class defined in a notebook's __main__), an
    exception from fn, or a result that cannot be pickled comes back as _Failed: the job's
    error, not the worker's death.
    """
    if initializer is not None:
        initializer()
    while True:
        try:
            data = conn.recv_bytes()
        except (EOFError, OSError):
            return
        try:
            job = pickle.loads(data)
        except Exception as e:  # noqa: BLE001 - e.g. AttributeError: Can't get attribute 'Policy'
            conn.send(_Failed(f"the worker process could not unpickle its job ({type(e).__name__}: {e})"))
            continue
        if job is None:
            return
        conn.send(_Started)  # the parent's hard timeout counts from here, not from the spawn
        try:
            result = fn(job)
        except Exception as e:  # noqa: BLE001 - fn should not raise; if it does, it is this job's error
            result = _Failed(f"{type(e).__name__}: {e}")
        try:
            conn.send(result)
        except (pickle.PicklingError, TypeError, AttributeError) as e:
            conn.send(_Failed(f"the worker process could not pickle the result ({type(e).__name__}: {e})"))


class _Failed:
    """A job's error, as the worker reports it."""

    def __init__(self, text: str):
        self.text = text


class _Worker:
    def __init__(self, ctx, fn, initializer):
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_serve, args=(child, fn, initializer), daemon=True)
        self.process.start()
        child.close()  # the parent's copy: without it a dead worker's pipe never reads EOF
        self.job = self.started = None
        self.jobs_done = 0

    def give(self, job) -> None:
        self.job, self.started = job, time.monotonic()
        with contextlib.suppress(OSError):  # it died: its sentinel says so, and the job is retried
            self.conn.send(job[1])

    def stop(self, *, kill: bool = False) -> None:
        if not kill:
            with contextlib.suppress(OSError):
                self.conn.send(None)
            self.process.join(5)
        if self.process.is_alive():
            self.process.kill()
        self.process.join()
        self.conn.close()


def death_text(exitcode: int | None) -> str:
    """How a worker process ended, in words."""
    if exitcode is not None and exitcode < 0:
        name = signal.Signals(-exitcode).name
        hint = ": e.g. the out-of-memory killer" if name == "SIGKILL" else ""
        return f"killed by {name}{hint}"
    return f"exit code {exitcode}"


def imap_supervised(fn: Callable[[Any], Any], jobs: Iterable[Any], *, workers: int,
                    on_error: Callable[[Any, str], Any], initializer: Callable[[], None] | None = None,
                    hard_timeout_s: float | None = None, label: Callable[[Any], str] = repr,
                    recycle_after: int | None = RECYCLE_AFTER_JOBS) -> Iterator[Any]:
    """Runs `fn(job)` for every job in `workers` spawned processes; yields results as they finish.

    Args:
        fn: a module-level (importable) function of one picklable job; it should not raise.
        jobs: the jobs; each runs in one worker, that worker's only job meanwhile.
        workers: processes (at most one per job is started).
        on_error: the stand-in result of a job that was lost, from the job and a one-line message.
        initializer: run once in each worker before its first job.
        hard_timeout_s: kill a worker still on its job after this many seconds (None: never).
        label: names a job in the warning printed when it is run again.
        recycle_after: replace a worker once it has run this many jobs (None: never).

    Returns:
        An iterator of fn(job) or on_error(job, message), one per job, in order of completion.
    """
    ctx = mp.get_context("spawn")  # a fresh interpreter per worker, no forked Drake/torch state
    queue = deque(enumerate(jobs))
    deaths: dict[int, int] = {}
    idle: list[_Worker] = []
    busy: list[_Worker] = []
    try:
        while queue or busy:
            while queue and len(busy) < workers:
                busy.append(_give(queue.popleft(), idle, ctx, fn, initializer))
            timeout = None
            if hard_timeout_s is not None:
                timeout = max(0.0, min(w.started for w in busy) + hard_timeout_s - time.monotonic())
            ready = set(wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout))
            for worker in list(busy):
                if worker.conn in ready or worker.process.sentinel in ready:
                    result = _receive(worker)
                    if result is _Started:
                        continue
                    busy.remove(worker)
                    if result is not _DEAD:
                        worker.jobs_done += 1
                        if recycle_after is not None and worker.jobs_done >= recycle_after:
                            worker.stop()  # a fresh process takes the next job (module docstring)
                        else:
                            idle.append(worker)
                        yield on_error(worker.job[1], result.text) if isinstance(result, _Failed) else result
                        continue
                    worker.stop(kill=True)
                    index, job = worker.job
                    deaths[index] = deaths.get(index, 0) + 1
                    how = death_text(worker.process.exitcode)
                    if deaths[index] == 1:
                        print(f"warning: a worker process died ({how}) running {label(job)}; "
                              f"running it once more", file=sys.stderr)
                        queue.appendleft(worker.job)
                    else:
                        yield on_error(job, f"WorkerDied: the worker process running this episode died "
                                            f"twice ({how})")
                elif hard_timeout_s is not None and time.monotonic() - worker.started >= hard_timeout_s:
                    busy.remove(worker)
                    worker.stop(kill=True)
                    yield on_error(worker.job[1], f"EpisodeTimeout: no result after {hard_timeout_s:g} s; "
                                                  f"its worker process was killed")
    finally:
        for worker in busy:
            worker.stop(kill=True)
        for worker in idle:
            worker.stop()


_DEAD = object()


class _Started:
    """What a worker sends when it has its job (the class itself: it pickles by reference)."""


def _give(job, idle: list, ctx, fn, initializer) -> _Worker:
    """Hands `job` to an idle worker, or to a new one if none is idle (or alive)."""
    while idle:
        worker = idle.pop()
        if worker.process.is_alive():
            break
        worker.stop(kill=True)  # it died while idle: its jobs were done, nothing is lost
    else:
        worker = _Worker(ctx, fn, initializer)
    worker.give(job)
    return worker


def _receive(worker: _Worker):
    """The worker's result, or _DEAD when its process died before sending one (its sentinel
    fired, or its pipe reads EOF)."""
    try:
        message = worker.conn.recv() if worker.conn.poll() else _DEAD
    except (EOFError, OSError):
        return _DEAD
    if message is _Started:
        worker.started = time.monotonic()
    return message
