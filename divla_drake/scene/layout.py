"""An episode's layout, the objects and their start poses, and the free bodies built from it.

Every task's `sample_layout(scenario, seed)` returns a `Layout` (pure numpy); `add_object` puts
one of its objects into a MultibodyPlant and `initial_pose` is where it starts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from divla_drake.objects import ObjectSpec
from divla_drake.scenario import StationScenario
from divla_drake.scene.shapes import HIDDEN, part_shape
from divla_drake.scene.table import contact_properties


@dataclass(frozen=True)
class PlacedObject:
    """One object of a layout: what it is, where it starts, and its unique body name."""

    spec: ObjectSpec
    body_name: str
    xyz: tuple[float, float, float]
    yaw: float


@dataclass(frozen=True)
class Layout:
    setting: str
    seed: int
    objects: tuple[PlacedObject, ...]
    # The episode's instruction; empty means the scenario's (sorting has one for all episodes).
    instruction: str = ""
    # Per object, the goal region it must end in, or None if it must stay; empty means each
    # object's category (sorting's sectors).
    goals: tuple = ()


def add_object(plant, placed: PlacedObject, scenario: StationScenario, parts=None, inertia=None):
    """Adds one free rigid body built from the spec's parts (or `parts`, the same object's
    geometry as the plant should hold it, e.g. `scene.shapes.footed(spec.parts)`); HIDDEN parts
    collide without a visual. `inertia` (a SpatialInertia about the body origin) replaces the
    default box estimate. Returns the body."""
    from pydrake.math import RigidTransform, RollPitchYaw
    from pydrake.multibody.tree import SpatialInertia

    spec = placed.spec
    instance = plant.AddModelInstance(placed.body_name)
    # Inertia of a solid box over the collision parts' bounds, about the body origin: close
    # enough for grasping, and always physically valid.
    if inertia is None:
        ext = np.array([spec.half_extent * 1.2, spec.half_extent * 0.8, max(spec.height, 0.01)])
        inertia = SpatialInertia.SolidBoxWithMass(spec.mass, *ext)
    body = plant.AddRigidBody(placed.body_name, instance, inertia)
    props = contact_properties(scenario)
    for k, part in enumerate(spec.parts if parts is None else parts):
        X_BP = RigidTransform(RollPitchYaw(part.rpy), np.asarray(part.xyz, float))
        shape = part_shape(part)
        if part.rgba != HIDDEN:
            plant.RegisterVisualGeometry(body, X_BP, shape, f"{placed.body_name}_v{k}", np.asarray(part.rgba))
        if part.collide:
            plant.RegisterCollisionGeometry(body, X_BP, shape, f"{placed.body_name}_c{k}", props)
    return body


def initial_pose(placed: PlacedObject):
    from pydrake.math import RigidTransform, RollPitchYaw

    return RigidTransform(RollPitchYaw(0.0, 0.0, placed.yaw), np.asarray(placed.xyz, float))
