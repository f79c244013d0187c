"""Pieces shared by the command-line entry points (eval, collect, train)."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path


class UsageError(ValueError):
    """A bad command-line value; main() prints it on one line and exits with status 2."""


def check_out_dir(out: Path) -> None:
    """Creates `out` and proves it writable, or raises UsageError naming it."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write_test.{os.getpid()}"  # per process: data-parallel ranks probe at once
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise UsageError(f"--out {str(out)!r} cannot be written ({e.strerror or e}); choose a writable "
                         f"directory") from None


@contextlib.contextmanager
def one_thread():
    """torch on one thread inside, as in a worker (worker_init), and its old count restored after.

    A learned policy's floating-point sums depend on the thread count, and a simulated episode
    amplifies the last bit: episodes run in this process must use a worker's count to give the
    same episode serial or parallel.
    """
    try:
        import torch
    except ImportError:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def worker_init() -> None:
    """Each worker runs one episode at a time on one core: torch and OpenMP must not oversubscribe."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def live_meshcat(meshcat, *, workers: int = 1, ray=False):
    """The Meshcat an evaluation draws its episodes in: ``meshcat`` itself, or a new one for True.

    Episodes run in this process only: a worker process or Ray task would draw in a server the
    caller cannot see, so ``workers > 1`` and ``ray`` are refused.
    """
    if workers != 1 or ray is not False:
        raise UsageError(f"--meshcat shows the episodes run in this process; run them with --workers 1 "
                         f"and without --ray (got workers={workers}, ray={ray!r})")
    if meshcat is True:
        from pydrake.geometry import StartMeshcat

        meshcat = StartMeshcat()  # loopback only; prints its URL (port 7000, or the next free one)
    return meshcat
