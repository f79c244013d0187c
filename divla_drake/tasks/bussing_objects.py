"""The bussing task's objects (paper §4.7): tableware (cups, bowls, plates) and trash (cans,
crumpled paper, wrappers), each in a seen and an unseen set.

They follow divla_drake.tasks.multitask_scene: collision geometry is one box on four small feet
(`divla_drake.scene.shapes.solid_parts`, so it rests still under point contact), round parts are visual only, the frame origin is on the table under the object's
centre, and the ViperX grasps top-down, closing along the object's y axis. Sizes fit that gripper:
its pad gap opens to 6.9 cm and the PD fingers squeeze with FINGER_KP times their remaining
travel, so every object is 4-5 cm across y (room to approach, and a firm grip). Masses are
those of the multi-task scene's objects, not lighter: SAP's near-rigid regularization lets a
pinched body creep in the grip roughly in proportion to its inverse mass (measured here: a 40 g
can slid 4 cm in the hand on its way to the bin and a 10 g wrapper fell out; at 4x those masses
they stayed within about 1 cm).
"""

from __future__ import annotations

from divla_drake.objects import ObjectSpec, Part
from divla_drake.scene.shapes import solid_parts
from divla_drake.tasks.multitask_scene import DARK, SILVER, WHITE

TABLEWARE, TRASH = "tableware", "trash"


def _cup(name, display, color, rgba, *, side=0.048, height=0.075) -> ObjectSpec:
    r = side / 2
    parts = solid_parts((side, side, height), rgba, visible=False) + (
        Part("cylinder", (r, height), (0, 0, height / 2), rgba, collide=False),
        # The handle points along +x, away from the fingers (they close along y).
        Part("box", (0.012, 0.008, height * 0.55), (r + 0.006, 0, height * 0.5), rgba, collide=False),
        Part("cylinder", (r * 0.8, 0.002), (0, 0, height + 0.0005), DARK, collide=False))
    return ObjectSpec(name, TABLEWARE, "novel", display, color, parts, 0.12, grasp_xyz=(0.0, 0.0, 0.045))


def _bowl(name, display, color, rgba, *, side=0.05, height=0.035) -> ObjectSpec:
    r = side / 2
    parts = solid_parts((side, side, height), rgba, visible=False) + (
        Part("cylinder", (r * 0.7, height * 0.3), (0, 0, height * 0.15), rgba, collide=False),
        Part("cylinder", (r, height * 0.7), (0, 0, height * 0.65), rgba, collide=False),
        Part("cylinder", (r * 0.8, 0.002), (0, 0, height + 0.0005), (0.2, 0.2, 0.2, 1.0), collide=False))
    return ObjectSpec(name, TABLEWARE, "novel", display, color, parts, 0.12, grasp_xyz=(0.0, 0.0, 0.022))


def _plate(name, display, color, rgba) -> ObjectSpec:
    # An oblong snack plate: the fingers close across its 5 cm width.
    sx, sy, h = 0.075, 0.05, 0.016
    parts = solid_parts((sx, sy, h), rgba, visible=False) + (
        Part("box", (sx, sy, h - 0.004), (0, 0, 0.002 + (h - 0.004) / 2), rgba, collide=False),
        Part("box", (sx - 0.014, sy - 0.014, 0.002), (0, 0, h - 0.001), (0.82, 0.82, 0.80, 1.0), collide=False))
    return ObjectSpec(name, TABLEWARE, "novel", display, color, parts, 0.12, grasp_xyz=(0.0, 0.0, 0.010))


def _can(name, display, color, rgba, *, side=0.046, height=0.095) -> ObjectSpec:
    parts = solid_parts((side, side, height), rgba, visible=False) + (
        Part("cylinder", (side / 2, height), (0, 0, height / 2), rgba, collide=False),
        Part("cylinder", (side / 2 + 0.0005, height * 0.25), (0, 0, height * 0.55), WHITE, collide=False),
        Part("cylinder", (side / 2 - 0.004, 0.003), (0, 0, height + 0.001), SILVER, collide=False))
    return ObjectSpec(name, TRASH, "novel", display, color, parts, 0.12, grasp_xyz=(0.0, 0.0, 0.05))


