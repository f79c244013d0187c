"""The benchmark suite in --quick mode: every figure runs, prints its table and writes its JSON."""

import json
import time

import pytest

from divla_drake.bench import cli as bench
from divla_drake.bench import shipped
from divla_drake.eval import DIVLA_CHECKPOINT as DEFAULT


def _run(argv, tmp_path, capsys):
    path = tmp_path / "bench.json"
    assert bench.main(argv + ["--quick", "--no-progress", "--json", str(path)]) == 0
    return json.loads(path.read_text()), capsys.readouterr().out


@pytest.mark.slow
def test_sim_reports_rtf_and_overhead_against_bare_drake(tmp_path, capsys):
    data, out = _run(["sim"], tmp_path, capsys)
    rows = data["rows"]
    assert [r["scene"] for r in rows] == ["no cameras", "3 cameras @ 10 Hz"]
    for r in rows:
        assert r["bare_rtf"] > 0 and r["replay_rtf"] > 0 and r["project_rtf"] > 0
        # The overhead is the same run's project wall time over bare Drake's replay, not a mix of runs.
        assert r["overhead"] == pytest.approx(r["project_wall_s"][0] / r["replay_wall_s"][0])
        assert r["overhead_vs_still"] == pytest.approx(r["project_wall_s"][0] / r["bare_wall_s"][0])
    assert "overhead" in out and "replay RTF" in out and data["machine"]["cores"] >= 1


@pytest.mark.slow
def test_the_bare_replay_moves_the_plant_exactly_as_the_project_run():
    """The overhead's denominator: bare Drake driven by the recorded desired states gives the same
    plant trajectory bit for bit, so the time difference is the project's own systems."""
    import argparse

    import numpy as np
    from pydrake.systems.analysis import Simulator

    from divla_drake.bench import simulation

    scenario, layout = simulation._scene(argparse.Namespace(scene_seed=0))
    commands = simulation._record_commands(scenario, layout, 1.0)
    assert commands[1].shape == (len(commands[0]), 18) and np.ptp(commands[1][:, :7], axis=0).max() > 0.05

    def positions(build, **kw):
        diagram, initialize = build(scenario, layout, cameras=False, **kw)
        sim = Simulator(diagram)
        initialize(sim.get_mutable_context())
        sim.Initialize()
        sim.AdvanceTo(1.0)
        plant = next(s for s in diagram.GetSystems() if type(s).__name__.startswith("MultibodyPlant"))
        return plant.GetPositions(plant.GetMyContextFromRoot(sim.get_context()))

    np.testing.assert_array_equal(positions(simulation._bare_diagram, commands=commands),
                                  positions(simulation._project_diagram))


def test_render_reports_each_camera_and_the_tick(tmp_path, capsys):
    data, out = _run(["render", "--frames", "3"], tmp_path, capsys)
    cams, tick = data["rows"][:-1], data["rows"][-1]
    assert [r["camera"] for r in cams] == ["front", "side", "wrist"]
    assert all(r["frames"] == 3 and r["median_ms"] > 0 for r in cams)
    assert tick["median_ms"] >= max(r["median_ms"] for r in cams)
    # Side by side: Drake's own parts and the merged camera meshes, in the same run.
    for r in data["rows"]:
        assert r["parts_ms"] > 0 and r["merged_cpu_ms"] > 0 and r["median_ms"] == r["merged_ms"]
        assert r["speedup"] == pytest.approx(r["parts_ms"] / r["merged_ms"])
    assert data["first_frame_ms"] > 0 and "one tick" in out and "parts ms" in out


@pytest.mark.slow
def test_policy_quick(tmp_path, capsys):
    data, out = _run(["policy", "--queries", "1", "--warmup", "0", "--policy", str(DEFAULT)], tmp_path, capsys)
    assert {r["mode"] for r in data["rows"]} >= {"no reasoning", "cached reasoning"}
    assert all(r["median_ms"] > 0 and r["n"] == 1 for r in data["rows"])
    # The shipped default by stage: it sees, reasons and denoises (10 DDIM steps), inside one query.
    (row,) = data["policies"]
    assert row["policy"] == "divla_tiny" and row["kind"] == "PixelPolicy" and row["n"] == 1
    assert row["vision_ms"] > 0 and row["reasoning_ms"] > 0 and row["denoising_ms"] > 0
    assert row["denoise_step_ms"] == pytest.approx(row["denoising_ms"] / 10)
    assert row["vision_ms"] + row["reasoning_ms"] + row["denoising_ms"] <= row["median_ms"]
    assert row["actions_per_s"] == pytest.approx(8 / (row["median_ms"] / 1e3))
    assert "trained policies" in out and "divla_tiny" in out


