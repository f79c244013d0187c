"""Objects and fixtures of the multi-task tasks (paper §4.2, Table 4): the household objects, the
bail-handled pot, the box with a hinged lid, the stepped shelf with its plate.

Objects follow divla_drake.objects: split "novel", collision geometry unrotated boxes only
(round parts are visual only), frame origin on the table under the object's centre, +z up, and a
top-down grasp closing along the object's y axis (1.2-6.5 cm there).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from divla_drake.objects import ObjectSpec, Part
from divla_drake.scene.fixtures import add_container
from divla_drake.scene.layout import add_object
from divla_drake.scene.shapes import HIDDEN, solid_parts
from divla_drake.scene.table import TABLE_TOP_Z, add_fixed_box, contact_properties

# -- household objects -------------------------------------------------------------------------

WHITE = (0.93, 0.93, 0.90, 1.0)
RED = (0.80, 0.12, 0.14, 1.0)
DARK = (0.10, 0.10, 0.12, 1.0)
SILVER = (0.74, 0.75, 0.78, 1.0)


def _cup(name, display, color, rgba, *, side=0.055, height=0.08) -> ObjectSpec:
    # One solid collision box (a hollow one adds contact pairs and nothing the tasks need); the
    # visual is a round mug whose handle points along +x, away from the fingers (they close on y).
    r = side / 2
    parts = solid_parts((side, side, height), rgba, visible=False) + (
        Part("cylinder", (r * 1.0, height), (0, 0, height / 2), rgba, collide=False),
        Part("box", (0.012, 0.01, height * 0.55), (r + 0.008, 0, height * 0.5), rgba, collide=False),
        Part("cylinder", (r * 0.8, 0.002), (0, 0, height + 0.0005), DARK, collide=False))
    return ObjectSpec(name, "cup", "novel", display, color, parts, 0.10, grasp_xyz=(0.0, 0.0, height * 0.55))


def _can(name, display, color, rgba) -> ObjectSpec:
    side, height = 0.052, 0.105
    parts = solid_parts((side, side, height), rgba, visible=False) + (
        Part("cylinder", (side / 2, height), (0, 0, height / 2), rgba, collide=False),
        Part("cylinder", (side / 2 + 0.0005, height * 0.3), (0, 0, height / 2), WHITE, collide=False),
        Part("cylinder", (side / 2 - 0.004, 0.003), (0, 0, height + 0.001), SILVER, collide=False))
    return ObjectSpec(name, "can", "novel", display, color, parts, 0.12, grasp_xyz=(0.0, 0.0, 0.06))


def _marker(name, display, color, rgba) -> ObjectSpec:
    parts = solid_parts((0.13, 0.018, 0.018), WHITE) + (
        Part("box", (0.045, 0.0195, 0.0195), (0.045, 0, 0.0095), rgba, collide=False),
        Part("box", (0.012, 0.01, 0.01), (0.071, 0, 0.009), rgba, collide=False))
    return ObjectSpec(name, "marker", "novel", display, color, parts, 0.03, grasp_xyz=(-0.01, 0.0, 0.010))


def _sponge(name, display, color, rgba) -> ObjectSpec:
    parts = solid_parts((0.09, 0.055, 0.03), rgba, visible=False) + (
        Part("box", (0.09, 0.055, 0.022), (0, 0, 0.011), rgba, collide=False),
        Part("box", (0.09, 0.055, 0.008), (0, 0, 0.026), (0.15, 0.55, 0.25, 1.0), collide=False))
    return ObjectSpec(name, "sponge", "novel", display, color, parts, 0.03, grasp_xyz=(0.0, 0.0, 0.018))


def _block(name, display, color, rgba, *, side=0.04) -> ObjectSpec:
    parts = solid_parts((side, side, side), rgba)
    return ObjectSpec(name, "cube" if name.endswith("cube") else "block", "novel", display, color, parts, 0.05,
                      grasp_xyz=(0.0, 0.0, side / 2))


def _apple(name, display, color, rgba) -> ObjectSpec:
    parts = solid_parts((0.06, 0.06, 0.06), rgba, visible=False) + (
        Part("sphere", (0.032,), (0, 0, 0.032), rgba, collide=False),
        Part("box", (0.004, 0.004, 0.015), (0, 0, 0.068), (0.35, 0.2, 0.08, 1.0), collide=False))
    return ObjectSpec(name, "apple", "novel", display, color, parts, 0.08, grasp_xyz=(0.0, 0.0, 0.032))


CUP = _cup("white_cup", "white cup", "white", WHITE)
CAN = _can("red_soda_can", "red soda can", "red", RED)
MARKER = _marker("black_marker", "black marker", "black", DARK)
SPONGE = _sponge("yellow_sponge", "yellow sponge", "yellow", (0.96, 0.84, 0.22, 1.0))
TOY_BLOCK = _block("purple_toy_block", "purple toy block", "purple", (0.50, 0.25, 0.70, 1.0), side=0.045)
APPLE = _apple("green_apple", "green apple", "green", (0.40, 0.75, 0.20, 1.0))
RED_CUBE = _block("red_cube", "red cube", "red", (0.85, 0.15, 0.15, 1.0))
GREEN_CUBE = _block("green_cube", "green cube", "green", (0.15, 0.65, 0.25, 1.0))

# -- the pot -----------------------------------------------------------------------------------
# Square pot (boxes collide; the visual adds a round rim) with a bail handle across its opening.
# Body frame B is the pot *lying on its side*: axis along +x_B, opening at +x_B, the bail a
# vertical bar standing POT_BAIL_GAP beyond the rim. A top-down pinch of the bar (closing along
# y_B) is a pivot about y_B, so the expert can tip the pot up about its lower bottom edge with
# the hand staying top-down (systems/multitask_expert.py).
POT_DEPTH = 0.11  # along the axis, bottom to rim
POT_HALF = 0.05  # half the side of its square cross-section
POT_WALL = 0.006
POT_FLOOR = 0.008
POT_BAIL_GAP = 0.03  # rim to bar: room for a finger
POT_BAR = (0.012, 0.016)  # bar size along x_B and (pinched) y_B
POT_MASS = 0.15
POT_GREY = (0.35, 0.36, 0.40, 1.0)


def _pot() -> ObjectSpec:
    h, r, w, f, g = POT_DEPTH, POT_HALF, POT_WALL, POT_FLOOR, POT_BAIL_GAP
    bx, by = POT_BAR
    black = (0.08, 0.08, 0.08, 1.0)
    # Collision: a square pot (hidden), looked at as a round one of the same width.
    hid = HIDDEN
    parts = (
        Part("box", (f, 2 * r, 2 * r), (-h / 2 + f / 2, 0, r), hid),  # bottom
        Part("box", (h, 2 * r, w), (0, 0, w / 2), hid),  # the side it lies on
        Part("box", (h, 2 * r, w), (0, 0, 2 * r - w / 2), hid),
        Part("box", (h, w, 2 * r - 2 * w), (0, r - w / 2, r), hid),
        Part("box", (h, w, 2 * r - 2 * w), (0, -r + w / 2, r), hid),
        Part("box", (bx, by, 2 * r), (h / 2 + g + bx / 2, 0, r), black),  # bail bar
        Part("box", (g, by, 0.012), (h / 2 + g / 2, 0, 0.006), black),  # bail posts
        Part("box", (g, by, 0.012), (h / 2 + g / 2, 0, 2 * r - 0.006), black),
        Part("cylinder", (r, h - 0.006), (-0.003, 0, r), POT_GREY, rpy=(0, np.pi / 2, 0), collide=False),
        Part("cylinder", (r + 0.003, 0.006), (h / 2 - 0.003, 0, r), (0.55, 0.56, 0.60, 1.0),
             rpy=(0, np.pi / 2, 0), collide=False),  # rim
        # The dark inside, so the opening (and which way it faces) reads from the cameras.
        Part("cylinder", (r - w, 0.002), (h / 2 + 0.0005, 0, r), (0.12, 0.12, 0.13, 1.0),
             rpy=(0, np.pi / 2, 0), collide=False),
    )
    # The pinch: 2.8 cm below the bar's top, clear of the upper post.
    return ObjectSpec("grey_pot", "pot", "novel", "grey pot", "grey", parts, POT_MASS,
                      grasp_xyz=(h / 2 + g + bx / 2, 0.0, 2 * r - 0.028))


POT = _pot()
# The lower edge of the bottom (the pot tips up about it) and the centre of the bottom's face.
POT_PIVOT_B = (-POT_DEPTH / 2, 0.0, 0.0)
POT_BOTTOM_B = (-POT_DEPTH / 2, 0.0, POT_HALF)


def pot_tilt(X_WB) -> float:
    """Angle between the pot's axis (x_B, bottom to opening) and world +z, rad."""
    return float(np.arccos(np.clip(X_WB.rotation().matrix()[2, 0], -1.0, 1.0)))


