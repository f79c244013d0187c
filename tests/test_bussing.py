"""The bimanual ALOHA station (robot: aloha) and the bussing task (paper §4.7)."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator

from divla_drake.episode import run_episode
from divla_drake.robots.aloha import ALOHA_LIMITS, PAD_INSET, home_action
from divla_drake.robots.rig import AlohaRig, PandaRig, make_rig
from divla_drake.scenario import ScenarioError, load_scenario
from divla_drake.scene.table import TABLE_TOP_Z
from divla_drake.station import make_station
from divla_drake.systems.policy_system import PolicyAdapterBase
from divla_drake.systems.task_monitor import classify
from divla_drake.tasks import get_task
from divla_drake.tasks.bussing import GOAL, SETTINGS, TASK
from divla_drake.tasks.bussing_objects import (
    SEEN,
    TABLEWARE,
    TRASH,
    UNSEEN,
    UNSEEN_NAMES,
    grasp_width,
)


def _scenario(setting="seen"):
    return load_scenario("bussing").replace(setting=setting)


class _Hold(PolicyAdapterBase):
    """Commands one constant action (no rendering: it never reads the cameras)."""

    def __init__(self, action, **kwargs):
        super().__init__(**kwargs)
        self._action = np.asarray(action, float)

    def _step(self, context, state):
        return self._action, state


def _hold_station(action, seed=0):
    scenario = _scenario()
    rig = AlohaRig()
    lower, upper = rig.action_limits()
    policy = _Hold(action, camera_names=[c.name for c in scenario.cameras], state_dim=28,
                   action_lower=lower, action_upper=upper, initial_action=rig.home_action(),
                   period=0.1, start_time=scenario.settle_time)
    return make_station(scenario, TASK.sample_layout(scenario, seed), policy)


def test_scenario_selects_the_aloha_rig():
    scenario = _scenario()
    assert scenario.robot == "aloha" and load_scenario("sorting").robot == "panda"
    assert isinstance(make_rig("aloha"), AlohaRig) and isinstance(make_rig("panda"), PandaRig)
    with pytest.raises(ScenarioError, match="did you mean 'aloha'"):
        load_scenario("sorting").replace(robot="alohaa")
    with pytest.raises(ScenarioError, match="bimanual"):
        scenario.replace(robot="panda")
    assert get_task("bussing") is TASK and TASK.settings == SETTINGS == ("seen", "mixed")


def test_station_exports_the_panda_stations_ports_at_14_d():
    station = _hold_station(home_action())
    d = station.diagram
    for name in ("high", "left_wrist", "right_wrist"):
        assert d.HasOutputPort(f"{name}_image")
    for name in ("reasoning", "outcomes", "done", "body_poses"):
        assert d.HasOutputPort(name)
    assert d.GetOutputPort("action").size() == 14
    assert d.GetOutputPort("joint_state").size() == 28  # 14 positions, then 14 velocities
    assert len(station.interpolators) == 2 and station.interpolator is station.interpolators[0]
    plant = station.plant
    assert [plant.GetModelInstanceName(i) for i in station.robot_instances] == ["aloha_left", "aloha_right"]
    assert station.panda == station.robot_instances[0]  # the old name, for existing code
    assert plant.HasFrameNamed("tcp", station.robot_instances[1])
    # The wrist cameras ride on their own arm's gripper.
    context = d.CreateDefaultContext()
    station.initialize(context)
    image = d.GetOutputPort("left_wrist_image").Eval(context)
    assert image.width() == image.height() == 224


@pytest.mark.slow
def test_a_constant_14_d_action_drives_each_arm_to_it():
    target = home_action()
    target[[0, 1, 2]] += [0.3, 0.1, -0.1]  # left arm: turn and lift, clear of the objects
    target[[7, 9, 11]] += [-0.4, -0.15, 0.5]
    target[6], target[13] = 0.09, 0.06
    station = _hold_station(target)
    simulator = Simulator(station.diagram)
    context = simulator.get_mutable_context()
    station.initialize(context)
    simulator.AdvanceTo(3.0)
    js = station.diagram.GetOutputPort("joint_state").Eval(context)
    arms = np.r_[0:6, 7:13]
    np.testing.assert_allclose(js[arms], target[arms], atol=np.deg2rad(1.0))
    np.testing.assert_allclose(js[[6, 13]], target[[6, 13]], atol=1e-3)
    np.testing.assert_allclose(js[14:], 0.0, atol=0.02)  # at rest
    plant_ctx = station.plant.GetMyContextFromRoot(context)
    left, right = (station.plant.GetPositions(plant_ctx, i) for i in station.robot_instances)
    np.testing.assert_allclose(left[:6], target[:6], atol=np.deg2rad(1.0))
    np.testing.assert_allclose(right[:6], target[7:13], atol=np.deg2rad(1.0))
    np.testing.assert_allclose(right[6:], [0.03, -0.03], atol=1e-3)  # one opening -> two fingers


@pytest.mark.slow
def test_recorder_writes_the_14_d_action_and_joint_state(tmp_path):
    from divla_drake.data.dataset import episode_arrays
    from divla_drake.systems.mcap_recorder import read_episode

    scenario = _scenario()
    station = make_station(scenario, TASK.sample_layout(scenario, 1), "expert", record=True)
    simulator = Simulator(station.diagram)
    station.initialize(simulator.get_mutable_context())
    path = tmp_path / "ep.mcap"
    station.recorder.open(path)
    simulator.AdvanceTo(0.75)
    station.recorder.close(outcomes={}, metadata={"task": "bussing"})
    episode = read_episode(path)
    names = episode["joint_state"]["names"]
    assert len(names) == 14 and names[6] == "left_opening" and names[13] == "right_opening"
    assert np.asarray(episode["joint_state"]["position"]).shape[1] == 14
    assert np.asarray(episode["desired_state"]["position"]).shape[1] == 14
    assert np.asarray(episode["action"]["action"]).shape[1] == 14
    assert set(episode["images"]) == {"high", "left_wrist", "right_wrist"}
    # The dataset reads it as it reads a Panda episode, at 14-D.
    arrays = episode_arrays(episode, ["high", "left_wrist", "right_wrist"])
    assert arrays["state"].shape[1] == arrays["actions"].shape[1] == 14
    np.testing.assert_allclose(arrays["state"][0], home_action(), atol=1e-3)


def test_layouts_have_both_kinds_and_mixed_has_an_unseen_object():
    for setting in SETTINGS:
        scenario = _scenario(setting)
        counts = set()
        for seed in range(30):
            layout = TASK.sample_layout(scenario, seed)
            assert layout == TASK.sample_layout(scenario, seed)
            specs = [p.spec for p in layout.objects]
            counts.add(len(specs))
            kinds = {s.category for s in specs}
            assert kinds == {TABLEWARE, TRASH}
            assert list(layout.goals) == [GOAL[s.category] for s in specs]
            assert len({s.name for s in specs}) == len(specs)
            unseen = [s.name in UNSEEN_NAMES for s in specs]
            assert any(unseen) if setting == "mixed" else not any(unseen)
            xy = np.array([p.xyz[:2] for p in layout.objects])
            assert np.all((xy[:, 0] >= -0.1) & (xy[:, 0] <= 0.1) & (xy[:, 1] >= 0.33) & (xy[:, 1] <= 0.67))
        assert counts == {3, 4, 5}


@pytest.mark.parametrize("spec", SEEN + UNSEEN, ids=lambda s: s.name)
def test_objects_fit_the_vx300s_gripper(spec):
    # Narrower than the open pad gap with a centimetre to spare on each side, and wide enough
    # that the closed fingers squeeze it.
    gap_max = ALOHA_LIMITS.gripper_max_opening - PAD_INSET
    assert 0.03 <= grasp_width(spec) <= gap_max - 0.015
    assert spec.mass <= 0.2 and 0 < spec.grasp_xyz[2] < spec.height


def test_success_detector():
    scenario = _scenario()
    layout = TASK.sample_layout(scenario, 0)
    from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
    from pydrake.systems.framework import DiagramBuilder

    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.002), DiagramBuilder())
    scene = TASK.build_scene(plant, scenario, layout)
    region = scene.region_at
    panel_top = TABLE_TOP_Z + 0.012
    px, py = scenario.panel_center
    bx, by = scenario.bin_center

    def at(x, y, z, tilt=0.0):
        return RigidTransform(RollPitchYaw(tilt, 0, 0.3), [x, y, z])

    on_panel, in_bin = at(px, py + 0.1, panel_top), at(bx + 0.03, by - 0.05, TABLE_TOP_Z + 0.008)
    assert region(on_panel) == "panel" and region(in_bin) == "bin"
    assert region(at(px, py, panel_top, tilt=np.pi / 2)) == "panel"  # fallen over, still on it
    assert region(at(0.0, 0.5, TABLE_TOP_Z)) is None  # still on the table
    assert region(at(px, py, panel_top + 0.1)) is None  # held over the panel
    assert region(at(bx, by, 0.2)) is None  # held over the bin
    assert region(at(bx + 0.2, by, TABLE_TOP_Z)) is None  # beside the bin
    for X, goal, want in ((on_panel, "panel", "correct"), (in_bin, "bin", "correct"),
                          (in_bin, "panel", "wrong_sector"), (on_panel, "bin", "wrong_sector")):
        assert classify(X, goal=goal, lifted=True, region_at=region) == want
    table = at(0.05, 0.45, TABLE_TOP_Z)
    assert classify(table, goal="bin", lifted=False, region_at=region) == "untouched"
    assert classify(table, goal="bin", lifted=True, region_at=region) == "dropped"


def test_expert_holds_both_arms_kinematics():
    scenario = _scenario()
    station = make_station(scenario, TASK.sample_layout(scenario, 3), "expert")
    assert type(station.policy).__name__ == "BimanualExpert"
    assert station.policy.HasInputPort("body_poses")


@pytest.mark.slow
def test_expert_episode_places_every_object():
    record = run_episode(_scenario("mixed"), 0)
    assert record["error"] is None
    assert record["n_correct"] == record["n_objects"] >= 3, record["objects"]
    texts = [text for _, text in record["reasoning_trace"]]
    # Both arms at work, the trash named as such, and at least once at the same time.
    assert any("on the panel" in t for t in texts) and any("into the bin" in t for t in texts)
    display = {s.name: s.display for s in SEEN + UNSEEN}
    assert all(any(display[o["name"]] in t for t in texts) for o in record["objects"])
    assert any(" and " in t for t in texts)


@pytest.mark.parametrize("variant", ["distractors", "background", "lighting", "camera_shift"])
def test_visual_variants_and_camera_shift_build(variant):
    base = _scenario()
    scenario = base.with_camera_shift() if variant == "camera_shift" else base.with_visual(variant)
    station = make_station(scenario, TASK.sample_layout(scenario, 0), "expert")
    simulator = Simulator(station.diagram)
    station.initialize(simulator.get_mutable_context())
    simulator.AdvanceTo(0.01)
    assert station.diagram.GetOutputPort("high_image").Eval(simulator.get_context()).width() == 224
