"""Factory sorting (paper §4.3): four categories into the four sectors of a box."""

from __future__ import annotations

from divla_drake.scenario import SORTING_SETTINGS, SortingScenario
from divla_drake.sorting_scene import (
    add_sorting_objects,
    add_table_and_box,
    category_phrase,
    sample_layout,
)
from divla_drake.tasks.base import Task, TaskScene, layout_goals

CARRY_Z = 0.17  # TCP height above the box while moving to the sector
RELEASE_Z = 0.12  # TCP height above the table when opening over the sector


def build_scene(plant, scenario: SortingScenario, layout, variant=None) -> TaskScene:
    box = add_table_and_box(plant, scenario, variant)
    bodies = add_sorting_objects(plant, layout, scenario)

    def region_at(X_WO):
        return box.sector_at(X_WO.translation())

    def make_expert(kinematics, **kwargs):
        from divla_drake.systems.scripted_expert import ExpertTarget, ScriptedExpert

        targets = []
        for body, placed in zip(bodies, layout.objects):
            spec = placed.spec
            c = box.sector_center(spec.category)
            targets.append(ExpertTarget(
                int(body.index()), spec.grasp_xyz, (float(c[0]), float(c[1]), RELEASE_Z), CARRY_Z,
                grab_phrase=f"grabbing the {spec.display}",
                place_phrase=f"placing the {spec.display} in the {category_phrase(spec.category)} sector"))
        return ScriptedExpert(kinematics=kinematics, targets=targets, region_at=region_at,
                              order=scenario.resolved_expert_order, done_phrase="all items are sorted",
                              hover_error=tuple(scenario.expert_hover_error),
                              error_share=scenario.expert_error_share, error_seed=layout.seed, **kwargs)

    return TaskScene(bodies=bodies, goals=layout_goals(layout), region_at=region_at,
                     make_expert=make_expert)


TASK = Task(
    name="sorting", scenario_type=SortingScenario, settings=SORTING_SETTINGS,
    sample_layout=sample_layout, build_scene=build_scene, metric="objects",
    train_settings=("seen", "cluttered_seen"),
    settings_help={"seen": "1-4 seen objects apart", "mixed": "1-4 objects, at least one unseen",
                   "cluttered_seen": "6-11 seen objects piled", "cluttered_mixed": "6-11 objects piled"},
)
