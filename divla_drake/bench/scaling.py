"""``scaling``: expert evaluation throughput on 1 and 2 processes and on a local 2-node Ray cluster.

The Ray cluster is two real nodes on loopback, what ``ray start --head`` plus ``ray start
--address HEAD`` make: ``ray.cluster_utils.Cluster`` starts a head node and one worker node, each
its own raylet with one CPU, and tears down only the processes it started (``ray stop`` would kill
every Ray process on the machine). Efficiency is a run's episodes per minute over N times the
1-process figure (N = 2 processes or 2 nodes), the same episodes in each.

It also measures what a much larger cluster's driver would meet, for docs/experiments/scaling.md's
plan: the round trip of an empty Ray task, the size of one episode's record, how fast the driver
appends records as ``eval`` does (json line, flush), and the size of the checkpoint every node
must read.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from divla_drake.bench.common import machine, print_table, quick_scenario_file


def configure_scaling(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scaling-episodes", type=int, default=None,
                   help="expert episodes of 'seen' per scaling run, seeds 0.. (6; --quick: 2)")
    p.add_argument("--no-ray", action="store_true", help="skip the Ray cluster row (Ray not installed)")


def _episodes(out: Path, episodes: int, scenario_file, **how) -> tuple[float, list[dict]]:
    from divla_drake import eval as divla_eval

    t0 = time.perf_counter()
    result = divla_eval.run("sorting", policy="expert", setting="seen", episodes=episodes, seed=0, out=out,
                            scenario_file=scenario_file, progress=False, quiet=True, **how)
    return time.perf_counter() - t0, result["episodes"]


def _ray_overheads(ray, n: int = 100) -> dict[str, float]:
    """Empty-task figures on the running cluster: one task's round trip and the time per task of
    ``n`` submitted together (scheduling throughput)."""

    @ray.remote(num_cpus=1)
    def noop(i):
        return i

    ray.get(noop.remote(0))  # worker start-up is not the figure
    trips = []
    for i in range(10):
        t0 = time.perf_counter()
        ray.get(noop.remote(i))
        trips.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    ray.get([noop.remote(i) for i in range(n)])
    return {"task_round_trip_ms": 1e3 * statistics.median(trips), "task_ms_batched": 1e3 * (time.perf_counter() - t0) / n}


def _driver_figures(records: list[dict], tmp: Path, n: int = 5000) -> dict[str, float]:
    """Record size and the driver's append rate (eval's finish(): a json line, then flush)."""
    from divla_drake.eval import DIVLA_CHECKPOINT

    rec = records[0]
    path = tmp / "append.jsonl"
    t0 = time.perf_counter()
    with path.open("a") as f:
        for _ in range(n):
            f.write(json.dumps(rec) + "\n")
            f.flush()
    ckpt = sum(p.stat().st_size for p in Path(DIVLA_CHECKPOINT).rglob("*") if p.is_file())
    return {"record_kib": statistics.median(len(json.dumps(r)) for r in records) / 1024,
            "records_per_s": n / (time.perf_counter() - t0), "checkpoint_mib": ckpt / 2**20}


def run_scaling(args: argparse.Namespace) -> dict[str, Any]:
    episodes = args.scaling_episodes or (2 if args.quick else 6)
    if episodes < 1:
        from divla_drake.cli import UsageError

        raise UsageError(f"--scaling-episodes must be >= 1, got {episodes}")
    rows, extra = [], {}
    with tempfile.TemporaryDirectory(prefix="divla_bench_scaling_") as tmp_name:
        tmp = Path(tmp_name)
        scenario_file = quick_scenario_file(tmp, args.quick)
        serial, records = _episodes(tmp / "w1", episodes, scenario_file, workers=1)
        runs = [("1 process", 1, serial), ("2 processes", 2, _episodes(tmp / "w2", episodes, scenario_file,
                                                                      workers=2)[0])]
        if not args.no_ray:
            from divla_drake.distributed import import_ray

            ray = import_ray()
            from ray.cluster_utils import Cluster

            cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
            try:
                cluster.add_node(num_cpus=1)
                cluster.wait_for_nodes()
                ray.init(address=cluster.address, log_to_driver=False)
                extra |= _ray_overheads(ray)
                runs.append(("Ray, 2 local nodes", 2, _episodes(tmp / "ray", episodes, scenario_file, workers=2,
                                                                ray=cluster.address)[0]))
            finally:
                ray.shutdown()
                cluster.shutdown()
        extra |= _driver_figures(records, tmp)
    base = 60 * episodes / serial
    for label, n, wall in runs:
        rate = 60 * episodes / wall
        rows.append({"how": label, "workers": n, "episodes": episodes, "wall_s": wall, "episodes_per_min": rate,
                     "efficiency": rate / (n * base)})
    print_table(rows, f"scaling: expert, setting 'seen', {episodes} episodes each (start-up included); efficiency "
                       f"= episodes/min / (N x 1-process episodes/min)",
                 [("how", "how", "{}"), ("N", "workers", "{}"), ("wall s", "wall_s", "{:.1f}"),
                  ("episodes/min", "episodes_per_min", "{:.1f}"), ("efficiency", "efficiency", "{:.0%}")])
    print("driver and cluster: " + ", ".join(f"{k} {v:.3g}" for k, v in extra.items()))
    return {"benchmark": "scaling", "machine": machine(), "rows": rows, **extra}
