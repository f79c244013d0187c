"""Checkpoint directories: everything needed to run a model, in one place.

Layout of a checkpoint directory::

    config.json           DiVLAConfig (strict: a missing key raises, see common/config_io.py)
    model.safetensors     all weights (float tensors kept in their dtype, so reload is bit-exact)
    tokenizer/            the text tokenizer (word vocabulary, or Qwen's files)
    normalization.json    action/state statistics per embodiment
    backbone/             Qwen2-VL only: the HF architecture config.json
    meta.json             format version and free-form metadata (e.g. training step)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from ..common.checkpoint_files import CheckpointError, reading
from ..common.config_io import ConfigError, config_to_dict
from ..common.normalization import Normalizer
from ..common.tokenizer import load_tokenizer
from .configuration import config_from_dict
from .modeling import DiVLA

FORMAT_VERSION = 1
_FILES = ("config.json", "model.safetensors", "normalization.json", "meta.json")
_RESAVE = "re-save it with models.divla.checkpoint.save_checkpoint (or copy the directory again)"

__all__ = ["CheckpointError", "load_checkpoint", "read_metadata", "save_checkpoint"]


def save_checkpoint(model: DiVLA, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
    """Writes ``model`` to the directory ``path`` (created if needed, files overwritten).

    Returns:
        The checkpoint directory.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps(config_to_dict(model.config), indent=1))
    # safetensors refuses shared storage; contiguous clones make every tensor its own buffer.
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    save_file(tensors, str(path / "model.safetensors"))
    model.tokenizer.save(path / "tokenizer")
    (path / "normalization.json").write_text(json.dumps(model.normalizer.to_dict()))
    if hasattr(model, "backbone") and hasattr(model.backbone, "save_extra"):
        model.backbone.save_extra(path / "backbone")
    meta = {"format_version": FORMAT_VERSION, **(metadata or {})}
    (path / "meta.json").write_text(json.dumps(meta, indent=1))
    return path


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> DiVLA:
    """Rebuilds a model saved by :func:`save_checkpoint`, in eval mode.

    Raises:
        CheckpointError: the directory or one of its files is missing, cut or corrupt (the message
            names the file and the fix).
        ConfigError: config.json lacks a key or has an unknown one.
    """
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(
            f"checkpoint directory {str(path)!r} does not exist. Fix: pass a directory written by "
            "models.divla.checkpoint.save_checkpoint (or models.divla.testing.make_untrained_checkpoint)."
        )
    if not any(path.iterdir()):
        raise CheckpointError(
            f"checkpoint directory {str(path)!r} is empty. Fix: pass the --out of a divla_drake.train "
            "run, or save one there with models.divla.checkpoint.save_checkpoint."
        )
    missing = [f for f in _FILES if not (path / f).is_file()]
    if missing:
        raise CheckpointError(
            f"checkpoint {str(path)!r} is incomplete: missing {missing}. Fix: re-save it with "
            "models.divla.checkpoint.save_checkpoint."
        )
    meta = read_metadata(path)
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {str(path)!r} has format_version={meta.get('format_version')!r}, "
            f"this code reads {FORMAT_VERSION}"
        )
    try:
        with reading(path / "config.json", _RESAVE, passthrough=(ConfigError,)):
            config = config_from_dict(_read_json_object(path / "config.json"))
    except ConfigError as e:
        raise ConfigError(f"{path / 'config.json'}: {e}") from None
    with reading(path / "tokenizer", _RESAVE):
        tokenizer = load_tokenizer(path / "tokenizer")
    hf_config = None
    if config.backbone.kind == "qwen2vl":
        from transformers import AutoConfig

        with reading(path / "backbone", _RESAVE):
            hf_config = AutoConfig.from_pretrained(str(path / "backbone"), local_files_only=True)
    # Extra embodiments are part of config.embodiments, so the module tree matches the weights.
    model = DiVLA(config, tokenizer, hf_config=hf_config)
    with reading(path / "model.safetensors", "the weights are truncated or corrupt, or were saved "
                 f"for another config.json; {_RESAVE}"):
        model.load_state_dict(load_file(str(path / "model.safetensors")), strict=True)
    with reading(path / "normalization.json", _RESAVE):
        model.normalizer = Normalizer.from_dict(_read_json_object(path / "normalization.json"))
    return model.to(device).eval()


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The free-form metadata stored with a checkpoint.

    Raises:
        CheckpointError: meta.json is missing, cut or not a JSON object.
    """
    with reading(Path(path) / "meta.json", _RESAVE):
        return _read_json_object(Path(path) / "meta.json")


def _read_json_object(file: Path) -> dict[str, Any]:
    value = json.loads(file.read_text())
    if not isinstance(value, dict):
        raise ValueError(f"expected a JSON object, got {type(value).__name__}")
    return value
