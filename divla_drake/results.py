"""Evaluation results: Wilson intervals, the per-setting table, summary JSON and the bar plot,
and the run manifest that episodes.jsonl (its first line) and summary.json carry."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import platform
import subprocess
import sys
from collections import OrderedDict
from pathlib import Path
from typing import Iterable
from urllib.parse import parse_qsl

import numpy as np

from divla_drake.cli import UsageError

# The first line of episodes.jsonl: {"manifest": {...}}, what the run is (run_manifest).
MANIFEST_KEY = "manifest"
# Manifest fields that do not change an episode's outcome, so --resume does not compare them:
# the code revision (a documentation commit would refuse every resume; it is recorded), the
# watchdog's limit (it only ends episodes that hang) and the interpreter's version.
UNCOMPARED_FIELDS = ("git_revision", "episode_timeout_s", "python")
VERSIONED_PACKAGES = ("drake", "torch", "numpy", "divla_drake")
# Files of a checkpoint that do not change what it does (model cards); the rest are hashed.
UNHASHED_SUFFIXES = (".md",)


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
                                          "second_placements": 0, "nan_episodes": 0, "nan_actions": 0,
                                          "clipped_actions": 0}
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
        # NaN actions (held at the last finite command) and clipped ones: a policy that emits
        # them is broken, not merely bad, and the table says so.
        row["nan_episodes"] += int(ep.get("nan_actions", 0) > 0)
        row["nan_actions"] += int(ep.get("nan_actions", 0))
        row["clipped_actions"] += int(ep.get("clipped_actions", 0))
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
    of two or more objects that placed at least two ("2nd"), the episodes with NaN actions, the NaN
    and the clipped actions ("NaN ep", "NaN act", "clipped"), wall time and
    the median closest approach of a gripper's TCP to a goal object ("reach cm"), and the share of
    reasoning phrases that name an object not in the scene ("absent")."""
    width = max([16] + [len(r["setting"]) for r in summary["rows"]])
    header = (f"{'setting':<{width}} {'episodes':>8} {'objects':>8} {'placed':>7} {'success':>8} "
              f"{'95% Wilson':>15} {'ep. ok':>7} {'ep. rate':>8} {'95% Wilson':>15} {'2nd':>7} {'NaN ep':>6} "
              f"{'NaN act':>7} {'clipped':>7} {'wall s':>8} "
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
                     f"{f'[{100 * elo:.1f}, {100 * ehi:.1f}]':>15} {second:>7} {r.get('nan_episodes', 0):>6} "
                     f"{r.get('nan_actions', 0):>7} {r.get('clipped_actions', 0):>7} {r['wall_time_s']:>8.1f} "
                     f"{reach:>8} {absent:>7}")
    return "\n".join(lines)


def write_summary(path: Path, summary: dict, meta: dict) -> None:
    path.write_text(json.dumps({**meta, **summary}, indent=2) + "\n")


def nan_warning(summary: dict) -> str | None:
    """One line when any episode's policy emitted NaN actions (a broken checkpoint), else None."""
    rows = summary["rows"]
    episodes, actions = sum(r.get("nan_episodes", 0) for r in rows), sum(r.get("nan_actions", 0) for r in rows)
    if not episodes:
        return None
    return (f"warning: the policy emitted NaN actions in {episodes} of {sum(r['episodes'] for r in rows)} "
            f"episodes ({actions} actions, held at the last finite command): a policy that outputs NaN is "
            f"broken, not merely bad; check its checkpoint")


# -- the run manifest ------------------------------------------------------------------------------
def run_manifest(*, task: str, scenario, policy, visual: str, camera_shift: bool, intervene: str | None,
                 n_action_steps: int | None, episode_timeout_s: float) -> dict:
    """What a run is: everything that changes its episodes' outcomes, and where it ran.

    `scenario` is the resolved scenario (visual variant and camera shift applied) of any of the
    run's settings: its "setting" is left out, each record names its own, so a resumed run may
    add settings or episodes. JSON-ready (a round trip returns it unchanged).
    """
    fields = {k: v for k, v in dataclasses.asdict(scenario).items() if k != "setting"}
    manifest = {"task": task, "scenario": fields, "policy": str(policy),
                "checkpoint_sha256": checkpoint_hash(policy), "visual": visual,
                "camera_shift": bool(camera_shift), "intervene": intervene, "n_action_steps": n_action_steps,
                "episode_timeout_s": episode_timeout_s, "versions": package_versions(),
                "git_revision": git_revision(), "python": platform.python_version()}
    return json.loads(json.dumps(manifest))


