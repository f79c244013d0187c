"""Benchmarks: ``python -m divla_drake.bench <name> [--json FILE]``.

Each benchmark is an entry of :data:`BENCHMARKS`: a function that adds its options to an argparse
sub-parser and a function ``run(args) -> dict`` that prints a table and returns a JSON-ready
summary. Add ``sim``, ``render``, ``eval`` the same way.

``policy``: latency of one :meth:`DiVLAPolicy.infer` query (batch 1, random weights, which is
what matters for timing), in three modes: generating the reasoning, reusing a cached reasoning,
and no reasoning. "actions/s" is what the robot receives when it executes ``n_action_steps`` of
each predicted chunk per query: ``n_action_steps / median latency``.
"""

from __future__ import annotations

import os

# Before torch loads OpenMP: with the default (active) wait policy, 2 intra-op threads on a
# 2-core machine that another process is also using spin against it. Measured: a tiny query
# went from ~0.12 s to 6-9 s; with PASSIVE it stays ~0.16 s. setdefault keeps a user's choice.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm


@dataclass
class Benchmark:
    """A named benchmark: its CLI options and its runner."""

    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], dict[str, Any]]


# --------------------------------------------------------------------------- policy
def _build_model(config: str, device: str, dtype: str | None):
    """An untrained model (random weights, dummy stats) built directly on ``device``."""
    from divla_drake.models.config import get_config
    from divla_drake.models.testing import DEFAULT_TEXTS, make_untrained_model

    cfg = get_config(config)
    if dtype is not None and cfg.backbone.kind == "qwen2vl":
        cfg.backbone.dtype = dtype
    with torch.device(device):  # allocates a 2B model on the GPU instead of initialising on CPU
        model = make_untrained_model(cfg, DEFAULT_TEXTS)
    if cfg.has_lm:
        # Random weights may emit the eos after a token or two. Zeroing its output row makes its
        # logit 0, below the max of the others, so "reasoning" rows time exactly the cap.
        bb = model.backbone
        head = bb.lm_head if hasattr(bb, "lm_head") else bb.hf.lm_head
        with torch.no_grad():
            head.weight[model.tokenizer.eos_id] = 0
    return model.to(device)


def _time_mode(policy, obs, *, queries: int, warmup: int, mode: str, bar) -> dict[str, Any]:
    sync = torch.cuda.synchronize if policy.model.device.type == "cuda" else (lambda: None)
    policy.reset(seed=0)
    if mode == "cached reasoning":
        policy.infer(obs)  # the first query of an episode fills the cache; not timed
    latencies, tokens = [], []
    for i in range(warmup + queries):
        sync()
        t0 = time.perf_counter()
        policy.infer(obs)
        sync()
        dt = time.perf_counter() - t0
        if i >= warmup:
            latencies.append(dt)
            tokens.append(len(policy._cached_ids or []))
            bar.update(1)
    med = statistics.median(latencies)
    return {
        "median_ms": 1e3 * med,
        "p90_ms": 1e3 * float(np.percentile(latencies, 90)),
        "queries_per_s": len(latencies) / sum(latencies),
        "actions_per_s": policy.n_action_steps / med,
        "reasoning_tokens": float(np.mean(tokens)),
        "n": len(latencies),
    }


