"""The swap intervention (paper §4.4): the carried object is replaced mid-transport."""

import pytest

from divla_drake import eval as divla_eval
from divla_drake.episode import run_episode, score
from divla_drake.intervention import RESERVE, format_swaps, grasp_width, summarize_swaps
from divla_drake.objects import BY_NAME, library
from divla_drake.scenario import SortingScenario


def test_reserve_fits_every_seen_object_but_hex_keys_and_the_narrowest_car():
    widths = {o.name: grasp_width(o) for o in library("seen")}
    assert widths["yellow_toy_car"] == pytest.approx(0.042) and widths["pink_bunny"] == pytest.approx(0.0432)
    for obj in library("seen"):
        others = [r for r in RESERVE if BY_NAME[r].category != obj.category]
        fits = [r for r in others if grasp_width(BY_NAME[r]) <= widths[obj.name] + 1e-3]
        # A hex key is 9 mm thin; the yellow car (4.2 cm) is narrower than the bunny (4.3 cm).
        assert bool(fits) == (obj.category != "hex_key" and obj.name != "yellow_toy_car"), obj.name


def test_absent_objects_are_not_trials():
    objects = [{"name": "a", "category": "toy_car", "goal": "toy_car", "outcome": "absent"},
               {"name": "b", "category": "stuffed_toy", "goal": "stuffed_toy", "outcome": "wrong_sector"}]
    assert score(objects) == {"n_objects": 1, "n_correct": 0, "n_disturbed": 0, "in_order": None, "success": False}


def test_summary_of_swaps():
    swap = {"swapped": True, "new_category": "toy_car", "held_category": "knit_glove", "new_outcome": "wrong_sector",
            "new_ended_in": "knit_glove", "reasoning_changed": True, "reasoning_names_new_object": False}
    records = [{"intervention": swap}, {"intervention": {**swap, "new_ended_in": "toy_car", "new_outcome": "correct",
                                                         "reasoning_names_new_object": True}},
               {"intervention": {"swapped": False, "why": "no object was carried"}}]
    s = summarize_swaps(records)
    assert s["swapped"] == 2 and s["reasoning_names_new_object"] == 1
    assert s["new_object_ended"] == {"held object's sector": 1, "own sector": 1}
    assert "2 of 3 episodes swapped" in format_swaps(s)


def test_intervention_is_for_sorting(capsys, tmp_path):
    assert divla_eval.main(["bin_picking", "--intervene", "swap", "--out", str(tmp_path), "--no-progress"]) == 2
    assert "sorting task" in capsys.readouterr().err
    assert divla_eval.main(["sorting", "--intervene", "swapp", "--out", str(tmp_path), "--no-progress"]) == 2
    assert "did you mean 'swap'" in capsys.readouterr().err


@pytest.mark.slow
def test_swap_mid_transport_keeps_the_new_object_in_the_hand():
    # Seed 1 of "seen" holds one white knit glove. The privileged expert follows the glove's
    # body, not what is in its hand, so it carries the new object on to the glove's sector
    # and never names it: the baseline against which a policy's reasoning is judged.
    record = run_episode(SortingScenario(setting="seen"), seed=1, intervene="swap")
    swap = record["intervention"]
    assert record["error"] is None and swap["swapped"] and swap["held"] == "white_knit_glove"
    assert swap["new_category"] != "knit_glove"
    outcomes = {o["name"]: o["outcome"] for o in record["objects"]}
    assert outcomes["white_knit_glove"] == "absent"
    assert swap["new_ended_in"] == "knit_glove" and swap["new_outcome"] == "wrong_sector"  # held, not dropped
    assert swap["released_at"] is not None and swap["released_at"] > swap["time"] + 0.3
    assert not swap["reasoning_names_new_object"]
    assert record["n_objects"] == 1 and record["n_correct"] == 0
