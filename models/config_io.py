"""JSON (de)serialization of the configs in config.py.

Loading is strict: a missing or unknown key raises :class:`~models.config.ConfigError` naming the
key, because a checkpoint whose config silently fell back to defaults would not be the network
that was trained.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

from .config import BackboneConfig, ConfigError, DecoderConfig, DiVLAConfig, EmbodimentConfig

# Keys added after checkpoints were shipped, with the value those checkpoints were trained with:
# a missing one means "the old behaviour", not whatever the dataclass default is today.
_ADDED_LATER = {
    (EmbodimentConfig, "action_frame"): "absolute",
    (BackboneConfig, "vit_stem"): "patch",
    (BackboneConfig, "num_keypoints"): 0,
    (BackboneConfig, "visual_tokens"): "resampler",
    # Checkpoints from before the eval crop keep their uncropped inference (and reported numbers).
    (DiVLAConfig, "eval_crop_area"): 1.0,
    (DiVLAConfig, "subgoal_weight"): 0.0,
    (DecoderConfig, "state_dropout"): 0.0,
    (DecoderConfig, "denoiser"): "unet",
    (DecoderConfig, "mlp_width"): 512,
    (DecoderConfig, "mlp_depth"): 4,
    (DiVLAConfig, "action_norm_per_step"): False,
}


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Returns a JSON-ready dict (tuples become lists)."""
    return dataclasses.asdict(cfg)


def _convert(hint: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        return _convert(args[0], value, path) if len(args) == 1 else value
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected an object for {hint.__name__}, got {value!r}")
        return _from_dict(hint, value, path)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def _from_dict(cls: type, data: dict[str, Any], path: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{path}: unknown key(s) {unknown} for {cls.__name__}; known: {sorted(fields)}. "
            "The checkpoint was written by a different version of models/config.py."
        )
    kwargs = {}
    for name, f in fields.items():
        key = f"{path}.{name}" if path else name
        if name not in data and (cls, name) in _ADDED_LATER:
            kwargs[name] = _ADDED_LATER[(cls, name)]
            continue
        if name not in data:
            if f.default is not dataclasses.MISSING:
                default = repr(f.default)
            elif f.default_factory is not dataclasses.MISSING:
                default = repr(f.default_factory())
            else:
                default = "(no default)"
            raise ConfigError(
                f"config key {key!r} is missing. Fix: add it to config.json (current default: "
                f"{default}) or re-save the checkpoint with models.checkpoint.save_checkpoint."
            )
        kwargs[name] = _convert(hints[name], data[name], key)
    return cls(**kwargs)


def config_from_dict(data: dict[str, Any]) -> DiVLAConfig:
    """Builds a :class:`DiVLAConfig` from :func:`config_to_dict` output; strict about keys."""
    return _from_dict(DiVLAConfig, data, "")
