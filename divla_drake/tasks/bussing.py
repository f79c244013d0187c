"""Bussing (paper §4.7, Table 6) on the bimanual ALOHA station: clear a table with two arms.

Three to five objects stand in the middle of the table, between the two ViperX arms. Tableware
(cups, bowls, plates) goes onto the panel on the left, trash (cans, crumpled paper, wrappers)
into the bin on the right. Settings: `seen` draws from the seen objects only; `mixed` holds at
least one unseen object (such as the green can), the rest from both sets. Every episode has at
least one object of each kind, so both arms work. Success is per object (metric "objects"): it
must rest on the panel or inside the bin, whichever its kind's.

The expert (systems/bimanual_expert.py) gives the tableware to the left arm and the trash to the
right arm; the arms take turns in the middle of the table and work at their own sides at once.
"""

# No `from __future__ import annotations`: yaml_load_typed needs the fields' real types.

from dataclasses import dataclass, field

import numpy as np

from divla_drake.scenario import CameraSpec, ScenarioError, StationScenario
from divla_drake.scenario_checks import check_area_fits
from divla_drake.scene.fixtures import add_container, add_panel, place_apart
from divla_drake.scene.layout import Layout, PlacedObject
from divla_drake.scene.table import TABLE_TOP_Z, add_table_and_floor
from divla_drake.tasks.base import Task, TaskScene, layout_goals, rng_for
from divla_drake.tasks.bussing_objects import (
    SEEN,
    TABLEWARE,
    TRASH,
    UNSEEN,
    UNSEEN_NAMES,
    grasp_width,
)
from divla_drake.tasks.multitask_scene import add_multitask_object, tilt

SETTINGS = ("seen", "mixed")
INSTRUCTION = "Put the tableware on the panel and throw the trash into the bin"
GOAL = {TABLEWARE: "panel", TRASH: "bin"}
PANEL_RGBA = (0.85, 0.85, 0.82, 1.0)
BIN_RGBA = (0.25, 0.27, 0.30, 1.0)


def _default_cameras() -> list[CameraSpec]:
    # gym-aloha's "top" camera, and its wrist cameras (gripper_link frame, looking at the
    # fingertips), wider than its 20 degrees so the objects stay in view while grasped.
    wrist = dict(xyz=[-0.1, 0.0, 0.16], rpy_deg=[-120.96, 0.0, -90.0], fov_y_deg=70.0)
    return [CameraSpec(name="high", xyz=[0.0, 0.05, 0.85], look_at=[0.0, 0.5, 0.0], fov_y_deg=60.0),
            CameraSpec(name="left_wrist", parent="aloha_left/gripper_link", **wrist),
            CameraSpec(name="right_wrist", parent="aloha_right/gripper_link", **wrist)]


