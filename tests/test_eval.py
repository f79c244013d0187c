"""End to end: real expert episodes, the eval command's files, parallel determinism, bad input."""

import json

import numpy as np
import pytest

from divla_drake import eval as divla_eval
from divla_drake.episode import run_episode
from divla_drake.results import read_episodes
from divla_drake.robots.panda import PANDA_LIMITS
from divla_drake.scenario import SortingScenario
from divla_drake.systems.mcap_recorder import read_episode


@pytest.mark.slow
def test_expert_episode_sorts_its_object():
    record = run_episode(SortingScenario(setting="seen"), seed=1)
    assert record["error"] is None
    assert record["n_objects"] >= 1 and record["n_correct"] == record["n_objects"]
    texts = [t for _, t in record["reasoning_trace"]]
    name = record["objects"][0]["name"].replace("_", " ")
    assert texts[0] == f"grabbing the {name}"
    assert texts[1].startswith(f"placing the {name} in the")
    # The expert's reasoning only names objects of its scene.
    assert record["reasoning_grounding"] == {"phrases": len(texts) - 1, "absent": 0}  # + "all ... sorted"
    assert record["sim_time_s"] < SortingScenario().time_limit(1)  # ended by the monitor, not the clock
    # The expert grasped every object: its TCP came within a few cm of each one's origin.
    assert all(0.0 <= o["closest_tcp_m"] < 0.03 for o in record["objects"])


@pytest.mark.slow
def test_closest_approach_of_a_robot_that_never_moves():
    """A policy that holds the home pose never gets near an object: closest_tcp_m is the distance
    from the home TCP (about 0.5 m up) to the object, and the summary reports it."""
    from divla_drake.robots.rig import PandaRig

    class Hold:
        def infer(self, obs):
            return {"actions": np.tile(PandaRig().home_action(), (16, 1)), "reasoning": ""}

    scenario = SortingScenario(setting="seen").replace(time_limit_base=1.0, time_limit_per_object=0.5)
    record = run_episode(scenario, seed=1, policy=Hold())
    assert record["n_correct"] == 0
    assert all(o["closest_tcp_m"] > 0.3 for o in record["objects"])
    from divla_drake.results import format_table, summarize

    row = summarize([record], ["seen"])["rows"][0]
    assert row["closest_tcp_m_median"] > 0.3 and row["reached_3cm"] == 0
    assert f"{100 * row['closest_tcp_m_median']:.1f}" in format_table({"rows": [row]}, title="t")
    # No reasoning phrase named an object, so there is no absent share to print.
    assert row["reasoning_absent_rate"] is None and format_table({"rows": [row]}, title="t").endswith("-")


def test_serial_episodes_use_a_workers_thread_count():
    """A learned policy's sums depend on torch's thread count, and an episode amplifies the last
    bit (seed 1006 of the shipped model placed 1 object in workers, 0 serially on 2 threads), so
    serial episodes run on one thread like a worker's, and the caller's count comes back."""
    import torch

    from divla_drake.cli import one_thread

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with one_thread():
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.slow
def test_eval_files_parallel_determinism_and_recording(tmp_path):
    kw = dict(policy="expert", setting="seen", episodes=2, seed=1, progress=False, quiet=True)
    serial = divla_eval.run("sorting", workers=1, out=tmp_path / "serial", record=True, **kw)
    parallel = divla_eval.run("sorting", workers=2, out=tmp_path / "parallel", **kw)

    def key(ep):
        return (ep["seed"], ep["objects"], ep["reasoning_trace"], ep["sim_time_s"])

    assert [key(e) for e in serial["episodes"]] == [key(e) for e in parallel["episodes"]]
    out = tmp_path / "serial"
    lines = read_episodes(out / "episodes.jsonl")
    assert sorted(e["seed"] for e in lines) == [1, 2]
    # The first line is the run's manifest, and summary.json holds the same.
    manifest = json.loads((out / "episodes.jsonl").read_text().splitlines()[0])["manifest"]
    assert manifest["policy"] == "expert" and manifest["scenario"]["physics"]["friction"] == 1.0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["manifest"] == manifest
    row = summary["rows"][0]
    assert row["setting"] == "seen" and row["objects"] == sum(e["n_objects"] for e in lines)
    assert 0.0 <= row["wilson95"][0] <= row["success_rate"] <= row["wilson95"][1] <= 1.0
    assert (out / "success.png").stat().st_size > 1000

    episode = read_episode(out / "mcap" / "seen_seed1.mcap")
    assert set(episode["images"]) == {"front", "side", "wrist"}
    recorded = episode["metadata"]["episode"]  # which physics recorded the demonstration
    assert recorded["physics"] == manifest["scenario"]["physics"] and recorded["object_feet"] is True
    sim_time = serial["episodes"][0]["sim_time_s"]
    for cam in episode["images"].values():
        t = np.asarray(cam["t"])
        assert abs(len(t) - sim_time * 10) <= 2  # 10 Hz
        np.testing.assert_allclose(np.diff(t), 0.1, atol=1e-6)
        assert cam["frames"].shape[1:] == (224, 224, 3)
    v_limit = PANDA_LIMITS.v_max * SortingScenario().velocity_scale
    commanded = np.asarray(episode["desired_state"]["velocity"])[:, :7]
    measured = np.asarray(episode["joint_state"]["velocity"])[:, :7]
    assert commanded.shape[0] > 100 and measured.shape == commanded.shape
    # The interpolator's commands respect its limits exactly; the PD-tracked robot within 5%.
    assert np.all(np.abs(commanded) <= v_limit * (1 + 1e-6))
    assert np.all(np.abs(measured) <= v_limit * 1.05)
    assert episode["outcomes"] and set(episode["outcomes"].values()) <= {"correct", "wrong_sector", "dropped",
                                                                        "untouched"}
    assert any("grabbing" in text for _, text in episode["reasoning"])
    assert episode["instruction"] == "Sort all items into corresponding areas"