def bench_policy(
    config: str = "tiny",
    *,
    device: str = "cpu",
    dtype: str | None = None,
    reasoning_tokens: int = 12,
    queries: int = 20,
    warmup: int = 2,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Times policy queries for one config on one device, in the three reasoning modes.

    Returns:
        One row per mode: config, device, dtype, mode and the timing fields of the table.
    """
    from divla_drake.models.policy import DiVLAPolicy
    from divla_drake.models.testing import fake_obs

    model = _build_model(config, device, dtype)
    obs = fake_obs(model.config)
    has_lm = model.config.has_lm
    modes = {
        f"reasoning ({reasoning_tokens} tok)": {"reasoning_every": 1},
        "cached reasoning": {"reasoning_every": 10**9},
        "no reasoning": {"generate_reasoning": False},
    }
    if not has_lm:
        modes = {"no reasoning": modes["no reasoning"]}
    rows = []
    bar = tqdm(
        total=len(modes) * queries, desc=f"{config} on {device}", disable=not progress, leave=False
    )
    for mode, kwargs in modes.items():
        policy = DiVLAPolicy(model, max_reasoning_tokens=reasoning_tokens, **kwargs)
        stats = _time_mode(policy, obs, queries=queries, warmup=warmup, mode=mode, bar=bar)
        dtype_name = (
            model.config.backbone.dtype if model.config.backbone.kind == "qwen2vl" else "float32"
        )
        rows.append(
            {"config": config, "device": device, "dtype": dtype_name, "mode": mode, **stats}
        )
    bar.close()
    return rows


def _print_table(rows: list[dict[str, Any]], header: str) -> None:
    cols = [
        ("config", "config", "{}"),
        ("device", "device", "{}"),
        ("dtype", "dtype", "{}"),
        ("mode", "mode", "{}"),
        ("tokens", "reasoning_tokens", "{:.1f}"),
        ("median ms", "median_ms", "{:.1f}"),
        ("p90 ms", "p90_ms", "{:.1f}"),
        ("queries/s", "queries_per_s", "{:.1f}"),
        ("actions/s", "actions_per_s", "{:.0f}"),
    ]
    table = [[c[0] for c in cols]] + [[fmt.format(r[key]) for _, key, fmt in cols] for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(cols))]
    print(header)
    for j, row in enumerate(table):
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)))
        if j == 0:
            print("  ".join("-" * w for w in widths))


def configure_policy(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="tiny", help="CPU config to time (default: tiny)")
    p.add_argument("--qwen-config", default="qwen2vl-2b", help="Qwen2-VL config for the GPU rows")
    p.add_argument(
        "--qwen-device",
        default=None,
        help="device for the Qwen rows (default: cuda if available, else skipped)",
    )
    p.add_argument("--reasoning-tokens", type=int, default=12)
    p.add_argument("--queries", type=int, default=20, help="timed queries per mode")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (machine: 2 cores)")


def run_policy(args: argparse.Namespace) -> dict[str, Any]:
    torch.set_num_threads(args.threads)
    common = {
        "reasoning_tokens": args.reasoning_tokens,
        "queries": args.queries,
        "warmup": args.warmup,
        "progress": not args.no_progress,
    }
    rows = bench_policy(args.config, device="cpu", **common)
    notes = []
    qdev = args.qwen_device or ("cuda" if torch.cuda.is_available() else None)
    if qdev is None:
        notes.append(f"{args.qwen_config} skipped: CUDA is not available on this machine")
    else:
        dtype = "bfloat16" if qdev == "cuda" else None
        rows += bench_policy(args.qwen_config, device=qdev, dtype=dtype, **common)
    from divla_drake.models.config import get_config

    cfg = get_config(args.config)
    header = (
        f"policy query latency, batch 1, random weights; torch {torch.__version__}, "
        f"{torch.get_num_threads()} CPU threads; horizon {cfg.decoder.horizon}, "
        f"n_action_steps {cfg.n_action_steps}, DDIM {cfg.decoder.num_inference_steps} steps"
    )
    _print_table(rows, header)
    for n in notes:
        print(f"note: {n}")
    return {
        "benchmark": "policy",
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        },
        "rows": rows,
        "notes": notes,
    }


BENCHMARKS: dict[str, Benchmark] = {
    "policy": Benchmark("DiVLA policy query latency", configure_policy, run_policy),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m divla_drake.bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="name", required=True)
    for name, bench in BENCHMARKS.items():
        p = sub.add_parser(name, help=bench.help)
        bench.configure(p)
        p.add_argument("--json", type=Path, default=None, help="also write the summary here")
        p.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    summary = BENCHMARKS[args.name].run(args)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
