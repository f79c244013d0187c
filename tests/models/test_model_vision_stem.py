"""The conv stem and spatial-softmax keypoints of the built-in ViT (config ``tiny-kp``)."""

import dataclasses

import pytest
import torch

from divla_drake.models.common.config_io import ConfigError, config_to_dict
from divla_drake.models.divla.configuration import BackboneConfig, config_from_dict
from divla_drake.models.divla.modeling import DiVLA
from divla_drake.models.divla.presets import get_config
from divla_drake.models.divla.testing import fake_batch, make_untrained_model, micro_config
from divla_drake.models.divla.vision import ConvStem, SpatialSoftmax, VisionEncoder


def test_spatial_softmax_finds_a_peak():
    kp = SpatialSoftmax(1, 1)
    with torch.no_grad():
        kp.proj.weight.fill_(1.0)
        kp.proj.bias.zero_()
        kp.log_temperature.fill_(-3.0)  # sharp: the expectation sits on the peak.
    feats = torch.zeros(2, 1, 12, 12)
    feats[0, 0, 2, 9] = 5.0  # row 2, column 9
    feats[1, 0, 11, 0] = 5.0
    xy = kp(feats)
    grid = torch.linspace(-1, 1, 12)
    assert xy.shape == (2, 2)
    assert torch.allclose(xy[0], torch.stack([grid[9], grid[2]]), atol=1e-3)
    assert torch.allclose(xy[1], torch.stack([grid[0], grid[11]]), atol=1e-3)


def test_spatial_softmax_is_differentiable_in_position():
    # Moving mass between neighbouring cells moves the keypoint smoothly (sub-cell precision).
    kp = SpatialSoftmax(1, 1)
    feats = torch.zeros(1, 1, 6, 6, requires_grad=True)
    kp(feats)[0, 0].backward()
    assert feats.grad is not None and feats.grad.abs().sum() > 0


def test_conv_stem_reaches_the_patch_grid_and_adds_one_keypoint_token():
    stem = ConvStem(patch_size=16, width=64, num_keypoints=8)
    grid, kp = stem(torch.randn(3, 3, 96, 96))
    assert grid.shape == (3, 64, 6, 6)
    assert kp.shape == (3, 1, 64)
    grid, kp = ConvStem(patch_size=8, width=32, num_keypoints=0)(torch.randn(1, 3, 32, 32))
    assert grid.shape == (1, 32, 4, 4) and kp is None


def test_tiny_kp_encoder_shapes_and_the_keypoints_reach_the_tokens():
    cfg = micro_config("tiny-kp")
    assert cfg.backbone.vit_stem == "conv" and cfg.backbone.num_keypoints > 0
    enc = VisionEncoder(cfg.backbone, num_views=2, out_dim=48)
    images = torch.rand(2, 2, 3, 40, 40)
    out = enc(images)
    assert out.shape == (2, 2 * cfg.backbone.num_visual_tokens, 48)
    out.sum().backward()
    assert enc.vit.patch_embed.keypoints.proj.weight.grad.abs().sum() > 0


def test_tiny_kp_trains_one_step_and_round_trips_its_config():
    model = make_untrained_model(micro_config("tiny-kp"), seed=0)
    batch = fake_batch(model, 2, seed=0)
    losses = model.compute_loss(batch)
    assert torch.isfinite(losses["loss"])
    losses["loss"].backward()
    cfg = config_from_dict(config_to_dict(model.config))
    assert cfg.backbone.vit_stem == "conv"
    assert isinstance(DiVLA(cfg, model.tokenizer).backbone.vision.vit.patch_embed, ConvStem)


def test_old_configs_load_with_the_patch_stem():
    data = config_to_dict(get_config("tiny"))
    del data["backbone"]["vit_stem"], data["backbone"]["num_keypoints"]  # written before the keys
    cfg = config_from_dict(data)
    assert (cfg.backbone.vit_stem, cfg.backbone.num_keypoints) == ("patch", 0)


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"vit_stem": "resnet"}, "vit_stem='resnet' must be one of"),
        ({"num_keypoints": 4}, "needs vit_stem='conv'"),
        ({"vit_stem": "conv", "vit_patch_size": 12, "internal_image_size": 96}, "power-of-two"),
        ({"vit_stem": "conv", "num_keypoints": -1}, "num_keypoints=-1 must be >= 0"),
    ],
)
def test_bad_stem_settings_are_named(fields, message):
    with pytest.raises(ConfigError, match=message):
        dataclasses.replace(BackboneConfig(), **fields)


def test_tiny_hr_is_tiny_with_the_views_at_224_px():
    hr = get_config("tiny-hr")
    assert hr.backbone.internal_image_size == hr.image_size == 224
    as_tiny = dataclasses.replace(hr, name="tiny",
                                  backbone=dataclasses.replace(hr.backbone, internal_image_size=96))
    assert as_tiny == get_config("tiny")
    # A 14 x 14 patch grid per view (tiny: 6 x 6), resampled to the same number of tokens.
    narrow = dataclasses.replace(hr.backbone, vit_width=32, vit_depth=1)
    enc = VisionEncoder(narrow, num_views=1, out_dim=16)
    assert enc.vit.pos_embed.shape[1] == (224 // 16) ** 2
    assert enc(torch.rand(1, 1, 3, 224, 224)).shape == (1, hr.backbone.num_visual_tokens, 16)
