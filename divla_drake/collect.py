"""Expert demonstrations for training: `python -m divla_drake.collect sorting [...]`, or `run(...)`.

Runs the privileged scripted expert (systems/scripted_expert.py) over seeded episodes of the
seen-object sorting settings and records one MCAP per episode (``run_episode(...,
record_path=...)``). Training uses SEEN objects only: the unseen ones are held out for the
"mixed" evaluation settings (paper §4.3), so those settings are refused here.

Seeds: episode i of a setting uses seed ``seed + i``. The default first seed, 100000
(``DEFAULT_SEED``), keeps training layouts disjoint from evaluation, which uses seeds 0..999 for
the expert check and 1000+ for held-out model evaluation.

Writes to --out:

* ``{setting}_seed{seed}.mcap``, one per episode (written as ``.part`` and renamed when
  finished, so an interrupted episode never looks finished);
* ``index.jsonl``, one line per finished episode, appended as each finishes: ``file`` (relative to
  --out), ``seed``, ``setting``, ``objects``, ``outcomes``, ``n_correct``, ``n_objects``,
  ``sim_time``, ``wall_time``, ``error``, ``ok`` (no error and every object correct), and what
  made it: ``task``, ``scenario`` (and ``scenario_file``). A (setting, seed) that another task or
  scenario already wrote is refused, not skipped as done. Failed
  episodes keep their file for inspection (Foxglove), but ``ok=false`` excludes them from training
  (divla_drake/data/dataset.py reads only ``ok`` lines).

Recovery data (``--recovery-from CKPT``, DAgger-style): in each episode the learned policy CKPT
drives for a seeded random time (``--handover LO,HI`` seconds after the settle period), then the
expert takes over from wherever it left the arm. Behaviour cloning fails by compounding error: a
few chunks in, the arm is where no demonstration goes. These episodes show the expert's way back
from there. Their files are ``{setting}_seed{seed}_recovery.mcap``; their index lines add
``lead``, ``kind: "recovery"`` and ``expert_from_s`` (the handover's sim time), and the dataset
trains only on the ticks from the handover on (the learner's part has its own, wrong, reasoning).
Their default first seed is 200000 (``RECOVERY_SEED``), apart from the demonstrations'.

Resumable: an episode whose (setting, seed) already has an index line and whose file exists is
skipped, so re-running the same command continues an interrupted collection (an episode that
raised before its file was finished has ``file: null`` and runs again). Episodes are
deterministic per (setting, seed), whatever --workers is.

An episode cannot fail the collection, as in eval: whatever it raises (SystemExit from a Drake
check too) is its index line's ``error``; a worker process that dies has its episode run once
more, then recorded as failed; ``--episode-timeout`` turns a hang into an error line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from divla_drake.cli import UsageError, check_out_dir, one_thread, worker_init
from divla_drake.data.index import INDEX_FILE, episode_filename, read_index
from divla_drake.episode_pool import hard_timeout, imap_supervised, watchdog
from divla_drake.scenario import ScenarioError, load_scenario, nearest
from divla_drake.tasks import TASKS, get_task

DEFAULT_SEED = 100_000
RECOVERY_SEED = 200_000
DEFAULT_HANDOVER = (1.0, 10.0)
# Wall-clock limit of one episode (--episode-timeout), as eval's: it turns a hang into an error line.
DEFAULT_EPISODE_TIMEOUT_S = 1800.0


def handover_time(seed: int, window: tuple[float, float] = DEFAULT_HANDOVER) -> float:
    """The seeded handover of a recovery episode: seconds after the settle period, in `window`."""
    import numpy as np

    return float(np.random.default_rng([int(seed), 0x5EC0]).uniform(*window))


def parse_handover(text: str | tuple) -> tuple[float, float]:
    """'LO,HI' (seconds) -> (lo, hi), with 0 <= lo <= hi."""
    try:
        lo, hi = (float(v) for v in (text.split(",") if isinstance(text, str) else text))
    except (TypeError, ValueError):
        raise UsageError(f"--handover must be LO,HI in seconds, e.g. 1,10; got {text!r}") from None
    if not 0 <= lo <= hi:
        raise UsageError(f"--handover LO,HI needs 0 <= LO <= HI, got {lo},{hi}")
    return lo, hi


def train_settings(task: str) -> tuple[str, ...]:
    """The settings of `task` whose demonstrations may be used for training."""
    return get_task(task).train_settings


def _index_entry(rec: dict, file: str | None) -> dict:
    success = rec.get("success", rec["n_objects"] > 0 and rec["n_correct"] == rec["n_objects"])
    ok = rec["error"] is None and bool(success)
    return {
        "file": file, "seed": rec["seed"], "setting": rec["setting"], "instruction": rec.get("instruction"),
        "objects": [{k: o.get(k) for k in ("name", "body", "category", "goal")} for o in rec["objects"]],
        "outcomes": {o["body"]: o["outcome"] for o in rec["objects"]},
        "n_correct": rec["n_correct"], "n_objects": rec["n_objects"],
        "sim_time": rec["sim_time_s"], "wall_time": rec["wall_time_s"], "error": rec["error"],
        "ok": bool(ok),
        **({"kind": "recovery", "lead": rec["lead"], "expert_from_s": rec.get("expert_from_s")}
           if rec.get("lead") is not None else {}),
        **({"unlabelled_s": rec["unlabelled_s"]} if rec.get("unlabelled_s") else {}),
    }


def _collect_job(job: tuple) -> dict:
    """Runs one expert episode into ``{out}/{file}``; returns its index entry (never raises)."""
    scenario, seed, out, file, lead, window = job[:6]
    timeout_s = job[6] if len(job) > 6 else None
    final = Path(out) / file
    part = final.with_name(final.name + ".part")
    t0 = time.perf_counter()
    handover = handover_time(seed, window) if lead is not None else None
    try:
        from divla_drake.episode import run_episode

        with watchdog(timeout_s):
            rec = run_episode(scenario, seed, "expert", record_path=part, lead=lead, handover_s=handover)
        os.replace(part, final)
    except KeyboardInterrupt:
        raise
    except BaseException as e:  # noqa: BLE001 - SystemExit too: a crashing episode is one failed demo
        return failed_entry(job, f"{type(e).__name__}: {e}", wall=time.perf_counter() - t0)
    return _index_entry(rec, file)


def failed_entry(job: tuple, error: str, *, wall: float = 0.0) -> dict:
    """The index line of an episode that did not finish (``file: null``: it runs again next time);
    its half-written ``.part`` file is removed."""
    scenario, seed, out, file, lead, window = job[:6]
    (Path(out) / f"{file}.part").unlink(missing_ok=True)
    handover = handover_time(seed, window) if lead is not None else None
    rec = {"seed": int(seed), "setting": scenario.setting, "objects": [], "n_objects": 0, "success": False,
           "n_correct": 0, "sim_time_s": 0.0, "error": error, "wall_time_s": round(wall, 3),
           **({"lead": lead, "expert_from_s": scenario.settle_time + handover} if lead is not None else {})}
    return _index_entry(rec, None)


def parse_settings(task: str, settings: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Validates the comma-separated (or listed) settings against the task's seen-only ones."""
    names = [s.strip() for s in settings.split(",")] if isinstance(settings, str) else list(settings)
    names = [s for s in names if s]
    allowed = train_settings(task)
    if not names:
        raise UsageError(f"--settings is empty; choose from {', '.join(allowed)}")
    for s in names:
        if s in get_task(task).settings and s not in allowed:
            raise UsageError(f"setting {s!r} contains unseen objects, which are held out for evaluation "
                             f"(paper §4.3); training data uses {', '.join(allowed)} only")
        if s not in allowed:
            raise UsageError(f"unknown setting {s!r}{nearest(s, allowed)}; choose from {', '.join(allowed)}")
    if len(set(names)) != len(names):
        raise UsageError(f"--settings lists a setting twice: {','.join(names)}")
    return tuple(names)


