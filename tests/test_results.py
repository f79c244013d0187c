"""Wilson intervals and the summary plot."""

import pytest

from divla_drake.results import plot_success, summarize, wilson_interval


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
