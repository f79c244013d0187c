"""Zero-shot bin picking (paper §4.5): unseen objects from a right panel into a left basket.

The 102 objects (divla_drake.object_sets) share no generator with the sorting library or the
training data. Episode k of seed s puts objects PERMUTATION[(n s + j) mod 102], j < n, on the
panel, so any n-per-episode run of 102/n consecutive seeds shows every object exactly once.
Success is per object: it must rest inside the basket.
"""

# No `from __future__ import annotations`: yaml_load_typed needs the fields' real types.

from dataclasses import dataclass, field

import numpy as np

from divla_drake.object_sets import bin_picking_objects
from divla_drake.scenario import ScenarioError, StationScenario
from divla_drake.scenario_checks import check_area_fits
from divla_drake.scene.fixtures import add_container, add_panel, place_apart
from divla_drake.scene.layout import Layout, PlacedObject, add_object
from divla_drake.scene.table import add_table_and_floor
from divla_drake.tasks.base import Task, TaskScene, layout_goals, rng_for

SETTINGS = ("unseen",)
INSTRUCTION = "move any object on the right panel to the left basket"
# A fixed shuffle of the 102 objects, so consecutive episodes mix sizes and shapes.
PERMUTATION = tuple(int(i) for i in np.random.default_rng(102).permutation(102))
PANEL_THICKNESS = 0.012
PANEL_RGBA = (0.82, 0.82, 0.80, 1.0)
BASKET_RGBA = (0.35, 0.22, 0.12, 1.0)


@dataclass
class BinPickingScenario(StationScenario):
    """Bin picking: a panel on the robot's right (-y) and a basket on its left (+y)."""

    task: str = "bin_picking"
    setting: str = "unseen"
    instruction: str = INSTRUCTION
    # Objects on the panel per episode.
    objects_per_episode: int = 3
    # Panel centre (x, y), size (x, y), metres.
    panel_center: list[float] = field(default_factory=lambda: [0.50, -0.20])
    panel_size: list[float] = field(default_factory=lambda: [0.30, 0.32])
    # Basket centre (x, y), inner size (x, y), wall height, metres.
    basket_center: list[float] = field(default_factory=lambda: [0.48, 0.26])
    basket_inner: list[float] = field(default_factory=lambda: [0.26, 0.24])
    basket_wall_height: float = 0.07
    # Episode time limit: base + per object.
    time_limit_per_object: float = 14.0

    TASK = "bin_picking"
    SETTINGS = SETTINGS

    def validate(self):
        super().validate()
        if not 1 <= self.objects_per_episode <= 6:
            raise ScenarioError(f"{self.objects_per_episode=} must be within 1..6 (the panel holds 6 at most)")
        for name in ("panel_size", "basket_inner"):
            if len(getattr(self, name)) != 2 or min(getattr(self, name)) <= 0.05:
                raise ScenarioError(f"{name}={getattr(self, name)} must be two sizes > 0.05 m")
        # sample_layout places each seed's objects apart, wholly inside the panel less 1 cm a side;
        # the seeds' groups of objects_per_episode cover all objects, so the largest group must fit.
        n, objects = self.objects_per_episode, bin_picking_objects()
        groups = [[objects[PERMUTATION[(n * s + j) % len(objects)]].half_extent for j in range(n)]
                  for s in range(len(objects))]
        radii = max(groups, key=lambda g: sum(r * r for r in g))
        cx, cy = self.panel_center
        hx, hy = self.panel_size[0] / 2 - 0.01, self.panel_size[1] / 2 - 0.01
        check_area_fits(f"panel_center={self.panel_center}, panel_size={self.panel_size}", [cx - hx, cx + hx], [cy - hy, cy + hy], radii,
                        gap=0.02, inset=True)


def episode_objects(scenario: BinPickingScenario, seed: int):
    objects = bin_picking_objects()
    n = scenario.objects_per_episode
    return [objects[PERMUTATION[(n * int(seed) + j) % len(objects)]] for j in range(n)]


def sample_layout(scenario: BinPickingScenario, seed: int) -> Layout:
    rng = rng_for(seed, 0xB1, 5)
    specs = episode_objects(scenario, seed)
    half = np.asarray(scenario.panel_size) / 2 - 0.01
    c = np.asarray(scenario.panel_center)
    poses = place_apart(rng, specs, [c[0] - half[0], c[0] + half[0]], [c[1] - half[1], c[1] + half[1]],
                        z=PANEL_THICKNESS, gap=0.02)
    objects = tuple(PlacedObject(spec, f"{spec.name}_{i}", xyz, yaw)
                    for i, (spec, (xyz, yaw)) in enumerate(zip(specs, poses)))
    return Layout(scenario.setting, int(seed), objects, goals=("basket",) * len(objects))


def build_scene(plant, scenario: BinPickingScenario, layout: Layout, variant=None) -> TaskScene:
    props = add_table_and_floor(plant, scenario, variant)
    add_panel(plant, props, "right_panel", scenario.panel_center, scenario.panel_size, PANEL_RGBA,
              thickness=PANEL_THICKNESS)
    basket = add_container(plant, props, "left_basket", scenario.basket_center, scenario.basket_inner,
                           scenario.basket_wall_height, BASKET_RGBA)
    bodies = [add_object(plant, placed, scenario) for placed in layout.objects]

    def region_at(X_WO):
        return "basket" if basket.contains(X_WO.translation()) else None

    def make_expert(kinematics, **kwargs):
        from divla_drake.systems.scripted_expert import ExpertTarget, ScriptedExpert

        targets = []
        for k, (body, placed) in enumerate(zip(bodies, layout.objects)):
            drop = basket.drop_point(k, height=0.06)
            targets.append(ExpertTarget(
                int(body.index()), placed.spec.grasp_xyz, drop, drop[2] + 0.06,
                grab_phrase=f"grabbing the {placed.spec.display}",
                place_phrase=f"putting the {placed.spec.display} into the left basket"))
        return ScriptedExpert(kinematics=kinematics, targets=targets, region_at=region_at,
                              done_phrase="the right panel is empty", **kwargs)

    return TaskScene(bodies=bodies, goals=layout_goals(layout), region_at=region_at,
                     make_expert=make_expert, info={"objects": [p.spec.name for p in layout.objects]})


TASK = Task(
    name="bin_picking", scenario_type=BinPickingScenario, settings=SETTINGS,
    sample_layout=sample_layout, build_scene=build_scene, metric="objects", train_settings=(),
    settings_help={"unseen": "3 of the 102 unseen objects on the right panel"},
)
