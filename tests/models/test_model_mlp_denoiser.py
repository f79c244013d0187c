"""The residual-MLP denoiser: the U-Net's interface, its reasoning FiLM, configs and checkpoints."""

import dataclasses

import numpy as np
import pytest
import torch

from divla_drake.models.common.config_io import ConfigError, config_to_dict
from divla_drake.models.divla.action_decoder import ActionDecoder
from divla_drake.models.divla.checkpoint import load_checkpoint, save_checkpoint
from divla_drake.models.divla.configuration import DecoderConfig, EmbodimentConfig, config_from_dict
from divla_drake.models.divla.mlp_denoiser import ConditionalMLPDenoiser
from divla_drake.models.divla.policy import DiVLAPolicy
from divla_drake.models.divla.presets import get_config
from divla_drake.models.divla.testing import (
    fake_batch,
    fake_obs,
    make_untrained_model,
    micro_config,
)


def test_shapes_and_film_identity_at_zero():
    torch.manual_seed(0)
    net = ConditionalMLPDenoiser(input_dim=6, horizon=8, global_cond_dim=5, diffusion_step_embed_dim=8,
                                 width=32, depth=3)
    x, cond = torch.randn(4, 8, 6), torch.randn(4, 5)
    t = torch.tensor([0, 10, 50, 99])
    out = net(x, t, cond)
    assert out.shape == x.shape and torch.isfinite(out).all()
    zero = [(torch.zeros(4, b.out_channels), torch.zeros(4, b.out_channels)) for b in net.residual_blocks()]
    torch.testing.assert_close(net(x, t, cond, zero), out)
    shifted = [(s, h + 1.0) for s, h in zero]
    assert not torch.allclose(net(x, t, cond, shifted), out)
    # A scalar step broadcasts to the batch; another step gives another prediction.
    torch.testing.assert_close(net(x, torch.tensor(10), cond)[1], out[1])
    assert not torch.allclose(net(x, torch.tensor(90), cond), net(x, torch.tensor(10), cond))
    with pytest.raises(ValueError, match=r"\(B, 8, 6\)"):
        net(torch.randn(4, 7, 6), t, cond)


@pytest.mark.slow
def test_mlp_decoder_learns_a_conditional_mapping():
    """The condition must move the sampled chunk: a regression a denoiser that ignores it fails."""
    torch.manual_seed(0)
    cfg = DecoderConfig(horizon=4, latent_action_dim=8, denoiser="mlp", mlp_width=64, mlp_depth=2,
                        diffusion_step_embed_dim=16, state_embed_dim=4, head_hidden_dim=16,
                        prediction_type="sample")
    dec = ActionDecoder(cfg, cond_dim=1, reasoning_dim=None,
                        embodiments=(EmbodimentConfig("toy", action_dim=2, state_dim=1),))
    opt = torch.optim.AdamW(dec.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    ramp = torch.linspace(0, 1, cfg.horizon)[None, :, None]
    for _ in range(400):
        c = torch.rand(64, 1, generator=g) * 2 - 1
        actions = 0.8 * c[:, :, None] * ramp * torch.tensor([1.0, -1.0])
        loss = dec.loss(actions, None, c, torch.zeros(64, 1), None, "toy", generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    dec.eval()
    c = torch.tensor([[-0.9], [0.0], [0.9]])
    x = dec.sample(c, torch.zeros(3, 1), None, "toy", generator=torch.Generator().manual_seed(1))
    want = 0.8 * c[:, :, None] * ramp * torch.tensor([1.0, -1.0])
    assert (x - want).abs().max() < 0.1, (x - want).abs().max()


def test_divla_with_mlp_denoiser_trains_saves_and_reloads(tmp_path):
    base = micro_config()
    cfg = dataclasses.replace(base, decoder=dataclasses.replace(base.decoder, denoiser="mlp", mlp_width=32,
                                                                mlp_depth=2))
    model = make_untrained_model(cfg, seed=0)
    assert model.decoder.injection is not None  # the reasoning FiLM has one head per MLP block
    assert len(model.decoder.injection.heads) == 2
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    batch = fake_batch(model, batch_size=4)
    losses = []
    for _ in range(15):
        out = model.compute_loss(batch, generator=torch.Generator().manual_seed(0))
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(out["loss"].item())
    assert losses[-1] < losses[0]
    save_checkpoint(model, tmp_path / "ckpt")
    loaded = load_checkpoint(tmp_path / "ckpt")
    assert loaded.config.decoder.denoiser == "mlp"
    obs = fake_obs(cfg)
    a = DiVLAPolicy(model.eval(), seed=3, max_reasoning_tokens=3).infer(obs)
    b = DiVLAPolicy(loaded, seed=3, max_reasoning_tokens=3).infer(obs)
    np.testing.assert_array_equal(a["actions"], b["actions"])


def test_denoiser_config_validation_and_legacy_default():
    with pytest.raises(ConfigError, match="denoiser"):
        DecoderConfig(denoiser="transformer")
    with pytest.raises(ConfigError, match="mlp_width"):
        DecoderConfig(denoiser="mlp", mlp_width=0)
    data = config_to_dict(get_config("tiny"))
    for key in ("denoiser", "mlp_width", "mlp_depth"):
        del data["decoder"][key]
    # A checkpoint from before the option was trained with the U-Net.
    assert config_from_dict(data).decoder.denoiser == "unet"


@pytest.mark.parametrize("denoiser", ["mlp", "unet"])
def test_ddim_with_all_steps_conditions_at_once_is_the_step_by_step_loop(denoiser):
    """sample() computes every block's step condition for the whole DDIM loop in one product
    (issue #38); the loop that recomputes it per step is the reference."""
    torch.manual_seed(0)
    cfg = DecoderConfig(denoiser=denoiser, horizon=8, latent_action_dim=8, down_dims=(16, 32), mlp_width=32,
                        mlp_depth=2, diffusion_step_embed_dim=8, state_embed_dim=4, injection_hidden_dim=8)
    emb = EmbodimentConfig("arm", action_dim=3, state_dim=5)
    dec = ActionDecoder(cfg, 6, 7, (emb,)).eval()
    cond, state, reasoning = torch.randn(2, 6), torch.randn(2, 5), torch.randn(2, 7)
    noise = torch.randn(2, 8, 3)
    fast = dec.sample(cond, state, reasoning, "arm", noise=noise)
    x = noise.clone()
    global_cond, film = dec.condition(cond, state, reasoning, "arm")
    with torch.no_grad():
        for t in dec.infer_scheduler.timesteps:
            out = dec.denoise(x, torch.full((2,), int(t)), global_cond, film, "arm")
            x = dec.infer_scheduler.step(out, int(t), x).prev_sample
    # Float rounding only: a batched product's last bits, which the epsilon DDIM step amplifies
    # (it divides by sqrt(alpha_cumprod), ~0.05 at the first step).
    torch.testing.assert_close(fast, x, rtol=1e-4, atol=1e-4)
    assert not torch.allclose(fast, dec.sample(cond.flip(0), state, reasoning, "arm", noise=noise), atol=1e-3)
