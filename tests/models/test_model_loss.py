"""L = L_diff + alpha * L_ntp, and padded action steps contribute nothing."""

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from divla_drake.models.common.tokenizer import IGNORE_INDEX
from divla_drake.models.divla.testing import fake_batch, make_untrained_model, micro_config


def _loss(model, batch, seed=0):
    return model.compute_loss(batch, generator=torch.Generator().manual_seed(seed))


def test_alpha_weighting_is_exact(micro_model):
    batch = fake_batch(micro_model, 3)
    ref = _loss(micro_model, batch)
    assert micro_model.config.ntp_weight == 10.0  # paper §3.2 default
    assert torch.equal(ref["loss"], ref["diffusion_loss"] + 10.0 * ref["ntp_loss"])
    for alpha in (0.0, 1.0, 3.5):
        micro_model.config.ntp_weight = alpha
        out = _loss(micro_model, batch)
        assert torch.equal(out["diffusion_loss"], ref["diffusion_loss"])
        assert torch.equal(out["ntp_loss"], ref["ntp_loss"])
        assert torch.equal(out["loss"], out["diffusion_loss"] + alpha * out["ntp_loss"])


def test_ntp_loss_is_reasoning_cross_entropy(micro_model):
    batch = fake_batch(micro_model, 2)
    out = _loss(micro_model, batch)
    bb = micro_model.backbone(batch["images"], batch["input_ids"], batch["attention_mask"])
    logits, labels = bb.logits[:, :-1], batch["labels"][:, 1:]
    ref = F.cross_entropy(
        logits.reshape(-1, logits.shape[-1]), labels.reshape(-1), ignore_index=IGNORE_INDEX
    )
    torch.testing.assert_close(out["ntp_loss"], ref)


def test_padded_steps_get_no_loss_or_gradient(micro_model):
    batch = fake_batch(micro_model, 2)
    is_pad = batch["action_is_pad"]
    assert is_pad.any() and not is_pad.all()
    captured = {}

    def hook(_module, _inp, out):
        out.retain_grad()
        captured["pred"] = out

    head = micro_model.decoder.embodiments["franka"].action_out
    handle = head.register_forward_hook(hook)
    out = _loss(micro_model, batch)
    out["diffusion_loss"].backward()
    handle.remove()
    grad = captured["pred"].grad  # d L_diff / d predicted noise, (B, H, D)
    assert (grad[is_pad] == 0).all()
    assert (grad[~is_pad] != 0).any()
    # Fully padded batch: nothing to learn from.
    batch["action_is_pad"] = torch.ones_like(is_pad)
    assert _loss(micro_model, batch)["diffusion_loss"].item() == 0.0


def test_dp_baseline_has_no_ntp_loss():
    model = make_untrained_model(micro_config("tiny-dp"))
    assert not hasattr(model, "backbone")
    out = _loss(model, fake_batch(model, 2))
    assert out["ntp_loss"].item() == 0.0
    assert torch.equal(out["loss"], out["diffusion_loss"])
    out["loss"].backward()  # trains through the same code path


def test_no_injection_baseline_trains_through_same_code():
    cfg = micro_config("tiny-no-injection")
    model = make_untrained_model(cfg)
    assert model.decoder.injection is None
    out = _loss(model, fake_batch(model, 2))
    assert out["ntp_loss"].item() > 0
    out["loss"].backward()
    assert dataclasses.asdict(model.config)["reasoning_injection"] is False


def test_diffusion_repeats_draw_more_noise_for_the_same_condition(micro_model):
    """repeats=M is the plain loss over every sample repeated M times (same generator), so it
    averages M noise draws per VLM pass; ntp is untouched."""
    batch = fake_batch(micro_model, 2)
    micro_model.eval()  # no dropout: the two computations must see the same network
    plain = _loss(micro_model, batch)
    out = micro_model.compute_loss(batch, generator=torch.Generator().manual_seed(0),
                                   diffusion_repeats=3)
    assert torch.equal(out["ntp_loss"], plain["ntp_loss"])
    assert not torch.equal(out["diffusion_loss"], plain["diffusion_loss"])
    with torch.no_grad():
        b = 2
        bb = micro_model.backbone(batch["images"], batch["input_ids"], batch["attention_mask"],
                                  micro_model.action_tokens.expand(b, -1, -1))
        cond = micro_model._pool(bb.action_hidden)
        reasoning = bb.text_hidden[:, -1].float()
        state = micro_model.normalizer.normalize(batch["state"], "franka", "state")
        actions = micro_model.normalizer.normalize(batch["actions"], "franka", "action")
        rep = lambda x: x.repeat_interleave(3, 0)  # noqa: E731
        ref = micro_model.decoder.loss(rep(actions), rep(batch["action_is_pad"]), rep(cond), rep(state),
                                       rep(reasoning), "franka", torch.Generator().manual_seed(0))
    torch.testing.assert_close(out["diffusion_loss"], ref)


def test_sample_prediction_regresses_the_clean_chunk(monkeypatch):
    """With prediction_type='sample' the target is the clean normalized chunk (not the noise):
    a U-Net that outputs exactly that scores 0, and one that outputs the noise does not."""
    cfg = micro_config()
    cfg.decoder = dataclasses.replace(cfg.decoder, prediction_type="sample")
    model = make_untrained_model(cfg, seed=0)
    decoder = model.decoder
    actions = torch.rand(3, cfg.decoder.horizon, 8) * 2 - 1
    cond = torch.zeros(3, 1)  # unused: predict is replaced
    monkeypatch.setattr(decoder, "predict", lambda noisy, *a, **k: actions)
    zero = decoder.loss(actions, None, cond, torch.zeros(3, 8), None, "franka",
                        torch.Generator().manual_seed(0))
    assert float(zero) == 0.0
    monkeypatch.setattr(decoder, "predict", lambda noisy, *a, **k: torch.zeros_like(actions))
    assert float(decoder.loss(actions, None, cond, torch.zeros(3, 8), None, "franka")) == \
        pytest.approx(float((actions ** 2).mean()))
    # And DDIM steps it through the same scheduler setting.
    assert decoder.infer_scheduler.config.prediction_type == "sample"
