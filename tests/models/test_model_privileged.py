"""The privileged-state policy network: its observation slots, what it learns, its checkpoint."""

import numpy as np
import pytest
import torch

from divla_drake.models.baselines.checkpoint import load_privileged, save_privileged
from divla_drake.models.baselines.slot_config import PrivilegedConfig
from divla_drake.models.baselines.slot_dp import SlotDiffusionPolicy
from divla_drake.models.baselines.slot_policy import relative_mask
from divla_drake.models.baselines.slots import OBJECT_FEATURES, order_slots, slot_features
from divla_drake.models.baselines.tcp import pose_from_tcp_vector, tcp_vector
from divla_drake.models.common.checkpoint_files import CheckpointError
from divla_drake.models.common.config_io import ConfigError
from divla_drake.models.common.normalization import compute_stats
from divla_drake.models.divla.configuration import DecoderConfig

SMALL = DecoderConfig(horizon=4, latent_action_dim=16, down_dims=(32,), diffusion_step_embed_dim=16,
                      state_embed_dim=8, head_hidden_dim=32, prediction_type="sample")


def _config(**kw):
    return PrivilegedConfig(identities=("cube", "key"), decoder=SMALL, hidden_dim=32, cond_dim=16,
                            n_action_steps=2, **kw)


def test_a_slot_holds_the_pose_in_the_world_and_tool_frames_and_reads_absent_off_the_table():
    X_WT = np.eye(4)
    X_WT[:3, 3] = [0.5, 0.0, 0.3]
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z
    f = slot_features([0.5, 0.1, 0.0], R, X_WT)
    assert f.shape == (OBJECT_FEATURES,) and f[0] == 1.0
    np.testing.assert_allclose(f[4:7], np.array([0.0, 0.1, -0.3]) / 0.3, atol=1e-6)
    np.testing.assert_allclose(f[7:10], R[:, 0]) and np.testing.assert_allclose(f[10:13], R[:, 1])
    assert not slot_features([0.5, 0.1, -0.5], R, X_WT).any()  # fell off the table: all zeros


def test_an_object_in_the_absent_region_reads_absent_and_the_region_is_checked():
    X_WT = np.eye(4)
    region = (0.3, -0.5, -0.03, 0.6, -0.2, 0.08)  # a box on the table
    assert slot_features([0.45, -0.3, 0.02], np.eye(3), X_WT)[0] == 1.0
    assert not slot_features([0.45, -0.3, 0.02], np.eye(3), X_WT, region).any()
    # Carried above the box's walls, or beside it, it is still there.
    assert slot_features([0.45, -0.3, 0.15], np.eye(3), X_WT, region)[0] == 1.0
    assert slot_features([0.45, 0.1, 0.02], np.eye(3), X_WT, region)[0] == 1.0
    assert _config(absent_region=list(region)).absent_region == region
    for bad in ((0.3, -0.5, 0.0), (0.6, -0.5, -0.03, 0.3, -0.2, 0.08)):
        with pytest.raises(ConfigError, match="absent_region"):
            _config(absent_region=bad)


def test_config_rejects_repeated_identities_and_too_many_executed_steps():
    with pytest.raises(ConfigError, match="distinct"):
        PrivilegedConfig(identities=("cube", "cube"))
    with pytest.raises(ConfigError, match="n_action_steps"):
        PrivilegedConfig(identities=("cube",), decoder=SMALL, n_action_steps=5)


def test_nearest_first_slots_put_the_object_by_the_tool_first_with_its_identity():
    n = 3
    obs = torch.zeros(2, n * OBJECT_FEATURES + 2)
    for row, dists in enumerate([(0.5, 0.2, None), (None, 0.9, 0.1)]):  # tool-frame x of each identity
        for j, d in enumerate(dists):
            if d is not None:
                obs[row, j * OBJECT_FEATURES] = 1.0
                obs[row, j * OBJECT_FEATURES + 4] = d
                obs[row, j * OBJECT_FEATURES + 1] = 10 * (j + 1)  # a tag to find the slot by
    obs[:, -2:] = torch.tensor([7.0, 8.0])  # the velocities ride along at the end
    out = order_slots(obs, n, max_objects=2)
    width = OBJECT_FEATURES + n
    assert out.shape == (2, 2 * width + 2)
    first, second = out[:, :width], out[:, width:2 * width]
    assert first[:, 1].tolist() == [20.0, 30.0] and second[:, 1].tolist() == [10.0, 20.0]
    assert first[:, OBJECT_FEATURES:].tolist() == [[0, 1, 0], [0, 0, 1]]
    assert second[:, OBJECT_FEATURES:].tolist() == [[1, 0, 0], [0, 1, 0]]
    assert out[:, -2:].tolist() == [[7.0, 8.0]] * 2
    # With one object, the second block is all zeros (no identity is absent-but-flagged).
    one = order_slots(obs[:, :OBJECT_FEATURES].clone(), 1, max_objects=4)
    assert one.shape == (2, OBJECT_FEATURES + 1) and one[1].abs().sum() == 0
    cfg = _config(slot_order="nearest", max_objects=1)
    assert cfg.obs_dim == 2 * OBJECT_FEATURES and cfg.encoder_dim == OBJECT_FEATURES + 2
    with pytest.raises(ConfigError, match="slot_order"):
        _config(slot_order="random")