def test_stage_times_are_exclusive_of_the_stages_called_inside():
    stages = shipped._Stages()

    def inner():
        time.sleep(0.02)

    wrapped_inner = stages.wrap("vision", inner)

    def outer():
        wrapped_inner()
        time.sleep(0.01)

    stages.wrap("reasoning", outer)()
    assert 0.02 <= stages.seconds["vision"] < 0.2
    assert 0.01 <= stages.seconds["reasoning"] < stages.seconds["vision"]  # the inner 20 ms is not counted twice


def test_an_unloadable_policy_spec_is_exit_2(tmp_path, capsys):
    assert bench.main(["policy", "--quick", "--no-progress", "--policy", "expert"]) == 2
    assert "bench times a trained policy" in capsys.readouterr().err


@pytest.mark.slow
def test_decoder_times_both_denoisers_in_one_run(tmp_path, capsys):
    data, out = _run(["decoder", "--batch-size", "8"], tmp_path, capsys)
    rows = {r["denoiser"]: r for r in data["rows"]}
    assert set(rows) == {"unet", "mlp"}
    for r in rows.values():
        assert r["batch_size"] == 8 and r["train_step_ms"] > 0 and r["ddim_ms"] > 0 and r["params"] > 0
        assert r["train_speedup"] == pytest.approx(rows["unet"]["train_step_ms"] / r["train_step_ms"])
    assert rows["unet"]["train_speedup"] == pytest.approx(1.0) and "train speed-up" in out


@pytest.mark.slow
@pytest.mark.parametrize("name", ["eval", "collect"])
def test_throughput_serial_and_two_workers(name, tmp_path, capsys):
    data, out = _run([name, "--episodes", "1"], tmp_path, capsys)
    assert [r["workers"] for r in data["rows"]] == [1, 2]
    assert all(r["episodes_per_min"] > 0 and r["episodes"] == 1 for r in data["rows"])
    if name == "collect":
        assert all(r["mib_per_episode"] > 0 for r in data["rows"]) and "MiB/ep" in out
    assert "episodes/min" in out


def test_all_runs_every_benchmark_with_every_option(monkeypatch, tmp_path, capsys):
    calls = []
    for name in ("sim", "render", "policy", "decoder", "eval", "collect", "contact", "scaling"):
        b = bench.BENCHMARKS[name]

        def fake(args, name=name):
            calls.append(name)
            return {"benchmark": name, "args": [args.episodes, args.frames, args.queries, args.batch_size]}

        monkeypatch.setitem(bench.BENCHMARKS, name, bench.Benchmark(b.help, b.configure, fake))
    data, _ = _run(["all", "--episodes", "2", "--frames", "4", "--queries", "5", "--batch-size", "6"],
                   tmp_path, capsys)
    assert calls == ["sim", "render", "policy", "decoder", "eval", "collect", "contact", "scaling"]
    assert data["results"]["eval"]["args"] == [2, 4, 5, 6]


