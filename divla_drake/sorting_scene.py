"""The factory-sorting scene (paper §4.3): table, a four-sector box, and seeded object layouts.

`sample_layout(scenario, seed)` is pure numpy: the same seed and setting give the same objects
and poses on every machine and in every worker process. `add_sorting_scene` puts a layout into
a MultibodyPlant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from divla_drake.objects import CATEGORIES, CATEGORY_NAMES, library
from divla_drake.scenario import SORTING_SETTINGS, SortingScenario
from divla_drake.scene.fixtures import place_apart
from divla_drake.scene.layout import Layout, PlacedObject, add_object
from divla_drake.scene.shapes import footed
from divla_drake.scene.table import (
    TABLE_TOP_Z,
    add_fixed_box,
    add_table_and_floor,
)
from divla_drake.scene.variety import variety_object

# Sector layout of the box, (sign of x offset, sign of y offset) from the box centre.
SECTOR_SIGNS: dict[str, tuple[int, int]] = {
    "toy_car": (1, 1),
    "knit_glove": (1, -1),
    "stuffed_toy": (-1, 1),
    "hex_key": (-1, -1),
}
SECTOR_TINTS: dict[str, tuple[float, float, float, float]] = {
    "toy_car": (0.78, 0.62, 0.45, 1.0),
    "knit_glove": (0.70, 0.55, 0.40, 1.0),
    "stuffed_toy": (0.74, 0.58, 0.42, 1.0),
    "hex_key": (0.66, 0.52, 0.37, 1.0),
}


@dataclass(frozen=True)
class SortingBox:
    """The box's geometry, shared by the scene builder, the expert and the monitor."""

    center: tuple[float, float]
    size: float
    wall_height: float
    floor_thickness: float = 0.008

    def sector_center(self, category: str) -> np.ndarray:
        sx, sy = SECTOR_SIGNS[category]
        q = self.size / 4
        return np.array([self.center[0] + sx * q, self.center[1] + sy * q,
                         TABLE_TOP_Z + self.floor_thickness])

    def interior(self, *, z_margin: float = 0.03) -> tuple[float, ...]:
        """The world box (x_lo, y_lo, z_lo, x_hi, y_hi, z_hi) in which a point is in the box: its
        footprint, from 3 cm below the table to ``z_margin`` above the walls."""
        (cx, cy), half = self.center, self.size / 2
        return (cx - half, cy - half, TABLE_TOP_Z - 0.03, cx + half, cy + half,
                TABLE_TOP_Z + self.wall_height + z_margin)

    def sector_at(self, p_WO: np.ndarray, *, z_margin: float = 0.03) -> str | None:
        """Returns the sector whose interior holds point p_WO, or None if it is not in the box.

        A point above the walls (say, in the gripper over the box) is not in the box.
        """
        # Plain float comparisons (the monitor asks for every object at 20 Hz): the same
        # answers as array ones, NaN included (every comparison with NaN is False).
        x_lo, y_lo, z_lo, x_hi, y_hi, z_hi = self.interior(z_margin=z_margin)
        x, y, z = float(p_WO[0]), float(p_WO[1]), float(p_WO[2])
        if not (x_lo <= x <= x_hi and y_lo <= y <= y_hi and z_lo <= z <= z_hi):
            return None
        dx, dy = p_WO[0] - self.center[0], p_WO[1] - self.center[1]
        signs = (1 if dx >= 0 else -1, 1 if dy >= 0 else -1)
        for category, s in SECTOR_SIGNS.items():
            if s == signs:
                return category
        raise AssertionError("unreachable")


def sorting_box(scenario: SortingScenario) -> SortingBox:
    return SortingBox(tuple(scenario.box_center), scenario.box_size, scenario.box_wall_height)


def sample_layout(scenario: SortingScenario, seed: int) -> Layout:
    """Draws the episode's objects and initial poses from its seed and setting."""
    setting_index = SORTING_SETTINGS.index(scenario.setting)
    rng = np.random.default_rng([int(seed), setting_index, 7])
    lo, hi = scenario.n_objects_cluttered if scenario.cluttered else scenario.n_objects_easy
    n = int(rng.integers(lo, hi + 1))
    seen, unseen = list(library("seen")), list(library("unseen"))
    if scenario.split == "seen":
        picks = [seen[i] for i in rng.choice(len(seen), size=min(n, len(seen)), replace=False)]
    else:
        # "Mixed" always holds at least one unseen object; the rest come from the whole library.
        first = unseen[int(rng.integers(len(unseen)))]
        rest_pool = [o for o in seen + unseen if o is not first]
        rest = [rest_pool[i] for i in rng.choice(len(rest_pool), size=n - 1, replace=False)]
        picks = [first] + rest
        rng.shuffle(picks)
    if scenario.variety > 0:
        picks = _with_variety(picks, scenario.variety, np.random.default_rng([int(seed), setting_index, 13]))
    if scenario.cluttered:
        poses = _place_cluttered(rng, picks, scenario)
    else:
        poses = _place_apart(rng, picks, scenario)
    objects = tuple(PlacedObject(spec, f"{spec.name}_{i}", xyz, yaw)
                    for i, (spec, (xyz, yaw)) in enumerate(zip(picks, poses)))
    return Layout(scenario.setting, int(seed), objects)


