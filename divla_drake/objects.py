"""The procedural object library of the factory-sorting task (paper §4.3, Figure 2).

Every object is a rigid body built from primitives, in four categories: toy cars, knit gloves,
stuffed toys and hex keys. The library is fixed data, so the seen/unseen split is the same on
every machine: *seen* instances may appear in demonstrations, *unseen* ones never do (the
paper's dark toy car, green gloves, toy cat and a screwdriver that sorts as a hex key).

Object frame convention: origin on the table plane under the object's centre, +z up, +x along
the object's long axis. Collision geometry is boxes only (no rolling cylinders or spheres), so
every object rests stably under point contact; visuals may be rounder.
"""

from __future__ import annotations

from dataclasses import dataclass

CATEGORIES: tuple[str, ...] = ("toy_car", "knit_glove", "stuffed_toy", "hex_key")
CATEGORY_NAMES: dict[str, str] = {
    "toy_car": "toy car",
    "knit_glove": "knit glove",
    "stuffed_toy": "stuffed toy",
    "hex_key": "hex key",
}

Rgba = tuple[float, float, float, float]


@dataclass(frozen=True)
class Part:
    """One primitive of an object, posed in the object frame.

    Attributes:
        shape: "box" (size = x, y, z extents), "cylinder" (size = radius, length; axis along
            the part's z), "sphere" (size = radius,), or "ellipsoid" (size = a, b, c).
        size: the shape's dimensions in metres.
        xyz: the part's centre in the object frame.
        rpy: roll-pitch-yaw of the part in the object frame.
        rgba: the colour.
        collide: whether the part is also collision geometry. Round parts are visual only.
    """

    shape: str
    size: tuple[float, ...]
    xyz: tuple[float, float, float]
    rgba: Rgba
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    collide: bool = True


@dataclass(frozen=True)
class ObjectSpec:
    """One object instance of the library.

    Attributes:
        name: unique identifier, e.g. "red_toy_car".
        category: one of CATEGORIES; decides the correct sector. Objects of other tasks
            (split "novel") may use any non-empty category, e.g. their shape family.
        split: "seen" or "unseen" for the sorting library; "novel" for objects of other tasks
            (divla_drake.object_sets), which are never in any training data.
        display: the phrase the expert's reasoning uses ("red toy car").
        color: the dominant colour's name (VQA ground truth).
        parts: primitives making the body.
        mass: kilograms.
        grasp_xyz: grasp point (TCP target) in the object frame.
        grasp_yaw: yaw of the gripper's closing axis relative to the object's y axis.
        shape_kind: optional shape family, for reports ("l_shape"); empty for the library.
        pattern: optional surface pattern, for reports ("striped"); empty for the library.
        half_extent: radius of the object's footprint, for placement without overlap.
        height: height of the object's top above its base.
    """

    name: str
    category: str
    split: str
    display: str
    color: str
    parts: tuple[Part, ...]
    mass: float
    grasp_xyz: tuple[float, float, float]
    grasp_yaw: float = 0.0
    shape_kind: str = ""
    pattern: str = ""

    def __post_init__(self):
        if self.split == "novel":
            # Other tasks' objects sort into no sector, so their category is free-form.
            if not self.category:
                raise ValueError(f"{self.name}: a novel object needs a non-empty category")
        else:
            if self.category not in CATEGORIES:
                raise ValueError(f"{self.name}: {self.category=} is not one of {CATEGORIES}")
            if self.split not in ("seen", "unseen"):
                raise ValueError(f"{self.name}: {self.split=} must be 'seen', 'unseen' or 'novel'")
        if not any(p.collide for p in self.parts):
            raise ValueError(f"{self.name}: needs at least one collision part")

    @property
    def half_extent(self) -> float:
        return max(_part_radius_xy(p) for p in self.parts)

    @property
    def height(self) -> float:
        return max(_part_top(p) for p in self.parts)


