"""The multi-task tasks (paper §4.2, Table 4): scenes, success detectors, the hinged lid, layouts,
and one real expert episode."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from divla_drake.episode import run_episode
from divla_drake.scenario import load_scenario
from divla_drake.station import make_station
from divla_drake.systems.task_monitor import classify
from divla_drake.tasks import get_task
from divla_drake.tasks.multitask import DEMOS_PER_TASK, INTENTS, SETTINGS, episode_facts
from divla_drake.tasks.multitask_scene import (
    APPLE,
    CAN,
    CUP,
    MARKER,
    POT,
    POT_BOTTOM_B,
    RED_CUBE,
    SPONGE,
    TOY_BLOCK,
    lid_angle,
)

TASK = get_task("multitask")


def _scenario(setting):
    return load_scenario("multitask").replace(setting=setting)


def _scene(setting, seed=0):
    """The task's scene in a bare plant (no robot, cameras or diagram): cheap."""
    scenario = _scenario(setting)
    layout = TASK.sample_layout(scenario, seed)
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.002, discrete_contact_approximation="sap"), builder)
    scene = TASK.build_scene(plant, scenario, layout)
    plant.Finalize()
    return scenario, layout, scene, plant, builder.Build()


def _outcome(scene, X, goal, lifted=True, p_start=None):
    return classify(X, goal=goal, lifted=lifted, region_at=scene.region_at, p_start=p_start)


def test_settings_are_the_papers_five_tasks_in_order():
    assert TASK.settings == SETTINGS == ("select_by_intent", "flip_pot", "cube_in_lidded_box",
                                         "cup_on_shelf_plate", "cube_in_colored_box")
    assert TASK.metric == "episodes" and TASK.train_settings == SETTINGS
    assert set(TASK.settings_help) == set(SETTINGS)
    assert list(DEMOS_PER_TASK) == list(SETTINGS) and sum(DEMOS_PER_TASK.values()) == 530
    assert TASK.demo_counts == DEMOS_PER_TASK  # collect --episodes paper


@pytest.mark.parametrize("spec", [CUP, CAN, MARKER, SPONGE, TOY_BLOCK, APPLE, RED_CUBE, POT], ids=lambda s: s.name)
def test_objects_are_top_down_graspable_boxes(spec):
    assert spec.split == "novel" and spec.mass <= 0.2
    boxes = [p for p in spec.parts if p.collide]
    assert boxes and all(p.shape == "box" and p.rpy == (0.0, 0.0, 0.0) for p in boxes)
    gx, _, gz = spec.grasp_xyz
    # The collision boxes the fingers meet at the grasp: their extent along y (the closing axis).
    hit = [p for p in boxes if abs(p.xyz[0] - gx) <= p.size[0] / 2 and abs(p.xyz[2] - gz) <= p.size[2] / 2]
    width = max(p.xyz[1] + p.size[1] / 2 for p in hit) - min(p.xyz[1] - p.size[1] / 2 for p in hit)
    assert 0.012 <= width <= 0.065


def test_every_setting_builds_and_simulates():
    for setting in SETTINGS:
        scenario = _scenario(setting)
        layout = TASK.sample_layout(scenario, 1)
        station = make_station(scenario, layout, "expert")
        simulator = Simulator(station.diagram)
        station.initialize(simulator.get_mutable_context())
        simulator.AdvanceTo(0.01)
        assert len(station.object_bodies) == len(layout.objects) == len(station.scene.goals)
        assert station.instruction == layout.instruction != ""
        assert station.scene.info and "wording" not in station.scene.info
        assert scenario.time_limit(1) >= 20.0


def test_layouts_are_deterministic_and_vary_with_the_seed():
    seen = {k: set() for k in ("intent", "drink", "extra", "pot_side", "tier", "named_colour", "yellow_side")}
    for setting in SETTINGS:
        scenario = _scenario(setting)
        instructions = set()
        for seed in range(20):
            layout = TASK.sample_layout(scenario, seed)
            assert layout == TASK.sample_layout(scenario, seed)
            assert layout.setting == setting and layout.seed == seed
            assert sum(g is not None for g in layout.goals) == 1
            facts = episode_facts(scenario, seed)
            for k, v in facts.items():
                if k in seen:
                    seen[k].add(v)
            instructions.add(layout.instruction)
            if setting == "select_by_intent":
                named = [p.spec.category for p, g in zip(layout.objects, layout.goals) if g == "tray"]
                assert layout.instruction in INTENTS[facts["intent"]] and 3 <= len(layout.objects) <= 4
                assert named == [{"drink": facts["drink"], "write": "marker", "clean": "sponge"}[facts["intent"]]]
            if setting == "cube_in_colored_box":
                assert facts["named_colour"] in layout.instruction
                assert layout.goals == (f"{facts['named_colour']}_box",)
            if setting == "flip_pot":  # lying on its side, opening (+x_B) toward the named side
                (pot,) = layout.objects
                assert np.sign(np.sin(pot.yaw)) == (1 if facts["pot_side"] == "left" else -1)
        assert len(instructions) >= 3  # the wording varies
    assert seen == {"intent": {"drink", "write", "clean"}, "drink": {"cup", "can"},
                    "extra": {"none", "toy_block", "apple"}, "pot_side": {"left", "right"},
                    "tier": {"lower", "upper"}, "named_colour": {"yellow", "blue"},
                    "yellow_side": {"left", "right"}}


