"""Configs: named sizes, validation messages, strict JSON round trip."""

import json

import pytest

from divla_drake.models.common.config_io import ConfigError, config_to_dict
from divla_drake.models.divla.configuration import DecoderConfig, DiVLAConfig, config_from_dict
from divla_drake.models.divla.presets import CONFIGS, get_config


def test_named_configs_build_and_round_trip():
    for name in CONFIGS:
        cfg = get_config(name)
        data = json.loads(json.dumps(config_to_dict(cfg)))
        assert config_from_dict(data) == cfg, name


def test_qwen_sizes_match_released_architectures():
    hidden = {n: get_config(f"qwen2vl-{n}").backbone.qwen.hidden_size for n in ("2b", "7b", "72b")}
    assert hidden == {"2b": 1536, "7b": 3584, "72b": 8192}
    assert get_config("qwen2vl-72b").backbone.qwen.num_hidden_layers == 80


def test_baselines_are_configs():
    assert get_config("tiny-no-injection").reasoning_injection is False
    dp = get_config("tiny-dp")
    assert dp.backbone.kind == "vision_only" and not dp.has_lm and dp.ntp_weight == 0.0


def test_typo_suggests_nearest_name():
    with pytest.raises(KeyError, match="Did you mean 'tiny'"):
        get_config("tiyn")


def test_validation_message_shows_values():
    with pytest.raises(ConfigError, match=r"self.horizon=15"):
        DecoderConfig(horizon=15)
    with pytest.raises(ConfigError, match=r"n_action_steps=17"):
        DiVLAConfig(n_action_steps=17)


def test_missing_key_names_key_and_fix():
    data = config_to_dict(get_config("tiny"))
    del data["decoder"]["horizon"]
    with pytest.raises(ConfigError, match=r"'decoder.horizon' is missing.*Fix"):
        config_from_dict(data)


def test_unknown_key_is_rejected():
    data = config_to_dict(get_config("tiny"))
    data["backbone"]["bogus"] = 1
    with pytest.raises(ConfigError, match="unknown key"):
        config_from_dict(data)
