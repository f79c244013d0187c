"""JSON (de)serialization of the config dataclasses (``divla/configuration.py``,
``baselines/slot_config.py``).

Loading is strict: a missing or unknown key raises :class:`ConfigError` naming the key, because a
checkpoint whose config silently fell back to defaults would not be the network that was trained.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any


class ConfigError(ValueError):
    """A config is invalid, or a serialized config does not match the dataclass."""


# Keys added after checkpoints were shipped, with the value those checkpoints were trained with:
# a missing one means "the old behaviour", not whatever the dataclass default is today. Each config
# module adds its own entries, keyed by (dataclass, field name).
ADDED_LATER: dict[tuple[type, str], Any] = {}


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
        return from_dict(hint, value, path)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def from_dict(cls: type, data: dict[str, Any], path: str) -> Any:
    """Builds the dataclass ``cls`` from ``data``, strict about keys except :data:`ADDED_LATER`'s;
    ``path`` is the key prefix errors name ("" at the top)."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{path}: unknown key(s) {unknown} for {cls.__name__}; known: {sorted(fields)}. "
            "The checkpoint was written by a different version of models/divla/configuration.py."
        )
    kwargs = {}
    for name, f in fields.items():
        key = f"{path}.{name}" if path else name
        if name not in data and (cls, name) in ADDED_LATER:
            kwargs[name] = ADDED_LATER[(cls, name)]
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
                f"{default}) or re-save the checkpoint with models.divla.checkpoint.save_checkpoint."
            )
        kwargs[name] = _convert(hints[name], data[name], key)
    return cls(**kwargs)