def package_versions() -> dict[str, str | None]:
    """The installed versions of the packages that decide an episode (None: not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    found = {}
    for name in VERSIONED_PACKAGES:
        try:
            found[name] = version(name)
        except PackageNotFoundError:
            found[name] = None
    return found


def git_revision() -> str | None:
    """The commit of the source checkout this package runs from, or None (an installed wheel, no
    git, anything else that fails): never an error."""
    root = Path(__file__).resolve().parents[1]
    if not (root / "pyproject.toml").is_file():
        return None
    try:
        done = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    revision = done.stdout.strip()
    return revision if done.returncode == 0 and revision else None


def checkpoint_paths(policy) -> list[Path]:
    """The directories a --policy value loads: its checkpoint (with a pipeline's parts) and a
    `?localizer=LOC`; none for the expert, a policy server or an object."""
    spec = str(policy)
    if not isinstance(policy, (str, Path)) or spec == "expert" or spec.startswith(("ws://", "wss://", "openpi://")):
        return []
    paths = [Path(spec)]
    if "?" in spec and not Path(spec).exists():
        path, query = spec.rsplit("?", 1)
        paths = [Path(path)] + [Path(v) for k, v in parse_qsl(query) if k == "localizer"]
    pipeline = paths[0] / "pipeline.json"
    try:
        spec_json = json.loads(pipeline.read_text()) if pipeline.is_file() else {}
        paths += [paths[0] / spec_json[k] for k in ("policy", "localizer") if k in spec_json]
    except (OSError, ValueError, TypeError):
        pass  # resolve_policy has refused a damaged pipeline already
    return [p for p in paths if p.exists()]


def checkpoint_hash(policy) -> str | None:
    """sha256 over the names, sizes and bytes of every file the policy loads (model cards aside),
    or None when it loads none."""
    paths = checkpoint_paths(policy)
    if not paths:
        return None
    files = set()
    for root in paths:
        found = [root] if root.is_file() else [p for p in root.rglob("*") if p.is_file()]
        files.update(p.resolve() for p in found
                     if p.suffix not in UNHASHED_SUFFIXES and "__pycache__" not in p.parts)
    base = paths[0].resolve()
    digest = hashlib.sha256()
    for file in sorted(files):
        name = str(file.relative_to(base)) if file.is_relative_to(base) else str(file)
        digest.update(f"{name}\0{file.stat().st_size}\0".encode())
        with file.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def is_manifest_line(record) -> bool:
    """Whether a parsed line of episodes.jsonl is its manifest header, not an episode."""
    return isinstance(record, dict) and MANIFEST_KEY in record and "seed" not in record


def manifest_line(manifest: dict) -> str:
    return json.dumps({MANIFEST_KEY: manifest}) + "\n"


def read_manifest(jsonl: Path) -> dict | None:
    """The manifest in the first line of an episodes.jsonl, or None (none there, or unreadable)."""
    with jsonl.open() as f:
        first = f.readline()
    try:
        record = json.loads(first)
    except json.JSONDecodeError:
        return None
    manifest = record[MANIFEST_KEY] if is_manifest_line(record) else None
    return manifest if isinstance(manifest, dict) else None


# What the summary reads from each episode record (results.summarize), so a resumed one must hold.
RECORD_FIELDS = ("n_correct", "n_objects", "wall_time_s", "sim_time_s", "objects")


def previous_records(jsonl: Path, policy: str, wanted: set[tuple[str, int]]) -> dict:
    """--resume: the newest record of each wanted (setting, seed) in an existing episodes.jsonl."""
    found: dict[tuple[str, int], dict] = {}
    if not jsonl.exists():
        return found
    skipped = 0
    for number, line in enumerate(jsonl.read_text().splitlines(), 1):
        try:
            rec = json.loads(line)
            if is_manifest_line(rec):
                continue
            key = (rec["setting"], int(rec["seed"]))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            skipped += 1  # e.g. the half-written last line of a killed run
            continue
        if key not in wanted:
            continue
        if rec.get("policy") != str(policy):
            raise UsageError(f"--resume: {jsonl} holds episodes of policy {rec.get('policy')!r}, not "
                             f"{str(policy)!r}; pass the same --policy or another --out")
        missing = [k for k in RECORD_FIELDS if k not in rec]
        if rec.get("error") is None and missing:  # a kept record is summed up as it is
            raise UsageError(f"--resume: {jsonl} line {number} ({rec['setting']} seed {rec['seed']}) lacks "
                             f"the field(s) {missing} of an episode record; delete that line to run the "
                             f"episode again, or pass another --out")
        found[key] = rec
    if skipped:
        print(f"warning: --resume ignored {skipped} unreadable line(s) of {jsonl}", file=sys.stderr)
    return found


def read_episodes(jsonl: Path) -> list[dict]:
    """The episode records of an episodes.jsonl, in file order: its manifest line and unreadable
    lines (the half-written last line of a killed run) left out."""
    records = []
    for line in Path(jsonl).read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and not is_manifest_line(record):
            records.append(record)
    return records


def _leaves(value, prefix: str = "") -> dict:
    """{dotted path: value} of a manifest's leaves ("scenario.physics.friction", "cameras[0].xyz")."""
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            out.update(_leaves(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        out = {f"{prefix}.length": len(value)}
        for i, v in enumerate(value):
            out.update(_leaves(v, f"{prefix}[{i}]"))
        return out
    return {prefix: value}


def manifest_differences(old: dict, new: dict) -> list[tuple[str, object, object]]:
    """(field, old value, new value) for each compared field that differs between two manifests."""
    a, b = _leaves(old), _leaves(new)
    skip = tuple(UNCOMPARED_FIELDS)
    missing = object()
    diffs = []
    for key in sorted(set(a) | set(b), key=lambda k: (k.count("."), k)):
        if key.split(".")[0].split("[")[0] in skip:
            continue
        if a.get(key, missing) != b.get(key, missing):
            diffs.append((key, a.get(key), b.get(key)))
    return diffs


def plot_success(path: Path, summary: dict, *, title: str, metric: str = "objects") -> None:
    """Bar plot of per-object (metric="objects") or per-episode success, with Wilson intervals.

    Drawn on a bare matplotlib Figure, not through pyplot, so that calling it (from `eval.run` in a
    notebook) leaves the caller's backend and open figures alone.
    """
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


# -- what --resume and --overwrite do with an --out that holds a run ---------------------------------
def check_same_run(jsonl: Path, manifest: dict) -> None:
    """--resume: refuses (UsageError) an episodes.jsonl without a manifest, or whose manifest
    differs from this run's in a field that changes outcomes."""
    old = read_manifest(jsonl)
    fix = "pass the same flags and scenario, another --out, or --overwrite to replace that run"
    if old is None:
        raise UsageError(f"--resume: {jsonl} has no run manifest on its first line (written before runs had "
                         f"one, or by hand), so whether its episodes match this run cannot be checked; "
                         f"pass another --out, or --overwrite to replace it")
    diffs = manifest_differences(old, manifest)
    if diffs:
        shown = "; ".join(f"{k} was {_short(a)}, now {_short(b)}" for k, a, b in diffs[:3])
        more = f" (and {len(diffs) - 3} more)" if len(diffs) > 3 else ""
        raise UsageError(f"--resume: {jsonl} is another run: {shown}{more}; {fix}")


def _short(value, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


# What a run writes to --out; --overwrite removes them (and mcap/*.mcap) before writing anew.
RESULT_FILES = ("episodes.jsonl", "summary.json", "success.png")


def check_previous_results(out: Path, *, resume: bool, overwrite: bool) -> None:
    """Refuses (UsageError) an --out that holds a run's results unless --resume or --overwrite
    says what to do with them, before anything is written there."""
    if resume and overwrite:
        raise UsageError("--resume continues the run in --out and --overwrite replaces it; pass one of them")
    held = [name for name in RESULT_FILES[:2] if (out / name).is_file() and (out / name).stat().st_size]
    if held and not (resume or overwrite):
        raise UsageError(f"--out {str(out)!r} already holds the results of a run ({', '.join(held)}); pass "
                         f"--resume to continue it, --overwrite to replace it, or another --out")


def remove_previous_results(out: Path) -> None:
    """--overwrite: the old run's files go, so that none of them is read as the new run's."""
    for name in RESULT_FILES:
        (out / name).unlink(missing_ok=True)
    for mcap in (out / "mcap").glob("*.mcap*") if (out / "mcap").is_dir() else ():
        mcap.unlink()
