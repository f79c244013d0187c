"""The pixel DiVLA's run time and data (issue #36): procedural instances that never resemble an
unseen one, the encoder's labels, and a checkpoint behind its frozen encoder as a policy on the
views, the joint state and the instruction alone."""

import json
import math

import numpy as np
import pytest
import torch

from divla_drake.models.baselines.checkpoint import save_privileged
from divla_drake.models.baselines.pixel_divla import PixelDiVLA
from divla_drake.models.baselines.slot_config import ObjectLMConfig, PrivilegedConfig
from divla_drake.models.common.config_io import ConfigError
from divla_drake.models.common.tokenizer import WordTokenizer
from divla_drake.models.divla.configuration import DecoderConfig, EmbodimentConfig
from divla_drake.models.perception.category_encoder import CategoryEncoder
from divla_drake.objects import CATEGORIES, library
from divla_drake.policies.pixel import PixelPolicy
from divla_drake.policies.resolve import PolicyLoadError, resolve_policy
from divla_drake.scenario import ScenarioError, load_scenario
from divla_drake.scene import variety
from divla_drake.sorting_scene import sample_layout
from divla_drake.training.category_encoder import SIGMA_CELLS, save_encoder, targets

INSTRUCTION = "Sort all items into corresponding areas"


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def test_procedural_instances_never_resemble_an_unseen_one():
    rng = np.random.default_rng(0)
    unseen = library("unseen")
    for _ in range(2000):
        cat = CATEGORIES[int(rng.integers(4))]
        spec = variety.variety_object(cat, rng)
        assert spec.category == cat and spec.split == "seen" and spec.name.startswith("variety_")
        assert spec.display == f"{spec.color} {cat.replace('_', ' ')}"
        body = np.array(spec.parts[0].rgba[:3])
        for u in unseen:
            if u.category == cat and cat != "hex_key":
                assert np.linalg.norm(body - np.array(u.parts[0].rgba[:3])) >= variety.NEAR
        if cat == "hex_key":  # the L-key's two bars, never a screwdriver's handle or a t-handle
            assert len(spec.parts) == 2 and spec.parts[0].size[1] == spec.parts[0].size[2]
    assert "green" not in variety.allowed_colours("toy_car")
    assert "purple" not in variety.allowed_colours("knit_glove")
    assert "orange" not in variety.allowed_colours("stuffed_toy")


def test_variety_replaces_objects_by_instances_of_their_category_and_keeps_the_rest():
    base = load_scenario("sorting")
    mixed = load_scenario("sorting", name="sorting_variety")
    assert mixed.variety == 0.5
    replaced = 0
    for seed in range(100000, 100030):
        a, b = sample_layout(base, seed).objects, sample_layout(mixed, seed).objects
        assert [o.spec.category for o in a] == [o.spec.category for o in b]
        for x, y in zip(a, b):
            if y.spec.name.startswith("variety_"):
                replaced += 1
            else:
                assert x.spec is y.spec
        assert sample_layout(mixed, seed) == sample_layout(mixed, seed)
    assert 0.3 < replaced / sum(len(sample_layout(base, s).objects) for s in range(100000, 100030)) < 0.7
    with pytest.raises(ScenarioError, match="variety=0.5 needs a seen setting"):
        mixed.replace(setting="mixed").validate()
    # The corrective scenario draws the same layouts; only its expert's hovers differ.
    corrective = load_scenario("sorting", name="sorting_variety_corrective")
    assert corrective.expert_hover_error == [0.015, 0.06] and base.expert_hover_error == [0.0, 0.0]
    assert all(sample_layout(corrective, s) == sample_layout(mixed, s) for s in range(100000, 100010))
    with pytest.raises(ScenarioError, match=r"expert_hover_error=\[0.05, 0.01\] must be"):
        corrective.replace(expert_hover_error=[0.05, 0.01]).validate()
    assert corrective.expert_error_share == 1.0
    assert load_scenario("sorting", name="sorting_variety_corrective_half").expert_error_share == 0.5
    with pytest.raises(ScenarioError, match="expert_error_share"):
        corrective.replace(expert_error_share=2.0).validate()


def test_encoder_targets_peak_at_each_visible_object_of_its_category():
    labels = {"uv": np.array([[[[0.5, 0.25], [np.nan, np.nan]]]], np.float32),  # (1 sample, 1 view, 2 objects)
              "cat": np.array([[2, 0]]), "col": np.array([[1, 0]]), "rot": np.zeros((1, 1, 2, 4), np.float32)}
    t = targets(labels, np.array([0]), 8, 4)
    assert t["heat"].shape == (1, 4, 8, 8)
    assert t["heat"][0, 2, 2, 4] == 1.0 and t["heat"][0, 0].max() == 0  # the absent object: no peak
    assert t["cell"].tolist() == [2 * 8 + 4] and t["colour"].tolist() == [1]
    # A neighbour cell: the Gaussian of its centre's distance (in cells) to the point (4.0, 2.0).
    near = float(t["heat"][0, 2, 2, 5])
    assert near == pytest.approx(np.exp(-((5.5 - 4.0) ** 2 + (2.5 - 2.0) ** 2) / (2 * SIGMA_CELLS ** 2)), rel=1e-5)


