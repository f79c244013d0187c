"""Inference's centre crop: the twin of training's random crop (``DiVLAConfig.eval_crop_area``)."""

import dataclasses

import pytest
import torch

from divla_drake.data.dataset import augment_views
from divla_drake.models.common.config_io import ConfigError, config_to_dict
from divla_drake.models.divla.configuration import config_from_dict
from divla_drake.models.divla.presets import get_config
from divla_drake.models.divla.testing import fake_batch, make_untrained_model, micro_config
from divla_drake.models.divla.vision import center_crop_views


def test_center_crop_zooms_on_the_centre():
    img = torch.zeros(1, 3, 40, 40, dtype=torch.uint8)
    img[..., 16:24, 16:24] = 200  # a centred square
    img[..., 0, 0] = 255  # a corner marker the crop must drop
    out = center_crop_views(img, 0.64)  # 32 x 32 of 40 x 40, resized back: 1.25x zoom
    assert out.shape == img.shape and out.dtype == torch.uint8
    assert out[..., 0, 0].max() == 0
    bright = (out[0, 0] > 100).sum().item()
    assert bright == 100  # 8 x 8 px became 10 x 10
    assert torch.equal(out[..., 20, 20], img[..., 20, 20])
    assert center_crop_views(img, 1.0) is img


def test_center_crop_matches_the_training_crop_when_only_the_centre_fits():
    # 5 x 5 views with crop area 9/25: the random crop has 3 positions per axis; with no jitter,
    # every draw that lands on the centre equals the centre crop.
    views = torch.randint(0, 256, (64, 3, 5, 5), dtype=torch.uint8)
    aug = augment_views(views, torch.Generator().manual_seed(0), crop_area=9 / 25,
                        brightness=0.0, contrast=0.0, saturation=0.0)
    centre = center_crop_views(views, 9 / 25)
    same = [torch.equal(a, c) for a, c in zip(aug, centre)]
    assert 0 < sum(same) < len(same)  # some draws are centred, others not


def test_predict_crops_the_views_as_configured():
    cropped = make_untrained_model(micro_config(eval_crop_area=0.81), seed=0).eval()
    plain = make_untrained_model(micro_config(), seed=0).eval()
    batch = fake_batch(plain, 2, seed=0)
    images = (torch.rand(batch["images"].shape, generator=torch.Generator().manual_seed(1)) * 255
              ).to(torch.uint8)

    def predict(model, imgs):
        return model.predict_action_chunk(imgs, batch["state"], ["pick it"] * 2,
                                          generator=torch.Generator().manual_seed(0))

    with torch.no_grad():
        a = predict(cropped, images)
        b = predict(plain, center_crop_views(images, 0.81))
        c = predict(plain, images)
    assert torch.equal(a["actions"], b["actions"]) and a["reasoning"] == b["reasoning"]
    assert not torch.equal(a["actions"], c["actions"])


def test_old_configs_load_without_the_crop_and_bad_areas_are_named():
    data = config_to_dict(get_config("tiny"))
    del data["eval_crop_area"]  # checkpoints written before the field
    assert config_from_dict(data).eval_crop_area == 1.0
    for bad in (0.0, 1.5):
        with pytest.raises(ConfigError, match="eval_crop_area"):
            dataclasses.replace(get_config("tiny"), eval_crop_area=bad)