def _part_half_sizes(p: Part) -> tuple[float, float, float]:
    if p.shape == "box":
        return p.size[0] / 2, p.size[1] / 2, p.size[2] / 2
    if p.shape == "cylinder":
        r, length = p.size
        # Axis along part z; rotated parts are only ever rotated about x or y by 90 degrees.
        if abs(p.rpy[0]) > 0.1:
            return r, length / 2, r
        if abs(p.rpy[1]) > 0.1:
            return length / 2, r, r
        return r, r, length / 2
    if p.shape == "sphere":
        return (p.size[0],) * 3
    if p.shape == "ellipsoid":
        return tuple(p.size)
    raise ValueError(f"unknown part shape {p.shape!r}")


def _part_radius_xy(p: Part) -> float:
    hx, hy, _ = _part_half_sizes(p)
    return ((abs(p.xyz[0]) + hx) ** 2 + (abs(p.xyz[1]) + hy) ** 2) ** 0.5


def _part_top(p: Part) -> float:
    return p.xyz[2] + _part_half_sizes(p)[2]


# ---------------------------------------------------------------------------------------------
# Generators: one per category, parameterised by colour and size, so seen and unseen instances
# differ in the ways the paper describes (new shapes, colours and sizes within a category).
# ---------------------------------------------------------------------------------------------


def toy_car(name, split, display, color, rgba, *, length=0.09, width=0.045, height=0.026,
            cabin=True, truck=False) -> ObjectSpec:
    wheel_r = 0.011
    body_z = wheel_r + height / 2 - 0.004
    black = (0.08, 0.08, 0.08, 1.0)
    parts = [Part("box", (length, width, height), (0, 0, body_z), rgba, collide=False),
             # One collision box from the wheels' bottom to the roof of the chassis: fewer contact
             # pairs than chassis + four wheel pads, which matters in clutter (SAP cost).
             Part("box", (length * 0.8, width, body_z + height / 2), (0, 0, (body_z + height / 2) / 2),
                  rgba, collide=True)]
    if cabin:
        cab_len = length * (0.35 if truck else 0.5)
        cab_x = length * (0.2 if truck else -0.05)
        parts.append(Part("box", (cab_len, width * 0.85, 0.018),
                          (cab_x, 0, body_z + height / 2 + 0.009),
                          (0.75, 0.85, 0.95, 1.0) if not truck else rgba))
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(Part("cylinder", (wheel_r, 0.008),
                              (sx * length * 0.32, sy * (width / 2 + 0.002), wheel_r),
                              black, rpy=(1.5708, 0, 0), collide=False))
    return ObjectSpec(name, "toy_car", split, display, color, tuple(parts), 0.08,
                      grasp_xyz=(0.0, 0.0, body_z + 0.004))


def knit_glove(name, split, display, color, rgba, *, length=0.085, width=0.052,
               thickness=0.02, cuff_rgba=None) -> ObjectSpec:
    t = thickness
    parts = [Part("box", (length, width, t), (0, 0, t / 2), rgba)]
    finger_len = length * 0.45
    for i in range(4):
        y = -width / 2 + width * (i + 0.5) / 4
        parts.append(Part("box", (finger_len, width / 4 - 0.003, t * 0.8),
                          (length / 2 + finger_len / 2 - 0.004, y, t * 0.4), rgba, collide=False))
    # The four fingers collide as one slab (fewer contact pairs in clutter).
    parts.append(Part("box", (finger_len, width - 0.003, t * 0.8),
                      (length / 2 + finger_len / 2 - 0.004, 0, t * 0.4), rgba, collide=True))
    parts.append(Part("box", (0.03, 0.014, t * 0.8), (0.01, width / 2 + 0.006, t * 0.4), rgba))
    parts.append(Part("box", (0.022, width + 0.004, t + 0.002), (-length / 2 - 0.008, 0, t / 2 + 0.001),
                      cuff_rgba or rgba))
    return ObjectSpec(name, "knit_glove", split, display, color, tuple(parts), 0.04,
                      grasp_xyz=(0.0, 0.0, t * 0.6))


