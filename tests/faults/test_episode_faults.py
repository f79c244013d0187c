"""Episodes that cannot fail the run (issue #37): whatever an episode raises, a worker killed
mid-run, and an episode that hangs each end as that episode's record, and the run goes on to
write summary.json."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from divla_drake import eval as divla_eval
from divla_drake.episode_pool import EpisodeTimeout, imap_supervised, watchdog
from divla_drake.results import read_episodes

# Episodes end after 0.6 + 1 + 1 s per object of simulated time: cheap, and still a real episode.
SHORT = "sorting:\n  time_limit_base: 1.0\n  time_limit_per_object: 1.0\n"


@pytest.fixture()
def short_scenario(tmp_path):
    path = tmp_path / "short.yaml"
    path.write_text(SHORT)
    return path


class _Hold:
    """Holds the home pose; on seed `bad_seed` its infer() does `fault` instead (module level, so
    that spawned workers can unpickle it)."""

    def __init__(self, fault: str, bad_seed: int = 2):
        self.fault, self.bad_seed, self.seed = fault, bad_seed, None

    def reset(self, seed):
        self.seed = seed

    def infer(self, obs):
        if self.seed == self.bad_seed:
            if self.fault == "exit":
                raise SystemExit("Failure at multibody_plant.cc: condition 'friction >= 0' failed.")
            if self.fault == "block_alarm":  # a hang the in-process watchdog cannot interrupt
                signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGALRM])
            time.sleep(3600)
        from divla_drake.robots.rig import PandaRig

        return {"actions": np.tile(PandaRig().home_action(), (16, 1)), "reasoning": ""}

    def __str__(self):
        return f"hold-{self.fault}"


def _run(tmp_path, name, policy, short_scenario, **kw):
    args = dict(setting="seen", episodes=2, seed=1, scenario_file=short_scenario, progress=False, quiet=True)
    return divla_eval.run("sorting", policy=policy, out=tmp_path / name, **{**args, **kw})


def _jsonl(out):
    return read_episodes(out / "episodes.jsonl")


def _same(ep):
    return (ep["seed"], ep["objects"], ep["sim_time_s"], ep["error"])


@pytest.mark.slow
def test_system_exit_in_an_episode_is_its_error_record_serial_and_parallel(tmp_path, short_scenario):
    serial = _run(tmp_path, "serial", _Hold("exit"), short_scenario)
    parallel = _run(tmp_path, "parallel", _Hold("exit"), short_scenario, workers=2)
    for result, name in ((serial, "serial"), (parallel, "parallel")):
        ok, bad = result["episodes"]
        assert ok["error"] is None and ok["sim_time_s"] > 1.0
        assert bad["error"].startswith("SystemExit: Failure at multibody_plant.cc")
        assert sorted(r["seed"] for r in _jsonl(tmp_path / name)) == [1, 2]
        assert (tmp_path / name / "summary.json").exists()
    assert [_same(e) for e in parallel["episodes"]] == [_same(e) for e in serial["episodes"]]


def test_a_base_exception_of_the_episode_becomes_its_record(monkeypatch, short_scenario):
    """Without simulating: SystemExit raised before the simulation (in run_episode itself)."""
    import divla_drake.episode as episode

    def exits(*args, **kwargs):
        raise SystemExit(1)

    monkeypatch.setattr(episode, "run_episode", exits)
    from divla_drake.scenario import load_scenario

    job = (load_scenario("sorting", filename=short_scenario).replace(setting="seen"), 3, "expert", None, None,
           None, 60.0)
    rec = divla_eval._episode_job(job)
    assert rec["error"] == "SystemExit: 1" and rec["seed"] == 3
    assert rec["objects"] and all(o["outcome"] == "not_run" for o in rec["objects"])

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(episode, "run_episode", interrupted)
    with pytest.raises(KeyboardInterrupt):  # Ctrl-C still stops the run
        divla_eval._episode_job(job)


@pytest.mark.slow
def test_a_hang_ends_at_the_episode_timeout_serial_and_parallel(tmp_path, short_scenario):
    for workers in (1, 2):
        t0 = time.monotonic()
        result = _run(tmp_path, f"w{workers}", _Hold("sleep"), short_scenario, workers=workers, episode_timeout=20)
        assert time.monotonic() - t0 < 120
        ok, hung = result["episodes"]
        assert ok["error"] is None
        assert hung["error"].startswith("EpisodeTimeout: the episode ran past its wall-clock limit of 20 s")
        assert (tmp_path / f"w{workers}" / "summary.json").exists()


@pytest.mark.slow
def test_a_worker_stuck_in_native_code_is_killed_past_the_timeout(tmp_path, short_scenario):
    t0 = time.monotonic()
    result = _run(tmp_path, "stuck", _Hold("block_alarm", bad_seed=1), short_scenario, workers=2, episodes=1,
                  episode_timeout=3)
    assert time.monotonic() - t0 < 120
    (rec,) = result["episodes"]
    hard = divla_eval.hard_timeout(3)
    assert rec["error"] == f"EpisodeTimeout: no result after {hard:g} s; its worker process was killed"
    assert (tmp_path / "stuck" / "summary.json").exists()


def _workers(pid):
    """The spawned worker processes of `pid` (not multiprocessing's resource tracker)."""
    import psutil

    return [c for c in psutil.Process(pid).children() if "spawn_main" in " ".join(c.cmdline())]


@pytest.mark.slow
def test_a_killed_worker_loses_no_episode(tmp_path, short_scenario):
    pytest.importorskip("psutil")
    out = tmp_path / "eval"
    cmd = [sys.executable, "-m", "divla_drake.eval", "sorting", "--policy", "expert", "--setting", "seen",
           "--episodes", "6", "--seed", "1", "--workers", "2", "--scenario-file", str(short_scenario),
           "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        # Once the first episode is written both workers are busy with the five left.
        while not ((out / "episodes.jsonl").exists() and _jsonl(out)):
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        victim = _workers(proc.pid)[0]
        os.kill(victim.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    assert "warning: a worker process died (killed by SIGKILL: e.g. the out-of-memory killer) running seen seed" in stderr
    assert "Traceback" not in stderr
    records = _jsonl(out)
    assert sorted(r["seed"] for r in records) == [1, 2, 3, 4, 5, 6]  # rerun once: nothing lost
    assert all(r["error"] is None for r in records)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rows"][0]["episodes"] == 6


# The pool alone, with toy jobs (fast): a death is retried once, then recorded; a stuck worker is
# killed; results come as each finishes.
def _square_or_die(job):
    if job < 0:
        os.kill(os.getpid(), signal.SIGKILL)
    if job == 0:
        signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGALRM])
        time.sleep(3600)
    return job * job


def test_the_pool_records_a_job_whose_worker_dies_twice_and_kills_a_stuck_one(capsys):
    results = list(imap_supervised(_square_or_die, [2, -1, 3, 0, 4], workers=2, hard_timeout_s=5,
                                   on_error=lambda job, msg: (job, msg), label=lambda job: f"job {job}"))
    assert sorted(r for r in results if isinstance(r, int)) == [4, 9, 16]
    errors = dict(r for r in results if isinstance(r, tuple))
    assert errors == {-1: "WorkerDied: the worker process running this episode died twice (killed by SIGKILL: "
                          "e.g. the out-of-memory killer)",
                      0: "EpisodeTimeout: no result after 5 s; its worker process was killed"}
    err = capsys.readouterr().err
    assert err.count("warning: a worker process died") == 1 and "running job -1; running it once more" in err


def _pid(job):
    return job, os.getpid()


def test_the_pool_replaces_a_worker_after_recycle_after_jobs():
    """pydrake leaks each episode's diagram (episode_pool's docstring): a worker runs at most
    recycle_after jobs, then a fresh process takes over; no job is lost or run twice."""
    results = list(imap_supervised(_pid, list(range(7)), workers=2, recycle_after=2, on_error=lambda j, m: m))
    assert sorted(job for job, _ in results) == list(range(7))
    per_pid = {}
    for _, pid in results:
        per_pid[pid] = per_pid.get(pid, 0) + 1
    assert max(per_pid.values()) <= 2 and len(per_pid) >= 4


def _fails_to_load():
    raise ImportError("No module named 'notebook_policy'")


class _LoadsNowhere:
    """Pickles, but does not unpickle in a worker (like a class defined in a notebook)."""

    def __reduce__(self):
        return (_fails_to_load, ())


def _raise_or_square(job):
    if job == 5:
        raise ValueError("five")
    return 4 if isinstance(job, _LoadsNowhere) else job * job


def test_a_job_that_does_not_unpickle_or_raises_is_its_error_and_the_worker_goes_on():
    results = list(imap_supervised(_raise_or_square, [_LoadsNowhere(), 5, 3], workers=1,
                                   on_error=lambda job, msg: msg))
    assert results == ["the worker process could not unpickle its job (ImportError: No module named "
                       "'notebook_policy')", "ValueError: five", 9]


def test_the_watchdog_interrupts_python_code_and_is_disarmed_after():
    before = signal.getsignal(signal.SIGALRM)
    t0 = time.monotonic()
    with pytest.raises(EpisodeTimeout, match="wall-clock limit of 0.2 s"), watchdog(0.2):
        time.sleep(5)
    assert time.monotonic() - t0 < 2
    with watchdog(0.2):
        pass
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)  # no alarm left behind
    assert signal.getsignal(signal.SIGALRM) == before


