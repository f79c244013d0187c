"""Closed-loop evaluation: `python -m divla_drake.eval sorting [...]`, or `run(...)` in a notebook.

Writes to --out: `episodes.jsonl` (a run manifest first, then one line per episode, appended as
each finishes, so nothing finished is lost), `summary.json` (with the same manifest),
`success.png`, and with --record one MCAP file per episode. An --out that holds results already
is continued with --resume (which refuses a run whose manifest differs: runs never mix) or
replaced with --overwrite; without either it is refused.

Episodes run serially, in --workers processes, or as Ray tasks (--ray, on a local instance or a
cluster); all three give the same per-episode results for the same seeds. --resume reruns only
the episodes missing from (or failed in) an existing episodes.jsonl. `--policy ws://HOST:PORT`
(`openpi://HOST:PORT`: openpi's protocol) queries a policy server instead of loading the network.

An episode that cannot run gets a record with "error" set and its objects marked "not_run",
and the evaluation goes on: whatever it raised (SystemExit from a failed Drake check too; only
KeyboardInterrupt stops the run), a policy server that is gone, a worker process that died twice
on it (once, and it runs again), or --episode-timeout passed (a worker stuck past it is killed).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path

from divla_drake.cli import UsageError, check_out_dir, live_meshcat, one_thread, worker_init
from divla_drake.episode_pool import hard_timeout, imap_supervised, process_rss_mb, watchdog
from divla_drake.scenario import ScenarioError, load_scenario, nearest
from divla_drake.tasks import TASKS, get_task

# Without this, torch's OpenMP threads spin-wait and an in-process DiVLA episode runs ~4x slower.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

DEFAULT_POLICY = "expert"
# --episode-timeout: generous (a DiVLA episode on a loaded machine takes minutes); it turns a hang into an error.
DEFAULT_EPISODE_TIMEOUT_S = 1800.0
CHECKPOINTS = Path(__file__).resolve().parent / "checkpoints"
# The default of `eval sorting` and `eval vqa` (the other tasks: their scripted expert): the pixel
# DiVLA-tiny, its frozen encoder and the DiVLA over its image tokens (issue #36, MODEL_CARD.md).
DIVLA_CHECKPOINT = SORTING_CHECKPOINT = CHECKPOINTS / "divla_tiny"
# The end-to-end image DiVLA-tiny with its own ViT, for the DiVLAPolicy tools (openloop, follow, ...).
VIT_CHECKPOINT = CHECKPOINTS / "divla_tiny_vit"
# The former sorting default, a baseline: a heatmap localizer + a slot policy (object-token DiVLA).
LOCALIZER_BASELINE = CHECKPOINTS / "localizer_slot_policy"
TASK_DEFAULT_POLICIES = {"sorting": str(SORTING_CHECKPOINT)}


def default_policy(task: str) -> str:
    """The policy `eval TASK` runs without --policy."""
    return TASK_DEFAULT_POLICIES.get(task, DEFAULT_POLICY)


VISUAL_CHOICES = ("none", "distractors", "background", "lighting")
# Where the full evaluation of a task is described, and its episodes per setting: a run of fewer
# settings or episodes (the quick start) ends by pointing there.
FULL_RUNS = {"sorting": ("python -m divla_drake.eval sorting --episodes 50 --seed 1000 "
                         "(docs/experiments/sorting.md)", 50)}


def _episode_job(job: tuple) -> dict:
    scenario, seed, policy, record_path, n_action_steps, intervene, timeout_s = job[:7]
    meshcat = job[7] if len(job) > 7 else None  # a live Meshcat: serial runs only (cli.live_meshcat)
    from divla_drake.episode import run_episode

    part = None if record_path is None else record_path.with_name(record_path.name + ".part")
    try:
        # Written as .part and renamed when finished, so a killed run leaves no truncated MCAP
        # under an episode's name.
        with watchdog(timeout_s):
            rec = run_episode(scenario, seed, policy, record_path=part, n_action_steps=n_action_steps,
                              intervene=intervene, meshcat=meshcat)
        if part is not None:
            os.replace(part, record_path)
    except KeyboardInterrupt:
        raise
    except BaseException as e:  # noqa: BLE001 - SystemExit too (a failed Drake check): the run goes on
        rec = failed_record(job, f"{type(e).__name__}: {e}")
    # The process's memory after the episode (issue #38): flat over a long run, or a leak.
    return {**rec, "worker_pid": os.getpid(), "worker_rss_mb": process_rss_mb()}


def _job_label(job: tuple) -> str:
    return f"{job[0].setting} seed {job[1]}"


def _ray_episode_job(job: tuple) -> dict:
    # A Ray worker runs many tasks in one process; pin its threads like a Pool worker's.
    worker_init()
    return _episode_job(job)


def failed_record(job: tuple, error: str) -> dict:
    """The record of an episode that did not run: its layout's objects, all "not_run"."""
    scenario, seed, policy = job[:3]
    from divla_drake.episode import episode_objects
    from divla_drake.tasks.base import layout_goals

    try:
        layout = get_task(scenario.task).sample_layout(scenario, seed)
        goals = layout_goals(layout)
        objects = episode_objects(layout, goals, ["not_run"] * len(goals))
    except Exception as e:  # noqa: BLE001 - the layout itself failed: the record says why
        goals, objects, error = [], [], f"{error}; the layout failed too: {type(e).__name__}: {e}"
    return {"seed": int(seed), "task": scenario.task, "setting": scenario.setting, "policy": str(policy),
            "visual": scenario.visual.mode, "n_objects": sum(g is not None for g in goals), "n_correct": 0,
            "success": False, "objects": objects, "reasoning_trace": [],
            "sim_time_s": 0.0, "wall_time_s": 0.0, "policy_queries": 0, "nan_actions": 0,
            "clipped_actions": 0, "error": error}