def test_bad_repeats_is_exit_2(capsys):
    assert bench.main(["sim", "--repeats", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--repeats must be >= 1" in err


@pytest.mark.slow
@pytest.mark.slow
def test_scaling_runs_one_and_two_processes_and_a_two_node_ray_cluster(tmp_path, capsys):
    pytest.importorskip("ray", reason="Ray is an optional extra: pip install 'divla_drake[ray]'")
    data, out = _run(["scaling", "--scaling-episodes", "2"], tmp_path, capsys)
    rows = {r["how"]: r for r in data["rows"]}
    assert list(rows) == ["1 process", "2 processes", "Ray, 2 local nodes"]
    assert rows["1 process"]["efficiency"] == pytest.approx(1.0)
    one = rows["1 process"]["episodes_per_min"]
    for r in rows.values():
        assert r["episodes_per_min"] > 0 and r["efficiency"] == pytest.approx(r["episodes_per_min"] / (r["workers"] * one))
    assert data["task_round_trip_ms"] > 0 and data["records_per_s"] > 0 and 0 < data["record_kib"] < 1000
    assert data["checkpoint_mib"] > 1 and "efficiency" in out


def test_contact_times_a_cluttered_expert_episode(tmp_path, capsys):
    data, out = _run(["contact"], tmp_path, capsys)
    now, before = data["rows"]  # the same episode under today's physics and the one before 2026-12-24
    assert (now["physics"], before["physics"]) == ("now", "before") and now["seed"] == before["seed"]
    assert now["objects"] == before["objects"] >= 6 and now["rtf"] == pytest.approx(now["sim_s"] / now["wall_s"])
    assert data["median_rtf"] == now["rtf"] and data["before_2026_12_24"]["median_rtf"] == before["rtf"]
    assert "RTF" in out and "before 2026-12-24" in out


def test_rss_growth_is_each_worker_s_slope_over_its_episodes():
    from divla_drake.bench.throughput import rss_growth

    recs = [{"seed": s, "worker_pid": 1 + s % 2, "worker_rss_mb": 500 + 10 * (s // 2) * (1 + s % 2)} for s in range(6)]
    assert sorted(rss_growth(recs)) == pytest.approx([10.0, 20.0])
    assert rss_growth([{"seed": 0, "worker_pid": 1, "worker_rss_mb": 5.0}]) == []  # one episode: no slope


def _summary():
    machine = {"date": "2026-12-23 22:00 UTC", "cpu": "cpu", "cores": 2, "drake": "1.51.1", "torch": "2.13.0"}
    return {"benchmark": "all", "machine": machine, "results": {
        "sim": {"rows": [{"overhead": 1.234, "project_rtf": 2.0, "replay_rtf": 2.5},
                         {"overhead": 1.1, "project_rtf": 1.0, "replay_rtf": 1.1}]},
        "render": {"rows": [{"camera": "front", "median_ms": 5.0}, {"camera": "all 3 (one tick)", "median_ms": 17.25, "parts_ms": 40.0}]},
        "policy": {"rows": [{"config": "tiny", "mode": "reasoning (12 tok)", "median_ms": 120.0, "actions_per_s": 66.7}],
                   "policies": [{"policy": "divla_tiny", "kind": "PixelPolicy", "median_ms": 70.0,
                                 "actions_per_s": 114.0}]},
        "eval": {"rows": [{"workers": 1, "episodes_per_min": 8.0, "episodes": 4, "rss_mb_per_episode": 3.0},
                          {"workers": 2, "episodes_per_min": 12.5, "episodes": 4, "rss_mb_per_episode": 14.5}]},
        "contact": {"median_rtf": 0.7, "placed": 10, "objects": 11, "episodes": 2},
        "scaling": {"rows": [{"how": "1 process", "workers": 1, "episodes": 6, "episodes_per_min": 8.0,
                              "efficiency": 1.0},
                             {"how": "Ray, 2 local nodes", "workers": 2, "episodes": 6, "episodes_per_min": 12.0,
                              "efficiency": 0.75}]}}}


def test_the_readme_table_is_made_from_a_bench_all_summary(tmp_path, capsys):
    path = tmp_path / "bench.json"
    summary = _summary()
    path.write_text(json.dumps(summary))
    readme = tmp_path / "README.md"
    readme.write_text("# x\n\n<!-- bench-table:start -->\nold\n<!-- bench-table:end -->\n\ntail\n")
    assert bench.main(["table", str(path), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert "old" not in text and text.startswith("# x") and text.endswith("tail\n")
    for cell in ("1.23x (RTF 2.00 vs bare Drake replaying its commands 2.50)", "17.2 ms (40.0 ms drawing Drake's own primitive parts)", "120.0 ms (67 actions/s)", "70.0 ms (114 actions/s)",
                 "0.70 (10 of 11 placed, 2 episodes)", "12.5 episodes/min", "+14.5 MiB per episode",
                 "| Ray, 2 local nodes | 2 | 12.0 | 75% |"):
        assert cell in text, cell
    assert bench.main(["table", str(path), "--readme", str(readme)]) == 0
    assert readme.read_text() == text  # regenerating from the same file changes nothing
    del summary["results"]["contact"]
    path.write_text(json.dumps(summary))
    assert bench.main(["table", str(path)]) == 0
    assert "| cluttered sorting, expert, real-time factor | not in bench.json |" in capsys.readouterr().out


@pytest.mark.parametrize("content,message", [(None, "does not exist"), ("{", "not a readable"),
                                             ('{"benchmark": "sim", "machine": {}, "results": {}}', "bench all")])
def test_a_bad_table_source_or_readme_is_exit_2(content, message, tmp_path, capsys):
    path = tmp_path / "bench.json"
    if content is not None:
        path.write_text(content)
    assert bench.main(["table", str(path)]) == 2
    assert message in capsys.readouterr().err
    path.write_text(json.dumps(_summary()))
    readme = tmp_path / "README.md"
    readme.write_text("no markers\n")
    assert bench.main(["table", str(path), "--readme", str(readme)]) == 2
    assert "bench-table:start" in capsys.readouterr().err and readme.read_text() == "no markers\n"