def stuffed_toy(name, split, display, color, rgba, *, body=0.05, ears="round", tail=False,
                accent=(0.1, 0.1, 0.1, 1.0)) -> ObjectSpec:
    b = body
    parts = [
        # A box carries the contact; the ellipsoids around it make it look plush.
        Part("box", (b * 1.1, b * 0.9, b * 0.8), (0, 0, b * 0.4), rgba),
        Part("ellipsoid", (b * 0.62, b * 0.5, b * 0.45), (0, 0, b * 0.45), rgba, collide=False),
        Part("box", (b * 0.6, b * 0.7, b * 0.6), (b * 0.75, 0, b * 0.5), rgba),
        Part("sphere", (b * 0.38,), (b * 0.78, 0, b * 0.55), rgba, collide=False),
        Part("sphere", (b * 0.06,), (b * 1.12, b * 0.12, b * 0.65), accent, collide=False),
        Part("sphere", (b * 0.06,), (b * 1.12, -b * 0.12, b * 0.65), accent, collide=False),
    ]
    for sy in (-1, 1):
        if ears == "round":
            parts.append(Part("sphere", (b * 0.14,), (b * 0.72, sy * b * 0.26, b * 0.92), rgba,
                              collide=False))
        elif ears == "pointy":
            parts.append(Part("box", (b * 0.12, b * 0.16, b * 0.26), (b * 0.72, sy * b * 0.22, b * 0.95),
                              rgba, rpy=(sy * 0.35, 0, 0), collide=False))
        elif ears == "long":
            parts.append(Part("box", (b * 0.12, b * 0.1, b * 0.5), (b * 0.66, sy * b * 0.14, b * 1.05),
                              rgba, collide=False))
    if tail:
        parts.append(Part("box", (b * 0.6, b * 0.12, b * 0.12), (-b * 0.8, 0, b * 0.3), rgba))
    return ObjectSpec(name, "stuffed_toy", split, display, color, tuple(parts), 0.05,
                      grasp_xyz=(0.0, 0.0, b * 0.5))


def hex_key(name, split, display, color, rgba, *, length=0.1, short=0.03, bar=0.009) -> ObjectSpec:
    parts = [
        Part("box", (length, bar, bar), (0, 0, bar / 2), rgba),
        Part("box", (bar, short, bar), (length / 2 - bar / 2, short / 2 - bar / 2, bar / 2), rgba),
    ]
    return ObjectSpec(name, "hex_key", split, display, color, tuple(parts), 0.04,
                      grasp_xyz=(-0.01, 0.0, bar / 2))


def screwdriver(name, split, display, color, rgba, *, handle=0.06, shaft=0.07) -> ObjectSpec:
    # Sorts as a hex key (paper §4.4): long, thin, metal-tipped.
    metal = (0.75, 0.75, 0.78, 1.0)
    parts = [
        Part("box", (handle, 0.022, 0.022), (-shaft / 2, 0, 0.011), rgba),
        Part("cylinder", (0.013, handle), (-shaft / 2, 0, 0.012), rgba, rpy=(0, 1.5708, 0),
             collide=False),
        Part("box", (shaft, 0.007, 0.007), (handle / 2, 0, 0.0035), metal),
    ]
    return ObjectSpec(name, "hex_key", split, display, color, tuple(parts), 0.05,
                      grasp_xyz=(-shaft / 2, 0.0, 0.012))


def t_handle_key(name, split, display, color, rgba) -> ObjectSpec:
    parts = [
        Part("box", (0.11, 0.008, 0.008), (0, 0, 0.004), (0.7, 0.7, 0.72, 1.0)),
        Part("box", (0.018, 0.07, 0.016), (-0.055, 0, 0.008), rgba),
    ]
    return ObjectSpec(name, "hex_key", split, display, color, tuple(parts), 0.04,
                      grasp_xyz=(0.01, 0.0, 0.004))


