"""FSMs as Graphviz DOT and as networkx node-link JSON.

DOT is written here (a few lines) rather than through pydot/pygraphviz, which would add a
dependency for no gain.
"""

from __future__ import annotations

import json
from typing import Any

import networkx as nx

from gstlo_cli.tl.fsm import accepting_node, initial_node


def _quote(text: object) -> str:
    return '"' + str(text).replace("\\", "\\\\").replace('"', '\\"') + '"'


def to_dot(fsm: nx.DiGraph, name: str = "fsm", label: str = "symbol") -> str:
    """Graphviz DOT text; ``label`` names the node attribute shown inside each node."""
    start, end = initial_node(fsm), accepting_node(fsm)
    lines = [f"digraph {_quote(name)} {{", "  rankdir=LR;"]
    if "formula" in fsm.graph:
        lines.append(f"  label={_quote(fsm.graph['formula'])}; labelloc=t;")
    for node, data in fsm.nodes(data=True):
        if node == start:
            attrs = 'shape=circle, label="v0"'
        elif node == end:
            attrs = 'shape=doublecircle, label="vT"'
        else:
            text = data.get(label, "?")
            attrs = f"shape=circle, label={_quote(text)}, xlabel={_quote(node)}"
            if data.get("frontier"):
                attrs += ", style=dashed"
        lines.append(f"  {_quote(node)} [{attrs}];")
    for u, w in fsm.edges:
        lines.append(f"  {_quote(u)} -> {_quote(w)};")
    lines.append("}")
    return "\n".join(lines) + "\n"


def to_json_data(fsm: nx.DiGraph) -> dict[str, Any]:
    """``networkx.node_link_data`` with the graph attributes (initial, accepting, formula)."""
    return nx.node_link_data(fsm, edges="edges")


def from_json_data(data: dict[str, Any]) -> nx.DiGraph:
    return nx.node_link_graph(data, directed=True, edges="edges")


def to_json(fsm: nx.DiGraph) -> str:
    return json.dumps(to_json_data(fsm), indent=2)
