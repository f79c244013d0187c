"""The decoder's optional state dropout (``DecoderConfig.state_dropout``, not in the paper)."""

import dataclasses
import json

import pytest
import torch

from divla_drake.models.common.config_io import ConfigError
from divla_drake.models.divla.checkpoint import load_checkpoint, save_checkpoint
from divla_drake.models.divla.configuration import DecoderConfig
from divla_drake.models.divla.testing import fake_batch, make_untrained_model, micro_config


def _model(p: float):
    cfg = micro_config()
    cfg.decoder = dataclasses.replace(cfg.decoder, state_dropout=p)
    return make_untrained_model(cfg, seed=0)


def _state_part(model, n: int, state: torch.Tensor) -> torch.Tensor:
    cond = torch.randn(n, model.config.decoder.latent_action_dim)  # any width: only the tail is read
    global_cond, _ = model.decoder.condition(cond, state, None, "franka")
    return global_cond[:, cond.shape[1]:]


def test_off_by_default_the_state_reaches_the_condition():
    model = make_untrained_model(micro_config(), seed=0)
    assert model.config.decoder.state_dropout == 0.0
    state = torch.randn(4, 8)
    model.train()
    expected = model.decoder.embodiments["franka"].state_encoder(state)
    assert torch.equal(_state_part(model, 4, state), expected)


def test_partial_dropout_zeroes_whole_samples_in_training_only():
    model = _model(0.5)
    state = torch.randn(400, 8)
    expected = model.decoder.embodiments["franka"].state_encoder(state)
    model.train()
    torch.manual_seed(0)
    got = _state_part(model, 400, state)
    dropped = (got == 0).all(1)
    kept = torch.isclose(got, expected).all(1)
    assert bool((dropped | kept).all())  # a sample keeps all of its embedding or none of it
    assert 150 < int(dropped.sum()) < 250
    model.eval()
    assert torch.equal(_state_part(model, 400, state), expected)


def test_full_dropout_the_state_never_reaches_the_network():
    model = _model(1.0)
    batch = fake_batch(model, 3, seed=0)
    model.train()
    model.compute_loss(batch, generator=torch.Generator().manual_seed(0))["loss"].backward()
    encoder = model.decoder.embodiments["franka"].state_encoder
    assert all(p.grad is None or not p.grad.any() for p in encoder.parameters())
    model.eval()
    # Absolute frame (the micro default), so nothing adds the state back to the output either.
    chunks = [model.predict_action_chunk(batch["images"][:1], torch.full((1, 8), v), ["sort the toys"],
                                         embodiment="franka", reasoning=["grabbing the red toy car"],
                                         generator=torch.Generator().manual_seed(1))["actions"]
              for v in (-0.4, 0.4)]
    assert torch.equal(chunks[0], chunks[1])
    assert not torch.equal(chunks[0], _model(0.0).eval().predict_action_chunk(
        batch["images"][:1], torch.full((1, 8), 0.4), ["sort the toys"], embodiment="franka",
        reasoning=["grabbing the red toy car"], generator=torch.Generator().manual_seed(1))["actions"])


def test_round_trip_old_configs_and_bad_values(tmp_path):
    model = _model(0.25)
    save_checkpoint(model, tmp_path / "ckpt")
    assert load_checkpoint(tmp_path / "ckpt").config.decoder.state_dropout == 0.25
    # A config.json from before the field reads as "no dropout", what such checkpoints trained with.
    path = tmp_path / "ckpt" / "config.json"
    cfg = json.loads(path.read_text())
    del cfg["decoder"]["state_dropout"]
    path.write_text(json.dumps(cfg))
    assert load_checkpoint(tmp_path / "ckpt").config.decoder.state_dropout == 0.0
    for bad in (-0.1, 1.5):
        with pytest.raises(ConfigError, match="state_dropout"):
            DecoderConfig(state_dropout=bad)
