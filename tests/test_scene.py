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