def _pipeline(tmp_path):
    cameras = load_scenario("sorting").cameras
    torch.manual_seed(0)
    net = CategoryEncoder(4, 5, len(cameras), width=8, feat_dim=4, tokens_per_view=2)
    save_encoder(net, tmp_path / "encoder", colours=["red", "blue", "white", "grey", "black"], cameras=cameras)
    emb = EmbodimentConfig("franka", 10, 10, action_frame="relative")
    cfg = PrivilegedConfig(identities=tuple(CATEGORIES), image_tokens=(len(cameras), 2, net.token_dim),
                           embodiment=emb, action_space="tcp", slot_order="nearest", velocity_scale=(1.0,) * 8,
                           decoder=DecoderConfig(prediction_type="sample", denoiser="mlp", horizon=8,
                                                 mlp_width=32, mlp_depth=2), n_action_steps=4,
                           lm=ObjectLMConfig(width=32, layers=1, heads=2, num_action_tokens=2))
    model = PixelDiVLA(cfg, WordTokenizer.build([INSTRUCTION, "grabbing the red toy car"]))
    model.set_normalization(action={"min": [-1.0] * 10, "max": [1.0] * 10}, state={"min": [-1.0] * 10, "max": [1.0] * 10})
    save_privileged(model.eval(), tmp_path / "policy")
    (tmp_path / "pipeline.json").write_text(json.dumps({"policy": "policy", "encoder": "encoder"}))
    return cameras


def _views_obs(cameras, seed: int) -> dict:
    """Random views of the station's cameras, a fixed arm state at rest and the instruction."""
    rng = np.random.default_rng(seed)
    return {"images": {c.name: rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for c in cameras},
            "state": np.array([0.1, -0.4, 0.0, -2.3, 0.0, 2.0, 0.8, 0.04]), "instruction": INSTRUCTION,
            "joint_state": np.zeros(18)}


def test_a_pixel_pipeline_acts_on_the_views_state_and_instruction_alone(tmp_path):
    cameras = _pipeline(tmp_path)
    policy = resolve_policy(str(tmp_path))
    assert isinstance(policy, PixelPolicy) and policy.observes_object_poses is False
    obs = _views_obs(cameras, seed=0)
    policy.reset(0)
    out = policy.infer(obs)
    assert out["actions"].shape == (8, 8) and np.isfinite(out["actions"]).all()
    assert isinstance(out["reasoning"], str)
    assert policy.last_tokens.shape == (len(cameras), 2, 3 + 4 + 4)
    policy.reset(0)
    np.testing.assert_array_equal(policy.infer(obs)["actions"], out["actions"])  # same seed, same chunk
    del obs["images"][cameras[0].name]
    with pytest.raises(ValueError, match="lacks"):
        policy.infer(obs)


def test_the_ddim_steps_option_samples_in_that_many_steps_on_its_own_copy(tmp_path):
    cameras = _pipeline(tmp_path)
    obs = _views_obs(cameras, seed=0)
    trained = resolve_policy(str(tmp_path))
    fast = resolve_policy(f"{tmp_path}?ddim_steps=3")
    assert fast.policy.model is not trained.policy.model
    assert trained.policy.model.config.decoder.num_inference_steps == 10
    calls = []
    for policy in (trained, fast):
        dec = policy.policy.model.decoder
        dec.denoise = lambda *a, _f=dec.denoise, **k: calls.append(1) or _f(*a, **k)
        policy.reset(0)
        out = policy.infer(obs)
        del dec.denoise
        assert np.isfinite(out["actions"]).all()
    assert len(calls) == 10 + 3
    for bad in ("0", "2.5", "1000"):
        with pytest.raises(PolicyLoadError, match="ddim_steps must be a whole number in \\[1, 100\\]"):
            resolve_policy(f"{tmp_path}?ddim_steps={bad}")


def test_a_pixel_checkpoint_without_its_encoder_is_named(tmp_path):
    _pipeline(tmp_path)
    with pytest.raises(PolicyLoadError, match="reads image tokens: pass its encoder"):
        resolve_policy(str(tmp_path / "policy"))
    (tmp_path / "encoder" / "encoder.pt").write_bytes(b"cut")
    with pytest.raises(PolicyLoadError, match="not a readable encoder"):
        resolve_policy(f"{tmp_path / 'policy'}?encoder={tmp_path / 'encoder'}")


def test_the_counterfactual_measures_how_far_the_named_object_pulls_the_chunk():
    from types import SimpleNamespace

    from divla_drake import counterfactual

    a, b = np.array([0.5, 0.0]), np.array([0.5, 0.2])

    class Follows:  # ends at whichever object the phrase names
        config = SimpleNamespace(action_space="tcp")

        def predict(self, obs, state, instructions, generator=None, reasoning=None):
            end = b if "lamb" in reasoning[0] else a
            rows = np.zeros((1, 4, 10), np.float32)
            rows[0, :, :2] = end
            return {"actions": torch.from_numpy(rows)}

    arrays = {"obs": np.zeros((3, 5), np.float32), "state": np.zeros((3, 10), np.float32),
              "instruction": [INSTRUCTION] * 3}
    frames = [{"sample": i, "a_xy": a.tolist(), "b_xy": b.tolist(), "phrase": "grabbing the red toy car",
               "b_phrase": "grabbing the white lamb"} for i in range(3)]
    r = counterfactual.measure(Follows(), arrays, frames)
    assert r["frames"] == 3 and r["shift_cm_mean"] == pytest.approx(20.0)
    assert r["toward_share"] == 1.0 and r["closer_share"] == 1.0
    Follows.predict = lambda self, obs, state, ins, generator=None, reasoning=None: {
        "actions": torch.from_numpy(np.tile(np.r_[a, np.zeros(8)].astype(np.float32), (1, 4, 1)))}
    r = counterfactual.measure(Follows(), arrays, frames)  # deaf to the phrase
    assert r["shift_cm_mean"] == 0.0 and r["toward_share"] == 0.0