@pytest.mark.parametrize("value", ["0", "-5", "nan", "inf"])
def test_a_bad_episode_timeout_is_one_line_and_exit_2(value, tmp_path):
    out = tmp_path / "eval"
    out.mkdir()
    jsonl = out / "episodes.jsonl"
    jsonl.write_text('{"seed": 0, "setting": "seen"}\n')
    before = hashlib.sha256(jsonl.read_bytes()).hexdigest()
    proc = subprocess.run([sys.executable, "-m", "divla_drake.eval", "sorting", "--policy", "expert",
                           "--episode-timeout", value, "--out", str(out), "--no-progress"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"error: --episode-timeout must be a positive number of seconds, got {float(value)}"
    assert hashlib.sha256(jsonl.read_bytes()).hexdigest() == before
    assert sorted(p.name for p in out.iterdir()) == ["episodes.jsonl"]


def test_help_documents_the_episode_timeout():
    text = divla_eval.build_parser().format_help()
    assert "--episode-timeout S" in text and "default 1800" in " ".join(text.split())


@pytest.mark.slow
def test_with_ray_a_system_exit_and_a_hang_are_error_records(tmp_path, short_scenario):
    ray = pytest.importorskip("ray", reason="Ray is an optional extra: pip install 'divla_drake[ray]'")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=100 * 2**20)
    # The policies defined in this (non-importable) test module travel by value to the workers.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    try:
        exits = _run(tmp_path, "exit", _Hold("exit"), short_scenario, ray=True)
        # 60 s: the good episode (and a Ray worker's start) must fit in it on a loaded 2-core machine
        # (30 s was too short for it beside two trainings and two evaluations: 35 min CI rehearsal).
        hangs = _run(tmp_path, "hang", _Hold("sleep"), short_scenario, ray=True, episode_timeout=60)
    finally:
        ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
        ray.shutdown()
    for result, error in ((exits, "SystemExit: Failure at"), (hangs, "EpisodeTimeout: the episode ran past")):
        ok, bad = result["episodes"]
        assert ok["error"] is None and bad["error"].startswith(error)
    assert (tmp_path / "hang" / "summary.json").exists()


# -- collect: the same supervised pool and watchdog ----------------------------------------------------
def _collect_job(tmp_path, scenario_file, timeout_s=60.0):
    from divla_drake.scenario import load_scenario

    scenario = load_scenario("sorting", filename=scenario_file).replace(setting="seen")
    return (scenario, 100_001, tmp_path, "seen_seed100001.mcap", None, (1.0, 10.0), timeout_s)


def test_collect_a_system_exit_is_the_index_lines_error_and_its_part_file_goes(monkeypatch, tmp_path, short_scenario):
    import divla_drake.episode as episode
    from divla_drake import collect

    def exits(scenario, seed, policy, *, record_path, **kwargs):
        record_path.write_bytes(b"half an mcap")
        raise SystemExit("Failure at multibody_plant.cc: condition 'friction >= 0' failed.")

    monkeypatch.setattr(episode, "run_episode", exits)
    entry = collect._collect_job(_collect_job(tmp_path, short_scenario))
    assert entry["error"].startswith("SystemExit: Failure at multibody_plant.cc") and entry["file"] is None
    assert entry["ok"] is False and not list(tmp_path.glob("*.part"))


def test_collect_a_hang_ends_at_its_episode_timeout(monkeypatch, tmp_path, short_scenario):
    import divla_drake.episode as episode
    from divla_drake import collect

    monkeypatch.setattr(episode, "run_episode", lambda *a, **k: time.sleep(60))
    t0 = time.monotonic()
    entry = collect._collect_job(_collect_job(tmp_path, short_scenario, timeout_s=0.5))
    assert time.monotonic() - t0 < 10
    assert entry["error"].startswith("EpisodeTimeout: the episode ran past its wall-clock limit of 0.5 s")


def test_collect_a_lost_episode_is_indexed_as_failed_and_runs_again_next_time(tmp_path, short_scenario):
    from divla_drake import collect

    job = _collect_job(tmp_path, short_scenario)
    (tmp_path / "seen_seed100001.mcap.part").write_bytes(b"cut by a kill")
    entry = collect.failed_entry(job, "WorkerDied: the worker process running this episode died twice")
    assert entry["file"] is None and entry["ok"] is False and entry["seed"] == 100_001
    assert not (tmp_path / "seen_seed100001.mcap.part").exists()


@pytest.mark.parametrize("value", ["0", "-5", "nan", "inf"])
def test_collect_bad_episode_timeout_is_one_line_and_exit_2(value, tmp_path):
    out = tmp_path / "data"
    out.mkdir()
    index = out / "index.jsonl"
    index.write_text('{"file": null, "seed": 100000, "setting": "seen", "ok": false}\n')
    before = hashlib.sha256(index.read_bytes()).hexdigest()
    proc = subprocess.run([sys.executable, "-m", "divla_drake.collect", "sorting", "--episode-timeout", value,
                           "--out", str(out), "--no-progress"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip() == f"error: --episode-timeout must be a positive number of seconds, got {float(value)}"
    assert hashlib.sha256(index.read_bytes()).hexdigest() == before


@pytest.mark.slow
def test_collect_a_killed_worker_loses_no_episode(tmp_path, short_scenario):
    pytest.importorskip("psutil")
    out = tmp_path / "data"
    cmd = [sys.executable, "-m", "divla_drake.collect", "sorting", "--settings", "seen", "--episodes", "5",
           "--workers", "2", "--scenario-file", str(short_scenario), "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while not ((out / "index.jsonl").exists() and (out / "index.jsonl").read_text().strip()):
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        os.kill(_workers(proc.pid)[0].pid, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        proc.kill()
    assert proc.returncode == 0 and "Traceback" not in stderr, stderr[-3000:]
    assert "warning: a worker process died (killed by SIGKILL" in stderr
    entries = [json.loads(line) for line in (out / "index.jsonl").read_text().splitlines()]
    assert sorted(e["seed"] for e in entries) == list(range(100_000, 100_005))
    assert all(e["error"] is None and (out / e["file"]).is_file() for e in entries)
    assert not list(out.glob("*.part"))


# -- --ray: a worker that dies ---------------------------------------------------------------------------
class _DiesOnce:
    """Kills its own process at seed `bad_seed`: every time, or (with a marker file) only the first."""

    def __init__(self, bad_seed: int, marker=None):
        self.bad_seed, self.marker, self.seed = bad_seed, marker, None

    def reset(self, seed):
        self.seed = seed

    def infer(self, obs):
        if self.seed == self.bad_seed and not (self.marker is not None and self.marker.exists()):
            if self.marker is not None:
                self.marker.write_text("died once")
            os.kill(os.getpid(), signal.SIGKILL)
        from divla_drake.robots.rig import PandaRig

        return {"actions": np.tile(PandaRig().home_action(), (16, 1)), "reasoning": ""}

    def __str__(self):
        return "dies"


@pytest.mark.slow
def test_with_ray_a_dead_worker_is_retried_once_then_recorded_and_the_run_finishes(tmp_path, short_scenario):
    ray = pytest.importorskip("ray", reason="Ray is an optional extra: pip install 'divla_drake[ray]'")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=100 * 2**20)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    try:
        always = _run(tmp_path, "always", _DiesOnce(2), short_scenario, ray=True)
        once = _run(tmp_path, "once", _DiesOnce(1, tmp_path / "marker"), short_scenario, ray=True)
    finally:
        ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
        ray.shutdown()
    ok, dead = always["episodes"]
    assert ok["error"] is None and dead["seed"] == 2
    assert dead["error"].startswith(("WorkerCrashedError", "ActorDiedError", "RayTaskError", "NodeDiedError"))
    assert all(o["outcome"] == "not_run" for o in dead["objects"])
    assert json.loads((tmp_path / "always" / "summary.json").read_text())["rows"][0]["failed_episodes"] == 1
    assert (tmp_path / "marker").exists()  # seed 1's worker died once ...
    assert all(e["error"] is None for e in once["episodes"])  # ... and its rerun finished it
    assert sorted(r["seed"] for r in _jsonl(tmp_path / "once")) == [1, 2]


@pytest.mark.slow
def test_a_checkpoint_that_outputs_only_nan_is_visibly_broken(tmp_path, short_scenario):
    """Issue #37: such a checkpoint exited 0 and looked like a bad policy; its NaN actions (held at
    the last finite command, never sent to the robot) now show in the table, summary.json and a
    warning."""
    import torch

    from divla_drake.models.divla.checkpoint import save_checkpoint
    from divla_drake.models.divla.testing import make_untrained_model

    model = make_untrained_model("tiny", ["Sort all items into corresponding areas", "grabbing the red toy car"])
    with torch.no_grad():
        for p in model.parameters():
            if p.is_floating_point():
                p.fill_(float("nan"))
    ckpt = save_checkpoint(model, tmp_path / "nan_ckpt", metadata={"untrained": True})
    out = tmp_path / "eval"
    proc = subprocess.run([sys.executable, "-m", "divla_drake.eval", "sorting", "--policy", str(ckpt),
                           "--setting", "seen", "--episodes", "1", "--seed", "1", "--scenario-file",
                           str(short_scenario), "--out", str(out), "--no-progress"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    (rec,) = _jsonl(out)
    assert rec["nan_actions"] > 0 and rec["error"] is None
    row = json.loads((out / "summary.json").read_text())["rows"][0]
    assert row["nan_episodes"] == 1 and row["nan_actions"] == rec["nan_actions"]
    assert "warning: the policy emitted NaN actions in 1 of 1 episodes" in proc.stderr
    assert "check its checkpoint" in proc.stderr
    line = proc.stdout.splitlines()[3]
    assert line.split()[-6:-4] == ["1", str(rec["nan_actions"])]