def _paper(name, display, color, rgba, *, side=0.042) -> ObjectSpec:
    # A crumpled ball: lumps of ellipsoids over a box.
    r = side / 2
    lumps = tuple(Part("ellipsoid", (r * a, r * b, r * c), (dx * r, dy * r, r + dz * r), rgba, collide=False)
                  for a, b, c, dx, dy, dz in ((0.9, 0.8, 0.85, 0, 0, 0), (0.5, 0.45, 0.5, 0.45, 0.3, 0.25),
                                              (0.45, 0.5, 0.4, -0.4, -0.3, 0.35), (0.4, 0.4, 0.45, 0.2, -0.45, -0.3)))
    parts = solid_parts((side, side, side), rgba, visible=False) + lumps
    return ObjectSpec(name, TRASH, "novel", display, color, parts, 0.06, grasp_xyz=(0.0, 0.0, side / 2))


def _wrapper(name, display, color, rgba, stripe) -> ObjectSpec:
    sx, sy, h = 0.09, 0.04, 0.012
    parts = solid_parts((sx, sy, h), rgba) + (
        Part("box", (0.02, sy + 0.001, h + 0.001), (0, 0, 0.002 + h / 2), stripe, collide=False),
        Part("box", (0.008, sy * 0.9, 0.004), (sx / 2 + 0.003, 0, 0.006), rgba, collide=False),
        Part("box", (0.008, sy * 0.9, 0.004), (-sx / 2 - 0.003, 0, 0.006), rgba, collide=False))
    return ObjectSpec(name, TRASH, "novel", display, color, parts, 0.06, grasp_xyz=(0.0, 0.0, 0.006))


# ObjectSpec.split is the sorting library's ("novel" for every other task's objects); which of
# these may appear in demonstrations is SEEN / UNSEEN membership.
SEEN = tuple((
    _cup("white_cup", "white cup", "white", WHITE),
    _cup("blue_mug", "blue mug", "blue", (0.15, 0.30, 0.75, 1.0), side=0.05, height=0.08),
    _bowl("white_bowl", "white bowl", "white", (0.92, 0.92, 0.88, 1.0)),
    _plate("white_plate", "white plate", "white", (0.95, 0.95, 0.93, 1.0)),
    _can("red_can", "red can", "red", (0.80, 0.12, 0.14, 1.0)),
    _paper("crumpled_paper", "crumpled paper", "white", (0.90, 0.90, 0.86, 1.0)),
    _wrapper("chip_wrapper", "chip wrapper", "yellow", (0.95, 0.78, 0.15, 1.0), (0.85, 0.2, 0.1, 1.0)),
))
# Never in demonstrations: other colours and kinds (the paper's mixed setting, e.g. a green can).
UNSEEN = tuple((
    _cup("green_cup", "green cup", "green", (0.25, 0.65, 0.30, 1.0), side=0.046, height=0.07),
    _bowl("yellow_bowl", "yellow bowl", "yellow", (0.95, 0.82, 0.25, 1.0), side=0.048, height=0.04),
    _plate("blue_plate", "blue plate", "blue", (0.35, 0.55, 0.85, 1.0)),
    _can("green_can", "green can", "green", (0.15, 0.60, 0.25, 1.0)),
    _paper("crumpled_brown_paper", "crumpled brown paper", "brown", (0.60, 0.45, 0.30, 1.0), side=0.045),
    _wrapper("silver_wrapper", "silver candy wrapper", "silver", (0.75, 0.76, 0.80, 1.0), (0.2, 0.3, 0.8, 1.0)),
))


UNSEEN_NAMES = frozenset(s.name for s in UNSEEN)


def grasp_width(spec: ObjectSpec) -> float:
    """The object's size along its y axis (where the fingers close), from its collision boxes."""
    return max(abs(p.xyz[1]) * 2 + p.size[1] for p in spec.parts if p.collide and p.shape == "box")
