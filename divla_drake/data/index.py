"""The episode index of a collected data directory (``index.jsonl``), the episode files' names,
and which of an episode's ticks its index line makes training labels."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

INDEX_FILE = "index.jsonl"


def read_index(out: str | Path) -> dict[tuple[str, int], dict]:
    """Reads ``index.jsonl``; the last line of each (setting, seed) wins.

    Lines are appended, so a re-recorded episode's newer line replaces the older one. A truncated
    last line (the process was killed while writing it) is ignored: that episode runs again.

    Raises:
        IndexLineError: a line is JSON but not an episode entry (edited or written by something else).
    """
    path = Path(out) / INDEX_FILE
    entries: dict[tuple[str, int], dict] = {}
    if not path.is_file():
        return entries
    for number, line in enumerate(path.read_text().splitlines(), 1):
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        entries[_key(entry, path, number)] = entry
    return entries


class IndexLineError(ValueError):
    """A line of ``index.jsonl`` is JSON but not an episode entry; the message names the line and the fix."""


def _key(entry, path: Path, number: int) -> tuple[str, int]:
    """The (setting, seed) of one index line; the fields every entry that collect writes holds."""
    fix = (f"Fix: delete line {number} (collect rewrites the episode it names), or restore the "
           f"file from a copy")
    if not isinstance(entry, dict):
        raise IndexLineError(f"{path} line {number} is not an episode entry (a JSON object) but "
                             f"{type(entry).__name__} {_short(entry)}. {fix}")
    missing = [k for k in ENTRY_FIELDS if k not in entry]
    if missing:
        raise IndexLineError(f"{path} line {number} lacks the field(s) {missing} of an episode entry. {fix}")
    seed = entry["seed"]
    if not isinstance(entry["setting"], str) or isinstance(seed, bool) or not isinstance(seed, int):
        raise IndexLineError(f"{path} line {number} has setting={_short(entry['setting'])}, "
                             f"seed={_short(seed)}; expected a name and a whole number. {fix}")
    return entry["setting"], seed


# The fields the readers of an index use (collect writes more).
ENTRY_FIELDS = ("setting", "seed", "ok", "file")


def _short(value) -> str:
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."


def episode_filename(setting: str, seed: int, kind: str = "expert") -> str:
    return f"{setting}_seed{seed}.mcap" if kind == "expert" else f"{setting}_seed{seed}_{kind}.mcap"


def label_start(t: np.ndarray, start: int, entry: dict) -> int:
    """The first tick whose labels are the expert's: ``start`` (the settle period's end), or the
    handover of a recovery episode (its index line's ``expert_from_s``), whichever is later."""
    if entry.get("expert_from_s") is None:
        return int(start)
    # A recovery episode (collect --recovery-from): the learner's ticks before the handover
    # carry its own actions and reasoning, not the expert's.
    return max(int(start), int(np.searchsorted(t, float(entry["expert_from_s"]) - 1e-6)))


def labelled_ticks(ep: dict) -> np.ndarray:
    """The ticks of episode ``ep`` (a dataset episode, after :func:`label_start`) that are samples:
    from its label start on, less those inside its ``unlabelled`` runs of tick times."""
    t = np.asarray(ep["t"], float)
    keep = np.arange(len(t)) >= ep["start"]
    for t0, t1 in ep.get("unlabelled", ()):
        keep &= ~((t >= t0 - 1e-6) & (t <= t1 + 1e-6))
    return np.flatnonzero(keep)
