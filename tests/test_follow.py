"""The follow diagnostic (divla_drake/follow.py): the expert moves with a shifted object, a policy
that ignores the scene does not."""

import numpy as np
import pytest

from divla_drake import follow
from divla_drake.cli import UsageError
from divla_drake.scenario import SortingScenario
from divla_drake.sorting_scene import sample_layout
from divla_drake.station import home_action

SEED = 1002  # a one-object held-out layout: room to move it every way


class _Blind:
    """Heads for the same joint target in every scene, as a memorized motion would."""

    def reset(self, seed):
        pass

    def infer(self, obs):
        target = home_action() + np.array([0.3, 0.2, 0.0, 0.2, 0.0, 0.1, 0.0, 0.0])
        return {"reasoning": "going", "actions": np.linspace(obs["state"], target, 9)[1:]}


def test_a_moved_object_stays_clear_of_the_others():
    layout = sample_layout(SortingScenario(setting="seen"), 1000)
    assert len(layout.objects) > 1
    a, b = np.asarray(layout.objects[0].xyz), np.asarray(layout.objects[1].xyz)
    onto_b = np.append((b - a)[:2], 0.0)
    assert follow._shifted(layout, 0, onto_b) is None
    moved = follow._shifted(layout, 0, np.array([0.0, 0.0, 0.01]))
    assert moved.objects[0].xyz[2] == pytest.approx(a[2] + 0.01) and moved.objects[1:] == layout.objects[1:]


@pytest.mark.slow
def test_the_expert_follows_the_object_and_a_blind_policy_does_not(tmp_path):
    s = follow.run(_Blind(), episodes=1, seed=SEED, out=tmp_path, progress=False)
    assert s["n"] == 3 and (tmp_path / "follow.json").is_file()
    for row in s["rows"]:
        assert row["expert_gain"] == pytest.approx(1.0, abs=0.1), row
        assert abs(row["policy_gain"]) < 0.02, row
    with pytest.raises(UsageError, match="--shift"):
        follow.run(_Blind(), shift=0.0)


def test_bad_input_is_one_line_and_status_2(capsys):
    assert follow.main(["--policy", "no/such/ckpt", "--episodes", "1"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert follow.main(["--policy", "expert", "--setting", "seenn"]) == 2
    assert "seen" in capsys.readouterr().err
