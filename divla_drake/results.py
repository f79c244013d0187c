"""Evaluation results: Wilson intervals, the per-setting table, summary JSON and the bar plot."""

from __future__ import annotations

import json
import math
from collections import OrderedDict
from pathlib import Path
from typing import Iterable


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (good at small n and near 0 or 1)."""
    if trials <= 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarize(episodes: Iterable[dict], settings_order: Iterable[str]) -> dict:
    """Aggregates per-episode records into per-setting rows (objects are the trials, as in §4.3)."""
    rows: "OrderedDict[str, dict]" = OrderedDict((s, None) for s in settings_order)
    for ep in episodes:
        row = rows.get(ep["setting"]) or {"setting": ep["setting"], "episodes": 0, "objects": 0,
                                          "sorted": 0, "wall_time_s": 0.0, "sim_time_s": 0.0,
                                          "failed_episodes": 0, "outcomes": {}}
        row["episodes"] += 1
        row["objects"] += ep["n_objects"]
        row["sorted"] += ep["n_correct"]
        row["wall_time_s"] += ep["wall_time_s"]
        row["sim_time_s"] += ep["sim_time_s"]
        row["failed_episodes"] += int(ep.get("error") is not None)
        for obj in ep["objects"]:
            row["outcomes"][obj["outcome"]] = row["outcomes"].get(obj["outcome"], 0) + 1
        rows[ep["setting"]] = row
    out = []
    for row in rows.values():
        if row is None:
            continue
        lo, hi = wilson_interval(row["sorted"], row["objects"])
        row["success_rate"] = row["sorted"] / row["objects"] if row["objects"] else 0.0
        row["wilson95"] = [lo, hi]
        row["rtf"] = row["sim_time_s"] / row["wall_time_s"] if row["wall_time_s"] > 0 else None
        out.append(row)
    return {"rows": out}


def format_table(summary: dict, *, title: str) -> str:
    header = (f"{'setting':<16} {'episodes':>8} {'objects':>8} {'sorted':>7} {'success':>8} "
              f"{'95% Wilson':>15} {'wall s':>8}")
    lines = [title, header, "-" * len(header)]
    for r in summary["rows"]:
        lo, hi = r["wilson95"]
        lines.append(f"{r['setting']:<16} {r['episodes']:>8} {r['objects']:>8} {r['sorted']:>7} "
                     f"{100 * r['success_rate']:>7.1f}% {f'[{100 * lo:.1f}, {100 * hi:.1f}]':>15} "
                     f"{r['wall_time_s']:>8.1f}")
    return "\n".join(lines)


def write_summary(path: Path, summary: dict, meta: dict) -> None:
    path.write_text(json.dumps({**meta, **summary}, indent=2) + "\n")


def plot_success(path: Path, summary: dict, *, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["rows"]
    names = [r["setting"] for r in rows]
    rates = [100 * r["success_rate"] for r in rows]
    # Clamped: at 0% or 100% rounding can put the rate a hair outside its own interval.
    err = [[max(0.0, 100 * (r["success_rate"] - r["wilson95"][0])) for r in rows],
           [max(0.0, 100 * (r["wilson95"][1] - r["success_rate"])) for r in rows]]
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(rows), 3.2))
    ax.bar(names, rates, yerr=err, capsize=4, color="#4c72b0")
    ax.set_ylim(0, 105)
    ax.set_ylabel("objects sorted (%)")
    ax.set_title(title)
    for i, r in enumerate(rates):
        ax.text(i, min(r + 3, 100), f"{r:.0f}", ha="center", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
