"""Checks a scenario's fields before any episode starts; each refusal is one line naming the field.

The typed YAML loader checks types; these check what it cannot: unknown keys (with a did-you-mean,
at their dotted path), non-finite numbers, list lengths, ranges, and areas too small for what
they must hold. A NaN box size or friction otherwise reaches a Drake check (SystemExit), an
infinite policy rate loops forever, and a one-number area fails each episode with an IndexError.
"""

import dataclasses
import math
import typing

from divla_drake.errors import ScenarioError, nearest


def check_keys(schema, data, where: str = "") -> None:
    """Refuses keys of raw YAML `data` that dataclass `schema` lacks, at their dotted path.

    Wrong types are left to `yaml_load_typed`, which names them.
    """
    if not isinstance(data, dict):
        return
    hints = typing.get_type_hints(schema)
    names = [f.name for f in dataclasses.fields(schema)]
    for key, value in data.items():
        path = f"{where}{key}"
        if key not in names:
            raise ScenarioError(f"unknown scenario field {path!r}{nearest(str(key), names)}; remove or "
                                f"rename it (fields: {schema.__name__} in {schema.__module__})")
        kind = hints[key]
        if dataclasses.is_dataclass(kind):
            check_keys(kind, value, f"{path}.")
        elif typing.get_origin(kind) is list and isinstance(value, list):
            (item,) = typing.get_args(kind)
            if dataclasses.is_dataclass(item):
                for i, v in enumerate(value):
                    check_keys(item, v, f"{path}[{i}].")


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def check_numbers(obj, where: str = "") -> None:
    """Refuses non-finite numbers anywhere in dataclass `obj`, and number lists whose length is not
    their default's; a [min, max] list (a name ending in _x or _y, or starting with n_) needs
    min <= max."""
    for f in dataclasses.fields(obj):
        v, path, default = getattr(obj, f.name), f"{where}{f.name}", _default(f)
        if dataclasses.is_dataclass(v):
            check_numbers(v, f"{path}.")
        elif _is_number(v) and not math.isfinite(v):
            raise ScenarioError(f"scenario field {path}={v} is not a finite number; give a finite value "
                                f"(default {default})")
        elif isinstance(v, list):
            _check_list(f.name, v, path, default)


def _check_list(name: str, v: list, path: str, default) -> None:
    for i, x in enumerate(v):
        if dataclasses.is_dataclass(x):
            check_numbers(x, f"{path}[{i}].")
        elif _is_number(x) and not math.isfinite(x):
            raise ScenarioError(f"scenario field {path}[{i}]={x} is not a finite number; give finite "
                                f"values, like the default {default}")
    numbers = isinstance(default, list) and default and all(_is_number(x) for x in default)
    if numbers and len(v) != len(default):
        raise ScenarioError(f"scenario field {path}={v} needs {len(default)} numbers, like the default "
                            f"{default}")
    is_range = name.endswith(("_x", "_y")) or name.startswith("n_")
    if numbers and is_range and len(v) == 2 and not v[0] <= v[1]:
        raise ScenarioError(f"scenario field {path}={v} must be [min, max] with min <= max")


def check_range(obj, name: str, lo: float, hi: float, *, where: str = "", lo_open: bool = False,
                hint: str = "") -> None:
    """Refuses getattr(obj, name) outside [lo, hi] ((lo, hi] with lo_open), naming the field."""
    v = getattr(obj, name)
    ok = (lo < v if lo_open else lo <= v) and v <= hi
    if not ok:
        bounds = f"{'(' if lo_open else '['}{lo}, {hi}]"
        raise ScenarioError(f"scenario field {where}{name}={v} must be in {bounds}{hint}")


def check_area_fits(label: str, area_x, area_y, radii, *, gap: float, inset: bool) -> None:
    """Refuses an area that cannot hold non-touching footprints of `radii`, `gap` apart.

    `label` names the fields the area comes from, with their values. Two necessary conditions
    only, so no area that could work is refused: the footprint discs cannot cover more than the
    region they lie in, and their centres, at least d apart, number at most Oler's bound
    (2/sqrt(3)) A/d^2 + P/(2d) + 1 for a convex region of area A and perimeter P, which is what
    refuses a long thin strip. inset: footprints lie wholly inside the area (else only their
    centres; `divla_drake.scene.fixtures.place_apart`).
    """
    wx, wy = area_x[1] - area_x[0], area_y[1] - area_y[0]
    if wx <= 0 or wy <= 0:
        raise ScenarioError(f"scenario fields {label}: the area must have x and y ranges [min, max] with "
                            f"min < max")
    if len(radii) < 2:
        return
    grow = gap if inset else 2 * max(radii) + gap
    region = (wx + grow) * (wy + grow)
    needed = sum(math.pi * (r + gap / 2) ** 2 for r in radii)
    d = 2 * min(radii) + gap
    cx, cy = (max(wx - 2 * min(radii), 0.0), max(wy - 2 * min(radii), 0.0)) if inset else (wx, wy)
    most = 2 / math.sqrt(3) * cx * cy / d**2 + (cx + cy) / d + 1
    if needed > region or len(radii) > most:
        raise ScenarioError(f"scenario fields {label}: the area ({wx:.3f} x {wy:.3f} m) cannot hold "
                            f"{len(radii)} of the largest objects apart; enlarge it or lower the object count")
