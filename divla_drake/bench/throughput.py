"""``eval`` and ``collect``: expert episodes per minute, serially and with two workers."""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from divla_drake.bench.common import machine, print_table, quick_scenario_file, repeat_count


def configure_throughput(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", type=int, default=None,
                   help="expert episodes per eval/collect run, seeds 0.. of 'seen' (4; --quick: 2)")


def _throughput(args: argparse.Namespace, *, record: bool) -> list[dict[str, Any]]:
    from divla_drake import eval as divla_eval

    episodes, repeats = args.episodes or (2 if args.quick else 4), repeat_count(args)
    figure = "collection (eval --record)" if record else "evaluation"
    rows = []
    with tempfile.TemporaryDirectory(prefix="divla_bench_") as tmp:
        scenario_file = quick_scenario_file(tmp, args.quick)
        for workers in (1, 2):
            walls, sim_s, mib, growth = [], [], [], []
            for r in tqdm(range(repeats), desc=f"{figure}, {workers} worker(s)", leave=False,
                          disable=args.no_progress):
                out = Path(tmp) / f"w{workers}_r{r}"
                t0 = time.perf_counter()
                result = divla_eval.run("sorting", policy="expert", setting="seen", episodes=episodes, seed=0,
                                        workers=workers, out=out, record=record, scenario_file=scenario_file,
                                        progress=False, quiet=True)
                walls.append(time.perf_counter() - t0)
                sim_s.append(sum(e["sim_time_s"] for e in result["episodes"]) / episodes)
                growth += rss_growth(result["episodes"])
                if record:
                    size = sum(f.stat().st_size for f in (out / "mcap").glob("*.mcap"))
                    mib.append(size / 2**20 / episodes)
            rows.append({"figure": figure, "workers": workers, "episodes": episodes, "repeats": repeats,
                         "wall_s": statistics.median(walls), "sim_s_per_episode": statistics.median(sim_s),
                         "episodes_per_min": statistics.median(60 * episodes / w for w in walls),
                         "mib_per_episode": statistics.median(mib) if mib else None, "wall_s_runs": walls,
                         "rss_mb_per_episode": statistics.median(growth) if growth else None})
    return rows


def rss_growth(records: list[dict]) -> list[float]:
    """Per worker process, its resident memory's growth per episode (MiB): the least-squares slope
    of ``worker_rss_mb`` over the episodes it ran, in the order it ran them (seed order)."""
    import numpy as np

    by_pid: dict[int, list[float]] = {}
    for r in sorted(records, key=lambda r: r["seed"]):
        if r.get("worker_rss_mb") is not None:
            by_pid.setdefault(r["worker_pid"], []).append(r["worker_rss_mb"])
    return [float(np.polyfit(np.arange(len(v)), v, 1)[0]) for v in by_pid.values() if len(v) >= 2]


_THROUGHPUT_COLUMNS = [("figure", "figure", "{}"), ("workers", "workers", "{}"),
                       ("episodes", "episodes", "{}"), ("sim s/ep", "sim_s_per_episode", "{:.1f}"),
                       ("wall s", "wall_s", "{:.1f}"), ("episodes/min", "episodes_per_min", "{:.1f}"),
                       ("RSS MiB/ep", "rss_mb_per_episode", "{:+.1f}")]


def run_eval(args: argparse.Namespace) -> dict[str, Any]:
    rows = _throughput(args, record=False)
    print_table(rows, f"evaluation throughput: expert, setting 'seen', median of {repeat_count(args)} runs "
                       f"(process start-up included)", _THROUGHPUT_COLUMNS)
    return {"benchmark": "eval", "machine": machine(), "rows": rows}


def run_collect(args: argparse.Namespace) -> dict[str, Any]:
    rows = _throughput(args, record=True)
    print_table(rows, f"collection throughput: expert episodes to MCAP (eval --record: 3 cameras 224 px "
                       f"JPEG at 10 Hz), median of {repeat_count(args)} runs",
                 _THROUGHPUT_COLUMNS + [("MiB/ep", "mib_per_episode", "{:.1f}")])
    return {"benchmark": "collect", "machine": machine(), "rows": rows}

