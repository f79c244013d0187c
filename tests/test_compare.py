"""python -m divla_drake.compare: pooled rates, the spread across training runs, and a paired,
episode-level bootstrap of the difference that separates arms only when the data do."""

import json

import pytest

from divla_drake import compare


def _run(tmp_path, name, placed_by_seed, n=2, setting="seen"):
    d = tmp_path / name
    d.mkdir()
    lines = [json.dumps({"manifest": {"task": "sorting"}})]  # a header line is skipped
    lines += [json.dumps({"seed": s, "setting": setting, "n_objects": n, "n_correct": k})
              for s, k in placed_by_seed.items()]
    (d / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    return str(d)


def test_a_clear_difference_holds_and_a_tie_does_not(tmp_path):
    seeds = range(100)
    good = [_run(tmp_path, f"g{i}", {s: 2 if (s + i) % 5 else 1 for s in seeds}) for i in range(3)]
    bad = [_run(tmp_path, f"b{i}", {s: 1 if (s + i) % 3 else 0 for s in seeds}) for i in range(3)]
    tie = [_run(tmp_path, f"t{i}", {s: 2 if (s + i + 1) % 5 else 1 for s in seeds}) for i in range(3)]
    r = compare.compare({"good": good, "bad": bad, "tie": tie}, n_boot=2000)["seen"]
    assert r["arms"]["good"]["objects"] == 600 and r["arms"]["good"]["placed"] == 540
    assert r["arms"]["good"]["runs"] == 3 and len(r["arms"]["good"]["run_rates"]) == 3
    d = r["differences"]["good - bad"]
    assert d["holds"] and d["ci95"][0] > 0 and d["difference"] == pytest.approx(0.9 - 1 / 3, abs=1e-9)
    assert not r["differences"]["good - tie"]["holds"]
    assert "| good | 3 | 540 / 600 |" in compare.format_markdown({"seen": r})


def test_bad_arms_are_named(tmp_path, capsys):
    assert compare.main(["--arm", "a=" + _run(tmp_path, "a", {1: 1})]) == 2
    assert "at least two" in capsys.readouterr().err
    assert compare.main(["--arm", "a", "--arm", "b=x"]) == 2
    assert "NAME=DIR" in capsys.readouterr().err
    assert compare.main(["--arm", f"a={tmp_path}/none", "--arm", f"b={tmp_path}/none"]) == 2
    assert "no episodes.jsonl" in capsys.readouterr().err


def test_one_checkpoint_evaluated_in_pieces_is_one_run(tmp_path, capsys):
    first = _run(tmp_path, "a_3000", {s: 1 for s in range(10)})
    later = _run(tmp_path, "a_3010", {s: 2 for s in range(10, 20)})
    other = _run(tmp_path, "b", {s: 1 for s in range(20)})
    r = compare.compare({"a": [f"{first}+{later}"], "b": [other]}, n_boot=500)["seen"]
    assert r["arms"]["a"]["runs"] == 1 and r["arms"]["a"]["run_rates"] == [0.75]
    assert r["arms"]["a"]["placed"] == 30 and r["differences"]["a - b"]["episodes"] == 20
    # The same episode in two pieces is not one run evaluated in pieces.
    assert compare.main(["--arm", f"a={first}+{first}", "--arm", f"b={other}"]) == 2
    assert "in both" in capsys.readouterr().err
