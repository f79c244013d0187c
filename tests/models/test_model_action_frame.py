"""Relative action frame: the head models targets minus the measured state (EmbodimentConfig)."""

import dataclasses

import numpy as np
import pytest
import torch

from divla_drake.models.common.config_io import ConfigError, config_to_dict
from divla_drake.models.divla.configuration import EmbodimentConfig, config_from_dict
from divla_drake.models.divla.policy import DiVLAPolicy
from divla_drake.models.divla.testing import (
    fake_batch,
    fake_obs,
    make_untrained_model,
    micro_config,
)


def _relative_model(seed=0):
    cfg = micro_config()
    cfg.embodiments = tuple(dataclasses.replace(e, action_frame="relative") for e in cfg.embodiments)
    return make_untrained_model(cfg, seed=seed)


def test_relative_needs_matching_widths_and_known_frames():
    assert EmbodimentConfig("franka", 8, 8, "relative").action_frame == "relative"
    with pytest.raises(ConfigError, match="needs action_dim == state_dim"):
        EmbodimentConfig("arm", 7, 14, "relative")
    with pytest.raises(ConfigError, match="action_frame='delta'"):
        EmbodimentConfig("arm", 7, 7, "delta")


def test_checkpoints_without_the_key_load_as_absolute():
    data = config_to_dict(_relative_model().config)
    assert config_from_dict(data).embodiments[0].action_frame == "relative"
    for e in data["embodiments"]:
        del e["action_frame"]  # a checkpoint written before the key existed
    assert {e.action_frame for e in config_from_dict(data).embodiments} == {"absolute"}


def test_frame_round_trip_and_loss_target():
    model = _relative_model()
    batch = fake_batch(model, 3, seed=1)
    rel = model.to_action_frame(batch["actions"], batch["state"], "franka")
    torch.testing.assert_close(rel, batch["actions"] - batch["state"][:, None])
    x = model.normalizer.normalize(rel, "franka", "action")
    torch.testing.assert_close(model.actions_from_normalized(x, batch["state"], "franka"),
                               batch["actions"], atol=1e-5, rtol=0)
    # The absolute model leaves actions alone.
    absolute = make_untrained_model(micro_config(), seed=0)
    assert absolute.to_action_frame(batch["actions"], batch["state"], "franka") is batch["actions"]
    assert torch.isfinite(model.compute_loss(batch)["loss"])


def test_policy_actions_follow_the_state_in_the_relative_frame():
    """Same weights, same noise: moving the measured state shifts a relative model's targets by
    exactly that much once the decoder ignores the state (its state lift zeroed)."""
    model = _relative_model()
    with torch.no_grad():
        for p in model.decoder.embodiments["franka"].state_encoder.parameters():
            p.zero_()
    policy = DiVLAPolicy(model, seed=0)
    obs = fake_obs(model.config, seed=2)
    a = policy.infer(obs)["actions"]
    policy.reset(0)
    shift = np.linspace(-0.1, 0.1, 8).astype(np.float32)
    b = policy.infer({**obs, "state": np.asarray(obs["state"], np.float32) + shift})["actions"]
    np.testing.assert_allclose(b - a, np.broadcast_to(shift, a.shape), atol=1e-5)


def test_per_step_statistics_scale_each_chunk_step_on_its_own():
    cfg = dataclasses.replace(micro_config(), action_norm_per_step=True)
    cfg.embodiments = tuple(dataclasses.replace(e, action_frame="relative") for e in cfg.embodiments)
    model = make_untrained_model(cfg, seed=0)
    h, d = cfg.decoder.horizon, cfg.embodiments[0].action_dim
    assert model.normalizer.dims["franka"]["action"] == h * d
    # Step k of the chunk spans k + 1 times the range of step 0: each normalizes to the same value.
    half = np.repeat(np.arange(1, h + 1, dtype=np.float32), d) * 0.01
    model.set_normalization("franka", action={"min": -half, "max": half},
                            state={"min": -np.ones(d, np.float32), "max": np.ones(d, np.float32)})
    chunk = torch.from_numpy(half.reshape(1, h, d) * 0.5)
    x = model.normalize_actions(chunk, "franka")
    torch.testing.assert_close(x, torch.full_like(x, 0.5))
    torch.testing.assert_close(model.normalize_actions(x, "franka", inverse=True), chunk)
    batch = fake_batch(model, 2, seed=1)
    assert torch.isfinite(model.compute_loss(batch)["loss"])
    data = config_to_dict(model.config)
    assert config_from_dict(data).action_norm_per_step
    del data["action_norm_per_step"]  # a checkpoint written before the key existed
    assert not config_from_dict(data).action_norm_per_step
    with pytest.raises(ConfigError, match="subgoal"):
        dataclasses.replace(cfg, subgoal_weight=1.0)