def run(task: str = "sorting", *, episodes: int | str = 10, workers: int = 1, out: str | Path = "data/sorting",
        settings: str | tuple[str, ...] | None = None, seed: int | None = None,
        scenario_file: str | Path | None = None, scenario_name: str | None = None,
        recovery_from: str | Path | None = None, handover: str | tuple = DEFAULT_HANDOVER,
        progress: bool = True, quiet: bool = False,
        episode_timeout: float = DEFAULT_EPISODE_TIMEOUT_S) -> dict:
    """Collects `episodes` expert episodes per setting into `out`, skipping finished ones.

    `episodes` is a number per setting, or "paper" for the task's demonstration counts of the
    paper (multitask: Table 4). `settings` defaults to all of the task's training settings.
    `recovery_from` (a checkpoint) collects recovery episodes instead (module docstring), led by
    it for a seeded time in `handover` (LO, HI seconds); `seed` then defaults to RECOVERY_SEED.
    `episode_timeout`: wall-clock seconds after which an episode is stopped and indexed as failed.

    Returns:
        A summary dict: ``planned``, ``skipped`` (finished before this call), ``ran``, ``ok`` and
        ``failed`` (over all planned episodes, and per setting in ``by_setting``), and the timing
        ``wall_time_s`` and ``wall_per_episode_s`` (mean over the episodes run now).
    """
    check_task(task)
    settings = parse_settings(task, train_settings(task) if settings is None else settings)
    per_setting = episodes_per_setting(task, settings, episodes)
    if workers <= 0:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    if not 0 < episode_timeout < float("inf"):
        raise UsageError(f"--episode-timeout must be a positive number of seconds, got {episode_timeout}")
    kind, lead, window = "expert", None, parse_handover(handover)
    if recovery_from is not None:
        if not Path(recovery_from).is_dir():
            raise UsageError(f"--recovery-from {str(recovery_from)!r} is not a checkpoint directory; pass the "
                             f"--out of a divla_drake.train run (e.g. divla_drake/checkpoints/divla_tiny_vit)")
        kind, lead = "recovery", str(Path(recovery_from).resolve())
        seed = RECOVERY_SEED if seed is None else seed
    seed = DEFAULT_SEED if seed is None else seed
    if seed < 0:
        raise UsageError(f"--seed must be >= 0, got {seed}")
    base = load_scenario(task, name=scenario_name, filename=scenario_file)
    out = Path(out)
    check_out_dir(out)
    try:
        done = read_index(out)
    except ValueError as e:  # IndexLineError: a line that is JSON but no episode entry
        raise UsageError(str(e)) from None
    # Index lines say what made them, so another task's or scenario's episode of the same
    # (setting, seed) is never counted as this one's.
    origin = {"task": task, "scenario": scenario_name or task,
              **({"scenario_file": str(Path(scenario_file).resolve())} if scenario_file else {})}
    jobs, skipped = plan_jobs(base, out, done, per_setting, seed=seed, kind=kind, lead=lead, window=window,
                              origin=origin)
    jobs = [(*job, episode_timeout) for job in jobs]
    t0 = time.perf_counter()
    ran = run_jobs(jobs, out, done, desc=f"collect {task}", workers=workers, progress=progress, origin=origin)
    wall = time.perf_counter() - t0
    planned = [done[(s, seed + i)] for s in settings for i in range(per_setting[s])]
    summary = summarize(task, out, settings, per_setting, planned, ran, skipped=skipped, wall=wall)
    if not quiet:
        rows = ", ".join(f"{s}: {v['ok']} ok / {v['failed']} failed" for s, v in summary["by_setting"].items())
        print(f"collected {summary['ran']} episodes ({summary['skipped']} already done) in {wall:.1f} s"
              + (f", {summary['wall_per_episode_s']} s per episode" if ran else "")
              + f"; {rows}. Failed expert episodes are excluded from training. Index: {out / INDEX_FILE}")
    return summary


