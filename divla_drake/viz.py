"""Notebook helpers and the diagram picture: draw a Diagram's systems and connections, show cameras.

`plot_diagram` draws the graph from `Diagram.connection_map()` with networkx and matplotlib, so it
needs no Graphviz binary. The picture in the README comes from Drake's own `GetGraphvizString`
instead, written by

    python -m divla_drake.viz diagram --out docs/diagram.svg [--task sorting] [--policy expert]

which builds the real station of one sampled layout (`make_station`, as `eval` does), writes the
Graphviz source beside `--out` (`docs/diagram.dot`) and renders it with the `dot` binary when
Graphviz is installed (`apt-get install graphviz`); without it only the .dot is written.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np


def diagram_graph(diagram):
    """A networkx DiGraph: one node per subsystem, one edge per connection, labelled by ports."""
    import networkx as nx

    graph = nx.DiGraph()
    for system in diagram.GetSystems():
        graph.add_node(system.get_name())
    for (dst, in_index), (src, out_index) in diagram.connection_map().items():
        label = f"{src.get_output_port(out_index).get_name()} -> {dst.get_input_port(in_index).get_name()}"
        a, b = src.get_name(), dst.get_name()
        if graph.has_edge(a, b):
            graph[a][b]["labels"].append(label)
        else:
            graph.add_edge(a, b, labels=[label])
    return graph


def plot_diagram(diagram, ax=None, *, highlight=("policy", "interpolator", "monitor", "recorder")):
    """Draws the diagram's graph; the project's own systems are highlighted."""
    import matplotlib.pyplot as plt
    import networkx as nx

    graph = diagram_graph(diagram)
    if ax is None:
        _, ax = plt.subplots(figsize=(12, 7))
    pos = nx.spring_layout(graph, seed=0, k=1.2)  # numpy-only layout (kamada_kawai needs scipy)
    colors = ["#f4a261" if n in highlight else "#8ecae6" for n in graph.nodes]
    nx.draw_networkx(graph, pos, ax=ax, node_color=colors, node_size=900, font_size=7, arrowsize=10,
                     edge_color="#555555")
    ax.set_title(f"{diagram.get_name()}: {graph.number_of_nodes()} systems, "
                 f"{sum(len(d['labels']) for *_, d in graph.edges(data=True))} connections")
    ax.axis("off")
    return ax


def camera_images(diagram, context, camera_names) -> dict[str, np.ndarray]:
    """Renders each camera's exported `{name}_image` port into an HxWx3 uint8 array."""
    return {name: np.array(diagram.GetOutputPort(f"{name}_image").Eval(context).data)[:, :, :3].copy()
            for name in camera_names}


def build_station(task: str = "sorting", policy: str | None = None, *, setting: str | None = None,
                  seed: int = 0, scenario_name: str | None = None):
    """The station `eval TASK --policy POLICY` builds for episode `seed` of `setting`.

    policy: a --policy value (default: what `eval TASK` runs without --policy).
    """
    from divla_drake.episode import resolve_policy
    from divla_drake.eval import default_policy
    from divla_drake.scenario import load_scenario
    from divla_drake.station import make_station
    from divla_drake.tasks import get_task

    scenario = load_scenario(task, name=scenario_name)
    if setting is not None:
        scenario = scenario.replace(setting=setting)
    layout = get_task(task).sample_layout(scenario, seed)
    policy_obj = resolve_policy(policy if policy is not None else default_policy(task))
    if hasattr(policy_obj, "use_cameras"):  # a localizer triangulates with the station's cameras
        policy_obj.use_cameras(scenario.cameras)
    return make_station(scenario, layout, policy_obj)


def sorted_edges(graphviz: str) -> str:
    """`graphviz` with each run of consecutive edge lines sorted.

    Drake lists a diagram's connections in the order of a hash map, which changes from run to run;
    sorted, the same diagram gives the same .dot and the same picture.
    """
    lines, out, run = graphviz.split("\n"), [], []
    for line in lines:
        if " -> " in line:
            run.append(line)
            continue
        out += sorted(run) + [line]
        run = []
    return "\n".join(out + sorted(run))


def write_diagram(out: Path, *, task: str = "sorting", policy: str | None = None,
                  setting: str | None = None, seed: int = 0, max_depth: int = 1) -> list[Path]:
    """Writes the station's `GetGraphvizString(max_depth)` to `out` with suffix .dot, and renders
    it to `out` (format from its suffix, e.g. .svg, .png) when Graphviz's `dot` is on PATH.

    Returns the files written: the .dot, then the picture if one was rendered.
    """
    out = Path(out)
    station = build_station(task, policy, setting=setting, seed=seed)
    dot_path = out.with_suffix(".dot")
    dot_path.parent.mkdir(parents=True, exist_ok=True)
    dot_path.write_text(sorted_edges(station.diagram.GetGraphvizString(max_depth=max_depth)))
    written = [dot_path]
    if out.suffix != ".dot" and shutil.which("dot") is not None:
        subprocess.run(["dot", f"-T{out.suffix.lstrip('.')}", str(dot_path), "-o", str(out)], check=True)
        written.append(out)
    return written


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m divla_drake.viz", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    diagram = commands.add_parser(
        "diagram", help="write the station's Graphviz diagram (.dot) and render it with dot if installed")
    diagram.add_argument("--out", type=Path, default=Path("docs/diagram.svg"),
                         help="the picture (.svg, .png, ...); the .dot goes beside it (default: %(default)s)")
    diagram.add_argument("--task", default="sorting", help="the task whose station to build (default: %(default)s)")
    diagram.add_argument("--policy", default=None,
                         help="a --policy value as eval takes it (default: eval's default for the task)")
    diagram.add_argument("--setting", default=None, help="the task's setting (default: the scenario's)")
    diagram.add_argument("--seed", type=int, default=0, help="the episode seed of the layout (default: 0)")
    diagram.add_argument("--max-depth", type=int, default=1,
                         help="how many levels of nested diagrams to expand (default: 1)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    written = write_diagram(args.out, task=args.task, policy=args.policy, setting=args.setting,
                            seed=args.seed, max_depth=args.max_depth)
    for path in written:
        print(f"wrote {path}")
    if len(written) == 1 and args.out.suffix != ".dot":
        print(f"Graphviz's dot is not on PATH, so {args.out} was not rendered "
              f"(apt-get install graphviz, or: dot -T{args.out.suffix.lstrip('.')} {written[0]} -o {args.out})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
