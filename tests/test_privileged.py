"""The privileged-state policy on a real recorded episode: its observations, training, resume,
and the station that hands it the plant's object poses."""

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from divla_drake import privileged
from divla_drake.data.poses import read_object_poses
from divla_drake.models.baselines.slots import OBJECT_FEATURES, WORKSPACE_HI, WORKSPACE_LO
from divla_drake.policies import slot_policy as slot_runtime
from divla_drake.training import common, slot_arrays, slot_policy


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _run(data, out, **kw):
    args = dict(steps=4, batch_size=8, log_every=1, ckpt_every=2, threads=1, hidden_dim=32, progress=False)
    return slot_policy.run(data, out=out, **{**args, **kw})


@pytest.mark.slow
def test_observations_hold_the_recorded_object_poses(expert_dir):
    arrays = slot_arrays.build_arrays(expert_dir, 16, progress=False)
    n = len(arrays["obs"])
    assert arrays["obs"].shape == (n, len(arrays["identities"]) * OBJECT_FEATURES)
    assert arrays["actions"].shape == (n, 16, 8) and arrays["state"].shape == (n, 8)
    slots = arrays["obs"].reshape(n, -1, OBJECT_FEATURES)
    (file,) = sorted(expert_dir.glob("*.mcap"))
    _, names, xyz = read_object_poses(file)
    assert len(arrays["identities"]) == len(names) == 1
    # The one object is present at the start, at its recorded place (the first settled tick).
    first = (slots[0, 0, 1:4] + 1) / 2 * (WORKSPACE_HI - WORKSPACE_LO) + WORKSPACE_LO
    assert slots[0, 0, 0] == 1.0
    assert np.linalg.norm(first[:2] - xyz[:, 0, :2], axis=1).min() < 1e-4
    # Its rotation columns are unit vectors; the arm carries it, so its tool-frame offset shrinks.
    np.testing.assert_allclose(np.linalg.norm(slots[:, 0, 7:10], axis=1), 1.0, atol=1e-5)
    rel = np.linalg.norm(slots[:, 0, 4:7], axis=1) * 0.3
    assert rel.min() < 0.03 < rel[0]


@pytest.mark.slow
def test_training_resumes_exactly_and_its_checkpoint_is_a_seeded_policy(expert_dir, tmp_path):
    _run(expert_dir, tmp_path / "whole")
    _run(expert_dir, tmp_path / "split", stop_at=2)
    _run(expert_dir, tmp_path / "split", resume=True)
    whole = load_file(str(tmp_path / "whole" / "model.safetensors"))
    split = load_file(str(tmp_path / "split" / "model.safetensors"))
    assert whole.keys() == split.keys() and all(torch.equal(whole[k], split[k]) for k in whole)
    logs = [(tmp_path / d / "train_log.csv").read_text().splitlines() for d in ("whole", "split")]
    assert len(logs[0]) == 5 and [r.split(",")[:3] for r in logs[0]] == [r.split(",")[:3] for r in logs[1]]
    with pytest.raises(privileged.UsageError, match="--resume"):
        _run(expert_dir, tmp_path / "whole")
    with pytest.raises(privileged.UsageError, match="different options"):
        _run(expert_dir, tmp_path / "whole", resume=True, lr=1e-3)
    policy = slot_runtime.PrivilegedPolicy.from_checkpoint(tmp_path / "whole")
    X = np.eye(4)
    X[:3, 3] = [0.5, 0.1, 0.02]
    obs = {"state": np.array([0, -0.3, 0, -2.2, 0, 2.0, 0.8, 0.04]), "object_poses": {"x_0": X}}
    policy.reset(3)
    a = policy.infer(obs)["actions"]
    policy.reset(3)
    assert a.shape == (16, 8) and np.isfinite(a).all() and np.array_equal(a, policy.infer(obs)["actions"])
    with pytest.raises(ValueError, match="object_poses"):
        policy.infer({"state": obs["state"]})
    with pytest.raises(ValueError, match="policy that reasons"):
        slot_runtime.PrivilegedPolicy.from_checkpoint(tmp_path / "whole", hold=3)


