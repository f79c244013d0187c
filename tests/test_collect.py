"""Expert data collection: a real one-object episode, its index line, resumability, bad input."""

import json

import pytest

from divla_drake import collect
from divla_drake.data.index import read_index
from divla_drake.scenario import SortingScenario
from divla_drake.sorting_scene import sample_layout

# A training seed whose "seen" layout holds a single object (a red toy car): a ~10 s episode.
ONE_OBJECT_SEED = 100_001


@pytest.fixture(scope="module")
def expert_dir(tmp_path_factory):
    # Shared by test_collect/test_dataset/test_train through the session's base temp directory;
    # collect is resumable, so whichever module runs first records the episode, once.
    assert len(sample_layout(SortingScenario(setting="seen"), ONE_OBJECT_SEED).objects) == 1
    out = tmp_path_factory.getbasetemp() / "expert_seen_one_object"
    summary = collect.run("sorting", episodes=1, settings="seen", seed=ONE_OBJECT_SEED, out=out,
                          progress=False, quiet=True)
    assert summary["ok"] == 1 and summary["failed"] == 0
    return out


@pytest.mark.slow
def test_index_line_and_resume_skips_finished(expert_dir):
    lines = (expert_dir / "index.jsonl").read_text().splitlines()
    assert len(lines) == 1
    entry = json.loads(lines[0])
    assert entry["file"] == f"seen_seed{ONE_OBJECT_SEED}.mcap" and (expert_dir / entry["file"]).is_file()
    assert entry["seed"] == ONE_OBJECT_SEED and entry["setting"] == "seen" and entry["ok"] is True
    assert entry["task"] == "sorting" and entry["scenario"] == "sorting" and "scenario_file" not in entry
    assert entry["n_objects"] == entry["n_correct"] == 1 and entry["error"] is None
    assert [o["name"] for o in entry["objects"]] == ["red_toy_car"]
    assert entry["outcomes"] == {"red_toy_car_0": "correct"}
    assert 1.0 < entry["sim_time"] < SortingScenario().time_limit(1)
    assert not list(expert_dir.glob("*.part"))
    mtime = (expert_dir / entry["file"]).stat().st_mtime_ns

    again = collect.run("sorting", episodes=1, settings="seen", seed=ONE_OBJECT_SEED, out=expert_dir,
                        progress=False, quiet=True)
    assert again["skipped"] == 1 and again["ran"] == 0 and again["ok"] == 1
    assert len((expert_dir / "index.jsonl").read_text().splitlines()) == 1
    assert (expert_dir / entry["file"]).stat().st_mtime_ns == mtime


def test_ok_needs_every_object_correct_and_no_error():
    rec = {"seed": 5, "setting": "seen", "n_objects": 2, "n_correct": 2, "sim_time_s": 9.0,
           "wall_time_s": 1.0, "error": None,
           "objects": [{"name": n, "body": f"{n}_{i}", "category": "toy_car", "outcome": "correct"}
                       for i, n in enumerate(["red_toy_car", "blue_toy_car"])]}
    assert collect._index_entry(rec, "f.mcap")["ok"] is True
    assert collect._index_entry({**rec, "n_correct": 1}, "f.mcap")["ok"] is False
    assert collect._index_entry({**rec, "error": "RuntimeError: x"}, "f.mcap")["ok"] is False
    # An episode that moved an object it should have left alone is no demonstration either.
    assert collect._index_entry({**rec, "success": False}, "f.mcap")["ok"] is False


def test_read_index_last_line_wins_and_ignores_a_torn_line(tmp_path):
    lines = [{"file": "a.mcap", "seed": 1, "setting": "seen", "ok": False},
             {"file": "a.mcap", "seed": 1, "setting": "seen", "ok": True}]
    (tmp_path / "index.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + '\n{"file": "b')
    entries = read_index(tmp_path)
    assert list(entries) == [("seen", 1)] and entries[("seen", 1)]["ok"] is True


def test_default_seed_is_disjoint_from_evaluation():
    assert collect.DEFAULT_SEED >= 100_000  # eval: 0..999 (expert check), 1000+ (held-out models)
    assert collect.RECOVERY_SEED >= collect.DEFAULT_SEED + 100_000  # apart from the demonstrations too
    assert collect.build_parser().parse_args(["sorting"]).seed is None  # run() picks by kind


def test_handover_is_seeded_and_inside_its_window():
    times = [collect.handover_time(s, (1.0, 10.0)) for s in range(200)]
    assert times == [collect.handover_time(s, (1.0, 10.0)) for s in range(200)]
    assert 1.0 <= min(times) < 2.0 and 9.0 < max(times) <= 10.0
    assert collect.handover_time(7, (2.5, 2.5)) == 2.5
    assert collect.parse_handover("1,10") == (1.0, 10.0)
    for bad in ("1", "a,b", "5,1", "-1,2"):
        with pytest.raises(collect.UsageError, match="--handover"):
            collect.parse_handover(bad)


def test_recovery_refuses_a_missing_checkpoint_and_seeds_of_demonstrations(tmp_path):
    with pytest.raises(collect.UsageError, match="not a checkpoint directory"):
        collect.run("sorting", episodes=1, settings="seen", recovery_from=tmp_path / "nope", out=tmp_path,
                    progress=False, quiet=True)
    entry = {"file": "seen_seed5.mcap", "seed": 5, "setting": "seen", "ok": True}
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "index.jsonl").write_text(json.dumps(entry) + "\n")
    (tmp_path / "ckpt").mkdir()
    with pytest.raises(collect.UsageError, match="already lists seen seed 5 as an 'expert' episode"):
        collect.run("sorting", episodes=1, settings="seen", seed=5, recovery_from=tmp_path / "ckpt",
                    out=tmp_path / "out", progress=False, quiet=True)