def check_task(task: str) -> None:
    """Refuses a task without training demonstrations (a zero-shot evaluation) or an unknown one."""
    if task in TASKS and not train_settings(task):
        trainable = [t for t in TASKS if train_settings(t)]
        raise UsageError(f"{task} is a zero-shot evaluation: its objects are never in training data, so it "
                         f"has no demonstrations to collect; tasks with them: {', '.join(trainable)}")
    if task not in TASKS:
        trainable = [t for t in TASKS if train_settings(t)]
        raise UsageError(f"unknown task {task!r}{nearest(task, trainable)}; tasks with training "
                         f"demonstrations: {', '.join(trainable)} (the others are zero-shot evaluations)")


def episodes_per_setting(task: str, settings: tuple[str, ...], episodes: int | str) -> dict[str, int]:
    """--episodes (a number, or "paper" for the task's counts of the paper) per setting."""
    counts = get_task(task).demo_counts
    if episodes == "paper":
        if not counts:
            raise UsageError(f"--episodes paper: {task} has no demonstration counts from the paper; "
                             f"pass a number")
        return {s: int(counts[s]) for s in settings}
    try:
        episodes = int(episodes)
    except (TypeError, ValueError):
        raise UsageError(f"--episodes must be a number or 'paper', got {episodes!r}") from None
    if episodes <= 0:
        raise UsageError(f"--episodes must be a positive number of episodes, got {episodes}")
    return {s: episodes for s in settings}


