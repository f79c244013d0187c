"""Closed-loop evaluation: `python -m divla_drake.eval sorting [...]`, or `run(...)` in a notebook.

Writes to --out: `episodes.jsonl` (one line per episode, appended as each finishes, so nothing
finished is lost), `summary.json`, `success.png`, and with --record one MCAP file per episode.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

from divla_drake.scenario import SORTING_SETTINGS, ScenarioError, load_scenario, nearest

TASKS: dict[str, tuple[str, ...]] = {"sorting": SORTING_SETTINGS}
DEFAULT_POLICY = "expert"


class UsageError(ValueError):
    """A bad command-line value; main() prints it on one line and exits with status 2."""


def _episode_job(job: tuple) -> dict:
    scenario, seed, policy, record_path, n_action_steps = job
    from divla_drake.episode import run_episode

    return run_episode(scenario, seed, policy, record_path=record_path, n_action_steps=n_action_steps)


def _worker_init():
    # Each worker runs one episode at a time on one core; torch must not oversubscribe.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


def _check_out_dir(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise UsageError(f"--out {str(out)!r} cannot be written ({e.strerror or e}); choose a writable "
                         f"directory") from None


def run(task: str = "sorting", *, policy: str = DEFAULT_POLICY, setting: str = "all", episodes: int = 10,
        seed: int = 0, workers: int = 1, out: str | Path = "out/eval", record: bool = False,
        scenario_file: str | Path | None = None, scenario_name: str | None = None,
        n_action_steps: int | None = None, progress: bool = True, quiet: bool = False) -> dict:
    """Evaluates `policy` on `episodes` seeded episodes of each selected setting.

    Episode i of a setting uses seed `seed + i`; its result does not depend on `workers`.

    Returns:
        The summary dict (also written to out/summary.json), with "rows" per setting and
        "episodes", the per-episode records in (setting, seed) order.
    """
    if task not in TASKS:
        raise UsageError(f"unknown task {task!r}{nearest(task, TASKS)}; tasks: {', '.join(TASKS)}")
    settings = TASKS[task] if setting == "all" else (setting,)
    if setting != "all" and setting not in TASKS[task]:
        raise UsageError(f"unknown setting {setting!r}{nearest(setting, TASKS[task])}; choose one of "
                         f"{', '.join(TASKS[task])} or all")
    if episodes <= 0:
        raise UsageError(f"--episodes must be a positive number of episodes, got {episodes}")
    if workers <= 0:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    from divla_drake.episode import resolve_policy

    resolve_policy(policy)  # fail fast on a missing checkpoint, before any worker starts
    base = load_scenario(task, name=scenario_name, filename=scenario_file)
    out = Path(out)
    _check_out_dir(out)
    mcap_dir = out / "mcap"
    if record:
        mcap_dir.mkdir(exist_ok=True)
    jobs = []
    for s in settings:
        scenario = base.replace(setting=s)
        for i in range(episodes):
            rec = mcap_dir / f"{s}_seed{seed + i}.mcap" if record else None
            jobs.append((scenario, seed + i, policy, rec, n_action_steps))

    from tqdm import tqdm

    from divla_drake.results import format_table, plot_success, summarize, write_summary

    t0 = time.perf_counter()
    records = []
    jsonl = out / "episodes.jsonl"
    with jsonl.open("w") as f, tqdm(total=len(jobs), desc=f"eval {task}", unit="ep",
                                    disable=not progress, file=sys.stderr) as bar:
        def finish(rec):
            records.append(rec)
            f.write(json.dumps(rec) + "\n")
            f.flush()
            bar.update(1)
            bar.set_postfix_str(f"{rec['setting']} seed {rec['seed']}: {rec['n_correct']}/{rec['n_objects']}")

        if workers == 1:
            for job in jobs:
                finish(_episode_job(job))
        else:
            # spawn: a fresh interpreter per worker, no forked Drake/torch state.
            with mp.get_context("spawn").Pool(workers, initializer=_worker_init) as pool:
                for rec in pool.imap_unordered(_episode_job, jobs):
                    finish(rec)
    order = {s: k for k, s in enumerate(settings)}
    records.sort(key=lambda r: (order[r["setting"]], r["seed"]))
    summary = summarize(records, settings)
    title = f"{task}: policy={policy}, seeds {seed}..{seed + episodes - 1}"
    meta = {"task": task, "policy": str(policy), "seed": seed, "episodes_per_setting": episodes,
            "workers": workers, "wall_time_s": round(time.perf_counter() - t0, 2)}
    write_summary(out / "summary.json", summary, meta)
    plot_success(out / "success.png", summary, title=title)
    if not quiet:
        print(format_table(summary, title=title))
        print(f"wrote {jsonl}, {out / 'summary.json'}, {out / 'success.png'}"
              + (f", {mcap_dir}/*.mcap" if record else ""))
    return {**meta, **summary, "episodes": records}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.eval", description=__doc__.splitlines()[0])
    p.add_argument("task", help=f"task to evaluate: {', '.join(TASKS)}")
    p.add_argument("--policy", default=DEFAULT_POLICY, help="'expert' or a DiVLA checkpoint directory")
    p.add_argument("--setting", default="all", help="a setting of the task, or 'all'")
    p.add_argument("--episodes", type=int, default=10, help="episodes per setting")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--workers", type=int, default=1, help="episodes run in this many processes")
    p.add_argument("--out", default="out/eval", help="output directory")
    p.add_argument("--record", action="store_true", help="write one MCAP file per episode")
    p.add_argument("--scenario-file", default=None, help="YAML file of named scenarios")
    p.add_argument("--scenario", default=None, help="scenario name in the file (default: the task's)")
    p.add_argument("--n-action-steps", type=int, default=None,
                   help="chunk rows executed per policy query (default: the checkpoint's)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        run(args.task, policy=args.policy, setting=args.setting, episodes=args.episodes, seed=args.seed,
            workers=args.workers, out=args.out, record=args.record, scenario_file=args.scenario_file,
            scenario_name=args.scenario, n_action_steps=args.n_action_steps,
            progress=not args.no_progress)
    except (UsageError, ScenarioError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        from divla_drake.episode import PolicyLoadError

        if isinstance(e, PolicyLoadError):
            print(f"error: {e}", file=sys.stderr)
            return 2
        raise
    return 0


if __name__ == "__main__":
    sys.exit(main())