@pytest.mark.parametrize("origin, field", [
    ({"task": "bussing", "scenario": "bussing"}, "task 'bussing', not 'sorting'"),
    ({"task": "sorting", "scenario": "sorting_variety"}, "scenario 'sorting_variety', not 'sorting'"),
    ({"task": "sorting", "scenario": "sorting", "scenario_file": "/x/mine.yaml"}, "scenario_file '/x/mine.yaml'"),
])
def test_an_episode_another_task_or_scenario_wrote_is_refused_not_counted_as_done(tmp_path, origin, field):
    """Issue #39: `collect bussing`, then `collect sorting` into the same --out counted the bussing
    episode of that seed as sorting's. Index lines now say what made them."""
    (tmp_path / "seen_seed5.mcap").write_bytes(b"not read")
    entry = {"file": "seen_seed5.mcap", "seed": 5, "setting": "seen", "ok": True, **origin}
    (tmp_path / "index.jsonl").write_text(json.dumps(entry) + "\n")
    with pytest.raises(collect.UsageError, match=f"already lists seen seed 5 from {field}.*another --out"):
        collect.run("sorting", episodes=1, settings="seen", seed=5, out=tmp_path, progress=False, quiet=True)
    legacy = {k: v for k, v in entry.items() if k not in origin}  # lines written before the fields: as they are
    (tmp_path / "index.jsonl").write_text(json.dumps(legacy) + "\n")
    assert collect.run("sorting", episodes=1, settings="seen", seed=5, out=tmp_path, progress=False,
                       quiet=True)["skipped"] == 1


@pytest.mark.parametrize("argv, message", [
    (["sortin"], "did you mean 'sorting'"),
    (["bin_picking"], "zero-shot evaluation"),
    (["sorting", "--episodes", "paper"], "no demonstration counts"),
    (["multitask", "--settings", "flip_pott"], "did you mean 'flip_pot'"),
    (["sorting", "--settings", "mixed"], "held out for evaluation"),
    (["sorting", "--settings", "seen,cluttered_mixed"], "held out for evaluation"),
    (["sorting", "--settings", "clutered_seen"], "did you mean 'cluttered_seen'"),
    (["sorting", "--episodes", "0"], "--episodes must be a positive"),
    (["sorting", "--workers", "0"], "--workers must be >= 1"),
    (["sorting", "--out", "/proc/no_such_dir/out"], "cannot be written"),
    (["sorting", "--recovery-from", "/no/such/ckpt"], "not a checkpoint directory"),
    (["sorting", "--handover", "9,1"], "--handover LO,HI needs"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys, tmp_path):
    if "--out" not in argv:
        argv = argv + ["--out", str(tmp_path)]
    assert collect.main(argv + ["--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert not (tmp_path / "index.jsonl").exists()


@pytest.mark.slow
def test_corrective_demonstration_lists_its_error_ticks_and_the_dataset_skips_them(tmp_path):
    from divla_drake.data.dataset import EpisodeDataset

    summary = collect.run("sorting", episodes=1, settings="seen", seed=ONE_OBJECT_SEED, out=tmp_path,
                          scenario_name="sorting_variety_corrective", progress=False, quiet=True)
    assert summary["ok"] == 1, (tmp_path / "index.jsonl").read_text()
    entry = json.loads((tmp_path / "index.jsonl").read_text())
    runs = entry["unlabelled_s"]  # one object: one erroneous approach, from the first tick on
    assert len(runs) == 1 and runs[0][0] == pytest.approx(SortingScenario().settle_time, abs=0.11)
    assert 1.0 < runs[0][1] - runs[0][0] < 4.0
    data = EpisodeDataset(tmp_path, image_size=32, cache="none", progress=False)
    ep = data.episodes[0]
    t = ep["t"][data.samples[:, 1]]
    assert not ((t >= runs[0][0] - 1e-6) & (t <= runs[0][1] + 1e-6)).any()
    n_error = int(((ep["t"] >= runs[0][0] - 1e-6) & (ep["t"] <= runs[0][1] + 1e-6)).sum())
    assert n_error == round((runs[0][1] - runs[0][0]) * 10) + 1
    assert len(data) == len(ep["t"]) - ep["start"] - n_error
