"""Wilson intervals and the summary plot."""

import pytest

from divla_drake.results import (
    format_table,
    plot_success,
    reasoning_grounding,
    summarize,
    wilson_interval,
)


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    assert wilson_interval(0, 5)[0] == 0.0 and wilson_interval(5, 5)[1] == 1.0


@pytest.mark.parametrize("correct", [0, 3, 4])
def test_plot_at_the_extremes(tmp_path, correct):
    ep = {"setting": "seen", "n_objects": 4, "n_correct": correct, "wall_time_s": 1.0, "sim_time_s": 2.0,
          "objects": [{"outcome": "correct"}] * correct + [{"outcome": "dropped"}] * (4 - correct)}
    summary = summarize([ep], ["seen"])
    plot_success(tmp_path / "p.png", summary, title="t")
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_plot_leaves_the_backend_and_pyplot_alone(tmp_path):
    # eval.run() in a notebook writes this plot; switching to Agg would silence the notebook's plots.
    import matplotlib
    import matplotlib.pyplot as plt

    backend, open_figures = matplotlib.get_backend(), plt.get_fignums()
    ep = {"setting": "seen", "n_objects": 1, "n_correct": 1, "wall_time_s": 1.0, "sim_time_s": 2.0,
          "objects": [{"outcome": "correct"}]}
    try:
        plt.switch_backend("svg")  # a backend other than Agg, as a notebook's inline one is
        plot_success(tmp_path / "p.png", summarize([ep], ["seen"]), title="t")
        assert matplotlib.get_backend() == "svg" and plt.get_fignums() == open_figures
    finally:
        plt.switch_backend(backend)


def test_reasoning_grounding_counts_phrases_that_name_absent_objects():
    vocab = ["red toy car", "blue hex key", "white lamb"]
    trace = [[0.1, "grabbing the red toy car"], [0.9, "placing the red toy car in the toy car sector"],
             [1.7, "grabbing the blue hex key"], [2.5, "all items are sorted"]]
    assert reasoning_grounding(trace, ["red toy car"], vocab) == {"phrases": 3, "absent": 1}
    assert reasoning_grounding(trace, ["red toy car", "blue hex key"], vocab) == {"phrases": 3, "absent": 0}
    # The longest name wins: "toy car" inside "red toy car" is not a second, absent object.
    assert reasoning_grounding(trace[:1], ["red toy car"], vocab + ["toy car"]) == {"phrases": 1, "absent": 0}
    # A word that merely contains a name is no mention of it.
    assert reasoning_grounding([[0, "grabbing the white lambs"]], [], vocab) == {"phrases": 0, "absent": 0}


def test_summary_and_table_carry_the_absent_share():
    eps = [{"setting": "seen", "n_objects": 1, "n_correct": 0, "wall_time_s": 1.0, "sim_time_s": 1.0,
            "objects": [{"outcome": "untouched", "category": "toy_car", "closest_tcp_m": 0.1}],
            "reasoning_grounding": {"phrases": g, "absent": a}} for g, a in ((3, 1), (1, 0))]
    row = summarize(eps, ["seen"])["rows"][0]
    assert (row["reasoning_phrases"], row["reasoning_absent"], row["reasoning_absent_rate"]) == (4, 1, 0.25)
    assert format_table({"rows": [row]}, title="t").endswith(" 25%")
    # Records from before the field count no phrases.
    old = [{k: v for k, v in eps[0].items() if k != "reasoning_grounding"}]
    assert summarize(old, ["seen"])["rows"][0]["reasoning_absent_rate"] is None


def test_summary_counts_placements_per_episode_and_second_placements():
    def ep(n, k):
        return {"setting": "seen", "n_objects": n, "n_correct": k, "wall_time_s": 1.0, "sim_time_s": 1.0,
                "objects": [{"outcome": "correct"}] * k + [{"outcome": "untouched"}] * (n - k)}

    # One object placed in every episode, a second only once: 4/6 per object looks fine,
    # 1/3 second placements does not.
    row = summarize([ep(1, 1), ep(2, 1), ep(3, 1), ep(2, 2)], ["seen"])["rows"][0]
    assert row["placed_per_episode"] == {"1": 3, "2": 1}
    assert (row["multi_object_episodes"], row["second_placements"]) == (3, 1)
    header, _, line = format_table({"rows": [row]}, title="t").splitlines()[1:]
    assert "2nd" in header.split() and "1/3" in line.split()
    single = summarize([ep(1, 0)], ["seen"])["rows"][0]
    assert single["placed_per_episode"] == {"0": 1} and " - " in format_table({"rows": [single]}, title="t")
