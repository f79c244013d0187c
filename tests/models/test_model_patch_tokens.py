"""Config ``tiny-pt``: every ViT patch token goes to the LM (no perceiver resampler)."""

import dataclasses

import pytest
import torch

from divla_drake.models.common.config_io import ConfigError, config_to_dict
from divla_drake.models.divla.configuration import BackboneConfig, config_from_dict
from divla_drake.models.divla.presets import get_config
from divla_drake.models.divla.testing import fake_batch, make_untrained_model, micro_config
from divla_drake.models.divla.vision import VisionEncoder


def test_tiny_pt_is_tiny_with_36_patch_tokens_per_view():
    pt = get_config("tiny-pt")
    assert (pt.backbone.visual_tokens, pt.backbone.num_visual_tokens) == ("patches", 36)
    as_tiny = dataclasses.replace(pt, name="tiny", backbone=dataclasses.replace(
        pt.backbone, visual_tokens="resampler", num_visual_tokens=16))
    assert as_tiny == get_config("tiny")


def test_patch_tokens_are_the_projected_patches_of_each_view():
    cfg = micro_config("tiny-pt").backbone
    enc = VisionEncoder(cfg, num_views=2, out_dim=24)
    assert enc.resampler is None
    with torch.no_grad():
        enc.view_embed.normal_()  # distinct per view, so a swap of views would show
    images = torch.rand(3, 2, 3, 40, 40)
    tokens, patches = enc(images, return_patches=True)
    assert tokens.shape == (3, 2 * 16, 24) and patches.shape == (3, 2, 16, cfg.vit_width)
    expected = (enc.patch_proj(patches) + enc.view_embed).reshape(3, 32, 24)
    torch.testing.assert_close(tokens, expected)
    # Views are encoded independently: changing view 1 leaves view 0's tokens as they were.
    other = images.clone()
    other[:, 1] = torch.rand_like(other[:, 1])
    torch.testing.assert_close(enc(other)[:, :16], tokens[:, :16])
    assert not torch.allclose(enc(other)[:, 16:], tokens[:, 16:])


def test_tiny_pt_trains_one_step_and_round_trips_its_config():
    model = make_untrained_model(micro_config("tiny-pt"), seed=0)
    losses = model.compute_loss(fake_batch(model, 2, seed=0))
    assert torch.isfinite(losses["loss"])
    losses["loss"].backward()
    assert model.backbone.vision.patch_proj[0].weight.grad.abs().sum() > 0
    cfg = config_from_dict(config_to_dict(model.config))
    assert cfg == model.config
    data = config_to_dict(get_config("tiny"))
    del data["backbone"]["visual_tokens"]  # written before the key: the resampler
    assert config_from_dict(data).backbone.visual_tokens == "resampler"


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"visual_tokens": "pooled"}, "visual_tokens='pooled' must be one of"),
        ({"visual_tokens": "patches", "num_visual_tokens": 16}, "must be the patch count 36"),
        ({"visual_tokens": "patches", "num_visual_tokens": 36, "vit_stem": "conv",
          "num_keypoints": 8}, "must be the patch count 37"),
    ],
)
def test_bad_patch_token_settings_are_named(fields, message):
    with pytest.raises(ConfigError, match=message):
        dataclasses.replace(BackboneConfig(), **fields)