def test_a_pixel_pipeline_is_served_and_answers_as_in_process(tmp_path):
    """Issue #39: the sorting default (a pixel pipeline) can be served; each connection has its own
    policy state, and a remote reply equals the in-process one."""
    from divla_drake import serve
    from divla_drake.systems.remote_policy import RemotePolicy

    cameras = _pipeline(tmp_path)
    obs = _views_obs(cameras, seed=1)
    local = resolve_policy(str(tmp_path))
    server = serve.PolicyServer.from_checkpoint(tmp_path, port=0)
    with server.running() as url, RemotePolicy(url, timeout_s=60) as client:
        assert client.metadata["camera_names"] == [c.name for c in cameras]
        assert client.metadata["n_action_steps"] == local.n_action_steps == 4
        client.reset(3)
        local.reset(3)
        expected = [local.infer(obs) for _ in range(2)]
        for k in range(2):  # the second query continues the same generator on both sides
            remote = client.infer(obs)
            assert remote["reasoning"] == expected[k]["reasoning"]
            np.testing.assert_allclose(remote["actions"], expected[k]["actions"], rtol=0, atol=1e-6)
        with RemotePolicy(url, timeout_s=60) as other:  # a second client does not disturb the first
            client.reset(3)
            other.reset(3)
            for k in range(2):
                np.testing.assert_allclose(client.infer(obs)["actions"], expected[k]["actions"], atol=1e-6)
                np.testing.assert_allclose(other.infer(obs)["actions"], expected[k]["actions"], atol=1e-6)


def test_token_fourier_features_resolve_a_token_coordinate_and_reach_both_paths():
    from divla_drake.models.baselines.slots import expand_image_tokens

    v, k, d, bands = 2, 3, 5, 4
    obs = torch.rand(2, v * k * d + 8)
    out = expand_image_tokens(obs, (v, k, d), bands)
    assert out.shape == (2, v * k * (d + 4 * bands) + 8)
    t = out[:, :v * k * (d + 4 * bands)].reshape(2, v * k, d + 4 * bands)
    raw = obs[:, :v * k * d].reshape(2, v * k, d)
    torch.testing.assert_close(t[..., :d], raw)  # the token itself is unchanged
    torch.testing.assert_close(out[:, -8:], obs[:, -8:])  # and so are the velocities after it
    # Band j of u is sin(2^j pi u): the finest band tells apart coordinates 1/64 of a view apart.
    torch.testing.assert_close(t[..., d + bands - 1], torch.sin(math.pi * 2 ** (bands - 1) * raw[..., 0]))
    torch.testing.assert_close(t[..., d + 2 * bands], torch.cos(math.pi * raw[..., 0]))
    assert expand_image_tokens(obs, (v, k, d), 0) is obs

    emb = EmbodimentConfig("franka", 10, 10, action_frame="relative")
    base = dict(identities=tuple(CATEGORIES), image_tokens=(v, k, d), embodiment=emb, action_space="tcp",
                slot_order="nearest", velocity_scale=(1.0,) * 8,
                decoder=DecoderConfig(prediction_type="sample", denoiser="mlp", horizon=8, mlp_width=32, mlp_depth=2),
                n_action_steps=4, lm=ObjectLMConfig(width=32, layers=1, heads=2, num_action_tokens=2, slot_skip=True))
    model = PixelDiVLA(PrivilegedConfig(**base, token_fourier=bands), WordTokenizer.build([INSTRUCTION, "grabbing"]))
    assert model.slot_in.in_features == d + 4 * bands
    assert model.slot_mlp[0].in_features == v * k * (d + 4 * bands) + 8
    state = torch.zeros(2, 10)
    model.set_normalization(action={"min": [-1.0] * 10, "max": [1.0] * 10}, state={"min": [-1.0] * 10, "max": [1.0] * 10})
    # Moving one token by 1/64 of the view changes the prefix it reads (a linear layer over the raw
    # coordinate would change it by 1/64 of one weight).
    moved = obs.clone()
    moved[:, 0] += 1 / 64
    assert (model._prefix(moved, state) - model._prefix(obs, state)).abs().max() > 1e-3
    with pytest.raises(ConfigError, match="token_fourier"):
        PrivilegedConfig(**{**base, "image_tokens": None}, token_fourier=2)


