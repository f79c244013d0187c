"""What every benchmark shares: the `Benchmark` entry, the machine line and the table printer."""

from __future__ import annotations

import argparse
import datetime
import os
import platform
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path
from typing import Any

import torch


@dataclass
class Benchmark:
    """A named benchmark: its CLI options and its runner."""

    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], dict[str, Any]]


def machine() -> dict[str, Any]:
    """Date and hardware, for the line that goes with a table."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "drake": version("drake"), "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            # Other work on a shared machine slows every figure: the 1-minute load when it started.
            "load_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None}


def print_table(rows: list[dict[str, Any]], header: str, cols: list[tuple[str, str, str]]) -> None:
    """Prints rows under `header`; cols are (title, key, format)."""
    table = [[c[0] for c in cols]] + [["-" if r.get(key) is None else fmt.format(r[key]) for _, key, fmt in cols]
                                      for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(cols))]
    print(header)
    for j, row in enumerate(table):
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)))
        if j == 0:
            print("  ".join("-" * w for w in widths))


def repeat_count(args: argparse.Namespace) -> int:
    return args.repeats or (1 if args.quick else 3)


def quick_scenario_file(tmp: Path, quick: bool, per_object_s: float = 1.0, *, extra: str = "",
                        name: str = "quick.yaml") -> Path | None:
    """--quick's scenario override, written into ``tmp``: sorting episodes end, after the settle, 1 s plus
    ``per_object_s`` per object of simulated time, sorted or not; ``extra`` adds indented YAML fields of
    the sorting scenario. None without --quick and without ``extra``."""
    if not quick and not extra:
        return None
    path = Path(tmp) / name
    limits = f"  time_limit_base: 1.0\n  time_limit_per_object: {per_object_s}\n" if quick else ""
    path.write_text("sorting:\n" + limits + extra)
    return path