class _Recorder:
    """Holds the arm still and keeps every observation it is given."""

    observes_object_poses = True
    n_action_steps = 2

    def __init__(self):
        self.seen = []

    def reset(self, seed):
        pass

    def infer(self, obs):
        self.seen.append(obs)
        return {"reasoning": "", "actions": np.tile(obs["state"], (4, 1))}


def test_the_station_hands_it_the_plants_object_poses_and_renders_no_camera():
    from pydrake.systems.analysis import Simulator

    from divla_drake.scenario import SortingScenario
    from divla_drake.sorting_scene import sample_layout
    from divla_drake.station import make_station
    from divla_drake.systems.privileged_policy_system import PrivilegedPolicySystem

    scenario = SortingScenario().replace(setting="seen")
    layout = sample_layout(scenario, 3)
    policy = _Recorder()
    station = make_station(scenario, layout, policy)
    assert isinstance(station.policy, PrivilegedPolicySystem)
    sim = Simulator(station.diagram)
    station.initialize(sim.get_mutable_context())
    sim.AdvanceTo(scenario.settle_time + 0.35)
    assert len(policy.seen) == 2  # queried every 2 ticks from the settle time on
    obs = policy.seen[-1]
    assert obs["images"] == {}
    plant_ctx = station.plant.GetMyContextFromRoot(sim.get_context())
    assert list(obs["object_poses"]) == [b.name() for b in station.object_bodies]
    for body in station.object_bodies:
        # The pose at the last query, 0.15 s before now: objects still settle (~1 mm, ~0.01 rad).
        X_now = station.plant.EvalBodyPoseInWorld(plant_ctx, body).GetAsMatrix4()
        X_seen = obs["object_poses"][body.name()]
        np.testing.assert_allclose(X_seen[:3, 3], X_now[:3, 3], atol=2e-3)
        np.testing.assert_allclose(X_seen[:3, :3], X_now[:3, :3], atol=2e-2)


@pytest.mark.slow
def test_velocity_option_adds_the_scaled_joint_velocities_to_the_observation(expert_dir, tmp_path):
    arrays = slot_arrays.build_arrays(expert_dir, 16, progress=False, velocity_scale="data")
    scale = np.array(arrays["velocity_scale"])
    assert scale.shape == (8,) and (scale > 0).all()
    np.testing.assert_allclose(arrays["obs"][:, -8:], np.clip(arrays["velocity"] / scale, -5, 5), rtol=1e-6)
    # The recorded velocities are those of the recorded positions (central differences, 0.1 s).
    s, v = arrays["state"][:, :7], arrays["velocity"][:, :7]
    fd = (s[2:] - s[:-2]) / 0.2
    assert np.median(np.abs(fd - v[1:-1])) < 0.3 * np.median(np.abs(v))
    _run(expert_dir, tmp_path / "v", velocity=True)
    policy = slot_runtime.PrivilegedPolicy.from_checkpoint(tmp_path / "v")
    assert policy.model.config.velocity_scale == tuple(arrays["velocity_scale"])
    q = np.array([0, -0.3, 0, -2.2, 0, 2.0, 0.8, 0.04])
    obs = {"state": q, "object_poses": {}, "joint_state": np.concatenate([q, np.zeros(8)])}
    policy.reset(0)
    still = policy.infer(obs)["actions"]
    policy.reset(0)
    moving = policy.infer(obs | {"joint_state": np.concatenate([q, np.full(8, 0.5)])})["actions"]
    assert still.shape == moving.shape == (16, 8) and not np.allclose(still, moving)


