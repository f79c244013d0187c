"""The diffusion decoder learns a two-mode action distribution and samples both modes."""

import pytest
import torch

from divla_drake.models.divla.action_decoder import ActionDecoder
from divla_drake.models.divla.configuration import DecoderConfig, EmbodimentConfig


@pytest.mark.slow
def test_decoder_samples_both_modes_of_a_bimodal_distribution():
    torch.manual_seed(0)
    # A very small U-Net (one level) on 4-step chunks: ~300 steps train it in a few seconds.
    cfg = DecoderConfig(
        horizon=4,
        latent_action_dim=16,
        down_dims=(32,),
        diffusion_step_embed_dim=16,
        state_embed_dim=8,
        head_hidden_dim=32,
    )
    dec = ActionDecoder(
        cfg,
        cond_dim=1,
        reasoning_dim=None,
        embodiments=(EmbodimentConfig("toy", action_dim=2, state_dim=1),),
    )
    opt = torch.optim.AdamW(dec.parameters(), lr=5e-3)
    g = torch.Generator().manual_seed(0)
    b = 64
    cond, state = torch.zeros(b, 1), torch.zeros(b, 1)
    mode = torch.tensor([0.6, -0.4])
    for _ in range(300):
        sign = torch.randint(0, 2, (b, 1, 1), generator=g) * 2.0 - 1.0
        actions = sign * mode + 0.02 * torch.randn(b, cfg.horizon, 2, generator=g)
        loss = dec.loss(actions, None, cond, state, None, "toy", generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    dec.eval()
    n = 200
    x = dec.sample(
        torch.zeros(n, 1),
        torch.zeros(n, 1),
        None,
        "toy",
        generator=torch.Generator().manual_seed(1),
    )
    assert torch.isfinite(x).all()
    chunk_mean = x.mean(1)  # (n, 2)
    positive = chunk_mean[:, 0] > 0
    frac = positive.float().mean().item()
    assert 0.2 < frac < 0.8, f"one mode missing: {frac=:.2f}"
    # Samples sit on the modes, not on their average (which a regressor would predict).
    dist = torch.minimum((chunk_mean - mode).norm(dim=1), (chunk_mean + mode).norm(dim=1))
    assert dist.median() < 0.1, f"{dist.median()=}"
    assert (chunk_mean.norm(dim=1) > 0.3).float().mean() > 0.9