def _check_policy_server(remote, scenario, n_action_steps: int | None) -> int:
    """Asks a policy server for its metadata, gives it the station's camera calibration (ws://; an
    openpi:// one checks it); returns the n_action_steps to use."""
    from divla_drake.systems.remote_policy import RemotePolicyError

    try:
        served, steps = list(remote.camera_names), remote.n_action_steps
        remote.use_cameras(scenario.cameras)
    except RemotePolicyError as e:
        raise UsageError(str(e)) from None
    cameras = [c.name for c in scenario.cameras]
    if served and served != cameras:  # an openpi server need not name its cameras
        raise UsageError(f"the scenario's cameras {cameras} do not match the served policy's "
                         f"{served}; use a scenario with those cameras, in that order")
    return n_action_steps or steps


def run(task: str = "sorting", *, policy: str | None = None, setting: str = "all", episodes: int = 10,
        seed: int = 0, workers: int = 1, out: str | Path = "out/eval", record: bool = False,
        scenario_file: str | Path | None = None, scenario_name: str | None = None,
        n_action_steps: int | None = None, progress: bool = True, quiet: bool = False,
        ray: bool | str = False, resume: bool = False, visual: str = "none", camera_shift: bool = False,
        task_id: int | None = None, intervene: str | None = None,
        episode_timeout: float = DEFAULT_EPISODE_TIMEOUT_S, overwrite: bool = False,
        meshcat=False) -> dict:
    """Evaluates `policy` on `episodes` seeded episodes of each selected setting.

    Episode i of a setting uses seed `seed + i`; its result does not depend on `workers` or `ray`.
    `setting` is one of the task's settings, a comma-separated list of them ("seen,mixed"), or
    "all".

    Args:
        policy: "expert", a checkpoint directory, "ws://HOST:PORT[?timeout_s=N]" or "openpi://..."
            (a policy server; its n_action_steps is the default of `n_action_steps`); None: the
            task's default (`default_policy`: the pixel DiVLA for sorting, else the expert).
        workers: processes (or, with `ray=True`, the local Ray instance's CPUs; 1 means all).
        ray: False; True for a local Ray instance; or a cluster address for `ray.init`.
        resume: keep the episodes already in out/episodes.jsonl without an error and run only
            the others, appending their records; the summary covers both. Refused (UsageError)
            when that file's manifest differs from this run's (`check_same_run`).
        overwrite: replace the results already in `out`; without it (or `resume`) an `out`
            holding results is refused.
        visual: visual-generalization variant, applied to every episode: none, distractors,
            background or lighting (paper §4.2). Objects and poses stay those of the seed.
        camera_shift: move the cameras to the scenario's `shifted_cameras` (paper Table 7).
        task_id: run only the task_id-th setting (1-based; multitask's five tasks).
        intervene: "swap" replaces the carried object by one of another category mid-transport
            (sorting, paper §4.4); each record's "intervention" holds the outcome.
        episode_timeout: wall-clock seconds after which an episode ends with an EpisodeTimeout
            error record (a worker stuck in native code is killed a little later).
        meshcat: True (a new Meshcat server) or a pydrake Meshcat: draw each episode there live
            and publish its recording; needs workers=1 and no Ray.

    Returns:
        The summary dict (also written to out/summary.json), with "rows" per setting and
        "episodes", the per-episode records in (setting, seed) order.
    """
    task_def, settings = _check_arguments(task, setting, task_id, intervene, visual, episodes, workers, ray,
                                          seed=seed, n_action_steps=n_action_steps)
    if not 0 < episode_timeout < float("inf"):
        raise UsageError(f"--episode-timeout must be a positive number of seconds, got {episode_timeout}")
    meshcat = None if meshcat is None or meshcat is False else live_meshcat(meshcat, workers=workers, ray=ray)
    if policy is None:
        policy = default_policy(task)
    from divla_drake.policies.resolve import resolve_policy

    # The scenario first: it is cheaper to check than a checkpoint is to load.
    base = load_scenario(task, name=scenario_name, filename=scenario_file)
    policy_obj = resolve_policy(policy)  # fail fast on a missing checkpoint, before any worker starts
    if camera_shift:
        base = base.with_camera_shift()
    if visual != "none":
        base = base.with_visual(visual)
    if str(policy).startswith(("ws://", "wss://", "openpi://")):
        n_action_steps = _check_policy_server(policy_obj, base, n_action_steps)
    out = Path(out)
    check_out_dir(out)
    from divla_drake.results import check_previous_results, check_same_run, run_manifest

    check_previous_results(out, resume=resume, overwrite=overwrite)
    manifest = run_manifest(task=task, scenario=base, policy=policy, visual=visual, camera_shift=camera_shift,
                            intervene=intervene, n_action_steps=n_action_steps, episode_timeout_s=episode_timeout)
    jsonl = out / "episodes.jsonl"
    continuing = resume and jsonl.is_file() and jsonl.stat().st_size > 0
    if continuing:
        check_same_run(jsonl, manifest)
    jobs = _plan_jobs(base, settings, episodes, seed, policy, out / "mcap" if record else None,
                      (n_action_steps, intervene, episode_timeout, meshcat))

    t0 = time.perf_counter()
    records, jobs = _resume(jsonl, policy, jobs) if continuing else ([], jobs)
    resumed = len(records)
    _run_jobs(jobs, records, jsonl, task=task, workers=workers, ray=ray, progress=progress,
              header=None if continuing else manifest)
    order = {s: k for k, s in enumerate(settings)}
    records.sort(key=lambda r: (order[r["setting"]], r["seed"]))
    from divla_drake.results import per_object_report, summarize

    summary = summarize(records, settings)
    summary["per_object"] = per_object_report(records)
    variant = "".join([f", visual={visual}" if visual != "none" else "", ", camera shift" if camera_shift else "",
                       f", intervene={intervene}" if intervene else ""])
    title = f"{task}: policy={policy}, seeds {seed}..{seed + episodes - 1}{variant}"
    meta = {"task": task, "policy": str(policy), "seed": seed, "episodes_per_setting": episodes,
            "visual": visual, "camera_shift": camera_shift, "intervene": intervene, "metric": task_def.metric,
            "workers": workers, "ray": ray, "resumed_episodes": resumed,
            "wall_time_s": round(time.perf_counter() - t0, 2), "manifest": manifest}
    if intervene == "swap":
        from divla_drake.intervention import summarize_swaps

        summary["intervention"] = summarize_swaps(records)
    _report(out, summary, meta, records, title=title, record=record, quiet=quiet)
    if not quiet and task in FULL_RUNS and (settings != task_def.settings or episodes < FULL_RUNS[task][1]):
        print(f"the full {len(task_def.settings)}-setting evaluation: {FULL_RUNS[task][0]}")
    return {**meta, **summary, "episodes": records}


