"""Object sets of bin picking (§4.5) and novel instructions (§4.6): fixed, graspable, unseen."""

import hashlib

import numpy as np
import pytest

from divla_drake import object_sets, objects
from divla_drake.object_sets import (
    FAMILIES,
    bin_picking_objects,
    bounds,
    describe,
    grasp_width,
    novel_instruction_objects,
    size_m,
)
from divla_drake.objects import CATEGORIES, LIBRARY, ObjectSpec, Part

BP = bin_picking_objects()
NOVEL = novel_instruction_objects()
ALL = BP + tuple(NOVEL.values())
# sha256 of repr(bin_picking_objects()); update it only when the generator is meant to change.
BP_SHA256 = "aa695d8156228649ac93e07ffe36c3527777e26e6e2657cef178dbf26c7b25d5"


def test_count_names_and_distinct_geometry():
    assert len(BP) == 102
    assert len({o.name for o in ALL}) == len(ALL)
    assert len({o.display for o in BP}) == len(BP)  # each instruction names one object
    assert len({o.parts for o in BP}) == len(BP)
    assert all(o.split == "novel" and o.category == o.shape_kind for o in BP)


def test_deterministic():
    assert hashlib.sha256(repr(BP).encode()).hexdigest() == BP_SHA256
    bin_picking_objects.cache_clear()
    again = bin_picking_objects()
    assert again == BP and again is not BP


def test_sizes_span_the_range_and_variety():
    sizes = np.array([size_m(o) for o in BP]) * 100
    assert 1.8 <= sizes.min() < 3.0 and 10.0 < sizes.max() <= 12.5
    assert len({o.shape_kind for o in BP}) >= 10
    assert len({o.color for o in BP}) >= 12
    assert {o.pattern for o in BP} == set(object_sets.PATTERNS)
    # Sizes vary within every family, not only across families.
    for fam in FAMILIES:
        fam_sizes = [size_m(o) for o in BP if o.shape_kind == fam]
        assert max(fam_sizes) - min(fam_sizes) > 0.03, fam


@pytest.mark.parametrize("spec", ALL, ids=lambda o: o.name)
def test_collision_is_unrotated_boxes_and_grasp_fits_the_hand(spec):
    coll = [p for p in spec.parts if p.collide]
    assert coll and all(p.shape == "box" and p.rpy == (0.0, 0.0, 0.0) for p in coll)
    lo, hi = bounds(spec, collide_only=True)
    assert abs(lo[2]) < 1e-9  # rests on the table plane
    assert hi[1] - lo[1] <= 0.065  # the whole object fits the 8 cm finger gap across y
    assert 0.012 <= grasp_width(spec) <= 0.065
    gx, gy, gz = spec.grasp_xyz
    assert lo[0] <= gx <= hi[0] and lo[1] <= gy <= hi[1] and 0.003 <= gz <= hi[2]
    assert 0.02 <= spec.mass <= 0.15
    assert spec.height < 0.12


def test_unseen_by_construction():
    lib_categories = {o.category for o in LIBRARY} | set(CATEGORIES)
    assert not set(FAMILIES) & lib_categories
    # Own generator functions, none of the library's.
    lib_functions = {v for v in vars(objects).values() if callable(v)}
    for gen, *_ in FAMILIES.values():
        assert gen.__module__ == object_sets.__name__ and gen not in lib_functions
    lib_pairs = {(o.category, o.color) for o in LIBRARY}
    lib_rgba = {p.rgba for o in LIBRARY for p in o.parts}
    lib_parts = {p for o in LIBRARY for p in o.parts}
    lib_boxes = {p.size for o in LIBRARY for p in o.parts if p.collide}
    for o in ALL:
        assert o.name not in objects.BY_NAME
        assert (o.category, o.color) not in lib_pairs and (o.shape_kind, o.color) not in lib_pairs
        assert not {p.rgba for p in o.parts} & lib_rgba, o.name
        assert not set(o.parts) & lib_parts, o.name
        assert not {p.size for p in o.parts if p.collide} & lib_boxes, o.name


def test_novel_instruction_objects():
    assert list(NOVEL) == ["watermelon", "lemonade", "blue_paper_trash", "red_pepper"]
    assert [o.display for o in NOVEL.values()] == ["watermelon", "lemonade", "blue paper trash",
                                                   "red pepper"]
    colours = {"watermelon": "green", "lemonade": "yellow", "blue_paper_trash": "blue",
               "red_pepper": "red"}
    assert {k: o.color for k, o in NOVEL.items()} == colours
    assert 0.07 <= size_m(NOVEL["watermelon"]) <= 0.09
    assert novel_instruction_objects() is not NOVEL  # callers may mutate their dict
    row = describe(NOVEL["red_pepper"])
    assert set(row) >= {"name", "family", "colour", "pattern", "size_cm", "mass"}
    assert row["family"] == "pepper" and 7.0 < row["size_cm"] < 8.0