def tilt(X_WO) -> float:
    """Angle between an object's z axis and world +z, rad."""
    return float(np.arccos(np.clip(X_WO.rotation().matrix()[2, 2], -1.0, 1.0)))


def add_multitask_object(plant, placed, scenario, *, true_com: bool = False):
    """divla_drake.scene.layout.add_object with, for `true_com`, the inertia about the true centre.

    As there, the centre of mass is at the frame origin (the object's base) unless `true_com`:
    a top-down pinch is a free pivot (one contact point per finger pad), so a held object hangs
    steadily only below the pinch; with its mass at its centre a grasped cube tumbles. The pot
    gets its true centre (over the collision boxes' volume) because it must stand on its bottom,
    and a mass on the wall it lay on would topple it.
    """
    from pydrake.multibody.tree import RotationalInertia, SpatialInertia

    spec = placed.spec
    if true_com:
        boxes = [p for p in spec.parts if p.collide]
        vols = np.array([np.prod(p.size) for p in boxes])
        masses = spec.mass * vols / vols.sum()
        centres = np.array([p.xyz for p in boxes])
        com = masses @ centres / spec.mass
        inertia_c = np.zeros((3, 3))  # about the centre of mass
        for m, p, c in zip(masses, boxes, centres):
            sx, sy, sz = p.size
            d = c - com
            inertia_c += np.diag([sy**2 + sz**2, sx**2 + sz**2, sx**2 + sy**2]) * m / 12
            inertia_c += m * (d @ d * np.eye(3) - np.outer(d, d))  # parallel axes
        inertia = SpatialInertia.MakeFromCentralInertia(
            spec.mass, com,
            RotationalInertia(*np.diag(inertia_c), inertia_c[0, 1], inertia_c[0, 2], inertia_c[1, 2]))
    else:
        inertia = None  # add_object's box estimate
    return add_object(plant, placed, scenario, inertia=inertia)