def _plan_jobs(base, settings, episodes: int, seed: int, policy, mcap_dir: Path | None,
               options: tuple) -> list:
    """One job per (setting, seed): scenario, seed, policy, MCAP path (or None), then options
    (n_action_steps, intervene, episode_timeout, meshcat)."""
    if mcap_dir is not None:
        mcap_dir.mkdir(exist_ok=True)
    def mcap(s: str, i: int) -> Path | None:
        return None if mcap_dir is None else mcap_dir / f"{s}_seed{seed + i}.mcap"

    return [(base.replace(setting=s), seed + i, policy, mcap(s, i), *options) for s in settings for i in range(episodes)]


def _check_arguments(task, setting, task_id, intervene, visual, episodes, workers, ray, *, seed=0,
                     n_action_steps=None):
    """Validates run()'s choices (UsageError names the bad one); returns the task and its settings
    to run."""
    if task not in TASKS:
        names = (*TASKS, "vqa")
        raise UsageError(f"unknown task {task!r}{nearest(task, names)}; tasks: {', '.join(names)}")
    task_def = get_task(task)
    settings = _settings(task, task_def.settings, setting, task_id)
    if intervene is not None:
        from divla_drake.intervention import INTERVENTIONS

        if intervene not in INTERVENTIONS:
            raise UsageError(f"unknown --intervene {intervene!r}{nearest(intervene, INTERVENTIONS)}; "
                             f"choose {', '.join(INTERVENTIONS)}")
        if task != "sorting":
            raise UsageError(f"--intervene {intervene} swaps objects between sorting categories; "
                             f"it runs with the sorting task, not {task}")
    if visual not in VISUAL_CHOICES:
        raise UsageError(f"unknown --visual {visual!r}{nearest(visual, VISUAL_CHOICES)}; choose one of "
                         f"{', '.join(VISUAL_CHOICES)}")
    if episodes <= 0:
        raise UsageError(f"--episodes must be a positive number of episodes, got {episodes}")
    if workers <= 0:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    if seed < 0:
        raise UsageError(f"--seed must be >= 0 (episode i uses seed + i), got {seed}")
    if n_action_steps is not None and n_action_steps < 1:
        raise UsageError(f"--n-action-steps must be >= 1 (chunk rows per policy query), got {n_action_steps}")
    if ray is not False:
        from divla_drake.distributed import RayUnavailableError, import_ray

        try:
            import_ray()
        except RayUnavailableError as e:
            raise UsageError(str(e)) from None
    return task_def, settings


