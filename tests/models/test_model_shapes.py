"""Shapes of every part of the network, on the `tiny` config."""

import torch

from divla_drake.models.divla.action_decoder import ActionDecoder
from divla_drake.models.divla.modeling import ActionTokenProjection
from divla_drake.models.divla.reasoning_injection import ReasoningInjection
from divla_drake.models.divla.testing import fake_batch
from divla_drake.models.divla.unet1d import ConditionalUnet1D
from divla_drake.models.divla.vision import VisionEncoder


def test_vision_encoder_tokens_per_view(tiny_model):
    cfg = tiny_model.config
    enc = tiny_model.backbone.vision
    assert isinstance(enc, VisionEncoder)
    images = torch.randint(0, 256, (2, 3, 3, cfg.image_size, cfg.image_size), dtype=torch.uint8)
    with torch.no_grad():
        out = enc(images)
    assert out.shape == (2, 3 * cfg.backbone.num_visual_tokens, cfg.backbone.lm_width)


def test_backbone_forward_shapes(tiny_model):
    b = fake_batch(tiny_model, 2)
    k, d = tiny_model.config.num_action_tokens, tiny_model.backbone.hidden_size
    with torch.no_grad():
        out = tiny_model.backbone(
            b["images"],
            b["input_ids"],
            b["attention_mask"],
            tiny_model.action_tokens.expand(2, -1, -1),
        )
    n_text = b["input_ids"].shape[1]
    assert out.logits.shape == (2, n_text, tiny_model.tokenizer.vocab_size)
    assert out.text_hidden.shape == (2, n_text, d)
    assert out.action_hidden.shape == (2, k, d)


def test_unet_and_injection_shapes():
    unet = ConditionalUnet1D(16, 10, 16, (16, 32, 64), kernel_size=5, n_groups=8)
    blocks = unet.residual_blocks()
    assert len(blocks) == 3 * 2 + 2 + 2 * 2  # down (2 per level), mid, up (2 per level)
    inj = ReasoningInjection(24, 16, [blk.out_channels for blk in blocks])
    film = inj(torch.randn(3, 24))
    assert [f[0].shape for f in film] == [(3, blk.out_channels) for blk in blocks]
    out = unet(torch.randn(3, 16, 16), torch.tensor([0, 5, 99]), torch.randn(3, 10), film)
    assert out.shape == (3, 16, 16)


def test_projection_and_decoder_shapes(tiny_model):
    cfg = tiny_model.config
    proj = tiny_model.projection
    assert isinstance(proj, ActionTokenProjection)
    z = proj(torch.randn(2, cfg.num_action_tokens, tiny_model.backbone.hidden_size))
    assert z.shape == (2, cfg.num_action_tokens, cfg.projection_dim)
    dec = tiny_model.decoder
    assert isinstance(dec, ActionDecoder)
    cond = torch.randn(2, cfg.num_action_tokens * cfg.projection_dim)
    for e in cfg.embodiments:  # franka 8-D, bimanual 14-D heads on the same U-Net
        x = torch.randn(2, cfg.decoder.horizon, e.action_dim)
        with torch.no_grad():
            eps = dec.predict(
                x,
                torch.tensor([3, 7]),
                cond,
                torch.randn(2, e.state_dim),
                torch.randn(2, 256),
                e.name,
            )
        assert eps.shape == x.shape


def test_compute_loss_and_predict_shapes(tiny_model):
    b = fake_batch(tiny_model, 2)
    with torch.no_grad():
        losses = tiny_model.compute_loss(b)
        assert set(losses) == {"loss", "diffusion_loss", "ntp_loss", "subgoal_loss"}
        assert all(v.ndim == 0 and torch.isfinite(v) for v in losses.values())
        out = tiny_model.predict_action_chunk(
            b["images"], b["state"], ["pick", "sort the bins"], max_reasoning_tokens=3
        )
    assert out["actions"].shape == (2, 16, 8) and out["actions"].dtype == torch.float32
    assert len(out["reasoning_ids"]) == 2 and all(len(r) <= 3 for r in out["reasoning_ids"])