def _with_variety(picks, share, rng):
    """Each pick replaced, with probability ``share``, by a procedural instance of its category.
    Its own random stream, so the draws of a scenario without variety are unchanged."""
    return [variety_object(o.category, rng) if rng.random() < share else o for o in picks]


def _place_apart(rng, picks, scenario):
    """Non-touching footprints (the paper's easy setting), centres anywhere in the area."""
    return place_apart(rng, picks, scenario.area_x, scenario.area_y, TABLE_TOP_Z, gap=0.015, tries=2000,
                       inset=False)


def _place_cluttered(rng, picks, scenario):
    """Samples in a small area; overlapping objects start stacked and settle onto each other."""
    placed: list[tuple[np.ndarray, float, float]] = []  # xy, radius, top z
    out = []
    for spec in picks:
        r = spec.half_extent
        xy = np.array([rng.uniform(*scenario.clutter_area_x), rng.uniform(*scenario.clutter_area_y)])
        z = TABLE_TOP_Z + 0.001
        for q, rq, top in placed:
            # Footprint circles are conservative: start above anything they might intersect.
            if np.linalg.norm(xy - q) < r + rq:
                z = max(z, top + 0.004)
        placed.append((xy, r, z + spec.height))
        out.append(((float(xy[0]), float(xy[1]), float(z)), float(rng.uniform(-np.pi, np.pi))))
    return out


# ---------------------------------------------------------------------------------------------
# Plant construction.
# ---------------------------------------------------------------------------------------------


def add_table_and_box(plant, scenario: SortingScenario, variant=None) -> SortingBox:
    """Adds the table, the floor and the four-sector box, welded to the world."""
    props = add_table_and_floor(plant, scenario, variant)
    box = sorting_box(scenario)
    cx, cy = box.center
    # Thick floor and walls: a thin plate lets point contact push objects through it once they
    # penetrate past its mid-plane. The floor slab reaches down into the (welded) table.
    s, h, t, w = box.size, box.wall_height, box.floor_thickness, 0.02
    slab = t + 0.03
    wall_rgba = (0.62, 0.48, 0.33, 1.0)
    # Sector floors in slightly different tints, so sectors are visible to a camera.
    for category in CATEGORIES:
        sx, sy = SECTOR_SIGNS[category]
        add_fixed_box(plant, f"box_floor_{category}", (s / 2, s / 2, slab),
                       (cx + sx * s / 4, cy + sy * s / 4, TABLE_TOP_Z + t - slab / 2),
                       SECTOR_TINTS[category], props)
    for i, (dx, dy, lx, ly) in enumerate([(s / 2 + w / 2, 0, w, s + 2 * w), (-s / 2 - w / 2, 0, w, s + 2 * w),
                                          (0, s / 2 + w / 2, s, w), (0, -s / 2 - w / 2, s, w)]):
        add_fixed_box(plant, f"box_wall_{i}", (lx, ly, h), (cx + dx, cy + dy, TABLE_TOP_Z + h / 2),
                       wall_rgba, props)
    # Dividers are lower than the walls, so a released object never lands on top of one.
    dh = 0.6 * h
    add_fixed_box(plant, "box_divider_x", (s, 0.012, dh), (cx, cy, TABLE_TOP_Z + dh / 2), wall_rgba, props)
    add_fixed_box(plant, "box_divider_y", (0.012, s, dh), (cx, cy, TABLE_TOP_Z + dh / 2), wall_rgba, props)
    return box


def add_sorting_object(plant, placed: PlacedObject, scenario: SortingScenario):
    """One sorting object as a free body, on feet unless the scenario says otherwise."""
    return add_object(plant, placed, scenario, parts=footed(placed.spec.parts) if scenario.object_feet else None)


def add_sorting_objects(plant, layout: Layout, scenario: SortingScenario) -> list:
    """The layout's objects as free bodies (add_sorting_object)."""
    return [add_sorting_object(plant, placed, scenario) for placed in layout.objects]


def category_phrase(category: str) -> str:
    return CATEGORY_NAMES[category]
