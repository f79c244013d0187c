"""Bad scenario files and CLI flags: exit 2 with one line naming the field, before any episode.

Each case runs `python -m divla_drake.eval` (or `collect`) in a subprocess, as a user would, and
asserts the exit code, a single `error:` line with no Traceback, the words that name the field or
the fix, and that no episode started (no episodes.jsonl or index.jsonl was written). Issue #37's
cases come first; NaN box sizes and frictions used to reach a Drake check (SystemExit, a hang
with 2 workers), an infinite policy rate looped forever, and a one-number area failed each
episode with an IndexError under exit 0.
"""

import hashlib
import subprocess
import sys

import pytest

from divla_drake.scenario import load_scenario

TIMEOUT_S = 180

# (id, scenario file text, words the one line must hold)
SCENARIO_CASES = [
    # -- issue #37 ---------------------------------------------------------------------------------
    ("box_size_nan", "sorting: {task: sorting, box_size: .nan}", ["box_size=nan", "finite"]),
    ("friction_nan", "sorting: {task: sorting, physics: {friction: .nan}}", ["physics.friction=nan", "finite"]),
    ("policy_rate_inf", "sorting: {task: sorting, policy_rate_hz: .inf}", ["policy_rate_hz=inf", "finite"]),
    ("time_limit_nan", "sorting: {task: sorting, time_limit_base: .nan}", ["time_limit_base=nan"]),
    ("time_limit_inf", "sorting: {task: sorting, time_limit_base: .inf}", ["time_limit_base=inf"]),
    ("monitor_period_zero", "sorting: {task: sorting, monitor_period: 0}", ["monitor_period=0.0", "(0.0, 1.0]"]),
    ("top_level_list", "- sorting\n- bin_picking\n", ["top level is a list", "mapping"]),
    ("top_level_scalar", "42\n", ["top level is a int", "mapping"]),
    ("top_level_string", "just some words\n", ["top level is a str", "mapping"]),
    ("area_x_one_number", "sorting: {task: sorting, area_x: [0.5]}", ["area_x=[0.5]", "needs 2 numbers"]),
    ("area_too_small", "sorting: {task: sorting, area_x: [0.5, 0.52], area_y: [0.0, 0.02]}",
     ["area_x=[0.5, 0.52]", "cannot hold 4 of the largest objects", "enlarge it"]),
    ("misspelt_field", "sorting: {task: sorting, box_sise: 0.3}", ["'box_sise'", "did you mean 'box_size'"]),
    ("misspelt_nested_field", "sorting: {task: sorting, physics: {frction: 1.0}}",
     ["'physics.frction'", "did you mean 'friction'"]),
    # -- more in the same spirit -------------------------------------------------------------------
    ("misspelt_camera_field", "sorting: {task: sorting, cameras: [{name: front, widht: 64}]}",
     ["'cameras[0].widht'", "did you mean 'width'"]),
    ("misspelt_visual_field", "sorting: {task: sorting, visual: {n_distractor: [1, 2]}}",
     ["'visual.n_distractor'", "did you mean 'n_distractors'"]),
    ("friction_inf", "sorting: {task: sorting, physics: {friction: .inf}}", ["physics.friction=inf"]),
    ("friction_negative", "sorting: {task: sorting, physics: {friction: -1.0}}", ["physics.friction=-1.0"]),
    ("friction_zero", "sorting: {task: sorting, physics: {friction: 0}}", ["physics.friction=0.0"]),
    ("stiffness_zero", "sorting: {task: sorting, physics: {point_stiffness: 0}}", ["physics.point_stiffness=0.0"]),
    ("dissipation_negative", "sorting: {task: sorting, physics: {dissipation: -0.1}}",
     ["physics.dissipation=-0.1"]),
    ("near_rigid_nan", "sorting: {task: sorting, physics: {sap_near_rigid_threshold: .nan}}",
     ["physics.sap_near_rigid_threshold=nan"]),
    ("time_step_zero", "sorting: {task: sorting, physics: {time_step: 0}}", ["physics.time_step=0.0"]),
    ("policy_rate_zero", "sorting: {task: sorting, policy_rate_hz: 0}", ["policy_rate_hz=0.0"]),
    ("policy_rate_negative", "sorting: {task: sorting, policy_rate_hz: -10}", ["policy_rate_hz=-10.0"]),
    ("interpolator_period_zero", "sorting: {task: sorting, interpolator_period: 0}", ["interpolator_period=0.0"]),
    ("monitor_period_negative", "sorting: {task: sorting, monitor_period: -0.05}", ["monitor_period=-0.05"]),
    ("monitor_period_nan", "sorting: {task: sorting, monitor_period: .nan}", ["monitor_period=nan"]),
    ("settle_time_negative", "sorting: {task: sorting, settle_time: -1}", ["settle_time=-1.0"]),
    ("time_limit_zero", "sorting: {task: sorting, time_limit_base: 0}", ["time_limit_base=0.0"]),
    ("time_per_object_inf", "sorting: {task: sorting, time_limit_per_object: .inf}",
     ["time_limit_per_object=inf"]),
    ("velocity_scale_nan", "sorting: {task: sorting, velocity_scale: .nan}", ["velocity_scale=nan"]),
    ("box_size_zero", "sorting: {task: sorting, box_size: 0}", ["box_size=0.0"]),
    ("box_size_negative", "sorting: {task: sorting, box_size: -0.36}", ["box_size=-0.36"]),
    ("box_wall_inf", "sorting: {task: sorting, box_wall_height: .inf}", ["box_wall_height=inf"]),
    ("box_center_nan", "sorting: {task: sorting, box_center: [.nan, 0.0]}", ["box_center[0]=nan"]),
    ("box_center_three", "sorting: {task: sorting, box_center: [0.4, 0.1, 0.0]}", ["box_center=", "needs 2"]),
    ("area_x_empty", "sorting: {task: sorting, area_x: []}", ["area_x=[]", "needs 2 numbers"]),
    ("area_x_reversed", "sorting: {task: sorting, area_x: [0.66, 0.38]}", ["area_x=[0.66, 0.38]", "min <= max"]),
    ("area_x_equal", "sorting: {task: sorting, area_x: [0.5, 0.5]}", ["area_x=[0.5, 0.5]", "min < max"]),
    ("area_y_inf", "sorting: {task: sorting, area_y: [0.0, .inf]}", ["area_y[1]=inf"]),
    ("clutter_area_one", "sorting: {task: sorting, clutter_area_x: [0.5]}", ["clutter_area_x=[0.5]"]),
    ("n_objects_reversed", "sorting: {task: sorting, n_objects_easy: [4, 1]}", ["n_objects_easy=[4, 1]"]),
    ("n_objects_one", "sorting: {task: sorting, n_objects_easy: [3]}", ["n_objects_easy=[3]", "needs 2"]),
    ("camera_xyz_nan", "sorting: {task: sorting, cameras: [{name: front, xyz: [1.0, .nan, 0.5]}]}",
     ["cameras[0].xyz[1]=nan"]),
    ("camera_rate_inf", "sorting: {task: sorting, cameras: [{name: front, rate_hz: .inf}]}",
     ["cameras[0].rate_hz=inf"]),
    ("camera_fov_nan", "sorting: {task: sorting, cameras: [{name: front, fov_y_deg: .nan}]}",
     ["cameras[0].fov_y_deg=nan"]),
    ("visual_size_nan", "sorting: {task: sorting, visual: {distractor_size: [.nan, 0.05]}}",
     ["visual.distractor_size[0]=nan"]),
    ("wrong_type_string", "sorting: {task: sorting, box_size: big}", ["could not convert", "big"]),
    ("wrong_type_bool", "sorting: {task: sorting, box_size: true}", ["box_size", "bool"]),
    ("wrong_type_null", "sorting: {task: sorting, settle_time: null}", ["settle_time"]),
    ("wrong_type_list_item", "sorting: {task: sorting, area_x: [a, 0.5]}", ["could not convert", "'a'"]),
    ("scenario_is_scalar", "sorting: 5\n", ["scenario 'sorting' must be a mapping"]),
    ("scenario_is_list", "sorting: [1, 2]\n", ["scenario 'sorting' must be a mapping"]),
    ("empty_file", "", ["the file is empty"]),
    ("only_comment", "# nothing here\n", ["the file is empty"]),
    ("not_yaml", "sorting: {task: sorting\n", ["not valid YAML"]),
    ("wrong_task", "sorting: {task: bin_picking}\n", ["bin_picking"]),
    ("camera_width_zero", "sorting: {task: sorting, cameras: [{name: front, width: 0}]}", ["width=0"]),
    ("visual_mode_misspelt", "sorting: {task: sorting, visual: {mode: distractor}}",
     ["visual.mode", "did you mean 'distractors'"]),
    ("aloha_base_nan", "sorting: {task: sorting, aloha_base_x: .nan}", ["aloha_base_x=nan"]),
    ("setting_misspelt", "sorting: {task: sorting, setting: sen}", ["did you mean 'seen'"]),
    ("robot_misspelt", "sorting: {task: sorting, robot: pnda}", ["did you mean 'panda'"]),
    ("unknown_top_field_far", "sorting: {task: sorting, zzzzzz: 1}", ["unknown scenario field 'zzzzzz'"]),
]