def test_object_spec_split_rules():
    box = (Part("box", (0.02, 0.02, 0.02), (0.0, 0.0, 0.01), (1.0, 1.0, 1.0, 1.0)),)
    ObjectSpec("x", "anything", "novel", "x", "white", box, 0.05, (0.0, 0.0, 0.01))
    ObjectSpec("x", "toy_car", "novel", "x", "white", box, 0.05, (0.0, 0.0, 0.01))
    with pytest.raises(ValueError, match="non-empty"):
        ObjectSpec("x", "", "novel", "x", "white", box, 0.05, (0.0, 0.0, 0.01))
    with pytest.raises(ValueError, match="category"):
        ObjectSpec("x", "block", "seen", "x", "white", box, 0.05, (0.0, 0.0, 0.01))
    with pytest.raises(ValueError, match="split"):
        ObjectSpec("x", "toy_car", "train", "x", "white", box, 0.05, (0.0, 0.0, 0.01))


# --- Drake -----------------------------------------------------------------------------------


def _placed(spec, xy, yaw=0.0, z=0.0):
    from divla_drake.scene.layout import PlacedObject

    return PlacedObject(spec, spec.name, (float(xy[0]), float(xy[1]), z), yaw)


def test_all_objects_build_in_a_plant():
    from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
    from pydrake.systems.framework import DiagramBuilder

    from divla_drake.scenario import SortingScenario
    from divla_drake.scene.layout import add_object

    scenario = SortingScenario()
    plant, _ = AddMultibodyPlantSceneGraph(DiagramBuilder(), 0.002)
    for k, spec in enumerate(ALL):
        add_object(plant, _placed(spec, (0.2 * (k % 10), 0.2 * (k // 10))), scenario)
    plant.Finalize()
    assert plant.num_bodies() == len(ALL) + 1


def test_objects_come_to_rest_upright_under_sap():
    # The smallest, a middle and the largest bin-picking object, and the novel-instruction ones,
    # with the project's contact properties. Without the corner pads (object_sets._with_pads)
    # each would rock on one contact point and sink 5-20 mm into the table.
    from pydrake.geometry import Box
    from pydrake.math import RigidTransform
    from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    from divla_drake.scenario import SortingScenario
    from divla_drake.scene.layout import add_object, initial_pose
    from divla_drake.scene.table import contact_properties

    scenario = SortingScenario()
    by_size = sorted(BP, key=size_m)
    picks = [by_size[0], by_size[len(by_size) // 2], by_size[-1], *NOVEL.values()]
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(
        time_step=0.002, discrete_contact_approximation="sap",
        sap_near_rigid_threshold=scenario.physics.sap_near_rigid_threshold), builder)
    plant.RegisterCollisionGeometry(plant.world_body(), RigidTransform([0.0, 0.0, -0.025]),
                                    Box(2.0, 1.0, 0.05), "table",
                                    contact_properties(scenario, stiffness=1e5))
    # Dropped from 1 cm, with yaws, 0.2 m apart.
    placed = [_placed(s, (-0.7 + 0.2 * k, 0.0), yaw=0.4 * k, z=0.01) for k, s in enumerate(picks)]
    bodies = [add_object(plant, p, scenario) for p in placed]
    plant.Finalize()
    sim = Simulator(builder.Build())
    ctx = plant.GetMyMutableContextFromRoot(sim.get_mutable_context())
    for p, b in zip(placed, bodies):
        plant.SetFreeBodyPose(ctx, b, initial_pose(p))
    sim.AdvanceTo(1.0)
    for p, b in zip(placed, bodies):
        X = plant.EvalBodyPoseInWorld(ctx, b)
        V = plant.EvalBodySpatialVelocityInWorld(ctx, b)
        xyz = X.translation()
        assert np.hypot(xyz[0] - p.xyz[0], xyz[1] - p.xyz[1]) < 0.005, p.spec.name
        assert abs(xyz[2]) < 0.001, (p.spec.name, xyz)
        assert X.rotation().matrix()[2, 2] > np.cos(np.radians(2)), p.spec.name
        assert np.linalg.norm(V.translational()) < 0.005, p.spec.name
        assert np.linalg.norm(V.rotational()) < 0.05, p.spec.name
