"""The sorting scene: a fixed library split and seeded, setting-true layouts."""

import numpy as np
import pytest

from divla_drake.objects import CATEGORIES, LIBRARY, library
from divla_drake.scenario import SORTING_SETTINGS, ScenarioError, SortingScenario, load_scenario
from divla_drake.sorting_scene import sample_layout, sorting_box

BASE = SortingScenario()


def test_library_split_is_fixed_and_covers_categories():
    seen, unseen = library("seen"), library("unseen")
    assert len(seen) + len(unseen) == len(LIBRARY)
    for split in (seen, unseen):
        assert {o.category for o in split} == set(CATEGORIES)
    names = {o.name for o in unseen}
    # The paper's unseen examples (§4.4).
    assert {"dark_toy_car", "green_knit_glove", "brown_toy_cat", "screwdriver"} <= names
    assert next(o for o in unseen if o.name == "screwdriver").category == "hex_key"
    for o in LIBRARY:  # graspable: the footprint's short side fits the 8 cm gripper
        assert o.height < 0.08 and o.mass < 0.2


@pytest.mark.parametrize("setting", SORTING_SETTINGS)
def test_layouts_follow_their_setting(setting):
    scenario = BASE.replace(setting=setting)
    lo, hi = (6, 11) if scenario.cluttered else (1, 4)
    counts = []
    for seed in range(30):
        layout = sample_layout(scenario, seed)
        n = len(layout.objects)
        counts.append(n)
        assert lo <= n <= hi
        splits = {p.spec.split for p in layout.objects}
        if setting.endswith("seen"):
            assert splits == {"seen"}
        else:
            assert "unseen" in splits
        if not scenario.cluttered:  # apart: footprints do not touch
            for i, a in enumerate(layout.objects):
                for b in layout.objects[i + 1:]:
                    d = np.hypot(a.xyz[0] - b.xyz[0], a.xyz[1] - b.xyz[1])
                    assert d > a.spec.half_extent + b.spec.half_extent
    assert min(counts) == lo and max(counts) == hi


def test_cluttered_layouts_overlap():
    scenario = BASE.replace(setting="cluttered_seen")
    stacked = sum(any(p.xyz[2] > 0.01 for p in sample_layout(scenario, s).objects) for s in range(10))
    assert stacked >= 8  # objects start on top of each other in nearly every cluttered episode


def test_layout_is_deterministic_per_seed_and_setting():
    a = sample_layout(BASE, 3)
    assert a == sample_layout(BASE, 3)
    assert a != sample_layout(BASE, 4)
    assert [p.spec.name for p in a.objects] != [p.spec.name for p in sample_layout(BASE.replace(setting="mixed"), 3).objects]


def test_box_sectors():
    box = sorting_box(BASE)
    for category in CATEGORIES:
        assert box.sector_at(box.sector_center(category) + [0, 0, 0.01]) == category
    assert box.sector_at(np.array([0.5, 0.3, 0.0])) is None


def test_scenario_errors_name_the_problem(tmp_path):
    with pytest.raises(ScenarioError, match="did you mean 'seen'"):
        BASE.replace(setting="sen")
    bad = tmp_path / "bad.yaml"
    bad.write_text("sorting:\n  setting: seen\n  tme_step: 3\n")
    with pytest.raises(ScenarioError, match="tme_step"):
        load_scenario("sorting", filename=bad)
    bad.write_text("sorting:\n  physics: {time_step: 0.5}\n")
    with pytest.raises(ScenarioError, match="time_step"):
        load_scenario("sorting", filename=bad)
    assert load_scenario("sorting", name="sorting_camera_shift").cameras[0].xyz != BASE.cameras[0].xyz


def test_every_easy_seed_places_its_objects_apart():
    # Greedy placement used to box itself in on ~3 seeds in 1000 (seen 106, 289, 1025; mixed 551).
    for setting, seeds in (("seen", (106, 289, 460, 1025)), ("mixed", (551, 638, 859))):
        for seed in seeds:
            layout = sample_layout(BASE.replace(setting=setting), seed)
            xy = [np.asarray(p.xyz[:2]) for p in layout.objects]
            r = [p.spec.half_extent for p in layout.objects]
            for i in range(len(xy)):
                for j in range(i):
                    assert np.linalg.norm(xy[i] - xy[j]) > r[i] + r[j]


def test_expert_order_follows_the_setting_and_is_checked():
    assert BASE.replace(setting="seen").resolved_expert_order == "nearest"
    assert BASE.replace(setting="cluttered_mixed").resolved_expert_order == "highest"
    assert BASE.replace(setting="cluttered_seen", expert_order="nearest").resolved_expert_order == "nearest"
    with pytest.raises(ScenarioError, match="expert_order='near'"):
        BASE.replace(expert_order="near")
    # The order of the demonstrations recorded before "nearest" existed.
    assert load_scenario("sorting", name="sorting_highest_first").resolved_expert_order == "highest"


