"""Scale-out and resumption: Ray tasks reproduce serial episodes, lost tasks and --resume."""

import importlib.util
import json
import os
import sys

import pytest

from divla_drake import eval as divla_eval
from divla_drake.distributed import ray_imap_unordered
from divla_drake.results import manifest_line, read_episodes, run_manifest
from divla_drake.scenario import load_scenario

needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                               reason="Ray is an optional extra: pip install 'divla_drake[ray]'")
# Episodes end after 0.6 + 1 + 1 s per object of simulated time, sorted or not: cheap, and still
# a grasp attempt whose objects, reasoning trace and end time must match exactly.
SHORT = "sorting:\n  time_limit_base: 1.0\n  time_limit_per_object: 1.0\n"


def _key(ep):
    return (ep["setting"], ep["seed"], ep["objects"], ep["reasoning_trace"], ep["sim_time_s"], ep["error"])


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance for the module (starting one costs seconds); always shut down."""
    ray = pytest.importorskip("ray", reason="Ray is an optional extra: pip install 'divla_drake[ray]'")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=100 * 2**20)
    # Tasks defined in this (non-importable) test module travel by value to the workers.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield ray
    ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    ray.shutdown()


@pytest.fixture()
def short_scenario(tmp_path):
    path = tmp_path / "short.yaml"
    path.write_text(SHORT)
    return path


def _square_or_die(job):
    if job == 2:
        os._exit(1)  # the worker process dies, as on a lost node
    return job * job


@pytest.mark.slow
@needs_ray
def test_tasks_go_out_in_a_window_the_size_of_the_cluster(local_ray, monkeypatch):
    import divla_drake.distributed as distributed

    sizes = []
    wait = local_ray.wait
    monkeypatch.setattr(local_ray, "wait", lambda refs, **kw: sizes.append(len(refs)) or wait(refs, **kw))
    monkeypatch.setattr(distributed, "IN_FLIGHT_PER_CPU", 1)  # 2 CPUs: at most 2 tasks out at a time
    results = list(ray_imap_unordered(_square_or_die, [1, 3, 4, 5, 6, 7, 8], on_error=lambda job, msg: msg))
    assert sorted(results) == [1, 9, 16, 25, 36, 49, 64]
    assert max(sizes) == 2 and len(sizes) == 7


@pytest.mark.slow
@needs_ray
def test_lost_worker_loses_only_its_own_task(local_ray):
    results = list(ray_imap_unordered(_square_or_die, [1, 2, 3], on_error=lambda job, msg: (job, msg)))
    assert sorted(r for r in results if isinstance(r, int)) == [1, 9]
    (failed,) = [r for r in results if isinstance(r, tuple)]
    assert failed[0] == 2 and failed[1].startswith(("WorkerCrashedError", "RayTaskError", "ActorDiedError"))
    assert local_ray.is_initialized()  # an instance the caller started is left running


@pytest.mark.slow
@needs_ray
def test_ray_eval_matches_serial(local_ray, tmp_path, short_scenario):
    kw = dict(policy="expert", setting="seen", episodes=2, seed=1, scenario_file=short_scenario, progress=False, quiet=True)
    serial = divla_eval.run("sorting", out=tmp_path / "serial", **kw)
    on_ray = divla_eval.run("sorting", out=tmp_path / "ray", ray=True, **kw)
    assert [_key(e) for e in on_ray["episodes"]] == [_key(e) for e in serial["episodes"]]
    assert any(e["reasoning_trace"] for e in serial["episodes"])  # the comparison saw the expert act
    assert sorted(r["seed"] for r in read_episodes(tmp_path / "ray" / "episodes.jsonl")) == [1, 2]


def _record(seed, *, error=None, wall=123.0):
    return {"seed": seed, "setting": "seen", "policy": "expert", "n_objects": 1, "n_correct": 1,
            "objects": [{"name": "x", "body": "x_0", "category": "toy_car", "split": "seen",
                         "outcome": "correct"}], "reasoning_trace": [], "sim_time_s": 9.0,
            "wall_time_s": wall, "policy_queries": 0, "nan_actions": 0, "clipped_actions": 0, "error": error}


def _header(scenario_file=None, policy="expert") -> str:
    """The manifest line that `eval sorting --policy POLICY` with this scenario file writes."""
    return manifest_line(run_manifest(task="sorting", scenario=load_scenario("sorting", filename=scenario_file),
                                      policy=policy, visual="none", camera_shift=False, intervene=None,
                                      n_action_steps=None, episode_timeout_s=divla_eval.DEFAULT_EPISODE_TIMEOUT_S))


@pytest.mark.slow
def test_resume_runs_only_missing_and_failed_episodes(tmp_path, short_scenario):
    out = tmp_path / "eval"
    out.mkdir()
    jsonl = out / "episodes.jsonl"
    kept, failed = _record(1), _record(2, error="RemotePolicyError: gone")
    # ...and the half-written line a killed run leaves behind.
    jsonl.write_text(_header(short_scenario) + json.dumps(kept) + "\n" + json.dumps(failed) + "\n" + '{"seed": 3, "sett')
    result = divla_eval.run("sorting", policy="expert", setting="seen", episodes=2, seed=1, out=out, resume=True,
                            scenario_file=short_scenario, progress=False, quiet=True)
    first, second = result["episodes"]
    assert first == kept  # not rerun
    assert second["seed"] == 2 and second["error"] is None and second["wall_time_s"] != 123.0
    assert result["resumed_episodes"] == 1
    records = read_episodes(jsonl)
    assert [(r["seed"], r["error"] is None) for r in records] == [(1, True), (2, False), (2, True)]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rows"][0]["episodes"] == 2 and summary["rows"][0]["failed_episodes"] == 0

    # Everything present: nothing runs, and the summary still covers both episodes.
    again = divla_eval.run("sorting", policy="expert", setting="seen", episodes=2, seed=1, out=out, resume=True,
                           scenario_file=short_scenario, progress=False, quiet=True)
    assert [e["seed"] for e in again["episodes"]] == [1, 2] and again["resumed_episodes"] == 2
    assert len(jsonl.read_text().splitlines()) == 5  # the manifest, 2 records, the cut line, 1 rerun


def test_resume_with_another_policy_is_exit_2(tmp_path, capsys):
    (tmp_path / "episodes.jsonl").write_text(_header(policy="/some/checkpoint")
                                             + json.dumps({**_record(0), "policy": "/some/checkpoint"}) + "\n")
    argv = ["sorting", "--policy", "expert", "--setting", "seen", "--episodes", "1", "--resume", "--out", str(tmp_path), "--no-progress"]
    assert divla_eval.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "policy was '/some/checkpoint', now 'expert'" in err


def test_ray_not_installed_is_exit_2(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    assert divla_eval.main(["sorting", "--ray", "--out", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install 'divla_drake[ray]'" in err
    assert not (tmp_path / "episodes.jsonl").exists()  # failed before touching --out
