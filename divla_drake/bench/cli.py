"""The ``python -m divla_drake.bench`` command line: :data:`BENCHMARKS` and `main`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import divla_drake.bench
from divla_drake.bench.common import Benchmark, machine
from divla_drake.bench.contact import configure_contact, run_contact
from divla_drake.bench.policy import configure_decoder, configure_policy, run_decoder, run_policy
from divla_drake.bench.scaling import configure_scaling, run_scaling
from divla_drake.bench.simulation import configure_scene, run_render, run_sim
from divla_drake.bench.throughput import configure_throughput, run_collect, run_eval


def run_all(args: argparse.Namespace) -> dict[str, Any]:
    results = {}
    for name in ("sim", "render", "policy", "decoder", "eval", "collect", "contact", "scaling"):
        results[name] = BENCHMARKS[name].run(args)
        print()
    return {"benchmark": "all", "machine": machine(), "results": results}


BENCHMARKS: dict[str, Benchmark] = {
    "sim": Benchmark("simulation real-time factor, project vs bare Drake", configure_scene, run_sim),
    "render": Benchmark("render time per frame and camera", configure_scene, run_render),
    "policy": Benchmark("DiVLA policy query latency", configure_policy, run_policy),
    "decoder": Benchmark("diffusion decoder training step and sampling, U-Net vs MLP", configure_decoder,
                         run_decoder),
    "eval": Benchmark("evaluation throughput, serial and 2 workers", configure_throughput, run_eval),
    "collect": Benchmark("collection (eval --record) throughput", configure_throughput, run_collect),
    "contact": Benchmark("cluttered sorting real-time factor (contact-heavy)", configure_contact, run_contact),
    "scaling": Benchmark("episodes per minute on 1 and 2 processes and a local 2-node Ray cluster",
                         configure_scaling, run_scaling),
}
BENCHMARKS["all"] = Benchmark("every benchmark above", lambda p: None, run_all)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m divla_drake.bench",
        description=divla_drake.bench.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="name", required=True)
    for name, bench in BENCHMARKS.items():
        p = sub.add_parser(name, help=bench.help)
        # `all` takes every benchmark's options; sim and render share theirs.
        benches = BENCHMARKS.values() if name == "all" else [bench]
        for configure in dict.fromkeys(b.configure for b in benches):
            configure(p)
        p.add_argument("--quick", action="store_true", help="fewer repeats, shorter runs (a smoke test)")
        p.add_argument("--repeats", type=int, default=None,
                       help="runs per figure, reported as the median (3; --quick: 1)")
        p.add_argument("--json", type=Path, default=None, help="also write the summary here")
        p.add_argument("--no-progress", action="store_true")
    table = sub.add_parser("table", help="issue #38's speed table from a `bench all --json FILE` run")
    table.add_argument("file", type=Path, help="the JSON that `bench all --json FILE` wrote")
    table.add_argument("--readme", type=Path, default=None,
                       help="also replace the table between the bench-table markers of this file")
    args = parser.parse_args(argv)
    if args.name == "table":
        return _table(args)
    for name in ("repeats", "episodes", "frames", "queries", "batch_size"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            print(f"error: --{name} must be >= 1, got {value}", file=sys.stderr)
            return 2
    if getattr(args, "duration", None) is not None and args.duration <= 0:
        print(f"error: --duration must be > 0 s, got {args.duration}", file=sys.stderr)
        return 2
    m = machine()
    print(f"divla_drake bench {args.name}{' --quick' if args.quick else ''}: {m['date']}, {m['cpu']}, "
          f"{m['cores']} cores, Python {m['python']}, drake {m['drake']}, torch {m['torch']}\n")
    from divla_drake.cli import UsageError

    try:
        summary = BENCHMARKS[args.name].run(args)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=1))
        print(f"wrote {args.json}")
    return 0



def _table(args: argparse.Namespace) -> int:
    from divla_drake.bench.table import run_table
    from divla_drake.cli import UsageError

    try:
        print(run_table(args.file, args.readme))
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.readme is not None:
        print(f"wrote the table into {args.readme}")
    return 0
