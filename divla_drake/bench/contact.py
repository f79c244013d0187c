"""``contact``: the expert's real-time factor in cluttered sorting, where contact dominates.

A cluttered scene piles 6-11 objects (setting ``cluttered_seen``); its cost is SAP's contact
solve, not the cameras or the project's systems. Each episode's RTF is its simulated time over
its own wall time (station build and pool start-up excluded), so it is comparable across runs.
The same episodes run under the physics before 2026-12-24 (2 ms steps, objects without feet)
beside today's (docs/experiments/contact.md).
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
    rows, before = [], []
    with tempfile.TemporaryDirectory(prefix="divla_bench_contact_") as tmp:
        for physics, extra, out in (("now", "", rows), ("before", BEFORE_2026_12_24, before)):
            scenario_file = quick_scenario_file(tmp, args.quick, per_object_s=0.5, extra=extra, name=f"{physics}.yaml")
            result = divla_eval.run("sorting", policy="expert", setting="cluttered_seen", episodes=episodes,
                                    seed=0, workers=1, out=Path(tmp) / physics, scenario_file=scenario_file,
                                    progress=False, quiet=True)
            out.extend({"physics": physics, "seed": e["seed"], "objects": e["n_objects"], "placed": e["n_correct"],
                        "sim_s": e["sim_time_s"], "wall_s": e["wall_time_s"],
                        "rtf": e["sim_time_s"] / e["wall_time_s"]} for e in result["episodes"])
    summary = _summary(rows)
    summary["before_2026_12_24"] = _summary(before)
    print_table(rows + before, f"cluttered sorting ('cluttered_seen'), expert, 1 worker: per-episode real-time "
                                f"factor, median {summary['median_rtf']:.2f} now (placed {summary['placed']} of "
                                f"{summary['objects']}) against {summary['before_2026_12_24']['median_rtf']:.2f} "
                                f"with the physics before 2026-12-24",
                [("physics", "physics", "{}"), ("seed", "seed", "{}"), ("objects", "objects", "{}"),
                 ("placed", "placed", "{}"), ("sim s", "sim_s", "{:.1f}"), ("wall s", "wall_s", "{:.1f}"),
                 ("RTF", "rtf", "{:.2f}")])
    return {"benchmark": "contact", "machine": machine(), "rows": rows + before, **summary}


# The sorting physics before 2026-12-24, as a scenario override: 2 ms steps, objects without feet.
BEFORE_2026_12_24 = "  object_feet: false\n  physics: {time_step: 0.002}\n"


def _summary(rows: list[dict]) -> dict[str, Any]:
    return {"episodes": len(rows), "median_rtf": statistics.median(r["rtf"] for r in rows),
            "placed": sum(r["placed"] for r in rows), "objects": sum(r["objects"] for r in rows)}
