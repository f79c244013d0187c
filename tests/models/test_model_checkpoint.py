"""Checkpoints: bit-exact reload, and clear errors for broken ones."""

import json

import numpy as np
import pytest
import torch

from divla_drake.models.common.config_io import ConfigError
from divla_drake.models.common.normalization import MissingStatisticsError
from divla_drake.models.divla.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from divla_drake.models.divla.policy import DiVLAPolicy
from divla_drake.models.divla.testing import (
    fake_batch,
    fake_obs,
    make_untrained_checkpoint,
    make_untrained_model,
    micro_config,
)


def test_save_load_is_bit_exact(tmp_path, micro_model):
    # Perturb a zero-initialised tensor so "exact" is not trivially about zeros.
    with torch.no_grad():
        micro_model.decoder.injection.heads[0].weight.normal_()
    save_checkpoint(micro_model, tmp_path / "ckpt", metadata={"step": 7})
    loaded = load_checkpoint(tmp_path / "ckpt")
    ref, got = micro_model.state_dict(), loaded.state_dict()
    assert ref.keys() == got.keys()
    for k in ref:
        assert ref[k].dtype == got[k].dtype and torch.equal(ref[k], got[k]), k
    assert loaded.config == micro_model.config
    assert loaded.tokenizer.itos == micro_model.tokenizer.itos
    assert loaded.normalizer.to_dict() == micro_model.normalizer.to_dict()
    # Same seed -> the same reasoning and actions from both.
    obs = fake_obs(micro_model.config)
    a = DiVLAPolicy(micro_model.eval(), seed=5, max_reasoning_tokens=4).infer(obs)
    b = DiVLAPolicy(loaded, seed=5, max_reasoning_tokens=4).infer(obs)
    assert a["reasoning"] == b["reasoning"]
    np.testing.assert_array_equal(a["actions"], b["actions"])


def test_make_untrained_checkpoint_loads_into_policy(tmp_path):
    path = make_untrained_checkpoint(tmp_path / "ckpt", vocab_texts=["put the cup on the plate"])
    policy = DiVLAPolicy.from_checkpoint(path)
    assert policy.camera_names == ("front", "side", "wrist")
    assert (policy.image_size, policy.action_dim, policy.state_dim) == (224, 8, 8)
    assert "cup" in policy.model.tokenizer.stoi


def test_missing_directory_is_a_clear_error(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist. Fix"):
        load_checkpoint(tmp_path / "nope")
    with pytest.raises(CheckpointError, match="does not exist"):
        DiVLAPolicy.from_checkpoint(tmp_path / "nope")


def test_incomplete_directory_names_missing_files(tmp_path, micro_model):
    save_checkpoint(micro_model, tmp_path)
    (tmp_path / "normalization.json").unlink()
    with pytest.raises(CheckpointError, match=r"missing \['normalization.json'\]"):
        load_checkpoint(tmp_path)


def test_config_lacking_a_key_names_it(tmp_path, micro_model):
    save_checkpoint(micro_model, tmp_path)
    data = json.loads((tmp_path / "config.json").read_text())
    del data["num_action_tokens"]
    (tmp_path / "config.json").write_text(json.dumps(data))
    with pytest.raises(ConfigError, match=r"config.json.*'num_action_tokens' is missing.*Fix"):
        load_checkpoint(tmp_path)


def test_missing_statistics_raise():
    model = make_untrained_model(micro_config(), with_stats=False)
    with pytest.raises(MissingStatisticsError, match="franka"):
        model.compute_loss(fake_batch(model, 2))
    with pytest.raises(MissingStatisticsError, match="set_normalization"):
        DiVLAPolicy(model)