def test_the_token_cache_of_a_grown_directory_reuses_its_ticks_and_computes_the_new_ones(expert_dir, tmp_path):
    import shutil

    from divla_drake.training.category_encoder import cache_tokens

    data = tmp_path / "data"
    shutil.copytree(expert_dir, data)
    _pipeline(tmp_path)
    path = cache_tokens(tmp_path / "encoder", data, stride=4, threads=1)
    with np.load(path) as z:
        fresh, n_old = z["tokens"].copy(), len(z["files"])
        marked = {k: z[k] for k in z.files}
    assert np.abs(fresh).max() > 0
    # Mark the cached ticks (zeros) to tell a reused tick from a recomputed one.
    np.savez(path, **{**marked, "tokens": np.zeros_like(fresh)})
    # The directory grows by a second episode (collect resuming into it with new seeds).
    entry = json.loads((data / "index.jsonl").read_text().splitlines()[0])
    copy = {**entry, "file": "seen_seed999999.mcap", "seed": 999999}
    shutil.copy(data / entry["file"], data / copy["file"])
    with open(data / "index.jsonl", "a") as f:
        f.write(json.dumps(copy) + "\n")
    cache_tokens(tmp_path / "encoder", data, stride=4, threads=1)
    with np.load(path) as z:
        files, tokens = z["files"], z["tokens"]
    assert len(files) == 2 * n_old and (files == copy["file"]).sum() == n_old
    assert not tokens[files == entry["file"]].any()  # reused, not recomputed
    np.testing.assert_array_equal(tokens[files == copy["file"]], fresh)  # the new episode's, computed
    # A recovery episode the learner finished before its handover: no expert tick, none cached,
    # and the trainer's arrays skip it instead of calling the cache incomplete.
    from divla_drake.training.category_encoder import load_token_cache
    from divla_drake.training.slot_arrays import build_arrays

    done = {**entry, "file": "seen_seed999998_recovery.mcap", "seed": 999998, "kind": "recovery",
            "lead": "ckpt", "expert_from_s": 1e3}
    shutil.copy(data / entry["file"], data / done["file"])
    with open(data / "index.jsonl", "a") as f:
        f.write(json.dumps(done) + "\n")
    cache_tokens(tmp_path / "encoder", data, stride=4, threads=1)
    with np.load(path) as z:
        assert done["file"] not in set(z["files"].tolist()) and len(z["files"]) == 2 * n_old
    arr = build_arrays(data, 8, progress=False, action_space="tcp", tokens=load_token_cache(data, tmp_path / "encoder"))
    used = {arr["dataset"].episodes[e]["file"] for e in arr["where"][:, 0].tolist()}
    assert len(arr["obs"]) == 2 * n_old and used == {entry["file"], copy["file"]}


def test_openloop_scores_a_pixel_pipeline_on_its_cached_tokens(expert_dir, tmp_path, capsys):
    import shutil

    from divla_drake import openloop
    from divla_drake.training.category_encoder import cache_tokens

    data = tmp_path / "data"
    shutil.copytree(expert_dir, data)
    _pipeline(tmp_path)
    cache_tokens(tmp_path / "encoder", data, stride=1, threads=1)
    summaries = {}
    for mode, extra in (("home", []), ("approach", ["--zero-velocity"]), ("approach", ["--teacher-forced"])):
        out = tmp_path / f"{mode}{''.join(extra)}.json"
        assert openloop.main(["--policy", str(tmp_path), "--data", str(data), "--mode", mode, "--samples", "6",
                              "--out", str(out), *extra]) == 0
        s = summaries[(mode, *extra)] = json.loads(out.read_text())
        assert 1 <= s["samples"] <= 6 and s["hold_still_err_cm"] > 0 and s["chunk_end_err_cm"] >= 0
        assert -1 <= s["cos_median"] <= 1
    assert 0 <= summaries[("home",)]["reasoning_exact"] <= 1
    assert summaries[("home",)]["subgoal_err_cm"] is None  # no subgoal head
    assert summaries[("approach", "--zero-velocity")]["zero_velocity"] is True
    tf = summaries[("approach", "--teacher-forced")]
    assert tf["teacher_forced"] is True and tf["reasoning_exact"] is None
    assert "open loop (home, table plane)" in capsys.readouterr().out
    # A policy that does not read image tokens, and --zero-velocity without a mode, are named.
    assert openloop.main(["--policy", "expert", "--data", str(data), "--mode", "home"]) == 2
    assert openloop.main(["--policy", str(tmp_path), "--data", str(data), "--zero-velocity"]) == 2
    err = capsys.readouterr().err
    assert "--policy expert is the scripted expert: drop --mode" in err and "--zero-velocity goes with --mode" in err


