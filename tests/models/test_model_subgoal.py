"""The optional subgoal loss (``DiVLAConfig.subgoal_weight``, not in the paper)."""

import pytest
import torch

from divla_drake.models.divla.checkpoint import load_checkpoint, save_checkpoint
from divla_drake.models.divla.testing import fake_batch, make_untrained_model, micro_config


def test_off_by_default_and_the_paper_loss_is_unchanged():
    model = make_untrained_model(micro_config(), seed=0)
    assert model.subgoal_heads is None
    batch = fake_batch(model, 2, seed=0)
    g = torch.Generator().manual_seed(0)
    losses = model.compute_loss(batch, generator=g)
    assert float(losses["subgoal_loss"]) == 0.0
    expected = losses["diffusion_loss"] + model.config.ntp_weight * losses["ntp_loss"]
    assert torch.allclose(losses["loss"], expected)


def test_weighted_term_adds_to_the_loss_and_trains_the_condition():
    model = make_untrained_model(micro_config(subgoal_weight=2.0), seed=0)
    batch = fake_batch(model, 3, seed=0)
    losses = model.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    sub = losses["subgoal_loss"]
    assert sub.item() > 0
    expected = losses["diffusion_loss"] + model.config.ntp_weight * losses["ntp_loss"] + 2.0 * sub
    assert torch.allclose(losses["loss"], expected)
    # Its gradient reaches the backbone (the action tokens), not only the head.
    model.zero_grad()
    sub.backward()
    assert model.action_tokens.grad is not None and model.action_tokens.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="needs batch\\['subgoal'\\]"):
        model.compute_loss({k: v for k, v in batch.items() if k != "subgoal"})


def test_a_few_steps_fit_the_subgoal_and_the_head_round_trips(tmp_path):
    model = make_untrained_model(micro_config(subgoal_weight=1.0), seed=0)
    batch = fake_batch(model, 4, seed=1)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for i in range(30):
        loss = model.compute_loss(batch, generator=torch.Generator().manual_seed(i))["subgoal_loss"]
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.3 * first
    save_checkpoint(model, tmp_path / "ckpt")
    loaded = load_checkpoint(tmp_path / "ckpt")
    assert loaded.config.subgoal_weight == 1.0
    for a, b in zip(model.subgoal_heads.parameters(), loaded.subgoal_heads.parameters()):
        assert torch.equal(a, b)
    loaded.add_embodiment("other", 5)
    assert loaded.subgoal_heads["other"][-1].out_features == 5