RED = (0.85, 0.1, 0.1, 1.0)
BLUE = (0.1, 0.3, 0.85, 1.0)
YELLOW = (0.95, 0.8, 0.1, 1.0)
WHITE = (0.92, 0.92, 0.9, 1.0)
GREY = (0.5, 0.5, 0.52, 1.0)
BROWN = (0.5, 0.32, 0.16, 1.0)
PINK = (0.95, 0.6, 0.7, 1.0)
SILVER = (0.72, 0.72, 0.75, 1.0)
BLACK = (0.1, 0.1, 0.1, 1.0)
GREEN = (0.15, 0.65, 0.2, 1.0)
DARK = (0.12, 0.12, 0.16, 1.0)
ORANGE = (0.95, 0.5, 0.1, 1.0)
PURPLE = (0.5, 0.2, 0.6, 1.0)

LIBRARY: tuple[ObjectSpec, ...] = (
    # Seen: these may appear in demonstrations.
    toy_car("red_toy_car", "seen", "red toy car", "red", RED),
    toy_car("blue_toy_car", "seen", "blue toy car", "blue", BLUE, length=0.085),
    toy_car("yellow_toy_car", "seen", "yellow toy car", "yellow", YELLOW, length=0.095, width=0.042),
    knit_glove("white_knit_glove", "seen", "white knit glove", "white", WHITE),
    knit_glove("grey_knit_glove", "seen", "grey knit glove", "grey", GREY, length=0.09),
    knit_glove("red_knit_glove", "seen", "red knit glove", "red", RED, width=0.05, cuff_rgba=WHITE),
    stuffed_toy("brown_teddy_bear", "seen", "brown teddy bear", "brown", BROWN),
    stuffed_toy("pink_bunny", "seen", "pink bunny", "pink", PINK, ears="long", body=0.048),
    stuffed_toy("white_lamb", "seen", "white lamb", "white", WHITE, body=0.052),
    hex_key("silver_hex_key", "seen", "silver hex key", "silver", SILVER),
    hex_key("black_hex_key", "seen", "black hex key", "black", BLACK, length=0.11, short=0.035),
    hex_key("blue_hex_key", "seen", "blue hex key", "blue", BLUE, length=0.09, bar=0.008),
    # Unseen: never in demonstrations (paper §4.4: dark car, green gloves, toy cat, screwdriver).
    toy_car("dark_toy_car", "unseen", "dark toy car", "black", DARK, length=0.1, height=0.022),
    toy_car("green_toy_truck", "unseen", "green toy truck", "green", GREEN, length=0.1,
            width=0.046, truck=True),
    knit_glove("green_knit_glove", "unseen", "green knit glove", "green", GREEN, length=0.08),
    knit_glove("striped_knit_glove", "unseen", "purple knit glove", "purple", PURPLE,
               cuff_rgba=ORANGE),
    stuffed_toy("brown_toy_cat", "unseen", "brown toy cat", "brown", BROWN, ears="pointy",
                tail=True, body=0.046),
    stuffed_toy("orange_toy_fox", "unseen", "orange toy fox", "orange", ORANGE, ears="pointy",
                body=0.05),
    screwdriver("screwdriver", "unseen", "screwdriver", "yellow", YELLOW),
    t_handle_key("t_handle_key", "unseen", "red t-handle key", "red", RED),
)

BY_NAME: dict[str, ObjectSpec] = {o.name: o for o in LIBRARY}
if len(BY_NAME) != len(LIBRARY):
    raise RuntimeError("duplicate object names in the sorting library")


def library(split: str | None = None) -> tuple[ObjectSpec, ...]:
    """Returns the library's objects, optionally only those of one split."""
    if split is None:
        return LIBRARY
    if split not in ("seen", "unseen"):
        raise ValueError(f"{split=} must be 'seen', 'unseen' or None")
    return tuple(o for o in LIBRARY if o.split == split)