def test_the_subgoal_head_is_built_last_trains_the_lm_and_needs_its_target():
    from divla_drake.models.common.tokenizer import collate_text

    v, k, d = 2, 3, 5
    emb = EmbodimentConfig("franka", 10, 10, action_frame="relative")
    base = dict(identities=tuple(CATEGORIES), image_tokens=(v, k, d), embodiment=emb, action_space="tcp",
                slot_order="nearest", decoder=DecoderConfig(prediction_type="sample", denoiser="mlp", horizon=8,
                                                            mlp_width=32, mlp_depth=2),
                n_action_steps=4, lm=ObjectLMConfig(width=32, layers=1, heads=2, num_action_tokens=2))
    tok = WordTokenizer.build([INSTRUCTION, "grabbing the red toy car"])
    models = []
    for w in (0.0, 1.0):
        torch.manual_seed(0)
        m = PixelDiVLA(PrivilegedConfig(**base, subgoal_weight=w), tok)
        m.set_normalization(action={"min": [-1.0] * 10, "max": [1.0] * 10}, state={"min": [-1.0] * 10, "max": [1.0] * 10})
        models.append(m)
    plain, sub = models
    assert plain.subgoal_head is None and sub.subgoal_head is not None
    # Every other weight is drawn as without the head (it is built last).
    own = {n: p for n, p in sub.state_dict().items() if not n.startswith("subgoal_head.")}
    assert own.keys() == plain.state_dict().keys()
    assert all(torch.equal(own[n], p) for n, p in plain.state_dict().items())
    g = torch.Generator().manual_seed(0)
    batch = {"obs": torch.rand(4, v * k * d, generator=g), "state": torch.rand(4, 10, generator=g) - 0.5,
             "actions": torch.rand(4, 8, 10, generator=g) - 0.5, "action_is_pad": torch.zeros(4, 8, dtype=torch.bool),
             **collate_text(tok, [INSTRUCTION] * 4, ["grabbing the red toy car"] * 4, max_len=32, add_eos=True)}
    out = plain.compute_loss(batch, generator=torch.Generator().manual_seed(1))
    assert float(out["subgoal_loss"]) == 0.0
    with pytest.raises(ValueError, match="needs batch\\['subgoal'\\]"):
        sub.compute_loss(batch)
    batch["subgoal"] = torch.rand(4, 10, generator=g) - 0.5
    out = sub.compute_loss(batch, generator=torch.Generator().manual_seed(1))
    base_loss = plain.compute_loss(batch, generator=torch.Generator().manual_seed(1))["loss"]
    assert float(out["subgoal_loss"].detach()) > 0
    torch.testing.assert_close(out["loss"], base_loss + out["subgoal_loss"])
    # Its gradient reaches the LM's image-token input: it teaches the LM where the grasp is.
    out["subgoal_loss"].backward()
    assert sub.slot_in.weight.grad.abs().max() > 0
    # At run time its row is only reported (a diagnostic); the model without it reports none.
    with torch.no_grad():
        pred = sub.predict(batch["obs"], batch["state"], [INSTRUCTION] * 4, generator=torch.Generator().manual_seed(0))
    assert pred["subgoal"].shape == (4, 10) and torch.isfinite(pred["subgoal"]).all()
    assert "subgoal" not in plain.predict(batch["obs"], batch["state"], [INSTRUCTION] * 4)
    with pytest.raises(ConfigError, match="subgoal_weight"):
        PrivilegedConfig(**base, subgoal_weight=-1.0)


def _token_config(v: int, k: int, d: int, **extra) -> dict:
    """PrivilegedConfig fields (all but lm) of a tiny pixel DiVLA over V x K image tokens of width D."""
    return dict(identities=tuple(CATEGORIES), image_tokens=(v, k, d),
                embodiment=EmbodimentConfig("franka", 10, 10, action_frame="relative"), action_space="tcp",
                slot_order="nearest", token_fourier=2,
                decoder=DecoderConfig(prediction_type="sample", denoiser="mlp", horizon=8, mlp_width=32, mlp_depth=2),
                n_action_steps=4, **extra)


def test_the_token_pointer_attends_within_each_view_and_ignores_the_token_order():
    from divla_drake.models.common.tokenizer import collate_text

    v, k, d = 3, 4, 5
    lm = dict(width=32, layers=1, heads=2, num_action_tokens=2)
    base = _token_config(v, k, d)
    tok = WordTokenizer.build([INSTRUCTION, "grabbing the red toy car"])
    torch.manual_seed(0)
    plain = PixelDiVLA(PrivilegedConfig(**base, lm=ObjectLMConfig(**lm)), tok)
    torch.manual_seed(0)
    model = PixelDiVLA(PrivilegedConfig(**base, lm=ObjectLMConfig(**lm, token_pointer=True)), tok)
    own = {n: p for n, p in model.state_dict().items() if not n.startswith("pointer_")}
    assert own.keys() == plain.state_dict().keys()
    assert all(torch.equal(own[n], p) for n, p in plain.state_dict().items())  # built after the rest
    for m in (plain, model):
        m.set_normalization(action={"min": [-1.0] * 10, "max": [1.0] * 10}, state={"min": [-1.0] * 10, "max": [1.0] * 10})
    g = torch.Generator().manual_seed(0)
    obs, states = torch.rand(2, v * k * d, generator=g), torch.randn(2, 2, 32, generator=g)
    picked, weights = model.point(states, obs)
    assert picked.shape == (2, v, d + 8) and weights.shape == (2, v, k)
    torch.testing.assert_close(weights.sum(-1), torch.ones(2, v))
    # The attended token of a view is a convex mix of that view's tokens (u stays in its range).
    u = obs.reshape(2, v, k, d)[..., 0]
    assert ((picked[..., 0] >= u.min(-1).values - 1e-6) & (picked[..., 0] <= u.max(-1).values + 1e-6)).all()
    # Reordering the tokens within each view changes nothing the pointer hands on.
    perm = obs.reshape(2, v, k, d)[:, :, torch.tensor([2, 0, 3, 1])].reshape(2, -1)
    torch.testing.assert_close(model.point(states, perm)[0], picked)
    # Its gradient reaches the action tokens: what the LM carries decides where it points.
    batch = {"obs": obs, "state": torch.zeros(2, 10), "actions": torch.rand(2, 8, 10, generator=g) - 0.5,
             **collate_text(tok, [INSTRUCTION] * 2, ["grabbing the red toy car"] * 2, max_len=32, add_eos=True)}
    model.compute_loss(batch, generator=torch.Generator().manual_seed(1))["loss"].backward()
    assert model.pointer_query.weight.grad.abs().max() > 0 and model.action_tokens.grad.abs().max() > 0
    # At run time the cached generation points from the same action-token states as a full pass.
    with torch.no_grad():
        fast, slow = (model.predict(obs, batch["state"], [INSTRUCTION] * 2, generator=torch.Generator().manual_seed(2),
                                    use_cache=c) for c in (True, False))
    assert fast["reasoning"] == slow["reasoning"]
    torch.testing.assert_close(fast["actions"], slow["actions"], atol=1e-4, rtol=0)
    with pytest.raises(ConfigError, match="token_pointer attends over image tokens"):
        PrivilegedConfig(**{**base, "image_tokens": None, "token_fourier": 0}, lm=ObjectLMConfig(**lm, token_pointer=True))


