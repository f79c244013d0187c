"""The episode index of a collected data directory (``index.jsonl``) and the episode files' names."""

from __future__ import annotations

import json
from pathlib import Path

INDEX_FILE = "index.jsonl"


def read_index(out: str | Path) -> dict[tuple[str, int], dict]:
    """Reads ``index.jsonl``; the last line of each (setting, seed) wins.

    Lines are appended, so a re-recorded episode's newer line replaces the older one. A truncated
    last line (the process was killed while writing it) is ignored: that episode runs again.
    """
    path = Path(out) / INDEX_FILE
    entries: dict[tuple[str, int], dict] = {}
    if not path.is_file():
        return entries
    for line in path.read_text().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        entries[(entry["setting"], int(entry["seed"]))] = entry
    return entries


def episode_filename(setting: str, seed: int, kind: str = "expert") -> str:
    return f"{setting}_seed{seed}.mcap" if kind == "expert" else f"{setting}_seed{seed}_{kind}.mcap"
