"""Notebook helpers: draw a Diagram's systems and connections, show camera images.

The graph is drawn from `Diagram.connection_map()` with networkx and matplotlib, so it needs no
Graphviz binary (Drake's `GetGraphvizString` does).
"""

from __future__ import annotations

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
