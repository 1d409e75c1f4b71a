"""The rebuilt FSM ``M^_phi`` of Section IV-B (Fig. 4, 5; Algorithm 1 lines 2, 6, 30-35).

A tree grown from ``v0``: every other node but ``vT`` carries ``state``, the index of its
important state in the shared ordered set ``S_I``. The graph has the layout of compiled FSMs
(``graph["initial"] = "v0"``, ``graph["accepting"] = "vT"``) so matching can compare the two.

- ``frontier``: nodes whose outgoing edges are not fully discovered (initially ``{v0}``).
- ``working_node``: the frontier node whose conditioned trajectories are being collected.
- A working node becomes fully discovered when ``K`` more conditioned trajectories bring no new
  next state (``record_trajectories`` / ``record_discovery``; the grounder also asks for enough
  evidence first). It then leaves the frontier, its discovered next states become its children
  (``expand``), which join the frontier, and a new working node is drawn uniformly from the
  frontier with a numpy Generator.
- A node whose conditioned trajectories succeed right at its important state is a leaf: it is
  joined to ``vT`` (``close_as_leaf``).
- ``close_dead_end``: a node given up on (no evidence after a budget) leaves the frontier with
  no children; it is listed in ``dead_ends`` so a partial result is visible, never hidden.
- ``incomplete_nodes`` / ``reopen`` (not in the paper; ``LearnerConfig.reopen_incomplete``):
  once the frontier is empty, the tree is compared with the *shape* of the task language (how
  many next symbols each prefix of each length has, and whether a word ends there; renaming
  symbols keeps it). A node with fewer children than every task prefix of its depth that it
  could stand for cannot be complete: some branch was never taken. Such nodes go back to the
  frontier once, with their children so far kept in ``reopened``.
- ``defer`` (not in the paper; ``LearnerConfig.node_turn_steps``): the working node goes back
  into the frontier unclosed and the next working node is drawn among the *other* frontier
  nodes; its count of conditioned trajectories is kept in ``deferred`` and restored when it is
  drawn again, so the budgets that give a node up count all its turns.

Node names are ``n1, n2, ...`` in creation order, so a run with one seed names them the same.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import networkx as nx
import numpy as np

V0 = "v0"
VT = "vT"


class RebuiltFSM:
    """The rebuilt FSM of one task with its exploration bookkeeping."""

    def __init__(self, rounds_without_discovery: int = 20) -> None:
        if rounds_without_discovery < 1:
            raise ValueError(
                f"RebuiltFSM: rounds_without_discovery (K) must be >= 1, "
                f"got {rounds_without_discovery}"
            )
        self.K = int(rounds_without_discovery)
        self.graph = nx.DiGraph(initial=V0, accepting=VT)
        self.graph.add_node(V0)
        self.graph.add_node(VT)
        self.frontier: list[str] = [V0]
        self.working_node: str | None = V0
        self.discovered: dict[str, list[int]] = {V0: []}
        """Important-state indices discovered next to each node while it was working."""
        self.since_discovery = 0
        """Conditioned trajectories collected at the working node since its last discovery."""
        self.conditioned_count = 0
        """Conditioned trajectories collected at the working node in all."""
        self.since_change = 0
        """Conditioned trajectories collected at the working node since its chosen next states
        last changed (``record_decision``; ``LearnerConfig.fully_discovered = "next_states"``)."""
        self.decision: tuple[int, ...] = ()
        """The working node's next states as last chosen (candidate numbers, sorted)."""
        self.dead_ends: list[str] = []
        self.reopened: dict[str, list[int]] = {}
        """Nodes put back into the frontier (``reopen``) -> their children's states then."""
        self.deferred: dict[str, int] = {}
        """Frontier nodes put back unclosed (``defer``) -> their ``conditioned_count`` then."""
        self._next_id = 1

    # -- queries ---------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        """Fully rebuilt: the frontier is empty."""
        return not self.frontier

    def path_to(self, node: str) -> list[str]:
        """Nodes from ``v0`` (excluded) to ``node`` (included) along the tree."""
        if node not in self.graph:
            raise KeyError(f"RebuiltFSM.path_to: no node {node!r}")
        path: list[str] = []
        cur = node
        while cur != V0:
            path.append(cur)
            preds = [p for p in self.graph.predecessors(cur)]
            if len(preds) != 1:
                raise ValueError(f"RebuiltFSM: node {cur!r} has {len(preds)} parents, not 1")
            cur = preds[0]
        return path[::-1]

    def path_states(self, node: str) -> list[int]:
        """``S_I`` indices of the important states along ``v0 -> node`` (Algorithm 1, line 6)."""
        return [int(self.graph.nodes[n]["state"]) for n in self.path_to(node)]

    def depth(self, node: str) -> int:
        return len(self.path_to(node))

    def children(self, node: str) -> list[str]:
        return [c for c in self.graph.successors(node) if c != VT]

    def new_child_states(self, node: str, states: list[int]) -> list[int]:
        """``states`` without repeats and without those ``node`` has a child for already, in
        order: two candidates that ``f_theta`` told apart when they were found can both be
        matched to one ``S_I`` entry when they are committed, and a reopened node keeps its
        children."""
        seen = {int(self.graph.nodes[c]["state"]) for c in self.children(node)}
        out = []
        for s in states:
            if int(s) not in seen:
                seen.add(int(s))
                out.append(int(s))
        return out

    def incomplete_nodes(self, shape: dict[int, list[tuple[int, bool]]]) -> list[str]:
        """Nodes (not ``vT``, not dead ends, not reopened before) that must miss children.

        ``shape`` (``prefix_shape`` of the task language): depth -> ``(number of next symbols,
        a word ends here)`` of every prefix of that length. A node with ``c`` children stands
        for a prefix with at least ``c`` next symbols (and, when it is joined to ``vT``, one
        where a word ends); when every such prefix has more than ``c``, the node is
        incomplete. Nodes deeper than every word, or with more children than any prefix
        allows, are left alone (the tree is wrong there, not incomplete).
        """
        out = []
        for node in self.graph.nodes:
            if node == VT or node in self.dead_ends or node in self.reopened:
                continue
            if node in self.frontier:
                continue
            depth = self.depth(node)
            c = len(self.children(node))
            leaf = self.graph.has_edge(node, VT)
            fits = [n for n, ends in shape.get(depth, []) if n >= c and (ends or not leaf)]
            if fits and min(fits) > c:
                out.append(node)
        return sorted(out, key=lambda n: (self.depth(n), n != V0, n))

    def grown_again(self) -> RebuiltFSM:
        """A fresh tree (``v0`` working, nothing discovered) with the same ``K`` whose new
        nodes are named after this tree's last one, so that stored runs conditioned on this
        tree's nodes are never taken for the new tree's (``restart_unmatched``)."""
        out = RebuiltFSM(self.K)
        out._next_id = self._next_id
        return out

    def reopen(self, nodes: list[str], rng: np.random.Generator) -> None:
        """Put ``nodes`` back into the frontier (their children stay); if no node is working,
        draw a new working node."""
        for node in nodes:
            if node in self.frontier:
                continue
            self.reopened[node] = [int(self.graph.nodes[c]["state"]) for c in self.children(node)]
            self.discovered[node] = []
            self.frontier.append(node)
        if self.working_node is None and self.frontier:
            self._choose_working(rng)

    # -- updates ---------------------------------------------------------------------------

    def record_trajectories(self, n: int) -> None:
        """``n`` more trajectories conditioned on the working node were collected."""
        self.since_discovery += int(n)
        self.since_change += int(n)
        self.conditioned_count += int(n)

    def record_discovery(self, states: list[int]) -> bool:
        """Note important states discovered next to the working node; True if any is new here."""
        if self.working_node is None:
            return False
        known = self.discovered.setdefault(self.working_node, [])
        new = [s for s in states if s not in known]
        known.extend(new)
        if new:
            self.since_discovery = 0
        return bool(new)

    def record_decision(self, chosen: Sequence[int]) -> bool:
        """Note the next states chosen for the working node now; True if the choice changed
        (``since_change`` starts again)."""
        key = tuple(sorted(int(c) for c in chosen))
        if key == self.decision:
            return False
        self.decision = key
        self.since_change = 0
        return True

    def defer(self, rng: np.random.Generator) -> bool:
        """Put the working node back into the frontier unclosed and draw the next working node
        among the other frontier nodes (``LearnerConfig.node_turn_steps``). Its next states
        found so far are dropped (the grounder drops its pending candidates with them); its
        ``conditioned_count`` comes back with it. False, and nothing changes, when it is the
        only frontier node."""
        node = self.working_node
        if node is None:
            raise ValueError("RebuiltFSM: no working node (the FSM is fully rebuilt)")
        others = [n for n in self.frontier if n != node]
        if not others:
            return False
        self.deferred[node] = self.conditioned_count
        self.discovered[node] = []
        self._choose_working(rng, among=others)
        return True

    @property
    def stale(self) -> bool:
        """K conditioned trajectories without a discovery at the working node (Alg. 1, l. 30)."""
        return self.since_discovery >= self.K

    def expand(self, next_states: list[int], rng: np.random.Generator) -> list[str]:
        """The working node is fully discovered: add its children, pick a new working node.

        Returns the names of the new nodes (Algorithm 1, lines 32-34). Siblings carry distinct
        important states (``new_child_states``): a repeat is a ``ValueError``.
        """
        if self.working_node is not None:
            fresh = self.new_child_states(self.working_node, next_states)
            if len(fresh) != len(next_states):
                raise ValueError(
                    f"RebuiltFSM.expand: {self.working_node} would get two children with one "
                    f"important state ({list(next_states)})"
                )
        node = self._take_working()
        new = []
        for s in next_states:
            name = f"n{self._next_id}"
            self._next_id += 1
            self.graph.add_node(name, state=int(s))
            self.graph.add_edge(node, name)
            self.discovered[name] = []
            self.frontier.append(name)
            new.append(name)
        self._choose_working(rng)
        return new

    def close_as_leaf(self, rng: np.random.Generator) -> None:
        """The working node's trajectories succeed at its own state: join it to ``vT``."""
        node = self._take_working()
        if node == V0:
            raise ValueError("RebuiltFSM: v0 cannot be joined to vT")
        self.graph.add_edge(node, VT)
        self._choose_working(rng)

    def close_dead_end(self, rng: np.random.Generator) -> None:
        """Give up on the working node (no children, not accepting); a reopened node keeps the
        children it had and is not listed as a dead end."""
        node = self._take_working()
        if node not in self.reopened:
            self.dead_ends.append(node)
        self._choose_working(rng)

    def _take_working(self) -> str:
        if self.working_node is None:
            raise ValueError("RebuiltFSM: no working node (the FSM is fully rebuilt)")
        node = self.working_node
        self.frontier.remove(node)
        return node

    def _choose_working(self, rng: np.random.Generator, among: list[str] | None = None) -> None:
        self.since_discovery = 0
        self.conditioned_count = 0
        self.since_change = 0
        self.decision = ()
        pool = self.frontier if among is None else among
        if pool:
            self.working_node = pool[int(rng.integers(0, len(pool)))]
            self.conditioned_count = self.deferred.pop(self.working_node, 0)
        else:
            self.working_node = None

    # -- export ----------------------------------------------------------------------------

    def to_json(self) -> dict[str, Any]:
        """Node-link data plus the exploration state (round-trips through ``from_json``)."""
        return {
            "graph": nx.node_link_data(self.graph, edges="edges"),
            "K": self.K,
            "frontier": list(self.frontier),
            "working_node": self.working_node,
            "discovered": {k: list(v) for k, v in self.discovered.items()},
            "since_discovery": self.since_discovery,
            "conditioned_count": self.conditioned_count,
            "since_change": self.since_change,
            "decision": list(self.decision),
            "dead_ends": list(self.dead_ends),
            "reopened": {k: list(v) for k, v in self.reopened.items()},
            "deferred": dict(self.deferred),
            "next_id": self._next_id,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RebuiltFSM:
        out = cls(int(data["K"]))
        out.graph = nx.node_link_graph(data["graph"], directed=True, edges="edges")
        out.frontier = list(data["frontier"])
        out.working_node = data["working_node"]
        out.discovered = {k: [int(x) for x in v] for k, v in data["discovered"].items()}
        out.since_discovery = int(data["since_discovery"])
        out.conditioned_count = int(data["conditioned_count"])
        # Checkpoints written before the "next_states" rule lack these two.
        out.since_change = int(data.get("since_change", out.conditioned_count))
        out.decision = tuple(int(x) for x in data.get("decision", ()))
        out.dead_ends = list(data["dead_ends"])
        out.reopened = {k: [int(x) for x in v] for k, v in data.get("reopened", {}).items()}
        out.deferred = {k: int(v) for k, v in data.get("deferred", {}).items()}
        out._next_id = int(data["next_id"])
        return out

    def to_dot(self) -> str:
        """Graphviz DOT: nodes labelled by their important-state index; frontier dashed,
        the working node red (as in Fig. 5 of the paper)."""
        lines = ["digraph rebuilt {", "  rankdir=LR;"]
        for n, attrs in self.graph.nodes(data=True):
            label = n if "state" not in attrs else f"{n}\\ns{attrs['state']}"
            style = []
            if n in self.frontier:
                style.append("style=dashed")
            if n == self.working_node:
                style.append("color=red")
            if n == VT:
                style.append("shape=doublecircle")
            extra = (", " + ", ".join(style)) if style else ""
            lines.append(f'  "{n}" [label="{label}"{extra}];')
        for u, w in self.graph.edges():
            lines.append(f'  "{u}" -> "{w}";')
        lines.append("}")
        return "\n".join(lines) + "\n"

    def dumps(self) -> str:
        return json.dumps(self.to_json(), sort_keys=True)


def following_symbols(words: Any) -> dict[tuple, set]:
    """Every prefix of ``words`` (a task language) -> the symbols that come next after it, with
    ``None`` where a word ends there."""
    following: dict[tuple, set] = {}
    for word in words:
        word = tuple(word)
        for i in range(len(word) + 1):
            following.setdefault(word[:i], set()).add(word[i] if i < len(word) else None)
    return following


def prefix_shape(words: Any) -> dict[int, list[tuple[int, bool]]]:
    """Depth -> ``(number of distinct next symbols, some word ends here)`` for every prefix of
    that length of ``words`` (a task language): what ``RebuiltFSM.incomplete_nodes`` compares
    the tree with. Renaming the symbols leaves it unchanged."""
    out: dict[int, list[tuple[int, bool]]] = {}
    for prefix, nxt in following_symbols(words).items():
        out.setdefault(len(prefix), []).append((len(nxt - {None}), None in nxt))
    return out


def rebuilt_from_known(
    task_fsm: nx.DiGraph,
    known: dict[str, int],
    rounds_without_discovery: int,
    rng: np.random.Generator,
) -> RebuiltFSM:
    """A rebuilt FSM started from symbols already grounded (for transfer, issue 6).

    The task FSM is unfolded into a tree from ``v0`` for as long as every symbol that may come
    next is in ``known`` (symbol -> important-state index): such nodes are fully discovered and
    get their children; a node whose prefix is a whole word is joined to ``vT``. A node after
    which some unknown symbol may come stays in the frontier (its children are discovered by
    exploration, as in a run from scratch). The working node is drawn from the frontier.
    """
    from gstlo_cli.tl.fsm import language

    following = following_symbols(language(task_fsm, satisfiable_only=True))
    out = RebuiltFSM(rounds_without_discovery)
    out.frontier = []
    stack = [(V0, ())]
    while stack:
        node, prefix = stack.pop()
        nxt = following.get(prefix, set())
        symbols = sorted(s for s in nxt if s is not None)
        if None in nxt and node != V0:
            out.graph.add_edge(node, VT)
        if not symbols:
            continue
        if all(s in known for s in symbols):
            children = []
            for s in symbols:
                name = f"n{out._next_id}"
                out._next_id += 1
                out.graph.add_node(name, state=int(known[s]))
                out.graph.add_edge(node, name)
                children.append(name)
                stack.append((name, (*prefix, s)))
            out.discovered[node] = [known[s] for s in symbols]
            for name in children:
                out.discovered.setdefault(name, [])
        else:
            out.frontier.append(node)
            out.discovered.setdefault(node, [])
    out.frontier.sort(key=lambda n: (n != V0, int(n[1:]) if n != V0 else 0))
    out._choose_working(rng)
    return out