def _toy_batch(g, b=64):
    """Two objects; the chunk moves the 2-D "arm" from its state to the present object's x, y."""
    cfg = _config()
    which = torch.randint(0, 2, (b,), generator=g)
    target = torch.rand(b, 2, generator=g) * 2 - 1
    obs = torch.zeros(b, cfg.obs_dim)
    for j in range(2):
        rows = which == j
        obs[rows, j * OBJECT_FEATURES] = 1.0
        obs[rows, j * OBJECT_FEATURES + 1:j * OBJECT_FEATURES + 3] = target[rows]
    state = torch.rand(b, 2, generator=g) * 0.4 - 0.2
    ramp = torch.linspace(0.25, 1.0, 4)[None, :, None]
    actions = state[:, None] + ramp * (target[:, None] - state[:, None])
    return {"obs": obs, "state": state, "actions": actions,
            "action_is_pad": torch.zeros(b, 4, dtype=torch.bool)}


def _toy_model(**kw):
    from divla_drake.models.divla.configuration import EmbodimentConfig

    torch.manual_seed(0)
    model = SlotDiffusionPolicy(_config(embodiment=EmbodimentConfig("toy", 2, 2, action_frame="relative"), **kw))
    big = _toy_batch(torch.Generator().manual_seed(9), 2048)
    rel = (big["actions"] - big["state"][:, None]).reshape(-1, 2).numpy()
    model.set_normalization(action=compute_stats(rel, "min_max"), state=compute_stats(big["state"].numpy(), "min_max"))
    return model


@pytest.mark.slow
@pytest.mark.parametrize("slot_order", ["identity", "nearest"])
def test_it_learns_to_reach_the_object_it_is_shown(slot_order):
    model = _toy_model(slot_order=slot_order)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(400):
        loss = model.compute_loss(_toy_batch(g), generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    test = _toy_batch(torch.Generator().manual_seed(5), 100)
    pred = model.predict_action_chunk(test["obs"], test["state"], generator=torch.Generator().manual_seed(1))
    assert pred.shape == (100, 4, 2) and torch.isfinite(pred).all()
    err = (pred[:, -1] - test["actions"][:, -1]).norm(dim=1)
    spread = (test["actions"][:, -1] - test["actions"][:, -1].mean(0)).norm(dim=1)
    # The end of the chunk follows the object: far below the spread of the targets.
    assert err.median() < 0.25 * spread.median(), (err.median(), spread.median())


def test_checkpoint_round_trip_predicts_the_same_chunks(tmp_path):
    model = _toy_model().eval()
    save_privileged(model, tmp_path / "ckpt", metadata={"step": 3})
    again = load_privileged(tmp_path / "ckpt")
    assert again.config == model.config
    batch = _toy_batch(torch.Generator().manual_seed(2), 5)
    a = model.predict_action_chunk(batch["obs"], batch["state"], generator=torch.Generator().manual_seed(0))
    b = again.predict_action_chunk(batch["obs"], batch["state"], generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, b)
    with pytest.raises(ValueError, match=r"obs must be \(B, 26\)"):
        again.predict_action_chunk(batch["obs"][:, :10], batch["state"])
    with pytest.raises(FileNotFoundError, match="not a privileged-policy checkpoint"):
        load_privileged(tmp_path / "nothing")


def test_a_checkpoint_from_before_the_slot_orders_loads_with_identity_slots(tmp_path):
    import json

    model = _toy_model(slot_order="nearest").eval()
    save_privileged(model, tmp_path / "ckpt")
    path = tmp_path / "ckpt" / "privileged.json"
    cfg = json.loads(path.read_text())
    assert cfg.pop("slot_order") == "nearest" and cfg.pop("max_objects") == 4
    path.write_text(json.dumps(cfg))
    # its encoder reads the identity layout: the weights do not fit, said in one line naming the file
    with pytest.raises(CheckpointError, match="model.safetensors.*size mismatch"):
        load_privileged(tmp_path / "ckpt")
    old = _toy_model()
    save_privileged(old, tmp_path / "old")
    cfg = json.loads((tmp_path / "old" / "privileged.json").read_text())
    del cfg["slot_order"], cfg["max_objects"]
    (tmp_path / "old" / "privileged.json").write_text(json.dumps(cfg))
    assert load_privileged(tmp_path / "old").config.slot_order == "identity"


def test_tool_pose_rows_round_trip_and_keep_the_gripper_absolute():
    Q, _ = np.linalg.qr(np.random.default_rng(2).normal(size=(5, 3, 3)))
    Q[:, :, 2] *= np.sign(np.linalg.det(Q))[:, None]  # proper rotations
    X = np.tile(np.eye(4), (5, 1, 1))
    X[:, :3, :3] = Q
    X[:, :3, 3] = np.random.default_rng(0).uniform(-1, 1, (5, 3))
    v = tcp_vector(X, np.linspace(0, 0.08, 5))
    assert v.shape == (5, 10)
    back, width = pose_from_tcp_vector(v)
    np.testing.assert_allclose(back, X, atol=1e-6)
    np.testing.assert_allclose(width, np.linspace(0, 0.08, 5), atol=1e-7)
    # A predicted row is not exactly orthonormal: Gram-Schmidt makes it a rotation again.
    noisy, _ = pose_from_tcp_vector(v + np.random.default_rng(1).normal(0, 0.05, v.shape))
    R = noisy[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.tile(np.eye(3), (5, 1, 1)), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)

    from divla_drake.models.divla.configuration import EmbodimentConfig

    tcp = _config(action_space="tcp", embodiment=EmbodimentConfig("franka", 10, 10, action_frame="relative"))
    assert relative_mask(tcp).tolist() == [1.0] * 9 + [0.0]
    assert relative_mask(_config(embodiment=EmbodimentConfig("toy", 2, 2))).tolist() == [1.0, 1.0]
    with pytest.raises(ConfigError, match="action_dim = state_dim = 10"):
        _config(action_space="tcp")
