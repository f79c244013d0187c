"""Adapting a Franka model to the bimanual robot: a fresh head, every other weight carried over."""

import dataclasses

import numpy as np
import pytest
import torch

from divla_drake.models.divla.adaptation import adapt_to_embodiment, carried_over
from divla_drake.models.divla.checkpoint import load_checkpoint, save_checkpoint
from divla_drake.models.divla.testing import (
    dummy_stats,
    fake_batch,
    make_untrained_model,
    micro_config,
)

BUSSING_TEXTS = ("Clear the table", "putting the cup on the panel", "throwing the green can into the bin")


def _franka_only(**kw):
    cfg = dataclasses.replace(micro_config(**kw), embodiments=micro_config().embodiments[:1])
    return make_untrained_model(cfg, seed=3)


@pytest.mark.parametrize("had_head", [False, True])
def test_every_franka_weight_is_carried_over_and_the_head_is_fresh(had_head, tmp_path):
    model = make_untrained_model(micro_config(), seed=3) if had_head else _franka_only()
    path = save_checkpoint(model, tmp_path / "franka")
    model = load_checkpoint(path)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    old_vocab = list(model.tokenizer.itos)

    report = adapt_to_embodiment(model, "bimanual", 14, texts=BUSSING_TEXTS,
                                 camera_names=("high", "left_wrist", "right_wrist"), seed=7)

    assert carried_over(before, model, "bimanual") == {"changed": [], "missing": []}
    after = model.state_dict()
    head = [k for k in after if k.startswith("decoder.embodiments.bimanual.")]
    assert head
    assert after["decoder.embodiments.bimanual.action_out.2.weight"].shape == (14, 16)
    if had_head:  # re-initialised, not kept
        assert not any(torch.equal(after[k], before[k]) for k in head if after[k].ndim == 2)
    # The franka head is untouched and still has its statistics; bimanual has none yet.
    assert all(torch.equal(after[k], before[k]) for k in before if ".franka." in k)
    assert model.normalizer.has_stats("franka", "action")
    assert not model.normalizer.has_stats("bimanual", "action")
    # Old ids are stable, the new words are appended and the matrices grew by as many rows.
    assert model.tokenizer.itos[: len(old_vocab)] == old_vocab
    assert {"panel", "throwing", "green", "can"} <= set(report["new_words"])
    n = model.tokenizer.vocab_size
    assert model.backbone.tok_embed.weight.shape[0] == n == model.backbone.lm_head.weight.shape[0]
    assert model.tokenizer.encode_reasoning("putting the cup on the panel").count(model.tokenizer.unk_id) == 0
    assert report["renamed_cameras"] == {"front": "high", "side": "left_wrist", "wrist": "right_wrist"}
    assert model.config.camera_names == ("high", "left_wrist", "right_wrist")
    assert model.config.embodiment("bimanual").action_dim == 14


def test_the_adapted_model_trains_and_round_trips(tmp_path):
    model = _franka_only()
    adapt_to_embodiment(model, "bimanual", 14, texts=BUSSING_TEXTS, seed=0)
    model.set_normalization("bimanual", action=dummy_stats(14, "min_max"), state=dummy_stats(14, "min_max"))
    model.train()
    batch = fake_batch(model, batch_size=2, embodiment="bimanual")
    losses = model.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    losses["loss"].backward()
    grad = model.decoder.embodiments["bimanual"].action_out[2].weight.grad
    assert torch.isfinite(losses["loss"]) and grad is not None and grad.abs().sum() > 0
    path = save_checkpoint(model.eval(), tmp_path / "bimanual")
    again = load_checkpoint(path)
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), again.state_dict().values()))
    assert again.tokenizer.itos == model.tokenizer.itos


def test_camera_count_must_match():
    model = _franka_only()
    with pytest.raises(ValueError, match="3 camera slots"):
        adapt_to_embodiment(model, "bimanual", 14, camera_names=("high", "left_wrist"))


def test_adaptation_leaves_the_global_rng_alone():
    model = _franka_only()
    torch.manual_seed(11)
    expected = torch.rand(3)
    torch.manual_seed(11)
    adapt_to_embodiment(model, "bimanual", 14, seed=5)
    assert torch.equal(torch.rand(3), expected)
    a, b = _franka_only(), _franka_only()
    adapt_to_embodiment(a, "bimanual", 14, seed=5)
    adapt_to_embodiment(b, "bimanual", 14, seed=5)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    assert np.isfinite(a.decoder.embodiments["bimanual"].action_in.weight.detach().numpy()).all()