def _settings(task: str, all_settings: tuple, setting: str, task_id: int | None) -> tuple:
    """The settings that --setting ('all', one, or a comma-separated list) or --task-id picks."""
    if task_id is not None:
        if setting != "all":
            raise UsageError("--task-id and --setting both pick settings; pass one of them")
        if not 1 <= task_id <= len(all_settings):
            raise UsageError(f"--task-id must be 1..{len(all_settings)} for {task} "
                             f"({', '.join(f'{k + 1}={s}' for k, s in enumerate(all_settings))}), got {task_id}")
        return (all_settings[task_id - 1],)
    if setting == "all":
        return all_settings
    settings = tuple(setting.split(","))
    for s in settings:
        if s not in all_settings:
            raise UsageError(f"unknown setting {s!r}{nearest(s, all_settings)}; choose one of "
                             f"{', '.join(all_settings)} or all (or several, comma-separated)")
    if len(set(settings)) < len(settings):
        raise UsageError(f"--setting {setting!r} names a setting twice")
    return settings


def _resume(jsonl: Path, policy, jobs: list) -> tuple[list, list]:
    """--resume: the records to keep from episodes.jsonl (those without an error), and the jobs
    still to run."""
    from divla_drake.results import previous_records

    found = previous_records(jsonl, policy, {(j[0].setting, j[1]) for j in jobs})
    previous = {k: r for k, r in found.items() if r.get("error") is None}
    jobs = [j for j in jobs if (j[0].setting, j[1]) not in previous]
    if jsonl.exists() and jsonl.stat().st_size and not jsonl.read_bytes().endswith(b"\n"):
        with jsonl.open("a") as f:
            f.write("\n")  # end a half-written line, so the next record starts on its own
    return list(previous.values()), jobs


