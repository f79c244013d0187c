"""Diffusion schedules: the paper's DDPM/DDIM settings, and no NaN at the extreme steps."""

import torch

from divla_drake.models.divla.action_decoder import make_schedulers
from divla_drake.models.divla.configuration import DecoderConfig


def test_schedules_match_the_spec():
    ddpm, ddim = make_schedulers(DecoderConfig())
    for s in (ddpm, ddim):
        assert s.config.num_train_timesteps == 100
        assert s.config.beta_schedule == "squaredcos_cap_v2"
        assert s.config.prediction_type == "epsilon" and s.config.clip_sample
    assert [int(t) for t in ddim.timesteps] == list(range(99, 0, -10))  # 10 steps, from pure noise
    assert float(ddim.final_alpha_cumprod) == 1.0  # the last step lands on the clean sample
    assert ddim.alphas_cumprod.dtype == torch.float32


def test_sampling_stays_finite_and_clipped_with_huge_predictions(micro_model):
    dec = micro_model.decoder
    with torch.no_grad():  # a wildly wrong noise prediction, as from an untrained bf16 model
        dec.embodiments["franka"].action_out[-1].weight.mul_(1e4)
    cfg = micro_model.config
    cond = torch.randn(3, cfg.num_action_tokens * cfg.projection_dim)
    x = dec.sample(cond, torch.randn(3, 8), torch.randn(3, 32), "franka",
                   generator=torch.Generator().manual_seed(0))  # fmt: skip
    assert x.dtype == torch.float32 and torch.isfinite(x).all()
    assert x.abs().max() <= 1.0 + 1e-6  # clip_sample keeps the final x0 in [-1, 1]