@pytest.mark.parametrize("argv, message", [
    (["sortin"], "did you mean 'sorting'"),
    (["sorting", "--setting", "clutered_seen"], "did you mean 'cluttered_seen'"),
    (["sorting", "--episodes", "0"], "--episodes must be a positive"),
    (["sorting", "--out", "/proc/no_such_dir/out"], "cannot be written"),
    (["sorting", "--policy", "/no/such/checkpoint"], "does not exist"),
    (["sorting", "--meshcat", "--workers", "2"], "--meshcat shows the episodes run in this process"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys, tmp_path):
    if "--out" not in argv:
        argv = argv + ["--out", str(tmp_path)]
    assert divla_eval.main(argv + ["--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err


def test_bad_scenario_field_exit_2(tmp_path, capsys):
    bad = tmp_path / "s.yaml"
    bad.write_text("sorting:\n  physics: {time_stp: 0.002}\n")
    assert divla_eval.main(["sorting", "--scenario-file", str(bad), "--out", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "time_stp" in err


def test_sorting_and_vqa_default_to_the_pixel_divla_on_views_state_and_instruction_alone():
    """Issue #36: the default is the paper's DiVLA from pixels, behind its frozen encoder: no object
    poses, no camera calibration (it has no use_cameras), no slot order, no sorted-region mask."""
    from divla_drake.policies.pixel import PixelPolicy
    from divla_drake.policies.resolve import resolve_policy

    assert divla_eval.default_policy("sorting") == str(divla_eval.DIVLA_CHECKPOINT)
    assert divla_eval.default_policy("bin_picking") == "expert"
    assert (divla_eval.DIVLA_CHECKPOINT / "MODEL_CARD.md").is_file()
    policy = resolve_policy(divla_eval.default_policy("sorting"))
    assert isinstance(policy, PixelPolicy) and not policy.observes_object_poses
    assert not hasattr(policy, "use_cameras")
    cfg = policy.policy.model.config
    assert cfg.image_tokens is not None and cfg.absent_region is None
    assert cfg.lm.reasoning_injection and cfg.lm.ntp_weight == 10.0
    # The recipe its model card documents: the yaw pointer over Fourier-coded image tokens, no joint velocities.
    assert cfg.lm.token_pointer and cfg.lm.pointer_values == "geometry_yaw"
    assert cfg.token_fourier == 6 and cfg.velocity_scale is None
    assert policy.encoder.camera_names == ["front", "side", "wrist"]
    policy.reset(0)
    views = {c: np.zeros((224, 224, 3), np.uint8) for c in ("front", "side", "wrist")}
    q = np.append(np.array([0.0, -0.4, 0.0, -2.3, 0.0, 2.0, 0.8]), 0.08)  # the station's joint_state: q, then v
    out = policy.infer({"images": views, "state": q, "joint_state": np.append(q, np.zeros(8)),
                        "instruction": "Sort all items into corresponding areas"})
    assert out["actions"].shape[0] == 16 and np.isfinite(out["actions"]).all() and out["reasoning"]


def test_the_former_default_is_the_localizer_slot_policy_baseline():
    from divla_drake.policies.localized import LocalizedPolicy
    from divla_drake.policies.resolve import resolve_policy

    assert (divla_eval.LOCALIZER_BASELINE / "MODEL_CARD.md").is_file()
    policy = resolve_policy(str(divla_eval.LOCALIZER_BASELINE))
    assert isinstance(policy, LocalizedPolicy) and not policy.observes_object_poses and policy.track
    lm = policy.policy.model.config.lm
    assert lm.reasoning_injection and lm.ntp_weight == 10.0 and lm.slot_skip


@pytest.mark.parametrize("name, injection", [("localizer_slot_policy_no_injection", False), ("localizer_slot_dp", None)])
def test_the_shipped_comparison_models_are_what_their_names_say(name, injection):
    """The ablation and the Diffusion Policy baseline of docs/experiments/comparison.md, behind the
    default's own localizer: the ablation is the default's LM without the FiLM path, DP has no LM."""
    from divla_drake.models.divla.checkpoint import read_metadata
    from divla_drake.policies.localized import LocalizedPolicy
    from divla_drake.policies.resolve import read_pipeline, resolve_policy

    path = divla_eval.CHECKPOINTS / name
    assert (path / "MODEL_CARD.md").is_file()
    policy = resolve_policy(str(path))
    assert isinstance(policy, LocalizedPolicy) and not policy.observes_object_poses
    policy_dir, options = read_pipeline(path, {})
    assert options["localizer"] == str((divla_eval.LOCALIZER_BASELINE / "localizer").resolve())
    lm = policy.policy.model.config.lm
    if injection is None:
        assert lm is None
    else:
        assert lm.reasoning_injection is injection and lm.slot_skip and lm.ntp_weight == 10.0
    # Same data and budget as the default: two stages, the second 10000 steps from the first.
    meta = read_metadata(policy_dir)
    assert meta["step"] == 10000 and meta["options"]["lr"] == 3e-4 and meta["samples"] == 44958


@pytest.mark.parametrize("name, injection", [("divla_tiny_no_injection", False), ("dp_image_tokens", None)])
def test_the_pixel_comparison_arms_share_the_defaults_encoder_data_and_budget(name, injection):
    """Issue #36's three arms over one frozen encoder: the ablation is the default's LM without the
    FiLM path; Diffusion Policy reads the same image tokens with no LM."""
    from divla_drake.models.divla.checkpoint import read_metadata
    from divla_drake.policies.pixel import PixelPolicy
    from divla_drake.policies.resolve import read_pipeline, resolve_policy

    path = divla_eval.CHECKPOINTS / name
    assert (path / "MODEL_CARD.md").is_file()
    policy = resolve_policy(str(path))
    assert isinstance(policy, PixelPolicy) and not policy.observes_object_poses
    policy_dir, options = read_pipeline(path, {})
    assert options["encoder"] == str((divla_eval.DIVLA_CHECKPOINT / "encoder").resolve())
    cfg = policy.policy.model.config
    if injection is None:
        assert cfg.lm is None
    else:
        assert cfg.lm.reasoning_injection is injection and cfg.lm.slot_skip and cfg.lm.ntp_weight == 10.0
        assert cfg.lm.token_pointer and cfg.lm.pointer_values == "geometry_yaw"
    assert cfg.token_fourier == 6 and cfg.velocity_scale is None
    default_dir, _ = read_pipeline(divla_eval.DIVLA_CHECKPOINT, {})
    meta, default = read_metadata(policy_dir), read_metadata(default_dir)
    for key in ("step", "samples"):
        assert meta[key] == default[key]
    assert meta["options"]["lr"] == default["options"]["lr"] and meta["options"]["data"] == default["options"]["data"]


def test_the_end_to_end_vit_checkpoint_loads_and_acts():
    from divla_drake.models.divla.checkpoint import read_metadata
    from divla_drake.models.divla.policy import DiVLAPolicy

    meta = read_metadata(divla_eval.VIT_CHECKPOINT)
    assert meta["weights"] == "ema" and meta["step"] > 0
    assert (divla_eval.VIT_CHECKPOINT / "MODEL_CARD.md").is_file()
    policy = DiVLAPolicy.from_checkpoint(divla_eval.VIT_CHECKPOINT)
    assert policy.embodiment == "franka" and policy.camera_names == ("front", "side", "wrist")
    s = policy.image_size
    out = policy.infer({"images": {c: np.zeros((s, s, 3), np.uint8) for c in policy.camera_names},
                        "state": np.append(np.zeros(7), 0.08), "instruction": "Sort all items into corresponding areas"})
    assert out["actions"].shape == (16, 8) and np.isfinite(out["actions"]).all() and out["reasoning"]


def test_a_bad_setting_in_a_comma_list_is_named(tmp_path, capsys):
    assert divla_eval.main(["sorting", "--setting", "seen,mised", "--out", str(tmp_path), "--no-progress"]) == 2
    assert "did you mean 'mixed'" in capsys.readouterr().err


@pytest.mark.slow
def test_setting_takes_a_comma_list_in_order_and_points_to_the_full_run(tmp_path, capsys):
    argv = ["sorting", "--policy", "expert", "--setting", "mixed,seen", "--episodes", "1", "--seed", "1",
            "--out", str(tmp_path), "--no-progress"]
    assert divla_eval.main(argv) == 0
    records = read_episodes(tmp_path / "episodes.jsonl")
    assert [r["setting"] for r in records] == ["mixed", "seen"]
    assert capsys.readouterr().out.strip().splitlines()[-1] == (
        "the full 4-setting evaluation: python -m divla_drake.eval sorting --episodes 50 --seed 1000 "
        "(docs/experiments/sorting.md)")