def _run_jobs(jobs: list, records: list, jsonl: Path, *, task: str, workers: int, ray, progress: bool,
              header: dict | None) -> None:
    """Runs the episodes of ``jobs`` serially, in a process pool or as Ray tasks, appending each
    record to ``records`` and to ``jsonl`` as it finishes. With a ``header`` (a manifest: a new
    run, not a resumed one) the old results in jsonl's directory are removed first, and jsonl
    starts with it."""
    from tqdm import tqdm

    previous = len(records)
    results = None
    if ray is not False and jobs:
        from divla_drake.distributed import RayStartError, ray_imap_unordered

        try:  # starts or joins Ray now, before episodes.jsonl is touched
            results = ray_imap_unordered(_ray_episode_job, jobs, on_error=failed_record,
                                         address=None if ray is True else str(ray),
                                         num_cpus=workers if workers > 1 else os.cpu_count())
        except RayStartError as e:
            raise UsageError(f"--ray: {e}") from None
    if header is not None:
        from divla_drake.results import manifest_line, remove_previous_results

        remove_previous_results(jsonl.parent)
        jsonl.write_text(manifest_line(header))
    with jsonl.open("a") as f, tqdm(
            total=len(jobs) + previous, initial=previous, desc=f"eval {task}", unit="ep",
            disable=not progress, file=sys.stderr) as bar:
        def finish(rec):
            records.append(rec)
            f.write(json.dumps(rec) + "\n")
            f.flush()
            bar.update(1)
            bar.set_postfix_str(f"{rec['setting']} seed {rec['seed']}: {rec['n_correct']}/{rec['n_objects']}")

        if results is not None:
            for rec in results:
                finish(rec)
        elif workers == 1:
            with one_thread():  # a pool worker's thread count: the same episodes serial or parallel
                for job in jobs:
                    finish(_episode_job(job))
        elif jobs:
            # A worker that dies runs its episode once more on a new one, then records it failed;
            # one stuck past the watchdog is killed (episode_pool.py).
            for rec in imap_supervised(_episode_job, jobs, workers=workers, on_error=failed_record,
                                       initializer=worker_init, hard_timeout_s=hard_timeout(jobs[0][6]),
                                       label=_job_label):
                finish(rec)