@dataclass
class BussingScenario(StationScenario):
    """Bussing on the ALOHA pair (bases at x = -+aloha_base_x, y = 0.5, facing each other)."""

    task: str = "bussing"
    instruction: str = INSTRUCTION
    robot: str = "aloha"
    # Closer than gym-aloha's 0.469: a top-down grasp then reaches the whole object area.
    aloha_base_x: float = 0.40
    cameras: list[CameraSpec] = field(default_factory=_default_cameras)
    # Objects per episode [min, max], inclusive.
    n_objects: list[int] = field(default_factory=lambda: [3, 5])
    # Where the objects stand: world x and y ranges, m (both arms reach all of it top-down).
    area_x: list[float] = field(default_factory=lambda: [-0.10, 0.10])
    area_y: list[float] = field(default_factory=lambda: [0.33, 0.67])
    # The tableware panel on the left: centre (x, y) and size (x, y), m. The expert sets the
    # tableware down along its y axis, one slot per object, `panel_slot_pitch` apart.
    panel_center: list[float] = field(default_factory=lambda: [-0.25, 0.5])
    panel_size: list[float] = field(default_factory=lambda: [0.14, 0.42])
    panel_slot_pitch: float = 0.08
    # The trash bin on the right: centre (x, y), inner size (x, y) and wall height, m.
    bin_center: list[float] = field(default_factory=lambda: [0.25, 0.5])
    bin_inner: list[float] = field(default_factory=lambda: [0.14, 0.24])
    bin_wall_height: float = 0.07
    # Episode time limit: base + per object (the arms work at once, so less than one arm's).
    time_limit_per_object: float = 10.0

    TASK = "bussing"
    SETTINGS = SETTINGS

    def validate(self):
        super().validate()
        if self.robot != "aloha":
            raise ScenarioError(f"bussing needs the bimanual robot: {self.robot=} must be 'aloha'")
        lo, hi = self.n_objects
        if not 2 <= lo <= hi <= 5:
            raise ScenarioError(f"n_objects={[lo, hi]} must satisfy 2 <= min <= max <= 5 (the panel has "
                                f"5 slots; one object of each kind at least)")
        for name in ("area_x", "area_y", "panel_center", "panel_size", "bin_center", "bin_inner"):
            if len(getattr(self, name)) != 2:
                raise ScenarioError(f"{name}={getattr(self, name)} must be two numbers")
        if self.panel_slot_pitch * 4 > self.panel_size[1]:
            raise ScenarioError(f"5 slots {self.panel_slot_pitch=} apart do not fit {self.panel_size=}")
        # sample_layout places the objects apart, centres anywhere in the area ("mixed": any of them).
        radii = sorted((s.half_extent for s in SEEN + UNSEEN), reverse=True)[:self.n_objects[1]]
        check_area_fits(f"area_x={self.area_x}, area_y={self.area_y}", self.area_x, self.area_y, radii, gap=0.035, inset=False)


def _pick(rng, pool, k):
    return [pool[i] for i in rng.choice(len(pool), size=k, replace=False)]


def episode_objects(scenario: BussingScenario, seed: int) -> list:
    """The episode's object specs: at least one tableware and one trash item; in `mixed` at least
    one unseen, the others from both sets."""
    rng = rng_for(seed, 0xB5, SETTINGS.index(scenario.setting))
    lo, hi = scenario.n_objects
    n = int(rng.integers(lo, hi + 1))
    pool = SEEN if scenario.setting == "seen" else SEEN + UNSEEN
    table = [s for s in pool if s.category == TABLEWARE]
    trash = [s for s in pool if s.category == TRASH]
    n_table = int(rng.integers(max(1, n - len(trash)), min(n - 1, len(table)) + 1))
    specs = _pick(rng, table, n_table) + _pick(rng, trash, n - n_table)
    if scenario.setting == "mixed" and not any(s.name in UNSEEN_NAMES for s in specs):
        k = int(rng.integers(len(specs)))
        others = [s for s in UNSEEN if s.category == specs[k].category and s not in specs]
        specs[k] = others[int(rng.integers(len(others)))]
    rng.shuffle(specs)
    return specs


def sample_layout(scenario: BussingScenario, seed: int) -> Layout:
    specs = episode_objects(scenario, seed)
    rng = rng_for(seed, 0xB5, 10 + SETTINGS.index(scenario.setting))
    # Wide gaps: the open fingers stand 6 cm to either side of an object's centre. Centres (not
    # whole footprints) in the area: that is where the arms reach.
    poses = place_apart(rng, specs, scenario.area_x, scenario.area_y, TABLE_TOP_Z, gap=0.035, inset=False)
    objects = tuple(PlacedObject(spec, f"{spec.name}_{i}", xyz, yaw)
                    for i, (spec, (xyz, yaw)) in enumerate(zip(specs, poses)))
    return Layout(scenario.setting, int(seed), objects, goals=tuple(GOAL[s.category] for s in specs))