@pytest.mark.slow
def test_hide_sorted_drops_the_object_once_it_lies_in_the_box(expert_dir, tmp_path):
    region = slot_runtime.sorted_region()
    seen = slot_arrays.build_arrays(expert_dir, 16, progress=False)["obs"]
    hidden = slot_arrays.build_arrays(expert_dir, 16, progress=False, absent_region=region)["obs"]
    present = hidden[:, 0] == 1.0
    # The expert sorts the one object: present until it lies in its sector, then absent to the end.
    assert present[0] and not present[-1] and seen[-1, 0] == 1.0
    assert not present[np.argmin(present):].any()
    np.testing.assert_array_equal(hidden[present], seen[present])
    _run(expert_dir, tmp_path / "h", hide_sorted=True)
    policy = slot_runtime.PrivilegedPolicy.from_checkpoint(tmp_path / "h")
    assert policy.model.config.absent_region == region
    with pytest.raises(privileged.UsageError, match="different options"):
        _run(expert_dir, tmp_path / "h", resume=True)
    # At inference, an object in the box is the same as no object at all.
    (name,) = policy.model.config.identities
    X_box = np.eye(4)
    X_box[:3, 3] = [(region[0] + region[3]) / 2, (region[1] + region[4]) / 2, 0.02]
    q = np.array([0, -0.3, 0, -2.2, 0, 2.0, 0.8, 0.04])
    chunks = []
    for poses in ({f"{name}_0": X_box}, {}):
        policy.reset(0)
        chunks.append(policy.infer({"state": q, "object_poses": poses})["actions"])
    np.testing.assert_array_equal(*chunks)


@pytest.mark.slow
def test_a_privileged_lead_gets_the_object_poses_in_a_recovery_episode():
    """collect --recovery-from with a privileged checkpoint: the expert's system plays the lead."""
    from divla_drake.episode import run_episode
    from divla_drake.scenario import SortingScenario

    lead = _Recorder()
    record = run_episode(SortingScenario(setting="seen"), 100_001, "expert", lead=lead, handover_s=0.3)
    assert record["error"] is None and record["expert_from_s"] == pytest.approx(0.9)
    assert len(lead.seen) == 2 and all(list(o["object_poses"]) == ["red_toy_car_0"] for o in lead.seen)
    assert record["objects"][0]["outcome"] == "correct"  # the expert sorted it after the handover


@pytest.mark.slow
def test_tool_pose_chunks_are_learned_from_joint_recordings_and_played_as_joint_targets(expert_dir, tmp_path):
    from divla_drake.kinematics import PandaKinematics

    kin = PandaKinematics()
    arrays = slot_arrays.build_arrays(expert_dir, 16, progress=False, action_space="tcp")
    joint = slot_arrays.build_arrays(expert_dir, 16, progress=False)
    assert arrays["state"].shape[1] == 10 and arrays["actions"].shape[2] == 10
    np.testing.assert_array_equal(arrays["obs"], joint["obs"])
    np.testing.assert_allclose(arrays["actions"][..., 9], joint["actions"][..., 7], atol=1e-7)  # widths
    # IK of the tool rows gives joint targets that put the tool where the expert's did.
    q = slot_runtime.joint_rows(kin, arrays["actions"][40], joint["state"][40, :7])
    tool = np.array([kin.fk(row[:7])[:3, 3] for row in q])
    assert np.abs(tool - arrays["actions"][40, :, :3]).max() < 1e-3

    # With the MLP denoiser, which long CPU runs use.
    _run(expert_dir, tmp_path / "tcp", action_space="tcp", denoiser="mlp")
    policy = slot_runtime.PrivilegedPolicy.from_checkpoint(tmp_path / "tcp")
    assert policy.model.config.action_space == "tcp" and policy.model.config.decoder.denoiser == "mlp"
    X = np.eye(4)
    X[:3, 3] = [0.5, 0.1, 0.02]
    obs = {"state": joint["state"][0].astype(float), "object_poses": {"x_0": X}}
    a = policy.infer(obs)["actions"]
    assert a.shape == (16, 8) and np.isfinite(a).all()