def _pot_pose(tilt_deg, bottom_z, xy=(0.5, 0.0), yaw=0.3):
    """The pot's body pose with its axis tilted tilt_deg from upright, bottom centre at bottom_z."""
    # Upright: x_B (the axis) along world z; then tilt about world y.
    R = RotationMatrix(RollPitchYaw(0, 0, yaw)) @ RotationMatrix(RollPitchYaw(0, np.deg2rad(tilt_deg - 90.0), 0))
    X = RigidTransform(R, [0, 0, 0])
    bottom = X.multiply(np.asarray(POT_BOTTOM_B))
    return RigidTransform(R, [xy[0] - bottom[0], xy[1] - bottom[1], bottom_z - bottom[2]])


def test_pot_detector():
    _, layout, scene, _, _ = _scene("flip_pot")
    start = layout.objects[0]
    lying = RigidTransform(RollPitchYaw(0, 0, start.yaw), start.xyz)
    assert _outcome(scene, lying, "upright", lifted=False) == "untouched"
    assert _outcome(scene, _pot_pose(0, -0.002), "upright") == "correct"
    assert _outcome(scene, _pot_pose(15, -0.001), "upright") == "correct"  # leaning a little, on its bottom
    assert _outcome(scene, _pot_pose(0, 0.10), "upright") == "dropped"  # upright, held in the air
    assert _outcome(scene, _pot_pose(20, 0.017), "upright") == "dropped"  # on its edge, still held
    assert _outcome(scene, _pot_pose(40, -0.001), "upright") == "dropped"
    assert _outcome(scene, _pot_pose(180, 0.11), "upright") == "dropped"  # upside down


def test_lidded_box_detector_and_hinge():
    scenario, layout, scene, plant, diagram = _scene("cube_in_lidded_box")
    (c_x, c_y), h = episode_facts(scenario, 0)["box_center"], scenario.lidded_box_wall_height
    cube = layout.objects[0].spec
    assert _outcome(scene, RigidTransform([c_x, c_y, 0.008]), "lidded_box") == "correct"
    upside_down = RigidTransform(RollPitchYaw(np.pi, 0, 0), [c_x + 0.03, c_y, 0.008 + cube.height])
    assert _outcome(scene, upside_down, "lidded_box") == "correct"
    assert _outcome(scene, RigidTransform([c_x, c_y, h + 0.01]), "lidded_box") == "dropped"  # on the closed lid
    assert _outcome(scene, RigidTransform([c_x, c_y, h + 0.08]), "lidded_box") == "dropped"  # held above
    assert _outcome(scene, RigidTransform([c_x, c_y + 0.2, 0.0]), "lidded_box") == "dropped"  # beside it

    lid = plant.GetBodyByName("lidded_box_lid")
    hinge = plant.GetJointByName("lidded_box_hinge")
    assert lid not in [plant.get_body(b.index()) for b in scene.bodies]  # not a free body
    assert hinge.position_upper_limits()[0] == pytest.approx(np.deg2rad(scenario.lid_open_limit_deg))
    simulator = Simulator(diagram)
    ctx = plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    scene.initialize(plant, ctx)
    assert lid_angle(plant.EvalBodyPoseInWorld(ctx, lid)) == pytest.approx(0.0, abs=1e-9)
    for commanded in (0.5, 1.2, 1.8):  # the lid's pose follows the commanded angle
        hinge.set_angle(ctx, commanded)
        assert lid_angle(plant.EvalBodyPoseInWorld(ctx, lid)) == pytest.approx(commanded, abs=1e-9)
    simulator.AdvanceTo(1.5)  # opened past vertical, it falls open onto its limit and stays there
    assert hinge.get_angle(ctx) == pytest.approx(np.deg2rad(scenario.lid_open_limit_deg), abs=np.deg2rad(1.5))
    hinge.set_angle(ctx, 0.5)
    hinge.set_angular_rate(ctx, 0.0)
    simulator.AdvanceTo(3.5)  # below vertical, it falls shut onto the box
    assert hinge.get_angle(ctx) == pytest.approx(0.0, abs=np.deg2rad(1.5))