def panel_region(panel):
    """pose -> "panel" when the object rests on the panel (upright, or fallen over on it)."""
    (lo_x, hi_x), (lo_y, hi_y) = panel.bounds()

    def on_panel(X_WO) -> bool:
        p = X_WO.translation()
        top = panel.top + (0.012 if tilt(X_WO) < np.deg2rad(45.0) else 0.06)
        return lo_x <= p[0] <= hi_x and lo_y <= p[1] <= hi_y and panel.top - 0.02 <= p[2] <= top
    return on_panel


def build_scene(plant, scenario: BussingScenario, layout: Layout, variant=None) -> TaskScene:
    props = add_table_and_floor(plant, scenario, variant, table_size=(1.3, 1.0), table_xy=(0.0, 0.5))
    panel = add_panel(plant, props, "tableware_panel", scenario.panel_center, scenario.panel_size, PANEL_RGBA)
    trash_bin = add_container(plant, props, "trash_bin", scenario.bin_center, scenario.bin_inner,
                              scenario.bin_wall_height, BIN_RGBA)
    bodies = [add_multitask_object(plant, placed, scenario) for placed in layout.objects]
    on_panel = panel_region(panel)

    def region_at(X_WO):
        if trash_bin.contains(X_WO.translation()):
            return "bin"
        return "panel" if on_panel(X_WO) else None

    def make_expert(kinematics, **kwargs):
        from divla_drake.robots.aloha import ALOHA_LIMITS, PAD_INSET
        from divla_drake.systems.bimanual_expert import ArmTarget, BimanualExpert, GripperRange

        arms = ([], [])
        slot, drop = 0, 0
        for body, placed in zip(bodies, layout.objects):
            spec = placed.spec
            if spec.category == TABLEWARE:
                # Slots from the middle outwards; set down 1.2 cm above the panel, fingers closing
                # along x so they stay clear of the neighbouring slots.
                dy = scenario.panel_slot_pitch * (0, -1, 1, -2, 2)[slot]
                slot += 1
                z = panel.top + spec.grasp_xyz[2] + 0.012
                arms[0].append(ArmTarget(
                    int(body.index()), spec.grasp_xyz, grasp_width(spec),
                    (panel.center[0], panel.center[1] + dy, z), z + 0.12,
                    grab_phrase=f"grabbing the {spec.display}",
                    place_phrase=f"putting the {spec.display} on the panel", place_yaw=np.pi / 2))
            else:
                # Dropped from 3 cm over the rim, long side along the bin's (y): a 9 cm wrapper
                # off the middle would otherwise land on a wall.
                x, y, _ = trash_bin.drop_point(drop)
                drop += 1
                z = TABLE_TOP_Z + trash_bin.wall_height + spec.grasp_xyz[2] + 0.03
                arms[1].append(ArmTarget(
                    int(body.index()), spec.grasp_xyz, grasp_width(spec), (x, y, z), z + 0.05,
                    grab_phrase=f"grabbing the {spec.display}",
                    place_phrase=f"throwing the {spec.display} into the bin", place_yaw=np.pi / 2))
        # Each arm waits over its own destination, 20 cm up.
        park = ((panel.center[0], panel.center[1], 0.2, np.pi / 2),
                (trash_bin.center[0], trash_bin.center[1], 0.2, np.pi / 2))
        gripper = GripperRange(ALOHA_LIMITS.gripper_min_opening, ALOHA_LIMITS.gripper_max_opening, PAD_INSET)
        return BimanualExpert(kinematics=kinematics, gripper=gripper, targets=arms, park=park,
                              region_at=region_at, done_phrase="the table is cleared", **kwargs)

    return TaskScene(bodies=bodies, goals=layout_goals(layout), region_at=region_at, make_expert=make_expert,
                     info={"objects": [p.spec.name for p in layout.objects]})


TASK = Task(
    name="bussing", scenario_type=BussingScenario, settings=SETTINGS,
    sample_layout=sample_layout, build_scene=build_scene, metric="objects", train_settings=("seen",),
    settings_help={"seen": "3-5 seen tableware and trash objects",
                   "mixed": "3-5 objects, at least one unseen (e.g. a green can)"},
)
