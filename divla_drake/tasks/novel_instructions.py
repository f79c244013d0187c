"""Novel instructions (paper §4.6, Table 3): pick up objects the training data never held.

The four objects (watermelon, lemonade, blue paper trash and red pepper analogues,
divla_drake.object_sets) all stand on the table. `single` names one of them ("Pick up the
watermelon."), `sequential` three, in an order ("Pick up the lemonade first, then pick up the red
pepper, finally pick up the watermelon."). A picked-up object goes into the tray in front of the
robot, which frees the hand for the next one; it counts as picked up once it rests in the tray.
An episode succeeds when every named object is in the tray, in the named order, and the others
stayed where they were.
"""

# No `from __future__ import annotations`: yaml_load_typed needs the fields' real types.

from dataclasses import dataclass, field

from divla_drake.object_sets import novel_instruction_objects
from divla_drake.scenario import ScenarioError, StationScenario
from divla_drake.scenario_checks import check_area_fits
from divla_drake.scene.fixtures import add_container, place_apart
from divla_drake.scene.layout import Layout, PlacedObject, add_object
from divla_drake.scene.table import add_table_and_floor
from divla_drake.tasks.base import Task, TaskScene, layout_goals, rng_for

SETTINGS = ("single", "sequential")
OBJECTS = ("watermelon", "lemonade", "blue_paper_trash", "red_pepper")


def instruction_for(names: list[str]) -> str:
    """The paper's templates (Table 3), filled with the objects' display phrases."""
    d = [novel_instruction_objects()[n].display for n in names]
    if len(d) == 1:
        return f"Pick up the {d[0]}."
    a, b, c = d
    return f"Pick up the {a} first, then pick up the {b}, finally pick up the {c}."


@dataclass
class NovelInstructionsScenario(StationScenario):
    """Four novel objects on the table and a tray to put picked-up ones in."""

    task: str = "novel_instructions"
    setting: str = "single"
    # Where the objects stand: world x and y ranges, metres.
    area_x: list[float] = field(default_factory=lambda: [0.40, 0.66])
    area_y: list[float] = field(default_factory=lambda: [-0.30, 0.12])
    # The tray: centre (x, y), inner size (x, y) and wall height, metres.
    tray_center: list[float] = field(default_factory=lambda: [0.50, 0.30])
    tray_inner: list[float] = field(default_factory=lambda: [0.26, 0.22])
    tray_wall_height: float = 0.05
    # Objects named by a sequential instruction.
    sequence_length: int = 3

    TASK = "novel_instructions"
    SETTINGS = SETTINGS

    def validate(self):
        super().validate()
        if self.sequence_length != 3:
            raise ScenarioError(f"{self.sequence_length=}: the paper's sequential template names 3 objects")
        # sample_layout places all four objects apart, wholly inside the area.
        radii = [novel_instruction_objects()[n].half_extent for n in OBJECTS]
        check_area_fits(f"area_x={self.area_x}, area_y={self.area_y}", self.area_x, self.area_y, radii, gap=0.03, inset=True)


def sample_layout(scenario: NovelInstructionsScenario, seed: int) -> Layout:
    rng = rng_for(seed, 0x40E1, SETTINGS.index(scenario.setting))
    specs = [novel_instruction_objects()[n] for n in OBJECTS]
    order = [int(i) for i in rng.permutation(len(specs))]
    specs = [specs[i] for i in order]
    poses = place_apart(rng, specs, scenario.area_x, scenario.area_y, z=0.0, gap=0.03)
    k = 1 if scenario.setting == "single" else scenario.sequence_length
    named = [int(i) for i in rng.choice(len(specs), size=k, replace=False)]
    # The named objects come first, in the instruction's order: the monitor's arrival times
    # are then checked in object order.
    rest = [i for i in range(len(specs)) if i not in named]
    objects = tuple(PlacedObject(specs[i], f"{specs[i].name}_{j}", *poses[i]) for j, i in enumerate(named + rest))
    goals = ("tray",) * k + (None,) * len(rest)
    return Layout(scenario.setting, int(seed), objects,
                  instruction=instruction_for([specs[i].name for i in named]), goals=goals)


def build_scene(plant, scenario: NovelInstructionsScenario, layout: Layout, variant=None) -> TaskScene:
    props = add_table_and_floor(plant, scenario, variant)
    tray = add_container(plant, props, "tray", scenario.tray_center, scenario.tray_inner,
                         scenario.tray_wall_height, (0.25, 0.45, 0.65, 1.0))
    bodies = [add_object(plant, placed, scenario) for placed in layout.objects]
    goals = layout_goals(layout)

    def region_at(X_WO):
        return "tray" if tray.contains(X_WO.translation()) else None

    def make_expert(kinematics, **kwargs):
        from divla_drake.systems.scripted_expert import ExpertTarget, ScriptedExpert

        targets = []
        for k, (body, placed, goal) in enumerate(zip(bodies, layout.objects, goals)):
            if goal is None:
                continue
            drop = tray.drop_point(k, height=0.07)
            targets.append(ExpertTarget(
                int(body.index()), placed.spec.grasp_xyz, drop, drop[2] + 0.08,
                grab_phrase=f"picking up the {placed.spec.display}",
                place_phrase=f"putting the {placed.spec.display} in the tray"))
        return ScriptedExpert(kinematics=kinematics, targets=targets, region_at=region_at, order="listed",
                              done_phrase="all named objects are picked up", **kwargs)

    named = [p.spec.name for p, g in zip(layout.objects, goals) if g is not None]
    return TaskScene(bodies=bodies, goals=goals, region_at=region_at, make_expert=make_expert,
                     ordered=scenario.setting == "sequential", info={"named": named})


TASK = Task(
    name="novel_instructions", scenario_type=NovelInstructionsScenario, settings=SETTINGS,
    sample_layout=sample_layout, build_scene=build_scene, metric="episodes", train_settings=(),
    settings_help={"single": "Pick up {obj}.",
                   "sequential": "Pick up {obj} first, then pick up the {obj}, finally pick up {obj}."},
)