@pytest.mark.slow
def test_expert_picks_first_the_object_nearest_the_gripper():
    """From the home pose the "nearest" expert's first phrase names the object whose grasp point
    is nearest the TCP. "highest" differs on a spread layout: every object stands on the table
    on its feet, so heights tie (to the millimetre) and its pick falls back to the smallest x.
    (Before objects had feet, how far each sank into the table decided it, which no camera sees.)"""
    from pydrake.systems.analysis import Simulator

    from divla_drake.station import make_station

    scenario = BASE.replace(setting="seen")

    def first_phrase(order, layout):
        station = make_station(scenario.replace(expert_order=order), layout)
        sim = Simulator(station.diagram)
        station.initialize(sim.get_mutable_context())
        plant_ctx = station.plant.GetMyContextFromRoot(sim.get_context())
        tcp = station.rig.tcp_frames(station.plant)[0].CalcPoseInWorld(plant_ctx).translation()
        poses = [station.plant.EvalBodyPoseInWorld(plant_ctx, b) for b in station.object_bodies]
        grasp = [X.multiply(np.asarray(p.spec.grasp_xyz)) for X, p in zip(poses, layout.objects)]
        dist = np.array([np.hypot(*(g[:2] - tcp[:2])) for g in grasp])
        said, t = "", 0.0
        while not said and t < 2.0:  # the first phrase comes with the first chunk played
            t += 0.1
            sim.AdvanceTo(t)
            said = station.diagram.GetOutputPort("reasoning").Eval(sim.get_context())
        return said, dist

    checked = 0
    for seed in range(12):
        layout = sample_layout(scenario, seed)
        if len(layout.objects) < 3:
            continue
        said, dist = first_phrase("nearest", layout)
        assert said == f"grabbing the {layout.objects[int(np.argmin(dist))].spec.display}", seed
        checked += 1
    assert checked >= 3
    # A layout where the two rules disagree: "highest" takes the object of smallest x.
    differ = 0
    for seed in range(12):
        layout = sample_layout(scenario, seed)
        nearest, dist = first_phrase("nearest", layout)
        lowest_x = min(layout.objects, key=lambda p: p.xyz[0]).spec.display
        if nearest != f"grabbing the {lowest_x}":
            assert first_phrase("highest", layout)[0] == f"grabbing the {lowest_x}", seed
            differ += 1
    assert differ >= 2


def test_a_released_station_is_freed_with_its_plant_and_python_systems():
    """Issue #38: run_episode releases its station; nothing of it may stay in the process."""
    import gc
    import weakref

    from pydrake.systems.analysis import Simulator

    from divla_drake.station import make_station

    scenario = load_scenario("sorting").replace(cameras=[])  # the cameras add nothing here but time
    station = make_station(scenario, sample_layout(scenario, 0))
    simulator = Simulator(station.diagram)
    station.initialize(simulator.get_mutable_context())
    simulator.AdvanceTo(0.01)
    parts = ("diagram", "plant", "policy", "monitor", "interpolator")
    refs = {name: weakref.ref(getattr(station, name)) for name in parts}
    assert station.release() >= 3  # expert, monitor, interpolator at least
    del station, simulator
    gc.collect()
    assert [name for name, ref in refs.items() if ref() is not None] == []


def test_footed_parts_keep_the_look_and_stand_bottom_boxes_on_four_feet():
    from divla_drake.scene.shapes import FOOT, HIDDEN, LIFT, footed

    for spec in LIBRARY:
        parts = footed(spec.parts)
        visual = [p for p in parts if p.rgba != HIDDEN]
        # Every visible part is still drawn, at its own size and place.
        assert sorted((p.shape, p.size, p.xyz) for p in visual) == sorted((p.shape, p.size, p.xyz) for p in spec.parts)
        collide = [p for p in parts if p.collide]
        lowest = min(p.xyz[2] - p.size[2] / 2 for p in collide)
        assert lowest == pytest.approx(0.0, abs=1e-9)
        on_table = [p for p in collide if p.xyz[2] - p.size[2] / 2 < 1e-9]
        # Only feet touch the table plane: at least four, each FOOT in size.
        assert len(on_table) >= 4 and all(p.size == (FOOT[0], FOOT[0], FOOT[1]) for p in on_table)
        raised = [p for p in collide if abs(p.xyz[2] - p.size[2] / 2 - LIFT) < 1e-9]
        assert len(on_table) == 4 * len(raised), spec.name
        for box in raised:  # each raised box has its four feet at its own corners
            feet = [f for f in on_table if abs(f.xyz[0] - box.xyz[0]) < box.size[0] / 2
                    and abs(f.xyz[1] - box.xyz[1]) < box.size[1] / 2]
            assert len(feet) >= 4
    unchanged = footed(LIBRARY[0].parts[:1])  # a visual-only part
    assert unchanged == LIBRARY[0].parts[:1]


@pytest.mark.slow
@pytest.mark.parametrize("feet", [True, False])
def test_sorting_objects_on_feet_rest_still_on_the_table(feet):
    # Without feet an object's box touches the table in one hopping corner point: it sinks and
    # keeps rocking. On feet every library object rests at the table plane, still.
    from pydrake.systems.analysis import Simulator

    from divla_drake.bench.simulation import _bare_diagram

    scenario = load_scenario("sorting").replace(setting="seen", cameras=[], object_feet=feet)
    layout = sample_layout(scenario, 3)
    diagram, initialize = _bare_diagram(scenario, layout, cameras=False)
    plant = diagram.GetSubsystemByName("plant")
    simulator = Simulator(diagram)
    initialize(simulator.get_mutable_context())
    simulator.AdvanceTo(2.0)
    plant_ctx = plant.GetMyContextFromRoot(simulator.get_context())
    speeds, sink = [], []
    for placed in layout.objects:
        body = plant.GetBodyByName(placed.body_name)
        speeds.append(np.linalg.norm(plant.EvalBodySpatialVelocityInWorld(plant_ctx, body).get_coeffs()))
        sink.append(placed.xyz[2] - plant.EvalBodyPoseInWorld(plant_ctx, body).translation()[2])
    if feet:
        assert max(speeds) < 0.01 and max(sink) < 0.002, (speeds, sink)
    else:
        assert max(speeds) > 0.1 or max(sink) > 0.005, (speeds, sink)