def center_of(X_WO, spec) -> np.ndarray:
    """World position of the middle of an object (half its height above its base): an object that
    landed upside down has its base frame on top."""
    return X_WO.multiply(np.array([0.0, 0.0, spec.height / 2]))


# -- the box with a hinged lid -----------------------------------------------------------------
LID_THICKNESS = 0.01
LID_HANDLE = (0.03, 0.016, 0.035)  # stub on the lid: x (radial), y (pinched), height
LID_HANDLE_INSET = 0.025  # handle centre from the lid's free edge
LID_GRASP_HEIGHT = 0.023  # TCP above the lid's top: the fingertips clear the lid as it turns


@dataclass(frozen=True)
class LiddedBox:
    """An open box welded to the table, with a lid hinged along its far (+x) top edge.

    The lid's frame L sits on the hinge line (at the lid's mid-thickness) with y_L along the
    hinge; the closed lid extends toward -x_L. Joint angle 0 is closed, positive opens (the free
    edge rises and swings away from the robot).
    """

    container: object  # scene.fixtures.Container: the inside
    lid: object  # the lid's RigidBody
    hinge: object  # its RevoluteJoint
    lid_length: float  # hinge to free edge, m
    open_limit: float  # rad
    hinge_z: float  # world z of the hinge line

    def handle_grasp_L(self) -> tuple[float, float, float]:
        return (-self.lid_length + LID_HANDLE_INSET, 0.0, LID_THICKNESS / 2 + LID_GRASP_HEIGHT)


def lid_angle(X_WL) -> float:
    """The hinge angle of a lid pose (rotation about +y from closed), rad."""
    R = X_WL.rotation().matrix()
    return float(np.arctan2(R[0, 2], R[0, 0]))


