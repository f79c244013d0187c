"""``contact``: the expert's real-time factor in cluttered sorting, where contact dominates.

A cluttered scene piles 6-11 objects (setting ``cluttered_seen``); its cost is SAP's contact
solve, not the cameras or the project's systems. Each episode's RTF is its simulated time over
its own wall time (station build and pool start-up excluded), so it is comparable across runs.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path
from typing import Any

from divla_drake.bench.common import machine, print_table, quick_scenario_file


def configure_contact(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cluttered-episodes", type=int, default=None,
                   help="expert episodes of 'cluttered_seen', seeds 0.. (2; --quick: 1)")


def run_contact(args: argparse.Namespace) -> dict[str, Any]:
    from divla_drake import eval as divla_eval

    episodes = args.cluttered_episodes or (1 if args.quick else 2)
    if episodes < 1:
        from divla_drake.cli import UsageError

        raise UsageError(f"--cluttered-episodes must be >= 1, got {episodes}")
    with tempfile.TemporaryDirectory(prefix="divla_bench_contact_") as tmp:
        scenario_file = quick_scenario_file(tmp, args.quick, per_object_s=0.5)
        result = divla_eval.run("sorting", policy="expert", setting="cluttered_seen", episodes=episodes, seed=0,
                                workers=1, out=Path(tmp) / "run", scenario_file=scenario_file, progress=False,
                                quiet=True)
    eps = result["episodes"]
    rows = [{"seed": e["seed"], "objects": e["n_objects"], "placed": e["n_correct"], "sim_s": e["sim_time_s"],
             "wall_s": e["wall_time_s"], "rtf": e["sim_time_s"] / e["wall_time_s"]} for e in eps]
    summary = {"episodes": len(rows), "median_rtf": statistics.median(r["rtf"] for r in rows),
               "placed": sum(r["placed"] for r in rows), "objects": sum(r["objects"] for r in rows)}
    print_table(rows, f"cluttered sorting ('cluttered_seen'), expert, 1 worker: per-episode real-time factor "
                       f"(median {summary['median_rtf']:.2f}); placed {summary['placed']} of {summary['objects']}",
                 [("seed", "seed", "{}"), ("objects", "objects", "{}"), ("placed", "placed", "{}"),
                  ("sim s", "sim_s", "{:.1f}"), ("wall s", "wall_s", "{:.1f}"), ("RTF", "rtf", "{:.2f}")])
    return {"benchmark": "contact", "machine": machine(), "rows": rows, **summary}
