"""What a task gives the station builder: `Task` (its definition) and `TaskScene` (one episode's).

A task adds only its scene, its expert and its success rule; the robot, cameras, interpolator,
policy adapter, monitor and recorder are the station's (divla_drake/station.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np


@dataclass(frozen=True)
class Task:
    """A task's definition.

    Attributes:
        name: the task name of `python -m divla_drake.eval <name>`.
        scenario_type: its scenario dataclass (a StationScenario subclass), the YAML schema.
        settings: its settings, in report order.
        sample_layout: (scenario, seed) -> Layout, pure numpy: the episode's objects and poses.
        build_scene: (plant, scenario, layout, variant) -> TaskScene; adds fixtures and objects to
            an unfinalized plant. `variant` is the episode's VisualVariant.
        metric: "objects" when success is counted per object (sorting, bin picking), "episodes"
            when an episode succeeds or fails as a whole (instructions that name one outcome).
        train_settings: the settings whose demonstrations may be collected for training.
        settings_help: one line per setting, describing it (documentation; not yet shown by --help).
        demo_counts: per setting, the paper's number of demonstrations (`collect --episodes paper`).
    """

    name: str
    scenario_type: type
    settings: tuple[str, ...]
    sample_layout: Callable
    build_scene: Callable
    metric: str = "objects"
    train_settings: tuple[str, ...] = ()
    settings_help: dict = field(default_factory=dict)
    demo_counts: dict = field(default_factory=dict)


@dataclass
class TaskScene:
    """One episode's scene in a plant, as the station, monitor and expert need it.

    Attributes:
        bodies: one free body per `layout.objects` entry, in that order.
        goals: per body, the goal region it must end in, or None if it must stay.
        region_at: a pose -> the goal region holding it, or None.
        make_expert: (kinematics, **adapter_kwargs) -> the task's ScriptedExpert.
        ordered: the goal objects must arrive in their listed order (sequential instructions).
        initialize: optional (plant, plant_context) -> None for state beyond free-body poses
            (hinge angles).
        info: task-specific facts for the episode record (e.g. which tier the plate is on).
    """

    bodies: list
    goals: list
    region_at: Callable
    make_expert: Callable
    ordered: bool = False
    initialize: Callable | None = None
    info: dict[str, Any] = field(default_factory=dict)


def footprint_keepout(layout, margin: float = 0.03) -> list[tuple[tuple[float, float], float]]:
    """Circles around every layout object, for distractor placement."""
    return [((float(p.xyz[0]), float(p.xyz[1])), float(p.spec.half_extent) + margin) for p in layout.objects]


def rng_for(seed: int, *stream: int) -> np.random.Generator:
    """A task's numpy generator for (seed, stream...): every task draws from its own stream."""
    return np.random.default_rng([int(seed), *[int(s) for s in stream]])


def layout_goals(layout) -> list:
    """The goal of each layout object: the layout's `goals` if it has them, else its category."""
    goals = getattr(layout, "goals", ())
    return list(goals) if goals else [p.spec.category for p in layout.objects]
