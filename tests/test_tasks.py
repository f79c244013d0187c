"""The Franka tasks beyond sorting: bin picking, novel instructions, and what every task shares
(visual variants, camera shift, the eval CLI's task flags)."""

import numpy as np
import pytest
from pydrake.math import RigidTransform

from divla_drake import eval as divla_eval
from divla_drake.episode import run_episode, score
from divla_drake.object_sets import bin_picking_objects
from divla_drake.scenario import ScenarioError, load_scenario
from divla_drake.station import make_station
from divla_drake.systems.task_monitor import classify
from divla_drake.tasks import TASKS, UnknownTaskError, get_task
from divla_drake.tasks.bin_picking import episode_objects
from divla_drake.tasks.novel_instructions import OBJECTS, instruction_for

FRANKA_TASKS = ("sorting", "bin_picking", "multitask", "novel_instructions")


def _station(task, setting=None, seed=0, scenario=None):
    scenario = scenario or load_scenario(task)
    if setting is not None:
        scenario = scenario.replace(setting=setting)
    layout = get_task(task).sample_layout(scenario, seed)
    station = make_station(scenario, layout, "expert")
    context = station.diagram.CreateDefaultContext()
    station.initialize(context)
    return station, context


def _images(station, context):
    return np.concatenate([station.diagram.GetOutputPort(f"{c.name}_image").Eval(context).data[:, :, :3]
                           for c in station.scenario.cameras], axis=1).astype(float)


def test_registry_suggests_the_nearest_task():
    with pytest.raises(UnknownTaskError, match="did you mean 'bin_picking'"):
        get_task("bin_pickin")
    assert set(FRANKA_TASKS) <= set(TASKS)


@pytest.mark.parametrize("task", FRANKA_TASKS)
def test_every_setting_builds_and_runs_a_few_steps(task):
    from pydrake.systems.analysis import Simulator

    for setting in get_task(task).settings:
        station, context = _station(task, setting, seed=1)
        simulator = Simulator(station.diagram, context)
        simulator.AdvanceTo(0.05)
        assert len(station.object_bodies) == len(station.layout.objects) == len(station.scene.goals)
        assert station.instruction


def test_bin_picking_objects_cover_all_102_in_34_episodes():
    scenario = load_scenario("bin_picking")
    assert scenario.objects_per_episode == 3
    seen = [o.name for s in range(34) for o in episode_objects(scenario, s)]
    assert len(seen) == 102 and set(seen) == {o.name for o in bin_picking_objects()}
    layout = get_task("bin_picking").sample_layout(scenario, 5)
    assert layout == get_task("bin_picking").sample_layout(scenario, 5)
    assert layout.instruction == "" and scenario.instruction == "move any object on the right panel to the left basket"
    panel = np.asarray(scenario.panel_center), np.asarray(scenario.panel_size) / 2
    for p in layout.objects:  # on the right panel
        assert np.all(np.abs(np.asarray(p.xyz[:2]) - panel[0]) <= panel[1])


def test_bin_picking_detector_on_constructed_states():
    station, _ = _station("bin_picking")
    region_at = station.scene.region_at
    c = station.scenario.basket_center

    def outcome(xyz, lifted=True):
        return classify(RigidTransform(np.asarray(xyz, float)), goal="basket", lifted=lifted, region_at=region_at)

    assert outcome((c[0], c[1], 0.02)) == "correct"
    assert outcome((c[0] + 0.1, c[1] - 0.1, 0.03)) == "correct"  # in a corner
    assert outcome((c[0], c[1], 0.30)) == "dropped"  # held above the basket is not in it
    assert outcome((c[0], c[1] - 0.2, 0.0)) == "dropped"  # lifted, left beside it
    assert outcome((0.5, -0.2, 0.013), lifted=False) == "untouched"  # still on the panel


def test_novel_instructions_layout_names_objects_in_order():
    task = get_task("novel_instructions")
    scenario = load_scenario("novel_instructions")
    for setting, k in (("single", 1), ("sequential", 3)):
        orders = set()
        for seed in range(12):
            layout = task.sample_layout(scenario.replace(setting=setting), seed)
            assert sorted(p.spec.name for p in layout.objects) == sorted(OBJECTS)
            assert layout.goals == ("tray",) * k + (None,) * (4 - k)
            named = [p.spec.name for p in layout.objects[:k]]
            assert layout.instruction == instruction_for(named)
            orders.add(tuple(named))
        assert len(orders) >= (4 if k == 1 else 6)  # the named objects and their order vary with the seed
    assert instruction_for(["watermelon", "lemonade", "red_pepper"]) == (
        "Pick up the watermelon first, then pick up the lemonade, finally pick up the red pepper.")
    assert instruction_for(["blue_paper_trash"]) == "Pick up the blue paper trash."