def run_cli(module: str, *args, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", f"divla_drake.{module}", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=TIMEOUT_S)


def assert_one_line_exit_2(proc: subprocess.CompletedProcess, words) -> str:
    """Exit 2, stderr one `error:` line holding `words`, no Traceback; returns that line."""
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr[-2000:]
    for word in words:
        assert word in lines[0], (word, lines[0])
    return lines[0]


def eval_with_scenario(tmp_path, scenario_file, *extra):
    out = tmp_path / "out"
    proc = run_cli("eval", "sorting", "--scenario-file", scenario_file, "--episodes", 1, "--workers", 1,
                   "--policy", "expert", "--out", out, "--no-progress", *extra, cwd=tmp_path)
    assert not (out / "episodes.jsonl").exists(), "an episode started"
    return proc


@pytest.mark.parametrize("text, words", [c[1:] for c in SCENARIO_CASES], ids=[c[0] for c in SCENARIO_CASES])
def test_bad_scenario_file_is_one_line_exit_2(tmp_path, text, words):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    line = assert_one_line_exit_2(eval_with_scenario(tmp_path, f), words)
    assert str(f) in line  # which file


# Areas too small for the other tasks' objects (each failed every episode under exit 0).
OTHER_TASK_CASES = [
    ("sorting_thin_strip", "sorting", "sorting: {task: sorting, area_x: [0.5, 0.51]}", ["area_x=[0.5, 0.51]"]),
    ("novel_thin_area", "novel_instructions", "n: {task: novel_instructions, area_x: [0.5, 0.55]}",
     ["area_x=[0.5, 0.55]", "cannot hold 4"]),
    ("bin_picking_small_panel", "bin_picking", "b: {task: bin_picking, panel_size: [0.1, 0.1]}",
     ["panel_size=[0.1, 0.1]", "cannot hold 3"]),
    ("bin_picking_six_on_small_panel", "bin_picking",
     "b: {task: bin_picking, objects_per_episode: 6, panel_size: [0.12, 0.2]}", ["cannot hold 6"]),
    ("bussing_thin_area", "bussing", "b: {task: bussing, area_x: [0.0, 0.02]}", ["area_x=[0.0, 0.02]", "cannot hold 5"]),
    ("bussing_area_nan", "bussing", "b: {task: bussing, area_y: [.nan, 0.6]}", ["area_y[0]=nan"]),
    ("multitask_tray_one", "multitask", "m: {task: multitask, tray_size: [0.2]}", ["tray_size=[0.2]", "needs 2"]),
    ("multitask_lid_inf", "multitask", "m: {task: multitask, lid_damping: .inf}", ["lid_damping=inf"]),
    ("multitask_misspelt", "multitask", "m: {task: multitask, pot_yaw_noise: 10}",
     ["'pot_yaw_noise'", "did you mean 'pot_yaw_noise_deg'"]),
]


@pytest.mark.parametrize("task, text, words", [c[1:] for c in OTHER_TASK_CASES],
                         ids=[c[0] for c in OTHER_TASK_CASES])
def test_bad_scenario_of_other_tasks(tmp_path, task, text, words):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    out = tmp_path / "out"
    proc = run_cli("eval", task, "--scenario-file", f, "--episodes", 1, "--workers", 1, "--policy", "expert",
                   "--out", out, "--no-progress", cwd=tmp_path)
    assert_one_line_exit_2(proc, words)
    assert not (out / "episodes.jsonl").exists()


def test_binary_scenario_file(tmp_path):
    f = tmp_path / "image.yaml"
    f.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe\x00\x01")
    assert_one_line_exit_2(eval_with_scenario(tmp_path, f), ["not a text file"])


def test_binary_but_utf8_control_characters(tmp_path):
    f = tmp_path / "control.yaml"
    f.write_bytes(b"sorting: {task: sorting}\n\x00\x01\x02\x03")
    assert_one_line_exit_2(eval_with_scenario(tmp_path, f), ["not valid YAML"])


def test_missing_scenario_file(tmp_path):
    assert_one_line_exit_2(eval_with_scenario(tmp_path, tmp_path / "nope.yaml"), ["does not exist"])


def test_directory_as_scenario_file(tmp_path):
    """A path that exists but cannot be read as a file (tests run as root, so chmod 000 would
    not make a file unreadable)."""
    d = tmp_path / "adir.yaml"
    d.mkdir()
    assert_one_line_exit_2(eval_with_scenario(tmp_path, d), ["is a directory"])


def test_unknown_scenario_name(tmp_path):
    f = tmp_path / "s.yaml"
    f.write_text("sorting: {task: sorting}\n")
    proc = eval_with_scenario(tmp_path, f, "--scenario", "sortng")
    assert_one_line_exit_2(proc, ["no scenario named 'sortng'", "did you mean 'sorting'"])


def test_bad_scenario_after_good_one_is_named(tmp_path):
    """The bad scenario picked by --scenario is the one refused; the file's first one is fine."""
    f = tmp_path / "s.yaml"
    f.write_text("good: {task: sorting}\nbad: {task: sorting, physics: {friction: .nan}}\n")
    assert_one_line_exit_2(eval_with_scenario(tmp_path, f, "--scenario", "bad"), ["physics.friction=nan"])


@pytest.mark.parametrize("flag, value, words", [
    ("--seed", -1, ["--seed must be >= 0", "-1"]),
    ("--n-action-steps", -1, ["--n-action-steps must be >= 1", "-1"]),
    ("--n-action-steps", 0, ["--n-action-steps must be >= 1", "0"]),
    ("--episodes", 0, ["--episodes", "0"]),
    ("--episodes", -3, ["--episodes", "-3"]),
    ("--workers", 0, ["--workers must be >= 1", "0"]),
    ("--workers", -2, ["--workers must be >= 1", "-2"]),
])
def test_eval_bad_flag(tmp_path, flag, value, words):
    out = tmp_path / "out"
    args = ["sorting", "--policy", "expert", "--out", out, "--no-progress", "--episodes", 1, "--workers", 1]
    proc = run_cli("eval", *args, flag, value, cwd=tmp_path)  # argparse keeps the last value given
    assert_one_line_exit_2(proc, words)
    assert not (out / "episodes.jsonl").exists()


def test_eval_bad_flag_leaves_earlier_results_unchanged(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    jsonl = out / "episodes.jsonl"
    jsonl.write_text('{"setting": "seen", "seed": 0, "n_correct": 1, "n_objects": 1, "error": null}\n')
    before = hashlib.sha256(jsonl.read_bytes()).hexdigest()
    f = tmp_path / "s.yaml"
    f.write_text("sorting: {task: sorting, policy_rate_hz: .inf}\n")
    proc = run_cli("eval", "sorting", "--policy", "expert", "--out", out, "--no-progress", "--episodes", 1,
                   "--scenario-file", f, cwd=tmp_path)
    assert_one_line_exit_2(proc, ["policy_rate_hz=inf"])
    assert hashlib.sha256(jsonl.read_bytes()).hexdigest() == before


@pytest.mark.parametrize("flag, value, words", [
    ("--seed", -1, ["--seed must be >= 0", "-1"]),
    ("--episodes", 0, ["--episodes must be >= 1", "0"]),
])
def test_eval_vqa_bad_flag(tmp_path, flag, value, words):
    out = tmp_path / "out"
    proc = run_cli("eval", "vqa", "--out", out, "--no-progress", "--episodes", 1, flag, value, cwd=tmp_path)
    assert_one_line_exit_2(proc, words)
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize("flag, value, words", [
    ("--seed", -1, ["--seed must be >= 0"]),
    ("--episodes", 0, ["--episodes", "0"]),
    ("--workers", 0, ["--workers must be >= 1"]),
])
def test_collect_bad_flag(tmp_path, flag, value, words):
    out = tmp_path / "data"
    proc = run_cli("collect", "sorting", "--out", out, "--no-progress", "--episodes", 1, flag, value, cwd=tmp_path)
    assert_one_line_exit_2(proc, words)
    assert not (out / "index.jsonl").exists()


@pytest.mark.parametrize("text, words", [
    ("sorting: {task: sorting, box_size: .nan}", ["box_size=nan"]),
    ("sorting: {task: sorting, monitor_period: 0}", ["monitor_period=0.0"]),
    ("- 1\n", ["top level is a list"]),
])
def test_collect_bad_scenario_file(tmp_path, text, words):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    out = tmp_path / "data"
    proc = run_cli("collect", "sorting", "--out", out, "--no-progress", "--episodes", 1, "--scenario-file", f,
                   cwd=tmp_path)
    assert_one_line_exit_2(proc, words)
    assert not (out / "index.jsonl").exists()


def test_shipped_scenarios_and_all_settings_still_load():
    """The checks refuse nothing the project ships, in any setting or visual variant."""
    from divla_drake.tasks import TASKS, get_task

    for task in TASKS:
        base = load_scenario(task)
        for setting in get_task(task).settings:
            for mode in ("none", "distractors", "background", "lighting"):
                base.replace(setting=setting).with_visual(mode)


@pytest.mark.parametrize("text, words", [
    ("sorting: {task: sorting, box_size: .nan}", ["box_size=nan"]),
    ("sorting: {task: sorting, physics: {friction: .nan}}", ["physics.friction=nan"]),
])
def test_issue_nan_with_two_workers_and_the_default_policy(tmp_path, text, words):
    """Issue #37's hang: NaN reached a Drake check in a pool worker. Now refused before the pool
    starts, and before the default checkpoint is loaded."""
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    out = tmp_path / "out"
    proc = run_cli("eval", "sorting", "--scenario-file", f, "--episodes", 1, "--workers", 2, "--out", out,
                   "--no-progress", cwd=tmp_path)
    assert_one_line_exit_2(proc, words)
    assert not (out / "episodes.jsonl").exists()