def plan_jobs(base, out: Path, done: dict, per_setting: dict[str, int], *, seed: int, kind: str,
              lead: str | None, window: tuple[float, float],
              origin: dict | None = None) -> tuple[list[tuple], int]:
    """The jobs of the episodes not finished yet (an index line and its file), and how many were.

    Raises:
        UsageError: the index already holds one of these (setting, seed) pairs from another task,
            scenario or scenario file (``origin``), or of another kind.
    """
    jobs, skipped = [], 0
    for s in per_setting:
        scenario = base.replace(setting=s)
        for i in range(per_setting[s]):
            entry = done.get((s, seed + i))
            if entry is not None and origin is not None:
                check_origin(entry, origin, out, s, seed + i)
            if entry is not None and entry.get("kind", "expert") != kind:
                raise UsageError(f"{out / INDEX_FILE} already lists {s} seed {seed + i} as an "
                                 f"{entry.get('kind', 'expert')!r} episode; {kind!r} episodes need other "
                                 f"seeds (pass --seed)")
            if entry is not None and entry["file"] is not None and (out / entry["file"]).is_file():
                skipped += 1
                continue
            jobs.append((scenario, seed + i, out, episode_filename(s, seed + i, kind), lead, window))
    return jobs, skipped


def check_origin(entry: dict, origin: dict, out: Path, setting: str, seed: int) -> None:
    """Refuses an index line of (setting, seed) that another task, scenario or scenario file
    wrote. Lines from before these fields were written carry none, and are taken as they are."""
    if "task" not in entry:
        return
    for field in ("task", "scenario", "scenario_file"):
        if entry.get(field) != origin.get(field):
            raise UsageError(f"{out / INDEX_FILE} already lists {setting} seed {seed} from {field} "
                             f"{entry.get(field)!r}, not {origin.get(field)!r}; collect into another --out, "
                             f"or pass another --seed")


def run_jobs(jobs: list[tuple], out: Path, done: dict, *, desc: str, workers: int,
             progress: bool, origin: dict | None = None) -> list[dict]:
    """Runs ``jobs`` (serially, or in ``workers`` processes), appending each finished episode's
    line to the index and to ``done``; returns their index entries in the order they finished."""
    from tqdm import tqdm

    ran: list[dict] = []
    with (out / INDEX_FILE).open("a") as f, tqdm(total=len(jobs), desc=desc, unit="ep",
                                                 disable=not progress, file=sys.stderr) as bar:
        def finish(entry):
            entry.update(origin or {})
            ran.append(entry)
            done[(entry["setting"], entry["seed"])] = entry
            f.write(json.dumps(entry) + "\n")
            f.flush()
            bar.update(1)
            bar.set_postfix_str(f"{entry['setting']} seed {entry['seed']}: "
                                f"{entry['n_correct']}/{entry['n_objects']}"
                                f"{'' if entry['ok'] else ' FAILED'}")

        if workers == 1 or len(jobs) <= 1:
            with one_thread():  # a worker's torch threads: the same recovery episodes serial or parallel
                for job in jobs:
                    finish(_collect_job(job))
        else:
            # As eval's: a worker that dies runs its episode once more, then it is indexed as
            # failed; one stuck past the watchdog is killed (episode_pool.py).
            hard = hard_timeout(jobs[0][6]) if len(jobs[0]) > 6 else None
            for entry in imap_supervised(_collect_job, jobs, workers=workers, on_error=failed_entry,
                                         initializer=worker_init, hard_timeout_s=hard,
                                         label=lambda job: f"{job[0].setting} seed {job[1]}"):
                finish(entry)
    return ran


