"""The VQA probe: scoring of constructed answers, scene ground truth, and a run on a tiny checkpoint."""

import json

import numpy as np
import pytest

from divla_drake import eval as eval_cli
from divla_drake import vqa
from divla_drake.scenario import load_scenario

CAR, BUNNY, KEY, GLOVE = (vqa.spec(n) for n in ("red_toy_car", "pink_bunny", "blue_hex_key", "white_knit_glove"))


@pytest.mark.parametrize("answer, ok", [
    ("a red toy car", True), ("It is a toy truck.", True), ("grabbing the blue toy car", True),
    ("the pink bunny", False), ("placing the hex key in the toy car sector", False), ("", False),
    ("a car next to a glove", True), ("a glove next to a car", False),
])
def test_object_question(answer, ok):
    assert vqa.score_object(answer, CAR) is ok


@pytest.mark.parametrize("answer, ok", [
    ("red", True), ("The object is red.", True), ("grabbing the red knit glove", True),
    ("blue and red", False), ("a toy car", False), ("dark", False),
])
def test_color_question(answer, ok):
    assert vqa.score_color(answer, CAR) is ok


def test_synonyms_and_places():
    m = vqa.mentions("placing the Pink Bunny in the stuffed toy sector")
    assert [(x.category, x.color, x.is_place) for x in m] == [
        ("stuffed_toy", "pink", False), ("stuffed_toy", None, True)]
    assert vqa.score_color("a dark toy car", vqa.spec("dark_toy_car"))  # "dark" reads as black
    assert vqa.score_object("a screwdriver", vqa.spec("screwdriver"))  # sorts as a hex key


def test_describe_scoring():
    specs, truth = [KEY, BUNNY], [(0, "left of", 1)]
    good = vqa.score_describe("A blue hex key is to the left of a pink bunny.", specs, truth)
    assert good["objects"] and good["relations"]
    # The same relation said the other way round.
    assert vqa.score_describe("the bunny is right of the key", specs, truth)["relations"]
    wrong = vqa.score_describe("the hex key is right of the bunny", specs, truth)
    assert wrong["objects"] and not wrong["relations"]
    silent = vqa.score_describe("a hex key and a bunny", specs, truth)
    assert silent["objects"] and not silent["relations"]
    extra = vqa.score_describe("a hex key left of a bunny and a car", specs, truth)
    assert not extra["objects"]
    assert not vqa.score_describe("grabbing the hex key", specs, truth)["objects"]
    stack = vqa.score_describe("a blue hex key on a white knit glove", [GLOVE, KEY], [(1, "on top of", 0)])
    assert stack["objects"] and stack["relations"]


def test_scenes_are_deterministic_and_their_relations_match_the_camera():
    scenario = load_scenario("sorting")
    X_CW = vqa._camera_frame(scenario).inverse()
    for seed in range(6):
        a, b = vqa.make_scene(scenario, seed, "pair"), vqa.make_scene(scenario, seed, "pair")
        assert a == b
        (left, rel, right), = a.relations
        assert rel == "left of" and a.specs[left].category != a.specs[right].category
        x = [(X_CW @ np.asarray(p.xyz, float))[0] for p in a.layout.objects]
        assert x[left] < x[right] - 0.05  # camera +x is image right
        stack = vqa.make_scene(scenario, seed, "stack")
        lower, upper = stack.layout.objects
        assert upper.xyz[2] > lower.xyz[2] + 0.005 and upper.xyz[:2] == lower.xyz[:2]
    with pytest.raises(ValueError, match="unknown scene kind"):
        vqa.make_scene(scenario, 0, "crowd")


@pytest.mark.slow
def test_the_probe_runs_on_a_checkpoint_and_writes_its_tables(tmp_path, capsys):
    from divla_drake.models.divla.testing import make_untrained_checkpoint, micro_config

    ckpt = make_untrained_checkpoint(tmp_path / "ckpt", config=micro_config())
    out = tmp_path / "vqa"
    assert eval_cli.main(["vqa", "--policy", str(ckpt), "--episodes", "1", "--out", str(out),
                          "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "describe_relations" in printed
    records = [json.loads(line) for line in (out / "answers.jsonl").read_text().splitlines()]
    assert [r["question_type"] for r in records] == ["object", "color", "describe"]
    assert all((out / r["image"]).stat().st_size > 1000 for r in records)
    summary = json.loads((out / "summary.json").read_text())
    assert [r["score"] for r in summary["rows"]] == list(vqa.SCORES)
    # The scores are those of the recorded answers, recomputed.
    scene = vqa.make_scene(load_scenario("sorting"), 0, "single")
    assert summary["rows"][0]["correct"] == int(vqa.score_object(records[0]["answer"], scene.specs[0]))
    assert "| image | question | answer | truth | correct |" in (out / "examples.md").read_text()
    assert eval_cli.main(["vqa", "--policy", "expert", "--out", str(tmp_path / "x")]) == 2
    assert "no language model" in capsys.readouterr().err
