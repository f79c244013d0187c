"""Evaluation results: Wilson intervals, the per-setting table, summary JSON and the bar plot."""

from __future__ import annotations

import json
import math
from collections import OrderedDict
from pathlib import Path
from typing import Iterable

import numpy as np


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (good at small n and near 0 or 1)."""
    if trials <= 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def reasoning_grounding(trace: Iterable, scene: Iterable[str], vocabulary: Iterable[str]) -> dict:
    """How many reasoning phrases name an object, and how many of those name one not in the scene.

    A phrase names the longest ``vocabulary`` entries it contains ("red toy car", not also "toy
    car"). A policy whose reasoning names absent objects has left the states it was trained on.

    Args:
        trace: ``[t, phrase]`` pairs (an episode's ``reasoning_trace``).
        scene: display names of the episode's objects ("red toy car").
        vocabulary: every display name a phrase could use (the library's, plus the scene's).

    Returns:
        ``{"phrases": n, "absent": k}``.
    """
    scene = set(scene)
    vocabulary = sorted(set(vocabulary) | scene, key=len, reverse=True)
    phrases = absent = 0
    for _, text in trace:
        found: list[str] = []
        for name in vocabulary:  # longest first, so a contained shorter name is skipped
            if f" {name} " in f" {text} " and not any(name in longer for longer in found):
                found.append(name)
        if found:
            phrases += 1
            absent += int(any(name not in scene for name in found))
    return {"phrases": phrases, "absent": absent}


def summarize(episodes: Iterable[dict], settings_order: Iterable[str]) -> dict:
    """Aggregates per-episode records into per-setting rows.

    Each row has both rates: per object (goal objects are the trials, as in §4.3) and per
    episode (every goal object correct, nothing disturbed, in order where that matters).
    """
    rows: "OrderedDict[str, dict]" = OrderedDict((s, None) for s in settings_order)
    for ep in episodes:
        row = rows.get(ep["setting"]) or {"setting": ep["setting"], "episodes": 0, "objects": 0,
                                          "sorted": 0, "wall_time_s": 0.0, "sim_time_s": 0.0,
                                          "failed_episodes": 0, "succeeded_episodes": 0, "outcomes": {},
                                          "_closest": [], "reasoning_phrases": 0, "reasoning_absent": 0,
                                          "placed_per_episode": {}, "multi_object_episodes": 0,
                                          "second_placements": 0}
        row["episodes"] += 1
        # A policy can place the first object of every episode and never a second (docs/experiments/privileged.md,
        # "One object per episode"); the per-object rate alone does not show it.
        k = str(int(ep["n_correct"]))
        row["placed_per_episode"][k] = row["placed_per_episode"].get(k, 0) + 1
        if ep["n_objects"] >= 2:
            row["multi_object_episodes"] += 1
            row["second_placements"] += int(ep["n_correct"] >= 2)
        success = ep.get("success")
        if success is None:  # records written before episodes had a success flag
            success = ep["n_objects"] > 0 and ep["n_correct"] == ep["n_objects"]
        row["succeeded_episodes"] += int(bool(success))
        row["objects"] += ep["n_objects"]
        row["sorted"] += ep["n_correct"]
        row["wall_time_s"] += ep["wall_time_s"]
        row["sim_time_s"] += ep["sim_time_s"]
        row["failed_episodes"] += int(ep.get("error") is not None)
        grounding = ep.get("reasoning_grounding") or {"phrases": 0, "absent": 0}
        row["reasoning_phrases"] += grounding["phrases"]
        row["reasoning_absent"] += grounding["absent"]
        for obj in ep["objects"]:
            row["outcomes"][obj["outcome"]] = row["outcomes"].get(obj["outcome"], 0) + 1
            if (obj.get("closest_tcp_m") is not None and obj["outcome"] != "absent"
                    and obj.get("goal", obj["category"]) is not None):
                row["_closest"].append(obj["closest_tcp_m"])
        rows[ep["setting"]] = row
    out = []
    for row in rows.values():
        if row is None:
            continue
        lo, hi = wilson_interval(row["sorted"], row["objects"])
        row["success_rate"] = row["sorted"] / row["objects"] if row["objects"] else 0.0
        row["wilson95"] = [lo, hi]
        row["episode_success_rate"] = row["succeeded_episodes"] / row["episodes"]
        row["episode_wilson95"] = list(wilson_interval(row["succeeded_episodes"], row["episodes"]))
        row["rtf"] = row["sim_time_s"] / row["wall_time_s"] if row["wall_time_s"] > 0 else None
        # How near a gripper came to each goal object (episode.py), for policies that score 0:
        # the median, and the share that a TCP came within 3 cm of (where a grasp can start).
        closest = sorted(row.pop("_closest"))
        row["closest_tcp_m_median"] = (float(np.median(closest)) if closest else None)
        row["reached_3cm"] = sum(d <= 0.03 for d in closest) if closest else None
        row["placed_per_episode"] = dict(sorted(row["placed_per_episode"].items(), key=lambda kv: int(kv[0])))
        n = row["reasoning_phrases"]
        row["reasoning_absent_rate"] = row["reasoning_absent"] / n if n else None
        out.append(row)
    return {"rows": out}


def per_object_report(episodes: Iterable[dict]) -> list[dict]:
    """Per object name (goal objects only): trials, successes and outcomes, to study failures."""
    by_name: "OrderedDict[str, dict]" = OrderedDict()
    for ep in episodes:
        for obj in ep["objects"]:
            if obj.get("goal", obj["category"]) is None:
                continue
            row = by_name.setdefault(obj["name"], {"name": obj["name"], "category": obj["category"],
                                                   "trials": 0, "correct": 0, "outcomes": {}})
            row["trials"] += 1
            row["correct"] += int(obj["outcome"] == "correct")
            row["outcomes"][obj["outcome"]] = row["outcomes"].get(obj["outcome"], 0) + 1
    return sorted(by_name.values(), key=lambda r: r["name"])


def format_table(summary: dict, *, title: str) -> str:
    """Per setting: objects placed and their rate, episodes succeeded and theirs, the episodes
    of two or more objects that placed at least two ("2nd"), wall time and
    the median closest approach of a gripper's TCP to a goal object ("reach cm"), and the share of
    reasoning phrases that name an object not in the scene ("absent")."""
    width = max([16] + [len(r["setting"]) for r in summary["rows"]])
    header = (f"{'setting':<{width}} {'episodes':>8} {'objects':>8} {'placed':>7} {'success':>8} "
              f"{'95% Wilson':>15} {'ep. ok':>7} {'ep. rate':>8} {'95% Wilson':>15} {'2nd':>7} {'wall s':>8} "
              f"{'reach cm':>8} {'absent':>7}")
    lines = [title, header, "-" * len(header)]
    for r in summary["rows"]:
        lo, hi = r["wilson95"]
        elo, ehi = r["episode_wilson95"]
        d = r.get("closest_tcp_m_median")
        reach = "-" if d is None else f"{100 * d:.1f}"
        a = r.get("reasoning_absent_rate")
        absent = "-" if a is None else f"{100 * a:.0f}%"
        m = r.get("multi_object_episodes")
        second = "-" if not m else f"{r['second_placements']}/{m}"
        lines.append(f"{r['setting']:<{width}} {r['episodes']:>8} {r['objects']:>8} {r['sorted']:>7} "
                     f"{100 * r['success_rate']:>7.1f}% {f'[{100 * lo:.1f}, {100 * hi:.1f}]':>15} "
                     f"{r['succeeded_episodes']:>7} {100 * r['episode_success_rate']:>7.1f}% "
                     f"{f'[{100 * elo:.1f}, {100 * ehi:.1f}]':>15} {second:>7} {r['wall_time_s']:>8.1f} "
                     f"{reach:>8} {absent:>7}")
    return "\n".join(lines)


def write_summary(path: Path, summary: dict, meta: dict) -> None:
    path.write_text(json.dumps({**meta, **summary}, indent=2) + "\n")


def plot_success(path: Path, summary: dict, *, title: str, metric: str = "objects") -> None:
    """Bar plot of per-object (metric="objects") or per-episode success, with Wilson intervals."""
    # A bare Figure, not pyplot: the caller's matplotlib backend (a notebook's inline one) is left
    # as it is, and no figure is left open in pyplot's list.
    from matplotlib.figure import Figure

    rows = summary["rows"]
    names = [r["setting"] for r in rows]
    rate, ci = ("success_rate", "wilson95") if metric == "objects" else ("episode_success_rate", "episode_wilson95")
    rates = [100 * r[rate] for r in rows]
    # Clamped: at 0% or 100% rounding can put the rate a hair outside its own interval.
    err = [[max(0.0, 100 * (r[rate] - r[ci][0])) for r in rows],
           [max(0.0, 100 * (r[ci][1] - r[rate])) for r in rows]]
    fig = Figure(figsize=(1.6 + 1.4 * len(rows), 3.2))
    ax = fig.subplots()
    ax.bar(names, rates, yerr=err, capsize=4, color="#4c72b0")
    ax.set_ylim(0, 105)
    ax.set_ylabel("objects placed (%)" if metric == "objects" else "episodes succeeded (%)")
    if len(rows) > 4:
        ax.tick_params(axis="x", labelrotation=25)
    ax.set_title(title)
    for i, r in enumerate(rates):
        ax.text(i, min(r + 3, 100), f"{r:.0f}", ha="center", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
