"""The error every checkpoint loader raises, and the one place that turns a damaged file into it.

A checkpoint directory that is empty, truncated or edited by hand fails in many ways deep inside
json, safetensors or torch (a JSONDecodeError, a SafetensorError, a size mismatch in
``load_state_dict``). A user needs one line naming the file and the fix, not that traceback.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


class CheckpointError(FileNotFoundError, ValueError):
    """A checkpoint directory is missing, incomplete or damaged; the message names the file and the fix.

    A FileNotFoundError (what a missing directory always raised) and a ValueError (a bad input, what
    the CLIs report in one line).
    """


def one_line(e: BaseException, limit: int = 300) -> str:
    """``Type: first line of the message``, shortened: safetensors and torch messages span lines."""
    text = " ".join(str(e).split())
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


@contextmanager
def reading(file: str | Path, fix: str, passthrough: tuple[type[Exception], ...] = ()) -> Iterator[None]:
    """Turns any failure while reading ``file`` into a one-line CheckpointError that ends with ``fix``.

    A CheckpointError, or one of ``passthrough`` (a ConfigError names the key already), passes
    through unchanged.
    """
    try:
        yield
    except (CheckpointError, *passthrough):
        raise
    except Exception as e:  # noqa: BLE001 - any damage to the file reads as "unreadable file"
        raise CheckpointError(f"{file} is unreadable or damaged ({one_line(e)}). Fix: {fix}") from None