def _report(out: Path, summary: dict, meta: dict, records: list, *, title: str, record: bool,
            quiet: bool) -> None:
    """Writes summary.json and success.png; unless quiet, prints the table and what was written."""
    from divla_drake.results import format_table, plot_success, write_summary

    jsonl = out / "episodes.jsonl"
    write_summary(out / "summary.json", summary, meta)
    plot_success(out / "success.png", summary, title=title, metric=meta["metric"])
    failed = [r for r in records if r.get("error")]
    from divla_drake.results import nan_warning

    if nan_warning(summary) and not quiet:
        print(nan_warning(summary), file=sys.stderr)
    if failed and not quiet:
        # The table counts their objects as not sorted; say why, so a broken setup is not
        # mistaken for a bad policy.
        print(f"warning: {len(failed)} of {len(records)} episodes failed (\"error\" in {jsonl}); first: "
              f"{failed[0]['setting']} seed {failed[0]['seed']}: {failed[0]['error']}", file=sys.stderr)
    if not quiet:
        print(format_table(summary, title=title))
        if "intervention" in summary:
            from divla_drake.intervention import format_swaps

            print(format_swaps(summary["intervention"]))
        print(f"wrote {jsonl}, {out / 'summary.json'}, {out / 'success.png'}"
              + (f", {out / 'mcap'}/*.mcap" if record else ""))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.eval", description=__doc__.splitlines()[0])
    p.add_argument("task", help=f"task to evaluate: {', '.join(TASKS)}, or vqa (the VQA probe: "
                                "--episodes scenes per question type, --policy CKPT)")
    p.add_argument("--task-id", type=int, default=None,
                   help="run only the K-th setting (multitask: 1 intent selection, 2 pot flip, 3 lidded "
                        "box, 4 shelf plate, 5 coloured box); default: all")
    p.add_argument("--visual", default="none", help=f"visual variant: {', '.join(VISUAL_CHOICES)}")
    p.add_argument("--intervene", default=None, metavar="swap",
                   help="swap: replace the carried object by one of another category mid-transport "
                        "(sorting; paper §4.4 interpretability)")
    p.add_argument("--camera-shift", action="store_true",
                   help="move the cameras to the scenario's shifted_cameras (view-shift experiment)")
    p.add_argument("--policy", default=None,
                   help="default: the task's (the pixel DiVLA for sorting and vqa, else the expert); 'expert', "
                        "a checkpoint or pipeline directory, ws://HOST:PORT[?timeout_s=N] (`python -m "
                        "divla_drake.serve`; timeout_s per reply, default 30) or openpi://HOST:PORT[?...]")
    p.add_argument("--setting", default="all",
                   help="a setting of the task, several comma-separated (seen,mixed), or 'all'")
    p.add_argument("--episodes", type=int, default=10, help="episodes per setting")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    p.add_argument("--workers", type=int, default=1,
                   help="episodes run in this many processes (with --ray: CPUs of the local Ray "
                        "instance, where 1 means all cores)")
    p.add_argument("--ray", nargs="?", const=True, default=False, metavar="ADDRESS",
                   help="run episodes as Ray tasks: on a new local instance, or on the cluster at "
                        "ADDRESS (e.g. auto, ray://HOST:10001); needs pip install 'divla_drake[ray]'")
    p.add_argument("--resume", action="store_true",
                   help="keep the finished episodes in --out/episodes.jsonl, run only the missing or "
                        "failed ones")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the results already in --out (without it, or --resume, such an --out "
                        "is refused)")
    p.add_argument("--out", default="out/eval", help="output directory")
    p.add_argument("--record", action="store_true", help="write one MCAP file per episode")
    p.add_argument("--meshcat", action="store_true",
                   help="draw the episodes live in Meshcat (a local server; prints its URL); --workers 1")
    p.add_argument("--scenario-file", default=None, help="YAML file of named scenarios")
    p.add_argument("--scenario", default=None, help="scenario name in the file (default: the task's)")
    p.add_argument("--n-action-steps", type=int, default=None,
                   help="chunk rows executed per policy query (default: the checkpoint's)")
    p.add_argument("--episode-timeout", type=float, default=DEFAULT_EPISODE_TIMEOUT_S, metavar="S",
                   help="wall-clock seconds after which an episode is stopped and recorded with an "
                        f"error, the run going on (default {DEFAULT_EPISODE_TIMEOUT_S:g})")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.task == "vqa":  # not a manipulation task: the probe asks questions (divla_drake/vqa.py)
            from divla_drake import vqa

            vqa.run(args.policy or str(DIVLA_CHECKPOINT), episodes=args.episodes, seed=args.seed, out=args.out,
                    progress=not args.no_progress)
            return 0
        run(args.task, policy=args.policy, setting=args.setting, episodes=args.episodes, seed=args.seed,
            workers=args.workers, out=args.out, record=args.record, scenario_file=args.scenario_file,
            scenario_name=args.scenario, n_action_steps=args.n_action_steps,
            progress=not args.no_progress, ray=args.ray, resume=args.resume, visual=args.visual,
            camera_shift=args.camera_shift, task_id=args.task_id, intervene=args.intervene,
            episode_timeout=args.episode_timeout, overwrite=args.overwrite, meshcat=args.meshcat)
        if args.meshcat and sys.stdin.isatty():
            with contextlib.suppress(EOFError):  # Ctrl-D quits as Enter does
                input("Meshcat keeps the last episode (its Animations menu replays it); Enter quits. ")
    except (UsageError, ScenarioError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        from divla_drake.policies.resolve import PolicyLoadError

        if isinstance(e, PolicyLoadError):
            print(f"error: {e}", file=sys.stderr)
            return 2
        raise
    return 0


if __name__ == "__main__":
    sys.exit(main())
