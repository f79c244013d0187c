"""Reasoning injection: an exact identity at init (zero-init FiLM); reasoning-dependent later."""

import copy

import torch

from divla_drake.models.divla.reasoning_injection import ReasoningInjection
from divla_drake.models.divla.testing import fake_batch


def _sample(decoder, reasoning, cond, state, seed=0):
    return decoder.sample(
        cond, state, reasoning, "franka", generator=torch.Generator().manual_seed(seed)
    )


def test_init_is_exactly_independent_of_reasoning(micro_model):
    dec = micro_model.decoder
    assert isinstance(dec.injection, ReasoningInjection)
    for head in dec.injection.heads:
        assert not head.weight.any() and not head.bias.any()
    cfg = micro_model.config
    cond = torch.randn(2, cfg.num_action_tokens * cfg.projection_dim)
    state = torch.randn(2, 8)
    r1, r2 = torch.randn(2, 32), 5 * torch.randn(2, 32)
    a1 = _sample(dec, r1, cond, state)
    assert torch.equal(a1, _sample(dec, r2, cond, state))
    assert torch.equal(a1, _sample(dec, None, cond, state))  # same as no injection at all


def test_full_model_at_init_matches_model_without_injection(micro_model):
    # Through the whole model too: with zero-init heads, removing the module changes nothing.
    no_inj = copy.deepcopy(micro_model)
    no_inj.decoder.injection = None
    b = fake_batch(micro_model, 2)
    kw = {"max_reasoning_tokens": 4}
    out = micro_model.predict_action_chunk(
        b["images"], b["state"], ["pick", "sort"], **kw, generator=torch.Generator().manual_seed(3)
    )
    ref = no_inj.predict_action_chunk(
        b["images"], b["state"], ["pick", "sort"], **kw, generator=torch.Generator().manual_seed(3)
    )
    assert torch.equal(out["actions"], ref["actions"])


def test_actions_depend_on_reasoning_after_training(micro_model):
    model = micro_model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    for step in range(5):
        loss = model.compute_loss(fake_batch(model, 4, seed=step), generator=g)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert any(head.weight.any() for head in model.decoder.injection.heads)
    model.eval()
    dec, cfg = model.decoder, model.config
    cond, state = torch.randn(2, cfg.num_action_tokens * cfg.projection_dim), torch.randn(2, 8)
    a1 = _sample(dec, torch.randn(2, 32), cond, state)
    a2 = _sample(dec, 5 * torch.randn(2, 32), cond, state)
    assert (a1 - a2).abs().max() > 1e-4
