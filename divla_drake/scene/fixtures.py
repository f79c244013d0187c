"""Scene fixtures shared by the tasks: open containers (baskets, bins, boxes) and flat panels.

All are welded to the world and built from boxes, with walls thick enough that point contact
cannot push an object through them (see divla_drake.sorting_scene.add_table_and_box).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from divla_drake.scene.table import TABLE_TOP_Z, add_fixed_box


@dataclass(frozen=True)
class Container:
    """An open box on the table: the goal region `name` is its inside."""

    name: str
    center: tuple[float, float]
    inner: tuple[float, float]  # inner x and y sizes, m
    wall_height: float
    floor_top: float  # world z of the inside floor

    def contains(self, p_WO: np.ndarray, *, z_margin: float = 0.03) -> bool:
        """Whether a point lies inside (not above the walls: held over it is not in it)."""
        dx, dy = p_WO[0] - self.center[0], p_WO[1] - self.center[1]
        if abs(dx) > self.inner[0] / 2 or abs(dy) > self.inner[1] / 2:
            return False
        return TABLE_TOP_Z - 0.03 <= p_WO[2] <= TABLE_TOP_Z + self.wall_height + z_margin

    def drop_point(self, k: int = 0, *, height: float = 0.10) -> tuple[float, float, float]:
        """A TCP release point over the container; k spreads successive objects over a 2x2 grid."""
        sx, sy = ((-1, -1), (1, 1), (-1, 1), (1, -1))[k % 4]
        ox, oy = sx * 0.2 * self.inner[0], sy * 0.2 * self.inner[1]
        return (self.center[0] + ox, self.center[1] + oy, TABLE_TOP_Z + self.wall_height + height)


def add_container(plant, props, name: str, center, inner, wall_height: float, rgba,
                  *, floor_rgba=None, wall=0.02, floor=0.008) -> Container:
    """Adds an open box; its floor slab reaches down into the table (thick, so nothing sinks)."""
    cx, cy = center
    lx, ly = inner
    slab = floor + 0.03
    add_fixed_box(plant, f"{name}_floor", (lx, ly, slab), (cx, cy, TABLE_TOP_Z + floor - slab / 2),
                  floor_rgba or rgba, props)
    for i, (dx, dy, sx, sy) in enumerate([(lx / 2 + wall / 2, 0, wall, ly + 2 * wall),
                                          (-lx / 2 - wall / 2, 0, wall, ly + 2 * wall),
                                          (0, ly / 2 + wall / 2, lx, wall), (0, -ly / 2 - wall / 2, lx, wall)]):
        add_fixed_box(plant, f"{name}_wall_{i}", (sx, sy, wall_height),
                      (cx + dx, cy + dy, TABLE_TOP_Z + wall_height / 2), rgba, props)
    return Container(name, (float(cx), float(cy)), (float(lx), float(ly)), float(wall_height),
                     TABLE_TOP_Z + floor)


@dataclass(frozen=True)
class Panel:
    """A flat board on the table that objects start on."""

    center: tuple[float, float]
    size: tuple[float, float]
    top: float  # world z of its surface

    def bounds(self, margin: float = 0.0) -> tuple[list[float], list[float]]:
        hx, hy = self.size[0] / 2 - margin, self.size[1] / 2 - margin
        return ([self.center[0] - hx, self.center[0] + hx], [self.center[1] - hy, self.center[1] + hy])


def add_panel(plant, props, name: str, center, size, rgba, *, thickness=0.012) -> Panel:
    # Reaches 2 cm into the table, so its contact is as thick as the table's.
    depth = thickness + 0.02
    add_fixed_box(plant, name, (size[0], size[1], depth), (center[0], center[1], TABLE_TOP_Z + thickness - depth / 2),
                  rgba, props)
    return Panel((float(center[0]), float(center[1])), (float(size[0]), float(size[1])), TABLE_TOP_Z + thickness)


def place_apart(rng, specs, area_x, area_y, z, *, gap=0.015, tries=4000, inset=True,
                restarts=50) -> list[tuple[tuple, float]]:
    """Rejection-samples non-touching footprints: [((x, y, z), yaw)] in `specs` order.

    Greedy placement can box itself in (about 3 seeds in 1000 of sorting's 4 objects did), so a
    failed pass starts again with fresh draws from the same generator: still deterministic, and
    a first pass that succeeds is unchanged.

    inset: keep whole footprints inside the area (False: only their centres, as sorting does).
    """
    for _ in range(restarts):
        out = _place_apart_once(rng, specs, area_x, area_y, z, gap, tries, inset)
        if out is not None:
            return out
    raise RuntimeError(f"could not place {len(specs)} objects apart in x {list(area_x)}, y {list(area_y)} "
                       f"({restarts} attempts); enlarge the area in the scenario")


def _place_apart_once(rng, specs, area_x, area_y, z, gap, tries, inset):
    placed: list[tuple[np.ndarray, float]] = []
    out = []
    for spec in specs:
        r = spec.half_extent
        m = r if inset else 0.0
        lo_x, hi_x = area_x[0] + m, area_x[1] - m
        lo_y, hi_y = area_y[0] + m, area_y[1] - m
        if lo_x > hi_x or lo_y > hi_y:
            lo_x = hi_x = (area_x[0] + area_x[1]) / 2
            lo_y = hi_y = (area_y[0] + area_y[1]) / 2
        for _ in range(tries):
            xy = np.array([rng.uniform(lo_x, hi_x), rng.uniform(lo_y, hi_y)])
            if all(np.linalg.norm(xy - q) > r + rq + gap for q, rq in placed):
                break
        else:
            return None
        placed.append((xy, r))
        out.append(((float(xy[0]), float(xy[1]), float(z) + 0.001), float(rng.uniform(-np.pi, np.pi))))
    return out
