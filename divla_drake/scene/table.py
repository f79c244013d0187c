"""The table, the floor and other boxes welded to the world, and the contact material of a scene.

Every task's scene starts with `add_table_and_floor`; the fixtures (divla_drake.scene.fixtures)
and the task scenes weld their boxes with `add_fixed_box`.
"""

from __future__ import annotations

import numpy as np

from divla_drake.scenario import StationScenario
from divla_drake.scene.visual_geometry import register_visual

TABLE_TOP_Z = 0.0


def contact_properties(scenario: StationScenario, *, stiffness: float | None = None):
    from pydrake.geometry import AddContactMaterial, ProximityProperties
    from pydrake.multibody.plant import CoulombFriction

    props = ProximityProperties()
    mu = scenario.physics.friction
    AddContactMaterial(scenario.physics.dissipation,
                       stiffness if stiffness is not None else scenario.physics.point_stiffness,
                       CoulombFriction(mu, mu), props)
    return props


def add_fixed_box(plant, name, size, xyz, rgba, props, *, collide=True):
    """A box welded to the world: visual in colour rgba, and (with collide) collision geometry."""
    _add_fixed_box(plant, name, size, xyz, rgba, None, props, collide=collide)


def _add_fixed_box(plant, name, size, xyz, rgba, texture, props, *, collide=True):
    from pydrake.geometry import Box
    from pydrake.math import RigidTransform

    X = RigidTransform(np.asarray(xyz, float))
    body = plant.world_body()
    if texture is None:
        plant.RegisterVisualGeometry(body, X, Box(*size), f"{name}_visual", np.asarray(rgba))
    else:  # a textured background variant: the texture needs the perception role's properties
        register_visual(plant, body, X, Box(*size), f"{name}_visual", rgba, texture)
    if collide:
        plant.RegisterCollisionGeometry(body, X, Box(*size), f"{name}_collision", props)


def add_table_and_floor(plant, scenario, variant=None, *, table_size=(1.3, 1.5), table_xy=(0.4, 0.0)):
    """Adds the table (top at TABLE_TOP_Z) and the floor, with the visual variant's looks."""
    props = contact_properties(scenario, stiffness=1e5)
    looks = background_looks(variant)
    _add_fixed_box(plant, "table", (*table_size, 0.05), (*table_xy, TABLE_TOP_Z - 0.025), *looks["table"], props)
    # The floor is a thick box, not a HalfSpace: Drake warns that half spaces do not support
    # deformable contact.
    _add_fixed_box(plant, "floor", (4.0, 4.0, 0.1), (0.4, 0.0, -0.80), *looks["floor"], props)
    return props


def background_looks(variant) -> dict:
    """(rgba, texture PNG or None) of the table and the floor, for a visual variant or None."""
    looks = {"table": ((0.55, 0.45, 0.35, 1.0), None), "floor": ((0.3, 0.3, 0.32, 1.0), None)}
    if variant is None:
        return looks
    for key, (rgba, _) in list(looks.items()):
        looks[key] = (getattr(variant, f"{key}_rgba") or rgba, getattr(variant, f"{key}_texture"))
    return looks