def test_a_geometry_pointer_hands_on_only_the_attended_image_points():
    v, k, d = 3, 4, 10  # (u, v, score), 4 category scores, a 3-wide feature
    lm = dict(width=32, layers=1, heads=2, num_action_tokens=2, token_pointer=True)
    base = _token_config(v, k, d)
    tok = WordTokenizer.build([INSTRUCTION, "grabbing the red toy car"])
    model = PixelDiVLA(PrivilegedConfig(**base, lm=ObjectLMConfig(**lm, pointer_values="geometry")), tok)
    assert model.pointer_mlp[0].in_features == v * 3
    g = torch.Generator().manual_seed(0)
    obs, states = torch.rand(2, v * k * d, generator=g), torch.randn(2, 2, 32, generator=g)
    picked, weights = model.point(states, obs)
    # The attention's mix of each view's (u, v, score), nothing else of the tokens.
    expected = (weights[..., None] * obs.reshape(2, v, k, d)[..., :3]).sum(2)
    torch.testing.assert_close(picked, expected)
    # geometry_feature: the (u, v, score) and the encoder's feature (after the 4 category scores).
    model = PixelDiVLA(PrivilegedConfig(**base, lm=ObjectLMConfig(**lm, pointer_values="geometry_feature")), tok)
    assert model.pointer_mlp[0].in_features == v * 6
    picked, weights = model.point(states, obs)
    t = obs.reshape(2, v, k, d)
    expected = (weights[..., None] * torch.cat([t[..., :3], t[..., 3 + len(CATEGORIES):]], -1)).sum(2)
    torch.testing.assert_close(picked, expected)
    with pytest.raises(ConfigError, match="pointer_values must be one of"):
        ObjectLMConfig(**lm, pointer_values="features")


def test_a_pointer_subgoal_head_reads_the_attended_values_and_teaches_the_attention():
    from divla_drake.models.common.tokenizer import collate_text

    v, k, d = 3, 4, 7
    lm = dict(width=32, layers=1, heads=2, num_action_tokens=2, token_pointer=True, pointer_values="geometry")
    base = _token_config(v, k, d, subgoal_weight=1.0)
    tok = WordTokenizer.build([INSTRUCTION, "grabbing the red toy car"])
    torch.manual_seed(0)
    model = PixelDiVLA(PrivilegedConfig(**base, lm=ObjectLMConfig(**lm, pointer_subgoal=True)), tok)
    assert model.subgoal_head[0].in_features == v * 3 + 10  # the attended (u, v, score) and the state
    model.set_normalization(action={"min": [-1.0] * 10, "max": [1.0] * 10}, state={"min": [-1.0] * 10, "max": [1.0] * 10})
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(2, v * k * d, generator=g)
    batch = {"obs": obs, "state": torch.zeros(2, 10), "actions": torch.rand(2, 8, 10, generator=g) - 0.5,
             "subgoal": torch.rand(2, 10, generator=g) - 0.5,
             **collate_text(tok, [INSTRUCTION] * 2, ["grabbing the red toy car"] * 2, max_len=32, add_eos=True)}
    out = model.compute_loss(batch, generator=torch.Generator().manual_seed(1))
    assert float(out["subgoal_loss"].detach()) > 0
    out["subgoal_loss"].backward()  # its loss alone reaches the pointer's keys and the action tokens
    assert model.pointer_key.weight.grad.abs().max() > 0 and model.action_tokens.grad.abs().max() > 0
    with torch.no_grad():
        pred = model.predict(obs, batch["state"], [INSTRUCTION] * 2, generator=torch.Generator().manual_seed(0))
    assert pred["subgoal"].shape == (2, 10) and torch.isfinite(pred["subgoal"]).all()
    with pytest.raises(ConfigError, match="pointer_subgoal .* needs lm.token_pointer and subgoal_weight"):
        PrivilegedConfig(**{**base, "subgoal_weight": 0.0}, lm=ObjectLMConfig(**lm, pointer_subgoal=True))