def summarize(task: str, out: Path, settings: tuple[str, ...], per_setting: dict[str, int],
              planned: list[dict], ran: list[dict], *, skipped: int, wall: float) -> dict:
    """run()'s summary of the ``planned`` episodes' entries, of which ``ran`` ran now."""
    by_setting = {s: {"ok": sum(e["ok"] for e in planned if e["setting"] == s),
                      "failed": sum(not e["ok"] for e in planned if e["setting"] == s)}
                  for s in settings}
    return {
        "task": task, "out": str(out), "settings": list(settings), "episodes": per_setting,
        "planned": len(planned), "skipped": skipped, "ran": len(ran),
        "ok": sum(e["ok"] for e in planned), "failed": sum(not e["ok"] for e in planned),
        "by_setting": by_setting, "wall_time_s": round(wall, 2),
        "wall_per_episode_s": round(sum(e["wall_time"] for e in ran) / len(ran), 2) if ran else None,
        "sim_time_s": round(sum(e["sim_time"] for e in ran), 2),
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.collect", description=__doc__.splitlines()[0])
    p.add_argument("task", help="task with training demonstrations: "
                   f"{', '.join(t for t in TASKS if train_settings(t))} (the others are zero-shot evaluations)")
    p.add_argument("--episodes", default="10",
                   help="episodes per setting, or 'paper' for the paper's counts (multitask: Table 4)")
    p.add_argument("--workers", type=int, default=1, help="episodes run in this many processes")
    p.add_argument("--out", default="data/sorting", help="output directory (MCAP files + index.jsonl)")
    p.add_argument("--settings", default=None,
                   help="comma-separated training settings (default: all of the task's; sorting: "
                        "seen,cluttered_seen)")
    p.add_argument("--seed", type=int, default=None,
                   help=f"seed of each setting's first episode (default {DEFAULT_SEED}, or {RECOVERY_SEED} "
                        f"with --recovery-from; disjoint from the evaluation seeds 0..999 and 1000+)")
    p.add_argument("--recovery-from", default=None, metavar="CKPT",
                   help="record recovery episodes: CKPT drives first, then the expert takes over "
                        "(DAgger-style data from the learner's own states)")
    handover = ",".join(f"{v:g}" for v in DEFAULT_HANDOVER)
    p.add_argument("--handover", default=handover, metavar="LO,HI",
                   help=f"with --recovery-from: the learner drives a seeded time in [LO, HI] s (default {handover})")
    p.add_argument("--scenario-file", default=None, help="YAML file of named scenarios")
    p.add_argument("--scenario", default=None, help="scenario name in the file (default: the task's)")
    p.add_argument("--episode-timeout", type=float, default=DEFAULT_EPISODE_TIMEOUT_S, metavar="S",
                   help="wall-clock seconds after which an episode is stopped and indexed as failed, the "
                        f"collection going on (default {DEFAULT_EPISODE_TIMEOUT_S:g})")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        run(args.task, episodes=args.episodes, workers=args.workers, out=args.out, settings=args.settings,
            seed=args.seed, scenario_file=args.scenario_file, scenario_name=args.scenario,
            recovery_from=args.recovery_from, handover=args.handover, progress=not args.no_progress,
            episode_timeout=args.episode_timeout)
    except (UsageError, ScenarioError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
