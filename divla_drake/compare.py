"""Arms compared as the issue asks (#36): each arm's rate over its training seeds, the spread
across them, and a paired, episode-level bootstrap interval of each difference.

    python -m divla_drake.compare --arm DiVLA=out/d0,out/d1,out/d2 --arm ablation=out/a0,out/a1,out/a2 \\
        --arm DP=out/p0,out/p1,out/p2 [--markdown FILE] [--json FILE]

Every directory is one `eval` run (``episodes.jsonl``) of one trained checkpoint. An arm's runs
are its training seeds. One checkpoint evaluated in pieces (say seeds 3000..3009, then
3010..3019) is one run: join its directories with ``+`` (``--arm base=out/a+out/a2``). Episodes are keyed by (setting, seed): the rate of an arm pools the
objects of all its runs, and a difference between two arms is bootstrapped by resampling the
episode keys that both arms ran (the same resampled keys for both, so the pairing holds), each
key carrying its objects summed over the arm's runs. One training run per arm cannot separate
arms; this says how far several do.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from divla_drake.cli import UsageError
from divla_drake.results import wilson_interval

BOOTSTRAP = 10000


def read_episodes(run_dir: str | Path) -> list[dict]:
    """The episode records of one eval run (header or manifest lines, without a seed, skipped)."""
    path = Path(run_dir) / "episodes.jsonl"
    if not path.is_file():
        raise UsageError(f"{run_dir} has no episodes.jsonl; pass the --out directory of an eval run")
    out = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            raise UsageError(f"{path}:{i} is not JSON; the file is damaged (rerun the eval with --resume)") from None
        if isinstance(rec, dict) and "seed" in rec and "n_objects" in rec:
            out.append(rec)
    if not out:
        raise UsageError(f"{path} holds no finished episode")
    return out


def arm_counts(runs: list[list[dict]]) -> dict:
    """{(setting, seed): [placed, objects]} summed over an arm's runs, and per run its totals."""
    keyed: dict[tuple[str, int], list[int]] = {}
    per_run = []
    for episodes in runs:
        placed = objects = 0
        for e in episodes:
            c = keyed.setdefault((e["setting"], int(e["seed"])), [0, 0])
            c[0] += int(e["n_correct"])
            c[1] += int(e["n_objects"])
            placed += int(e["n_correct"])
            objects += int(e["n_objects"])
        per_run.append((placed, objects))
    return {"episodes": keyed, "runs": per_run}


def summarize_arm(counts: dict, setting: str) -> dict:
    keys = [k for k in counts["episodes"] if k[0] == setting]
    placed = sum(counts["episodes"][k][0] for k in keys)
    objects = sum(counts["episodes"][k][1] for k in keys)
    lo, hi = wilson_interval(placed, objects)
    return {"placed": placed, "objects": objects, "rate": placed / objects if objects else float("nan"),
            "wilson": [lo, hi], "episodes": len(keys)}


def run_rates(runs: list[list[dict]], setting: str) -> list[float]:
    """Each training run's own rate on ``setting``: the spread across training seeds."""
    rates = []
    for episodes in runs:
        sel = [e for e in episodes if e["setting"] == setting]
        objects = sum(int(e["n_objects"]) for e in sel)
        if objects:
            rates.append(sum(int(e["n_correct"]) for e in sel) / objects)
    return rates


def paired_difference(a: dict, b: dict, setting: str, *, n: int = BOOTSTRAP, seed: int = 0) -> dict:
    """Rate of arm a minus arm b on the episodes both ran, with a bootstrap 95% interval over
    episodes (percentile) and the two-sided share of resamples on the other side of zero."""
    keys = sorted(k for k in a["episodes"] if k[0] == setting and k in b["episodes"])
    if not keys:
        return {"episodes": 0}
    pa = np.array([a["episodes"][k] for k in keys], float)
    pb = np.array([b["episodes"][k] for k in keys], float)
    diff = pa[:, 0].sum() / pa[:, 1].sum() - pb[:, 0].sum() / pb[:, 1].sum()
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(keys), (n, len(keys)))
    with np.errstate(invalid="ignore", divide="ignore"):
        boot = pa[idx, 0].sum(1) / pa[idx, 1].sum(1) - pb[idx, 0].sum(1) / pb[idx, 1].sum(1)
    boot = boot[np.isfinite(boot)]
    lo, hi = np.percentile(boot, [2.5, 97.5])
    p = 2 * min(np.mean(boot <= 0), np.mean(boot >= 0))
    return {"episodes": len(keys), "difference": float(diff), "ci95": [float(lo), float(hi)],
            "p_two_sided": float(min(p, 1.0)), "holds": bool(lo > 0 or hi < 0)}


