"""`python -m divla_drake.viz diagram` writes the real station's Graphviz diagram (no episode runs)."""

import shutil

import pytest

from divla_drake import viz

# The systems of every station: the policy adapter, the plant, the interpolator, the task monitor.
SYSTEMS = ("name=policy", "name=plant", "name=interpolator", "name=monitor")


def test_diagram_writes_the_station_dot(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(viz.shutil, "which", lambda name: None)  # the render part is the next test's
    out = tmp_path / "pictures" / "diagram.svg"
    assert viz.main(["diagram", "--out", str(out), "--policy", "expert", "--seed", "1"]) == 0
    dot = (tmp_path / "pictures" / "diagram.dot").read_text()
    assert dot.startswith("digraph")
    for name in SYSTEMS:
        assert name in dot, name
    assert "RuckigInterpolator" in dot and "TaskMonitor" in dot
    assert not out.exists()  # no dot binary: only the source is written, and the output says so
    assert "not rendered" in capsys.readouterr().out


@pytest.mark.skipif(shutil.which("dot") is None, reason="Graphviz's dot is not installed")
def test_diagram_renders_svg_with_dot(tmp_path):
    out = tmp_path / "diagram.svg"
    written = viz.write_diagram(out, task="sorting", policy="expert", seed=1)
    assert written == [out.with_suffix(".dot"), out]
    svg = out.read_text()
    assert "<svg" in svg and "interpolator" in svg


def test_sorted_edges_orders_each_run_of_connections_only():
    text = "digraph {\nb\ns2 -> s1\ns1 -> s3\na\ns9 -> s0\n}"
    assert viz.sorted_edges(text) == "digraph {\nb\ns1 -> s3\ns2 -> s1\na\ns9 -> s0\n}"