def test_pointer_targets_pick_the_detection_of_the_object_the_phrase_ends_holding():
    from divla_drake.kinematics import PandaKinematics
    from divla_drake.perception.camera import camera_mounts, camera_poses, project
    from divla_drake.perception.rotation import yaw_features
    from divla_drake.training.category_encoder import pointer_targets, pointer_yaws

    cameras = [c for c in load_scenario("sorting").cameras if c.parent == "world"]
    X = PandaKinematics().fk(np.array([0.0, -0.4, 0.0, -2.2, 0.0, 1.8, 0.8]))
    mounts = camera_mounts(cameras)
    objects = np.array([[0.45, 0.10, 0.03], [0.55, -0.12, 0.03]])  # the second is the one grasped
    uv = project(cameras, camera_poses(cameras, mounts, X), objects, crop_area=1.0)  # (V, 2 objects, 2)
    assert not np.isnan(uv).any()
    v, k = len(cameras), 3
    tokens = np.zeros((3, v, k, 7), np.float32)
    for view in range(v):  # token 0: object 0, token 2: object 1, token 1: a weak peak on object 1
        tokens[:, view, 0, :2], tokens[:, view, 0, 2] = uv[view, 0], 0.9
        tokens[:, view, 1, :2], tokens[:, view, 1, 2] = uv[view, 1], 0.1
        tokens[:, view, 2, :2], tokens[:, view, 2, 2] = uv[view, 1] + 0.01, 0.8
    tokens[2, 0, 2, :2] += 0.3  # sample 2: in view 0 the grasped object's detection is elsewhere
    held = objects.copy()
    held[1, 2] += 0.12  # at the phrase's end the grasped object is lifted, in the hand
    tool_end = np.array([held[1] + [0, 0, 0.01], held[1] + [0, 0, 0.01], held[1] + [0, 0, 0.01]])
    tool_end[1] = [0.2, 0.4, 0.3]  # sample 1: the phrase ends with nothing near the tool
    out = pointer_targets(tokens, [X] * 3, np.stack([objects] * 3), np.stack([held] * 3), tool_end, cameras, mounts)
    assert out.shape == (3, v)
    assert out[0].tolist() == [2] * v  # the strong detection nearest the grasped object, not the weak one
    assert out[1].tolist() == [-1] * v
    assert out[2].tolist() == [-1] + [2] * (v - 1)
    # The yaw labels: the grasped object's double-angle yaw in each labelled view, 0 elsewhere.
    c, s_ = np.cos(0.7), np.sin(0.7)
    R = np.stack([np.eye(3), [[c, -s_, 0], [s_, c, 0], [0, 0, 1]]])  # object 1 turned 0.7 rad
    yaw = pointer_yaws(out, [X] * 3, np.stack([R] * 3), np.stack([held] * 3), tool_end, cameras, mounts)
    want = yaw_features(R[1:], camera_poses(cameras, mounts, X))[:, 0, 2:]  # (V, 2)
    np.testing.assert_allclose(yaw[0], want, atol=1e-6)
    assert not yaw[1].any() and not yaw[2, 0].any()
    np.testing.assert_allclose(yaw[2, 1:], want[1:], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(yaw[0], axis=1), 1.0, atol=1e-6)


def _fit_alone(model, batch: dict, key: str, *, lr: float, steps: int) -> float:
    """``steps`` Adam steps on the loss term ``key`` of ``model.compute_loss`` alone; its value after."""
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        model.compute_loss(batch, generator=torch.Generator().manual_seed(1))[key].backward()
        opt.step()
    return float(model.compute_loss(batch)[key].detach())


def test_the_pointer_target_loss_is_the_attention_cross_entropy_and_teaches_the_pointer():
    from divla_drake.models.common.tokenizer import collate_text

    v, k, d = 3, 4, 7
    lm = dict(width=32, layers=1, heads=2, num_action_tokens=2, token_pointer=True, pointer_values="geometry")
    base = _token_config(v, k, d)
    tok = WordTokenizer.build([INSTRUCTION, "grabbing the red toy car"])
    torch.manual_seed(0)
    model = PixelDiVLA(PrivilegedConfig(**base, lm=ObjectLMConfig(**lm, pointer_target_weight=1.0)), tok)
    model.set_normalization(action={"min": [-1.0] * 10, "max": [1.0] * 10}, state={"min": [-1.0] * 10, "max": [1.0] * 10})
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(2, v * k * d, generator=g)
    target = torch.tensor([[1, -1, 0], [3, 2, -1]])
    batch = {"obs": obs, "state": torch.zeros(2, 10), "actions": torch.rand(2, 8, 10, generator=g) - 0.5,
             "pointer_target": target,
             **collate_text(tok, [INSTRUCTION] * 2, ["grabbing the red toy car"] * 2, max_len=32, add_eos=True)}
    captured = []
    point = model.point
    model.point = lambda states, o: captured.append(point(states, o)) or captured[-1]
    out = model.compute_loss(batch, generator=torch.Generator().manual_seed(1))
    w = captured[-1][1]  # (B, V, K)
    expected = -torch.log(torch.stack([w[0, 0, 1], w[0, 2, 0], w[1, 0, 3], w[1, 1, 2]])).mean()
    torch.testing.assert_close(out["pointer_loss"], expected)
    torch.testing.assert_close(out["loss"], out["diffusion_loss"] + 10 * out["ntp_loss"] + out["pointer_loss"])
    model.point = point
    # The loss alone moves the attention onto the targets.
    assert _fit_alone(model, batch, "pointer_loss", lr=3e-3, steps=60) < 0.2 * float(expected.detach())
    none = {**batch, "pointer_target": torch.full((2, 3), -1)}
    assert float(model.compute_loss(none)["pointer_loss"].detach()) == 0.0
    with pytest.raises(ValueError, match="needs batch\\['pointer_target'\\]"):
        model.compute_loss({key: val for key, val in batch.items() if key != "pointer_target"})
    with pytest.raises(ConfigError, match="pointer_target_weight supervises the pointer's attention"):
        PrivilegedConfig(**base, lm=ObjectLMConfig(**{**lm, "token_pointer": False}, pointer_target_weight=1.0))
    with pytest.raises(ConfigError, match="pointer_target_weight must be >= 0"):
        ObjectLMConfig(**lm, pointer_target_weight=-1.0)