def add_lidded_box(plant, props, scenario, name, center, inner, wall_height, rgba, lid_rgba, *,
                   open_limit_deg, damping, lid_mass=0.12, wall=0.02) -> LiddedBox:
    from pydrake.geometry import Box
    from pydrake.math import RigidTransform
    from pydrake.multibody.tree import FixedOffsetFrame, RevoluteJoint, SpatialInertia

    container = add_container(plant, props, name, center, inner, wall_height, rgba, wall=wall)
    lx, ly = inner[0] + 2 * wall, inner[1] + 2 * wall
    t = LID_THICKNESS
    hinge_W = RigidTransform([center[0] + lx / 2, center[1], TABLE_TOP_Z + wall_height + t / 2])
    instance = plant.AddModelInstance(f"{name}_lid")
    # The handle's mass is negligible: the lid's inertia is its plate's, about the plate centre.
    inertia = SpatialInertia.SolidBoxWithMass(lid_mass, lx, ly, t)
    lid = plant.AddRigidBody(f"{name}_lid", instance, SpatialInertia.MakeFromCentralInertia(
        lid_mass, [-lx / 2, 0, 0], inertia.CalcRotationalInertia()))
    lid_props = contact_properties(scenario)
    hx, hy, hz = LID_HANDLE
    for k, (size, xyz, color) in enumerate([
            ((lx, ly, t), (-lx / 2, 0, 0), lid_rgba),
            ((hx, hy, hz), (-lx + LID_HANDLE_INSET, 0, t / 2 + hz / 2), (0.1, 0.1, 0.1, 1.0))]):
        X = RigidTransform(np.asarray(xyz, float))
        plant.RegisterVisualGeometry(lid, X, Box(*size), f"{name}_lid_v{k}", np.asarray(color))
        plant.RegisterCollisionGeometry(lid, X, Box(*size), f"{name}_lid_c{k}", lid_props)
    # Hinge knuckles, for the cameras.
    add_fixed_box(plant, f"{name}_hinge", (0.012, ly * 0.8, 0.012),
                  hinge_W.translation() + [0.004, 0, -0.004], (0.2, 0.2, 0.2, 1.0), props, collide=False)
    parent = plant.AddFrame(FixedOffsetFrame(f"{name}_hinge_frame", plant.world_frame(), hinge_W))
    limit = float(np.deg2rad(open_limit_deg))
    # The lid's parent is the world, so the plant filters its contact with everything welded
    # to the world (box walls, table): it rests closed on its lower joint limit.
    hinge = plant.AddJoint(RevoluteJoint(f"{name}_hinge", parent, lid.body_frame(), [0.0, 1.0, 0.0],
                                         0.0, limit, damping))
    return LiddedBox(container, lid, hinge, lx, limit, float(hinge_W.translation()[2]))


# -- the stepped two-tier shelf ------------------------------------------------------------------
@dataclass(frozen=True)
class Shelf:
    """Two tiers as steps (x ranges and top heights); the plate lies on one of them."""

    tiers: dict  # name -> (x_min, x_max, top z)
    center_y: float
    width: float
    plate_center: tuple[float, float]
    plate_size: float
    plate_top: float

    def on_plate(self, X_WO, *, max_tilt: float) -> bool:
        """Whether an object rests upright on the plate (its base on it, not held above)."""
        p = X_WO.translation()
        half = self.plate_size / 2
        if abs(p[0] - self.plate_center[0]) > half or abs(p[1] - self.plate_center[1]) > half:
            return False
        return self.plate_top - 0.015 <= p[2] <= self.plate_top + 0.012 and tilt(X_WO) < max_tilt


def add_stepped_shelf(plant, props, *, center_y, width, lower, upper, tier, plate_size,
                      rgba=(0.62, 0.45, 0.28, 1.0)) -> Shelf:
    """lower/upper: (x_min, x_max, height); the plate (welded) is centred on tier `tier`."""
    from pydrake.geometry import Box, Cylinder
    from pydrake.math import RigidTransform

    tiers = {"lower": tuple(lower), "upper": tuple(upper)}
    for name, (x0, x1, h) in tiers.items():
        # Solid steps reaching into the table, so nothing can be pushed through them.
        add_fixed_box(plant, f"shelf_{name}_tier", (x1 - x0, width, h + 0.02),
                      ((x0 + x1) / 2, center_y, TABLE_TOP_Z + h / 2 - 0.01), rgba, props)
    x0, x1, h = tiers[tier]
    c = ((x0 + x1) / 2, center_y)
    t = 0.01
    # The plate's collision slab reaches 2 cm into the tier (point contact needs thickness).
    X = RigidTransform([c[0], c[1], TABLE_TOP_Z + h + t / 2 - 0.01])
    plant.RegisterCollisionGeometry(plant.world_body(), X, Box(plate_size, plate_size, t + 0.02),
                                    "shelf_plate_collision", props)
    plant.RegisterVisualGeometry(plant.world_body(), RigidTransform([c[0], c[1], TABLE_TOP_Z + h + t / 2]),
                                 Cylinder(plate_size / 2, t), "shelf_plate_visual", np.array([0.95, 0.95, 0.97, 1.0]))
    plant.RegisterVisualGeometry(plant.world_body(), RigidTransform([c[0], c[1], TABLE_TOP_Z + h + t + 0.0005]),
                                 Cylinder(plate_size / 2 - 0.015, 0.001), "shelf_plate_well",
                                 np.array([0.85, 0.86, 0.90, 1.0]))
    return Shelf(tiers, float(center_y), float(width), (float(c[0]), float(c[1])), float(plate_size),
                 TABLE_TOP_Z + h + t)
