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
        assert r["bare_rtf"] > 0 and r["project_rtf"] > 0
        # The overhead is the same run's project wall time over bare Drake's, not a mix of runs.
        assert r["overhead"] == pytest.approx(r["project_wall_s"][0] / r["bare_wall_s"][0])
    assert "overhead" in out and "bare RTF" in out and data["machine"]["cores"] >= 1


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
    for name in ("sim", "render", "policy", "decoder", "eval", "collect"):
        b = bench.BENCHMARKS[name]

        def fake(args, name=name):
            calls.append(name)
            return {"benchmark": name, "args": [args.episodes, args.frames, args.queries, args.batch_size]}

        monkeypatch.setitem(bench.BENCHMARKS, name, bench.Benchmark(b.help, b.configure, fake))
    data, _ = _run(["all", "--episodes", "2", "--frames", "4", "--queries", "5", "--batch-size", "6"],
                   tmp_path, capsys)
    assert calls == ["sim", "render", "policy", "decoder", "eval", "collect"]
    assert data["results"]["eval"]["args"] == [2, 4, 5, 6]


def test_bad_repeats_is_exit_2(capsys):
    assert bench.main(["sim", "--repeats", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--repeats must be >= 1" in err