def test_shelf_plate_detector():
    scenario, layout, scene, _, _ = _scene("cup_on_shelf_plate")
    facts = episode_facts(scenario, 0)
    x0, x1, h = scenario.shelf_lower if facts["tier"] == "lower" else scenario.shelf_upper
    x0o, x1o, ho = scenario.shelf_upper if facts["tier"] == "lower" else scenario.shelf_lower
    px, py, top = (x0 + x1) / 2, facts["shelf_y"], h + 0.01
    assert scene.info["tier"] == facts["tier"]
    assert _outcome(scene, RigidTransform([px + 0.02, py - 0.02, top - 0.002]), "plate") == "correct"
    assert _outcome(scene, RigidTransform([px, py + 0.09, h]), "plate") == "dropped"  # beside it, same tier
    assert _outcome(scene, RigidTransform([(x0o + x1o) / 2, py, ho]), "plate") == "dropped"  # the other tier
    assert _outcome(scene, RigidTransform(RollPitchYaw(np.pi / 2, 0, 0), [px, py, top + 0.03]), "plate") == "dropped"
    assert _outcome(scene, RigidTransform([px, py, top + 0.05]), "plate") == "dropped"  # held above
    assert _outcome(scene, RigidTransform(layout.objects[0].xyz), "plate", lifted=False) == "untouched"


def test_colored_box_detector():
    scenario, layout, scene, _, _ = _scene("cube_in_colored_box")
    facts = episode_facts(scenario, 0)
    left, right = scenario.left_box_center, scenario.right_box_center
    yellow, blue = (left, right) if facts["yellow_side"] == "left" else (right, left)
    named, other = (yellow, blue) if facts["named_colour"] == "yellow" else (blue, yellow)
    goal = layout.goals[0]
    assert goal == f"{facts['named_colour']}_box"
    assert _outcome(scene, RigidTransform([*named, 0.01]), goal) == "correct"
    assert _outcome(scene, RigidTransform([*other, 0.01]), goal) == "wrong_sector"
    assert _outcome(scene, RigidTransform([*named, 0.2]), goal) == "dropped"  # held above it
    assert _outcome(scene, RigidTransform([0.5, 0.0, 0.0]), goal) == "dropped"
    assert _outcome(scene, RigidTransform(layout.objects[0].xyz), goal, lifted=False) == "untouched"


def test_intent_detector_and_objects_that_must_stay():
    scenario, layout, scene, _, _ = _scene("select_by_intent")
    tray = RigidTransform([*scenario.tray_center, 0.012])
    k = next(i for i, g in enumerate(layout.goals) if g is not None)
    assert scene.info["target"] == layout.objects[k].spec.name
    assert _outcome(scene, tray, "tray") == "correct"
    fallen = RigidTransform(RollPitchYaw(np.pi / 2, 0, 0), [*scenario.tray_center, 0.04])  # on its side
    assert _outcome(scene, fallen, "tray") == "correct"
    assert _outcome(scene, RigidTransform([*scenario.tray_center, 0.15]), "tray") == "dropped"  # held above
    assert _outcome(scene, RigidTransform([*scenario.tray_center, 0.04]), "tray") == "dropped"  # upright, held
    other = next(p for p, g in zip(layout.objects, layout.goals) if g is None)
    p0 = np.asarray(other.xyz)
    assert _outcome(scene, RigidTransform(p0), None, lifted=False, p_start=p0) == "stayed"
    assert _outcome(scene, tray, None, lifted=False, p_start=p0) == "disturbed"  # handed over, not asked for


@pytest.mark.slow
def test_expert_puts_the_cube_into_the_named_box():
    record = run_episode(_scenario("cube_in_colored_box"), seed=0)
    assert record["error"] is None and record["success"]
    colour = record["scene"]["named_colour"]
    assert colour in record["instruction"]
    texts = [t for _, t in record["reasoning_trace"]]
    assert texts[:2] == ["grabbing the red cube", f"putting the red cube into the {colour} box"]
    assert record["sim_time_s"] < _scenario("cube_in_colored_box").time_limit(1)  # ended by the monitor


@pytest.mark.slow
@pytest.mark.parametrize("setting", ["select_by_intent", "flip_pot", "cube_in_lidded_box", "cup_on_shelf_plate"])
def test_expert_solves_a_short_episode_of_every_task(setting):
    record = run_episode(_scenario(setting), seed=1)
    assert record["error"] is None and record["success"], (setting, record["objects"], record["scene"])
    assert record["reasoning_trace"], setting