def test_sequential_success_needs_the_named_order():
    objects = [{"name": n, "category": "x", "goal": g, "outcome": o}
               for n, g, o in (("a", "tray", "correct"), ("b", "tray", "correct"), ("c", None, "stayed"))]
    assert score(objects, ordered=True, arrivals=[1.0, 2.0, None])["success"]
    assert not score(objects, ordered=True, arrivals=[2.0, 1.0, None])["success"]
    assert score(objects, ordered=False, arrivals=[2.0, 1.0, None])["success"]
    objects[2]["outcome"] = "disturbed"  # an object the instruction did not name was moved
    assert not score(objects, ordered=True, arrivals=[1.0, 2.0, None])["success"]


@pytest.mark.parametrize("task", FRANKA_TASKS)
def test_variants_change_the_pixels_and_nothing_else(task):
    base = load_scenario(task)
    plain, plain_ctx = _station(task, seed=3, scenario=base)
    reference = _images(plain, plain_ctx)
    for name, scenario in [("distractors", base.with_visual("distractors")),
                           ("background", base.with_visual("background")),
                           ("lighting", base.with_visual("lighting")),
                           ("camera shift", base.with_camera_shift())]:
        station, context = _station(task, seed=3, scenario=scenario)
        assert station.layout == plain.layout, name  # the same objects and poses
        changed = np.mean(np.abs(_images(station, context) - reference).max(axis=2) > 10)
        assert changed > 0.003, f"{task} {name}: only {changed:.4f} of the pixels changed"
        plant_ctx = station.plant.GetMyContextFromRoot(context)
        q = station.plant.GetPositions(plant_ctx)
        np.testing.assert_array_equal(q, plain.plant.GetPositions(plain.plant.GetMyContextFromRoot(plain_ctx)))
        # Distractors, textures and lights add no collision geometry: the physics is the task's.
        inspector = station.scene_graph.model_inspector()
        from pydrake.geometry import Role

        assert inspector.NumGeometriesWithRole(Role.kProximity) == \
            plain.scene_graph.model_inspector().NumGeometriesWithRole(Role.kProximity)


def test_camera_shift_needs_shifted_cameras():
    scenario = load_scenario("sorting")
    shifted = scenario.with_camera_shift()
    assert [c.name for c in shifted.cameras] == [c.name for c in scenario.cameras]
    assert shifted.cameras[0].xyz != scenario.cameras[0].xyz and shifted.cameras[2] == scenario.cameras[2]
    with pytest.raises(ScenarioError, match="no shifted_cameras"):
        scenario.replace(shifted_cameras=[]).with_camera_shift()


@pytest.mark.parametrize("argv, message", [
    (["bin_pickng"], "did you mean 'bin_picking'"),
    (["novel_instructions", "--setting", "sequentail"], "did you mean 'sequential'"),
    (["sorting", "--task-id", "9"], "--task-id must be 1..4"),
    (["sorting", "--visual", "lightning"], "did you mean 'lighting'"),
])
def test_task_flags_bad_input(argv, message, capsys, tmp_path):
    assert divla_eval.main(argv + ["--out", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err


@pytest.mark.slow
def test_short_bin_picking_episode_succeeds_and_records(tmp_path):
    from divla_drake.systems.mcap_recorder import read_episode

    scenario = load_scenario("bin_picking").replace(objects_per_episode=1)
    record = run_episode(scenario, seed=2, record_path=tmp_path / "ep.mcap")
    assert record["error"] is None and record["success"], record["objects"]
    assert record["reasoning_trace"][0][1].startswith("grabbing the ")
    assert "into the left basket" in record["reasoning_trace"][1][1]
    episode = read_episode(tmp_path / "ep.mcap")  # the same MCAP layout as sorting's
    assert set(episode["images"]) == {"front", "side", "wrist"}
    assert episode["instruction"] == "move any object on the right panel to the left basket"
    assert list(episode["outcomes"].values()) == ["correct"]


@pytest.mark.slow
def test_short_novel_instruction_episode_succeeds_and_leaves_the_rest():
    record = run_episode(load_scenario("novel_instructions"), seed=1)
    assert record["error"] is None and record["success"], record["objects"]
    assert [o["outcome"] for o in record["objects"]] == ["correct", "stayed", "stayed", "stayed"]
    assert record["instruction"].startswith("Pick up the ")
