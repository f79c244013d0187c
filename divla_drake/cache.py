"""On-disk cache for generated assets (converted robot models, ...).

The root is ``$DIVLA_DRAKE_CACHE`` or ``~/.cache/divla_drake``. Several worker processes (data
collection, evaluation) may ask for the same asset at the same time, so generation goes through
:func:`build_once`: a per-entry ``fcntl`` lock makes only one process do the work, and the
result is written into a temporary sibling directory and renamed into place, so a reader never
sees a half-written entry even if the builder crashes or the lock is unavailable (e.g. NFS).
"""

from __future__ import annotations

import fcntl
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

ENV_VAR = "DIVLA_DRAKE_CACHE"


def cache_root() -> Path:
    """The cache root; read from the environment on every call so tests can redirect it."""
    root = os.environ.get(ENV_VAR)
    return Path(root).expanduser() if root else Path.home() / ".cache" / "divla_drake"


def cache_dir(*parts: str) -> Path:
    """Returns ``cache_root() / parts...`` (not created)."""
    return cache_root().joinpath(*parts)


def build_once(target: Path, build: Callable[[Path], None]) -> Path:
    """Makes sure directory ``target`` exists, calling ``build(tmp_dir)`` at most once per cache.

    Args:
        target: the final directory. Its existence means "complete", because it only ever
            appears through an atomic ``os.rename`` of a fully built directory.
        build: writes the entry's files into the (empty) directory it is given.

    Returns:
        ``target``.
    """
    if target.is_dir():  # Fast path: no locking once built.
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(target.parent / f".{target.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # Others wait here, then take the fast path below.
        try:
            if target.is_dir():
                return target
            tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
            try:
                build(tmp)
                os.rename(tmp, target)  # Atomic on POSIX; fails if target appeared meanwhile.
            except OSError:
                if not target.is_dir():
                    raise
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return target