def test_a_yaw_pointer_hands_on_a_learned_yaw_and_its_loss_teaches_it():
    from divla_drake.models.common.tokenizer import collate_text

    v, k, d = 3, 4, 10  # (u, v, score), 4 category scores, a 3-wide feature
    lm = dict(width=32, layers=1, heads=2, num_action_tokens=2, token_pointer=True, pointer_values="geometry_yaw")
    base = _token_config(v, k, d)
    tok = WordTokenizer.build([INSTRUCTION, "grabbing the red toy car"])
    torch.manual_seed(0)
    model = PixelDiVLA(PrivilegedConfig(**base, lm=ObjectLMConfig(**lm, pointer_target_weight=1.0,
                                                                   pointer_yaw_weight=1.0)), tok)
    assert model.pointer_mlp[0].in_features == v * 5 and model.pointer_yaw.in_features == 3 + v
    model.set_normalization(action={"min": [-1.0] * 10, "max": [1.0] * 10}, state={"min": [-1.0] * 10, "max": [1.0] * 10})
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(2, v * k * d, generator=g)
    t = obs.reshape(2, v, k, d)
    # The attended values: each view's (u, v, score) and the yaw map of its feature and view.
    picked, weights = model.point(torch.randn(2, 2, 32, generator=g), obs)
    onehot = torch.eye(v)[None, :, None].expand(2, v, k, v)
    yaw = model.pointer_yaw(torch.cat([t[..., 3 + len(CATEGORIES):], onehot], -1))
    torch.testing.assert_close(picked, (weights[..., None] * torch.cat([t[..., :3], yaw], -1)).sum(2))
    # The loss: the squared error of the labelled tokens' yaw maps against the labels.
    target = torch.tensor([[1, -1, 0], [3, 2, -1]])
    label = torch.nn.functional.normalize(torch.randn(2, v, 2, generator=g), dim=-1)
    batch = {"obs": obs, "state": torch.zeros(2, 10), "actions": torch.rand(2, 8, 10, generator=g) - 0.5,
             "pointer_target": target, "pointer_yaw": label,
             **collate_text(tok, [INSTRUCTION] * 2, ["grabbing the red toy car"] * 2, max_len=32, add_eos=True)}
    out = model.compute_loss(batch, generator=torch.Generator().manual_seed(1))
    rows = [(0, 0, 1), (0, 2, 0), (1, 0, 3), (1, 1, 2)]
    expected = torch.stack([((yaw[b, view, i] - label[b, view]) ** 2).sum() for b, view, i in rows]).mean()
    torch.testing.assert_close(out["yaw_loss"], expected)
    torch.testing.assert_close(out["loss"], out["diffusion_loss"] + 10 * out["ntp_loss"] + out["pointer_loss"]
                               + out["yaw_loss"])
    # Its loss alone fits the map to the labels.
    assert _fit_alone(model, batch, "yaw_loss", lr=1e-2, steps=100) < 0.2 * float(expected.detach())
    with pytest.raises(ValueError, match="needs batch\\['pointer_yaw'\\]"):
        model.compute_loss({key: val for key, val in batch.items() if key != "pointer_yaw"})
    with pytest.raises(ConfigError, match="pointer_yaw_weight teaches the pointer's yaw map: it needs"):
        ObjectLMConfig(**{**lm, "pointer_values": "geometry"}, pointer_yaw_weight=1.0)
    with pytest.raises(ConfigError, match="pointer_yaw_weight must be >= 0"):
        ObjectLMConfig(**lm, pointer_yaw_weight=-1.0)


def test_train_pixel_trains_the_pointer_target_loss_on_cached_tokens(expert_dir, tmp_path):
    import shutil

    from divla_drake import train_pixel
    from divla_drake.training.category_encoder import cache_tokens, load_token_cache
    from divla_drake.training.slot_arrays import build_arrays

    data = tmp_path / "data"
    shutil.copytree(expert_dir, data)
    _pipeline(tmp_path)
    cache_tokens(tmp_path / "encoder", data, stride=2, threads=1)
    arr = build_arrays(data, 8, progress=False, action_space="tcp", tokens=load_token_cache(data, tmp_path / "encoder"))
    v, k, _ = arr["image_tokens"]
    assert arr["pointer_target"].shape == (len(arr["obs"]), v)
    assert arr["pointer_target"].min() >= -1 and arr["pointer_target"].max() < k
    labelled = arr["pointer_target"] >= 0  # (the tiny encoder may detect nothing: pointer_yaws' own test has values)
    assert arr["pointer_yaw"].shape == (len(arr["obs"]), v, 2)
    np.testing.assert_allclose(np.linalg.norm(arr["pointer_yaw"][labelled], axis=-1), 1.0, atol=1e-5)
    assert not arr["pointer_yaw"][~labelled].any()
    out = tmp_path / "run"
    assert train_pixel.main(["--data", str(data), "--tokens", str(tmp_path / "encoder"), "--steps", "2",
                             "--batch-size", "8", "--token-pointer", "--pointer-target-weight", "1",
                             "--pointer-values", "geometry_yaw", "--pointer-yaw-weight", "1",
                             "--out", str(out)]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["options"]["pointer_target_weight"] == 1.0 and meta["step"] == 2
    assert meta["options"]["pointer_yaw_weight"] == 1.0
    policy = resolve_policy(f"{out}?encoder={tmp_path / 'encoder'}")
    assert policy.policy.model.config.lm.pointer_target_weight == 1.0
    assert policy.policy.model.config.lm.pointer_yaw_weight == 1.0