def read_run(spec: str) -> list[dict]:
    """One training run's episodes: an eval directory, or several joined with ``+`` (one
    checkpoint evaluated in pieces); an episode in two pieces is an error."""
    episodes, seen = [], {}
    for part in spec.split("+"):
        for e in read_episodes(part):
            key = (e["setting"], int(e["seed"]))
            if key in seen:
                raise UsageError(f"{spec}: episode {key[0]} seed {key[1]} is in both {seen[key]} and {part}; "
                                 "the pieces of one run must hold different episodes")
            seen[key] = part
            episodes.append(e)
    return episodes


def compare(arms: dict[str, list[str]], *, n_boot: int = BOOTSTRAP) -> dict:
    """Per setting: each arm's pooled rate, its runs' rates, and every pair's difference."""
    loaded = {name: [read_run(d) for d in dirs] for name, dirs in arms.items()}
    counts = {name: arm_counts(runs) for name, runs in loaded.items()}
    settings = sorted({k[0] for c in counts.values() for k in c["episodes"]})
    names = list(arms)
    out = {}
    for s in settings:
        rows = {}
        for name in names:
            rates = run_rates(loaded[name], s)
            rows[name] = {**summarize_arm(counts[name], s), "runs": len(arms[name]), "run_rates": rates,
                          "run_spread": [min(rates), max(rates)] if rates else None,
                          "run_sd": float(np.std(rates, ddof=1)) if len(rates) > 1 else None}
        pairs = {f"{x} - {y}": paired_difference(counts[x], counts[y], s, n=n_boot)
                 for i, x in enumerate(names) for y in names[i + 1:]}
        out[s] = {"arms": rows, "differences": pairs}
    return out


def format_markdown(result: dict) -> str:
    lines = []
    for setting, r in result.items():
        lines += [f"### {setting}", "", "| arm | runs | placed | rate (95% Wilson) | per run | sd |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for name, a in r["arms"].items():
            runs = ", ".join(f"{x:.1%}" for x in a["run_rates"])
            sd = f"{a['run_sd']:.1%}" if a["run_sd"] is not None else "-"
            lines.append(f"| {name} | {a['runs']} | {a['placed']} / {a['objects']} | {a['rate']:.1%} "
                         f"[{a['wilson'][0]:.1%}, {a['wilson'][1]:.1%}] | {runs} | {sd} |")
        lines += ["", "| difference | episodes | rate difference | bootstrap 95% | p | holds |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for pair, d in r["differences"].items():
            if not d["episodes"]:
                lines.append(f"| {pair} | 0 | - | - | - | - |")
                continue
            lines.append(f"| {pair} | {d['episodes']} | {d['difference']:+.1%} | [{d['ci95'][0]:+.1%}, "
                         f"{d['ci95'][1]:+.1%}] | {d['p_two_sided']:.3f} | {'yes' if d['holds'] else 'no'} |")
        lines.append("")
    return "\n".join(lines)


def parse_arms(values: list[str]) -> dict[str, list[str]]:
    arms: dict[str, list[str]] = {}
    for v in values:
        name, sep, dirs = v.partition("=")
        if not sep or not name or not dirs:
            raise UsageError(f"--arm {v!r}: write NAME=DIR[,DIR...] (one eval --out directory per training seed; "
                             "DIR+DIR for one checkpoint evaluated in pieces)")
        if name in arms:
            raise UsageError(f"--arm {name!r} is given twice")
        arms[name] = [d for d in dirs.split(",") if d]
    if len(arms) < 2:
        raise UsageError("give at least two --arm NAME=DIR[,DIR...] to compare")
    return arms


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m divla_drake.compare", description=__doc__.split("\n\n")[0])
    p.add_argument("--arm", action="append", default=[], metavar="NAME=DIR[,DIR...]",
                   help="an arm and its eval runs, one per training seed (DIR+DIR: one checkpoint "
                        "evaluated in pieces)")
    p.add_argument("--bootstrap", type=int, default=BOOTSTRAP, help="bootstrap resamples")
    p.add_argument("--markdown", help="also write the tables to this file")
    p.add_argument("--json", help="also write the figures to this file")
    args = p.parse_args(argv)
    try:
        if args.bootstrap < 100:
            raise UsageError(f"--bootstrap must be >= 100, got {args.bootstrap}")
        result = compare(parse_arms(args.arm), n_boot=args.bootstrap)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = format_markdown(result)
    print(text)
    if args.markdown:
        Path(args.markdown).write_text(text + "\n")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