@pytest.mark.slow
def test_a_recovery_episode_that_ended_before_its_handover_adds_no_samples(expert_dir, tmp_path):
    """The lead can finish an episode before the handover time; it then has no expert labels."""
    import json
    import shutil

    data = tmp_path / "data"
    data.mkdir()
    (entry,) = [json.loads(line) for line in (expert_dir / "index.jsonl").read_text().splitlines()]
    shutil.copy(expert_dir / entry["file"], data / entry["file"])
    late = {**entry, "file": "seen_seed200000_recovery.mcap", "seed": 200000, "lead": "ckpt",
            "expert_from_s": entry["sim_time"] + 5.0}
    shutil.copy(expert_dir / entry["file"], data / late["file"])
    (data / "index.jsonl").write_text(json.dumps(entry) + "\n" + json.dumps(late) + "\n")
    for space in ("joint", "tcp"):
        alone = slot_arrays.build_arrays(expert_dir, 16, progress=False, action_space=space)
        both = slot_arrays.build_arrays(data, 16, progress=False, action_space=space)
        assert len(both["obs"]) == len(alone["obs"]) == len(both["state"]) == len(both["actions"])
        np.testing.assert_array_equal(both["actions"], alone["actions"])


@pytest.mark.slow
def test_pose_noise_moves_each_object_by_a_fixed_error_per_episode(expert_dir, tmp_path):
    from divla_drake.eval import VIT_CHECKPOINT
    from divla_drake.policies.resolve import PolicyLoadError, resolve_policy

    _run(expert_dir, tmp_path / "p")
    noisy = resolve_policy(f"{tmp_path / 'p'}?position_noise=0.02&yaw_noise=0.3")
    clean = slot_runtime.PrivilegedPolicy.from_checkpoint(tmp_path / "p")
    assert (noisy.position_noise, noisy.yaw_noise) == (0.02, 0.3) and clean.position_noise == clean.yaw_noise == 0
    (name,) = noisy.model.config.identities
    q = np.array([0, -0.3, 0, -2.2, 0, 2.0, 0.8, 0.04])
    X = np.eye(4)
    X[:3, 3] = [0.5, 0.1, 0.02]
    body = f"{name}_0"
    noisy.reset(7)
    a = noisy.infer({"state": q, "object_poses": {body: X}})["actions"]
    offset, yaw = noisy.pose_error(body)
    assert 0 < np.abs(offset).max() < 0.1 and 0 < abs(yaw) < 1.5
    # The noisy policy sees the object where the clean one would see it moved by the error (the
    # yaw about the vertical), and the diffusion noise is the same stream.
    X_seen = X.copy()
    X_seen[:3, 3] += offset
    X_seen[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    clean.reset(7)
    np.testing.assert_allclose(a, clean.infer({"state": q, "object_poses": {body: X_seen}})["actions"], atol=1e-6)
    clean.reset(7)
    assert np.abs(a - clean.infer({"state": q, "object_poses": {body: X}})["actions"]).max() > 1e-4
    # Fixed within the episode, redrawn (deterministically) with the next seed; the offset does
    # not depend on whether the yaw is perturbed.
    noisy.infer({"state": q, "object_poses": {body: X}})
    np.testing.assert_array_equal(noisy.pose_error(body)[0], offset)
    noisy.reset(8)
    other = noisy.pose_error(body)[0]
    noisy.reset(7)
    assert not np.allclose(other, offset) and np.array_equal(noisy.pose_error(body)[0], offset)
    only_position = resolve_policy(f"{tmp_path / 'p'}?position_noise=0.02")
    only_position.reset(7)
    assert np.array_equal(only_position.pose_error(body)[0], offset) and only_position.pose_error(body)[1] == 0
    # Bad options name the problem.
    with pytest.raises(PolicyLoadError, match="unknown policy option 'noise'"):
        resolve_policy(f"{tmp_path / 'p'}?noise=0.02")
    with pytest.raises(PolicyLoadError, match="not a number"):
        resolve_policy(f"{tmp_path / 'p'}?position_noise=two")
    with pytest.raises(PolicyLoadError, match=">= 0"):
        resolve_policy(f"{tmp_path / 'p'}?yaw_noise=-1")
    with pytest.raises(PolicyLoadError, match="privileged checkpoints"):
        resolve_policy(f"{VIT_CHECKPOINT}?position_noise=0.02")


@pytest.mark.slow
def test_divla_over_object_tokens_trains_on_the_subtask_phrases_resumes_exactly_and_reasons(expert_dir, tmp_path):
    kw = dict(encoder="lm", action_space="tcp", denoiser="mlp", hide_sorted=True)
    _run(expert_dir, tmp_path / "whole", **kw)
    _run(expert_dir, tmp_path / "split", stop_at=2, **kw)
    _run(expert_dir, tmp_path / "split", resume=True, **kw)
    whole = load_file(str(tmp_path / "whole" / "model.safetensors"))
    split = load_file(str(tmp_path / "split" / "model.safetensors"))
    assert any(k.startswith("blocks.") for k in whole) and not any(k.startswith("encoder.") for k in whole)
    assert all(torch.equal(whole[k], split[k]) for k in whole)
    header, *rows = (tmp_path / "whole" / "train_log.csv").read_text().splitlines()
    loss, diff, ntp = (float(v) for v in rows[-1].split(",")[1:4])
    assert ntp > 0 and loss == pytest.approx(diff + 10 * ntp, rel=1e-3)  # L = L_diff + 10 L_ntp
    arrays = slot_arrays.build_arrays(expert_dir, 16, progress=False)
    assert len(arrays["reasoning"]) == len(arrays["obs"]) and "" not in set(arrays["reasoning"])
    policy = slot_runtime.PrivilegedPolicy.from_checkpoint(tmp_path / "whole")
    X = np.eye(4)
    X[:3, 3] = [0.5, 0.1, 0.02]
    out = policy.infer({"state": arrays["state"][0].astype(float), "joint_state": np.zeros(16),
                        "object_poses": {"x_0": X}, "instruction": str(arrays["instruction"][0])})
    assert out["actions"].shape == (16, 8) and np.isfinite(out["actions"]).all()
    assert isinstance(out["reasoning"], str)  # whatever 4 steps taught it, decoded words
    with pytest.raises(privileged.UsageError, match="different options"):
        _run(expert_dir, tmp_path / "whole", resume=True, **{**kw, "reasoning_injection": False})
    with pytest.raises(privileged.UsageError, match="needs --encoder lm"):
        _run(expert_dir, tmp_path / "x", reasoning_injection=False)
    # hold=K: a new phrase takes over only after K queries in a row produced it.
    held = slot_runtime.PrivilegedPolicy.from_checkpoint(tmp_path / "whole", hold=3)
    phrases = iter([[5], [6], [6], [6], [5]])
    held.model._generate = lambda *a, **k: ([next(phrases)], None)  # what each query generates
    given = []
    choose = held._held  # the phrase each query acts on
    held._held = lambda ids: [given.append(choose(ids)[0]) or given[-1]]
    obs = {"state": arrays["state"][0].astype(float), "joint_state": np.zeros(16), "object_poses": {"x_0": X},
           "instruction": str(arrays["instruction"][0])}
    for _ in range(5):
        held.infer(obs)
    assert given == [[5], [5], [5], [6], [6]]
    with pytest.raises(ValueError, match="hold"):
        slot_runtime.PrivilegedPolicy.from_checkpoint(tmp_path / "whole", hold=1.5)
    # --init: a fresh schedule from those weights (the first loss is that of the trained model).
    _run(expert_dir, tmp_path / "ft", init=tmp_path / "whole", **kw)
    ft = load_file(str(tmp_path / "ft" / "model.safetensors"))
    assert ft.keys() == whole.keys() and not all(torch.equal(ft[k], whole[k]) for k in ft)
    with pytest.raises(privileged.UsageError, match="do not fit"):
        _run(expert_dir, tmp_path / "ft2", init=tmp_path / "whole", action_space="tcp", denoiser="mlp")
    # --slot-skip from those weights: only the new MLP starts fresh.
    _run(expert_dir, tmp_path / "skip", init=tmp_path / "whole", slot_skip=True, **kw)
    skip = load_file(str(tmp_path / "skip" / "model.safetensors"))
    assert {k for k in skip if not k.startswith("slot_mlp.")} == set(whole) and len(skip) > len(whole)
    assert slot_runtime.PrivilegedPolicy.from_checkpoint(tmp_path / "skip").model.config.lm.slot_skip
    with pytest.raises(privileged.UsageError, match="--slot-skip needs --encoder lm"):
        _run(expert_dir, tmp_path / "x", slot_skip=True)


@pytest.mark.parametrize("field, value, words", [
    ("steps", 0, "--steps must be >= 1, got steps=0"),
    ("threads", 0, "--threads must be >= 1, got threads=0"),
    ("lr", -1.0, "--lr must be > 0, got lr=-1.0"),
    ("encoder", "cnn", "--encoder must be one of"),
    ("slot_skip", True, "--slot-skip needs --encoder lm"),
])
def test_slot_policy_config_names_the_bad_field_in_one_line(tmp_path, capsys, field, value, words):
    with pytest.raises(privileged.UsageError) as e:
        slot_policy.SlotPolicyTrainConfig(**{"data": tmp_path, "steps": 4, "out": tmp_path / "o", field: value})
    assert words in str(e.value) and "\n" not in str(e.value)
    if field in ("steps", "threads", "lr", "slot_skip"):  # argparse's choices refuse the encoder first
        flag = "--" + field.replace("_", "-")
        argv = ["--data", str(tmp_path), "--out", str(tmp_path / "o")]
        argv += [flag] if value is True else [flag, str(value)]
        argv += [] if field == "steps" else ["--steps", "4"]
        assert privileged.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and words in err
    assert not (tmp_path / "o").exists()


def test_resume_refuses_a_changed_option_and_reads_runs_saved_before_newer_options(tmp_path):
    c = slot_policy.SlotPolicyTrainConfig(data=tmp_path, steps=4, out=tmp_path / "o")
    saved = c.saved_options()
    legacy = slot_policy.added_later()
    assert common.changed_options(saved, c.saved_options(), legacy) == []
    lr = slot_policy.SlotPolicyTrainConfig(data=tmp_path, steps=4, out=tmp_path / "o", lr=3e-4)
    assert common.changed_options(saved, lr.saved_options(), legacy) == ["lr"]
    # A run saved before --slot-order existed used identity order, which the default is not.
    old = {k: v for k, v in saved.items() if k not in legacy}
    assert common.changed_options(old, c.saved_options(), legacy) == ["slot_order"]
    ident = slot_policy.SlotPolicyTrainConfig(data=tmp_path, steps=4, out=tmp_path / "o", slot_order="identity")
    assert common.changed_options(old, ident.saved_options(), legacy) == []
    # Through run(): the error names the option, with the saved and the given value.
    (tmp_path / "o").mkdir()
    torch.save({"options": old}, tmp_path / "o" / slot_policy.STATE_FILE)
    with pytest.raises(privileged.UsageError, match=r"different options .*'slot_order': \('identity', 'nearest'\)"):
        slot_policy.run(c.data, steps=4, out=c.out, resume=True)


def test_the_subgoal_head_learns_the_row_at_each_phrases_end_and_adds_its_loss(expert_dir, tmp_path):
    arrays = slot_arrays.build_arrays(expert_dir, 16, progress=False, action_space="tcp")
    sub, where, reasoning = arrays["subgoal"], arrays["where"], np.array(arrays["reasoning"])
    assert sub.shape == (len(arrays["obs"]), arrays["actions"].shape[2])
    ends = np.flatnonzero(np.r_[(reasoning[1:] != reasoning[:-1]) | (where[1:, 0] != where[:-1, 0]), True])
    assert len(ends) > 1
    # The last tick of each phrase is its own subgoal (row 0 of its chunk is its action) ...
    np.testing.assert_array_equal(sub[ends], arrays["actions"][ends, 0])
    # ... and every tick of the phrase has that same subgoal.
    starts = np.r_[0, ends[:-1] + 1]
    for a, b in zip(starts, ends):
        assert (sub[a:b + 1] == sub[b]).all()
    kw = dict(encoder="lm", action_space="tcp", denoiser="mlp")
    _run(expert_dir, tmp_path / "sg", subgoal_weight=1.0, **kw)
    header, *rows = (tmp_path / "sg" / "train_log.csv").read_text().splitlines()
    loss, diff, ntp = (float(v) for v in rows[-1].split(",")[1:4])
    assert loss > diff + 10 * ntp + 1e-4  # + 1.0 L_subgoal
    weights = load_file(str(tmp_path / "sg" / "model.safetensors"))
    assert any(k.startswith("subgoal_head.") for k in weights)
    policy = slot_runtime.PrivilegedPolicy.from_checkpoint(tmp_path / "sg")
    assert policy.model.config.subgoal_weight == 1.0
    with pytest.raises(privileged.UsageError, match="different options"):
        _run(expert_dir, tmp_path / "sg", resume=True, subgoal_weight=0.5, **kw)
    with pytest.raises(privileged.UsageError, match="--subgoal-weight must be >= 0"):
        _run(expert_dir, tmp_path / "x", subgoal_weight=-1.0, **kw)
    # Diffusion Policy (no LM) takes the same head, so the comparison arms can share the recipe.
    _run(expert_dir, tmp_path / "dp", subgoal_weight=1.0, action_space="tcp", denoiser="mlp")
    loss, diff, ntp = (float(v) for v in (tmp_path / "dp" / "train_log.csv").read_text().splitlines()[-1].split(",")[1:4])
    assert ntp == 0 and loss > diff + 1e-4


def test_the_token_pointer_needs_image_tokens_and_the_lm(tmp_path):
    for kw in ({"encoder": "lm"}, {"tokens": tmp_path}):
        with pytest.raises(privileged.UsageError, match="--token-pointer .* needs --tokens and --encoder lm"):
            slot_policy.SlotPolicyTrainConfig(data=tmp_path, steps=4, out=tmp_path / "o", token_pointer=True, **kw)
    with pytest.raises(privileged.UsageError, match="--pointer-values, .* need --token-pointer"):
        slot_policy.SlotPolicyTrainConfig(data=tmp_path, steps=4, out=tmp_path / "o", tokens=tmp_path,
                                          encoder="lm", pointer_values="geometry")
    for kw in ({"pointer_target_weight": 1.0}, {"pointer_yaw_weight": 1.0}):
        with pytest.raises(privileged.UsageError, match="--pointer-yaw-weight shape the pointer: they need --token-pointer"):
            slot_policy.SlotPolicyTrainConfig(data=tmp_path, steps=4, out=tmp_path / "o", tokens=tmp_path,
                                              encoder="lm", **kw)
    for flag in ("target", "yaw"):
        with pytest.raises(privileged.UsageError, match=f"--pointer-{flag}-weight must be >= 0"):
            slot_policy.SlotPolicyTrainConfig(data=tmp_path, steps=4, out=tmp_path / "o", tokens=tmp_path, encoder="lm",
                                              token_pointer=True, pointer_values="geometry_yaw",
                                              **{f"pointer_{flag}_weight": -1.0})
    with pytest.raises(privileged.UsageError, match="--pointer-yaw-weight .* needs --pointer-values geometry_yaw"):
        slot_policy.SlotPolicyTrainConfig(data=tmp_path, steps=4, out=tmp_path / "o", tokens=tmp_path,
                                          encoder="lm", token_pointer=True, pointer_values="geometry",
                                          pointer_yaw_weight=1.0)
