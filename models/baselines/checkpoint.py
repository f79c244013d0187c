"""Save and load of the slot policies (:class:`SlotDiffusionPolicy`, :class:`ObjectDiVLA`): one
directory with the config, the weights, the normalization statistics, metadata and, for the LM
policy, its word tokenizer. Which class to build is read from the config (``lm`` set or not)."""

from __future__ import annotations

import json
from pathlib import Path

from safetensors.torch import load_file, save_file

from ..common.checkpoint_files import CheckpointError, reading
from ..common.config_io import ConfigError, config_to_dict, from_dict
from ..common.normalization import Normalizer
from ..common.tokenizer import load_tokenizer
from .object_divla import ObjectDiVLA
from .pixel_divla import PixelDiVLA
from .slot_config import PrivilegedConfig
from .slot_dp import SlotDiffusionPolicy
from .slot_policy import SlotPolicy

FILE_CONFIG, FILE_WEIGHTS, FILE_NORM, FILE_META = ("privileged.json", "model.safetensors",
                                                    "normalization.json", "meta.json")
# A policy over a frozen encoder's image tokens (the pixel DiVLA, or DP over the same tokens) is not
# privileged: its config file says so by its name. The shipped camera-only pipelines' slot policies
# (behind a localizer) carry the same name; either name loads.
FILE_CONFIG_TOKENS = "policy.json"


def config_file(path: str | Path) -> Path:
    """The config file of a slot-policy checkpoint: policy.json (image tokens) or privileged.json."""
    tokens = Path(path) / FILE_CONFIG_TOKENS
    return tokens if tokens.is_file() else Path(path) / FILE_CONFIG


def save_privileged(model: SlotPolicy, path: str | Path, metadata: dict | None = None) -> Path:
    """Writes the config, weights, statistics and metadata into the directory ``path``."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    name = FILE_CONFIG_TOKENS if model.config.image_tokens is not None else FILE_CONFIG
    (path / name).write_text(json.dumps(config_to_dict(model.config), indent=1))
    save_file({k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()},
              str(path / FILE_WEIGHTS))
    (path / FILE_NORM).write_text(json.dumps(model.normalizer.to_dict()))
    (path / FILE_META).write_text(json.dumps({"kind": "privileged", **(metadata or {})}, indent=1))
    if model.config.lm is not None:  # models/baselines/object_divla.py: its word tokenizer
        model.tokenizer.save(path)
    return path


def is_privileged_checkpoint(path: str | Path) -> bool:
    """Whether ``path`` is a directory written by :func:`save_privileged`."""
    return config_file(path).is_file()


def load_privileged(path: str | Path) -> SlotPolicy:
    """Rebuilds a model written by :func:`save_privileged`, in eval mode.

    Raises:
        CheckpointError: a file is missing, cut or corrupt (the message names it and the fix).
        ConfigError: privileged.json lacks a key or has an unknown one.
    """
    path = Path(path)
    config_path = config_file(path)
    missing = [f for f in (config_path.name, FILE_WEIGHTS, FILE_NORM) if not (path / f).is_file()]
    if missing:
        raise CheckpointError(f"{path} is not a privileged-policy checkpoint: {missing} missing; "
                              "train one with python -m divla_drake.privileged --out DIR")
    with reading(config_path, _RETRAIN, passthrough=(ConfigError,)):
        config = from_dict(PrivilegedConfig, _json_object(config_path), "")
    if config.lm is not None:
        cls = PixelDiVLA if config.image_tokens is not None else ObjectDiVLA
        with reading(path, f"its word tokenizer is missing or damaged; {_RETRAIN}"):
            model = cls(config, load_tokenizer(path))
    else:
        model = SlotDiffusionPolicy(config)
    with reading(path / FILE_WEIGHTS, f"the weights are truncated or corrupt, or were saved for another "
                 f"{config_path.name}; {_RETRAIN}"):
        model.load_state_dict(load_file(str(path / FILE_WEIGHTS)))
    with reading(path / FILE_NORM, _RETRAIN):
        model.normalizer = Normalizer.from_dict(_json_object(path / FILE_NORM))
    return model.eval()


_RETRAIN = "copy the directory again, or retrain it with python -m divla_drake.privileged --out DIR"


def _json_object(file: Path) -> dict:
    value = json.loads(file.read_text())
    if not isinstance(value, dict):
        raise ValueError(f"expected a JSON object, got {type(value).__name__}")
    return value
