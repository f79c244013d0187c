"""Procedural training instances of the four sorting categories (issue #36).

A category-level vision encoder must see many instances of a category, not the 12 seen
identities, or an unseen toy car is invisible to it. `variety_object(category, rng)` draws one:
the category's own generator from divla_drake.objects, a named colour jittered a little, sizes
within the seen library's range. Its phrase is "<colour> <category>" ("teal toy car").

The 8 unseen instances, and anything that closely resembles one, stay out by construction:
- toy cars: no truck cabin, and no colour near the dark car's or the green truck's;
- knit gloves: no colour near green or purple, and no orange cuff (the striped glove's);
- stuffed toys: round or long ears only (the cat and the fox have pointy ears), no tail, and no
  colour near the fox's orange;
- hex keys: the L-shaped hex-key generator only, never the screwdriver's or the t-handle's.

"Near" is a Euclidean RGB distance below `NEAR`. `resembles_unseen` states the rule as a
predicate, and tests check it on thousands of draws.
"""

from __future__ import annotations

import numpy as np

from divla_drake.objects import (
    CATEGORIES,
    CATEGORY_NAMES,
    ObjectSpec,
    hex_key,
    knit_glove,
    library,
    stuffed_toy,
    toy_car,
)

NEAR = 0.35  # RGB distance under which two colours read as the same one

# Named colours of the procedural instances. Names are the reasoning's and VQA's words.
COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.82, 0.12, 0.12), "orange": (0.95, 0.52, 0.12), "yellow": (0.95, 0.82, 0.15),
    "green": (0.18, 0.62, 0.22), "teal": (0.08, 0.52, 0.52), "cyan": (0.35, 0.78, 0.9),
    "blue": (0.12, 0.28, 0.82), "navy": (0.1, 0.14, 0.42), "purple": (0.5, 0.22, 0.62),
    "magenta": (0.82, 0.2, 0.58), "pink": (0.95, 0.62, 0.72), "brown": (0.48, 0.3, 0.15),
    "beige": (0.88, 0.8, 0.62), "white": (0.93, 0.93, 0.91), "grey": (0.52, 0.52, 0.54),
    "black": (0.09, 0.09, 0.1), "silver": (0.73, 0.73, 0.76),
}
JITTER = 0.05  # uniform, per RGB channel, so no two instances share an exact colour
VARIETY_PREFIX = "variety"  # spec names start with it: "variety_teal_toy_car"


def _rgb_near(a, b) -> bool:
    return float(np.linalg.norm(np.asarray(a[:3]) - np.asarray(b[:3]))) < NEAR


def _unseen_colours(category: str) -> list[tuple[float, ...]]:
    """The body colour of each unseen instance of ``category`` whose shape a procedural one
    can take. Hex keys have none: the unseen two (screwdriver, t-handle key) are shapes that
    no procedural hex key takes, whatever its colour."""
    if category == "hex_key":
        return []
    return [o.parts[0].rgba for o in library("unseen") if o.category == category]


def resembles_unseen(spec: ObjectSpec, *, shape: dict) -> bool:
    """Whether a procedural instance is too close to an unseen one to be trained on.

    ``shape`` holds the generator's shape flags (truck, ears, tail, cuff, generator).
    """
    body = spec.parts[0].rgba
    if spec.category == "hex_key":
        return shape.get("generator") != "hex_key"
    if spec.category == "stuffed_toy" and (shape.get("ears") == "pointy" or shape.get("tail")):
        return True
    if spec.category == "toy_car" and shape.get("truck"):
        return True
    cuff = shape.get("cuff")
    if spec.category == "knit_glove" and cuff is not None and _rgb_near(cuff, COLOURS["orange"]):
        return True
    return any(_rgb_near(body, c) for c in _unseen_colours(spec.category))


def allowed_colours(category: str) -> tuple[str, ...]:
    """The named colours a procedural instance of ``category`` may take (jitter included, they
    stay farther than NEAR - JITTER * sqrt(3) from every unseen colour of the category)."""
    margin = NEAR + JITTER * 3 ** 0.5
    unseen = _unseen_colours(category)
    return tuple(name for name, rgb in COLOURS.items()
                 if all(np.linalg.norm(np.asarray(rgb) - np.asarray(c[:3])) >= margin for c in unseen))


def variety_object(category: str, rng: np.random.Generator) -> ObjectSpec:
    """One procedural instance of ``category``, drawn from ``rng`` (deterministic per state)."""
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; one of {CATEGORIES}")
    names = allowed_colours(category)
    colour = names[int(rng.integers(len(names)))]
    rgb = np.clip(np.asarray(COLOURS[colour]) + rng.uniform(-JITTER, JITTER, 3), 0.0, 1.0)
    rgba = (*(round(float(v), 3) for v in rgb), 1.0)
    s = lambda lo, hi: round(float(rng.uniform(lo, hi)), 4)  # noqa: E731 - a size draw
    name = f"{VARIETY_PREFIX}_{colour}_{category}"
    display = f"{colour} {CATEGORY_NAMES[category]}"
    if category == "toy_car":
        shape = {"truck": False}
        spec = toy_car(name, "seen", display, colour, rgba, length=s(0.082, 0.098),
                       width=s(0.04, 0.047), height=s(0.023, 0.029), cabin=bool(rng.random() < 0.8))
    elif category == "knit_glove":
        cuff_name = ("white", "same", "beige", "grey")[int(rng.integers(4))]
        cuff = None if cuff_name == "same" else (*COLOURS[cuff_name], 1.0)
        shape = {"cuff": cuff}
        spec = knit_glove(name, "seen", display, colour, rgba, length=s(0.078, 0.092),
                          width=s(0.048, 0.055), thickness=s(0.017, 0.022), cuff_rgba=cuff)
    elif category == "stuffed_toy":
        shape = {"ears": ("round", "long")[int(rng.integers(2))], "tail": False}
        spec = stuffed_toy(name, "seen", display, colour, rgba, body=s(0.046, 0.053), ears=shape["ears"])
    else:
        shape = {"generator": "hex_key"}
        spec = hex_key(name, "seen", display, colour, rgba, length=s(0.088, 0.11),
                       short=s(0.028, 0.036), bar=s(0.008, 0.0095))
    if resembles_unseen(spec, shape=shape):  # allowed_colours keeps this unreachable
        raise AssertionError(f"{spec.name} resembles an unseen instance")
    return spec
