"""Compiling formulas into FSMs, their languages, and satisfiability (DESIGN.md section 3).

A compiled FSM is a loop-free ``networkx.DiGraph`` with one initial node (graph attribute
``initial``, node ``"v0"``) and one accepting node (``accepting``, ``"vT"``). Every other node
carries ``symbol``: the subgoal whose completion moves a run into that node. An edge u -> w means
"after u's subgoal, w's subgoal may come next".

Compilation is compositional over (entries, exits) fragments: ``;`` joins the exits of each part
to the entries of the next, ``|`` unions, and an n-ary ``&`` builds the lattice of completed
subsets of its operands, with a fresh copy of an operand's fragment for every place it is
embedded (RSG, Luo et al.). The paper's binary ``p & q`` is the two-operand case.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import networkx as nx

from gstlo_cli.tl.syntax import And, Formula, Or, Symbol, Then, _Nary, as_formula, walk

INITIAL = "v0"
ACCEPTING = "vT"

#: Refuse to build FSMs larger than this (an n-ary ``&`` of k operands copies each 2^(k-1) times).
MAX_FSM_NODES = 200_000


class FormulaTooLargeError(ValueError):
    """The FSM of a formula would have more nodes than :data:`MAX_FSM_NODES`."""


def fsm_size(formula: Formula) -> int:
    """Number of subgoal nodes :func:`compile_fsm` would create (exact, without building)."""
    kind = type(formula)
    if kind is Symbol:
        return 1
    assert isinstance(formula, _Nary)
    total = 0
    for part in formula.parts:
        total += 1 if type(part) is Symbol else fsm_size(part)
    return total << (len(formula.parts) - 1) if kind is And else total


def compile_fsm(formula_or_text: Formula | str) -> nx.DiGraph:
    """The FSM of a formula (text or AST). Raises FormulaSyntaxError / FormulaTooLargeError."""
    formula = as_formula(formula_or_text)
    size = fsm_size(formula)
    if size > MAX_FSM_NODES:
        raise FormulaTooLargeError(
            f"the FSM of this formula would have {size} nodes (limit {MAX_FSM_NODES}); "
            "an n-ary '&' of k operands copies each operand 2^(k-1) times"
        )
    # Subgoal nodes are numbered 1..size in creation order (node "v<i>"); edges are collected as
    # index pairs, and the graph's dicts are filled once at the end (see _graph_of).
    symbols: list[str] = []
    edges: list[tuple[int, int]] = []

    def build(node: Formula) -> tuple[list[int], list[int]]:
        # Symbol parts are handled in place (no call): they are half of all nodes.
        kind = type(node)
        if kind is Symbol:
            symbols.append(node.name)
            index = [len(symbols)]
            return index, index
        parts = node.parts
        if kind is Then:
            entries = exits = None
            for part in parts:
                if type(part) is Symbol:
                    symbols.append(part.name)
                    part_entries = part_exits = [len(symbols)]
                else:
                    part_entries, part_exits = build(part)
                if entries is None:
                    entries = part_entries
                else:
                    edges.extend([(u, w) for u in exits for w in part_entries])
                exits = part_exits
            return entries, exits
        if kind is Or:
            entries, exits = [], []
            for part in parts:
                if type(part) is Symbol:
                    symbols.append(part.name)
                    entries.append(len(symbols))
                    exits.append(len(symbols))
                else:
                    part_entries, part_exits = build(part)
                    entries += part_entries
                    exits += part_exits
            return entries, exits
        assert kind is And
        k = len(parts)
        # state_exits[S]: the nodes a run can be in right after completing the subset S
        state_exits: dict[int, list[int]] = {0: []}
        entries = []
        for subset in _subsets_by_size(k):
            sources = state_exits[subset]
            for i in range(k):
                if subset >> i & 1:
                    continue
                part = parts[i]
                if type(part) is Symbol:
                    symbols.append(part.name)
                    part_entries = part_exits = [len(symbols)]
                else:
                    part_entries, part_exits = build(part)
                if subset == 0:
                    entries += part_entries
                else:
                    edges.extend([(u, w) for u in sources for w in part_entries])
                done = subset | 1 << i
                if done in state_exits:
                    state_exits[done] += part_exits
                else:
                    state_exits[done] = list(part_exits)
        return entries, state_exits[2**k - 1]

    entries, exits = build(formula)
    last = len(symbols) + 1
    edges.extend([(0, w) for w in entries])
    edges.extend([(u, last) for u in exits])
    return _graph_of(symbols, edges, str(formula))


@lru_cache(maxsize=64)
def _subsets_by_size(k: int) -> tuple[int, ...]:
    """The proper subsets of k operands (bit masks), smaller subsets first."""
    return tuple(sorted(range(2**k - 1), key=lambda s: (s.bit_count(), s)))


_NAMES = ["v0"]


def _node_names(count: int) -> list[str]:
    """["v0", "v1", ..., "v<count-1>"] (the names are made once and reused)."""
    if len(_NAMES) < count:
        _NAMES.extend(f"v{i}" for i in range(len(_NAMES), count))
    return _NAMES[:count]


def _graph_of(symbols: list[str], edges: list[tuple[int, int]], text: str) -> nx.DiGraph:
    """The DiGraph of nodes v0, v1..vN (with their symbols), vT, and index-pair edges.

    networkx's ``add_nodes_from``/``add_edges_from`` cost more than the whole compilation (about
    2 us per node or edge). This fills the graph's node, successor and predecessor dicts directly,
    the way the DiGraph data descriptors allow (``_succ``/``_adj`` and ``_pred`` are set
    together and share each edge's data dict); the node and edge order is the insertion order
    that ``add_*_from`` would give.
    """
    names = _node_names(len(symbols) + 1)
    names.append(ACCEPTING)
    node = {INITIAL: {}}
    for name, symbol in zip(names[1:-1], symbols, strict=True):
        node[name] = {"symbol": symbol}
    node[ACCEPTING] = {}
    succ = {name: {} for name in names}
    pred = {name: {} for name in names}
    for u, w in edges:
        data = {}
        source, target = names[u], names[w]
        succ[source][target] = data
        pred[target][source] = data
    graph = nx.DiGraph(initial=INITIAL, accepting=ACCEPTING, formula=text)
    graph._node = node
    graph._adj = succ  # also sets graph._succ
    graph._pred = pred
    return graph


def symbols_of(formula_or_fsm: Formula | str | nx.DiGraph) -> tuple[str, ...]:
    """The sorted symbols used by a formula or an FSM."""
    if isinstance(formula_or_fsm, nx.DiGraph):
        found = {d["symbol"] for _, d in formula_or_fsm.nodes(data=True) if "symbol" in d}
    else:
        formula = as_formula(formula_or_fsm)
        found = {n.name for n in walk(formula) if isinstance(n, Symbol)}
    return tuple(sorted(found))


def initial_node(fsm: nx.DiGraph) -> str:
    return fsm.graph.get("initial", INITIAL)


def accepting_node(fsm: nx.DiGraph) -> str:
    return fsm.graph.get("accepting", ACCEPTING)


def language(
    fsm: nx.DiGraph,
    *,
    label: str = "symbol",
    satisfiable_only: bool = False,
    limit: int | None = None,
) -> set[tuple]:
    """The set of label sequences along paths from the initial to the accepting node.

    ``label`` names the node attribute to read (``symbol`` for compiled FSMs; a rebuilt FSM may
    use another). With ``satisfiable_only``, words that repeat a label twice in a row are left
    out: no trace can complete them (see :func:`satisfiability`). ``limit`` bounds the number of
    words; past it a ValueError says so.
    """
    start, end = initial_node(fsm), accepting_node(fsm)
    order = list(nx.topological_sort(fsm))
    words: dict[str, set[tuple]] = {end: {()}}
    for node in reversed(order):
        if node == end:
            continue
        here = fsm.nodes[node].get(label)
        acc: set[tuple] = set()
        for succ in fsm.successors(node):
            for word in words.get(succ, ()):
                if satisfiable_only and here is not None and word and word[0] == here:
                    continue
                acc.add(word if here is None else (here, *word))
                if limit is not None and len(acc) > limit:
                    raise ValueError(f"the FSM's language has more than {limit} words")
        words[node] = acc
    return words.get(start, set())


@dataclass(frozen=True)
class Satisfiability:
    """Whether any trace can complete an FSM's task, and which parts can never be completed.

    A word g_1..g_k of the FSM is satisfiable iff no two neighbours are equal: the boundary state
    that completes g_i must hold g_i and must not hold g_(i+1) (paper Section III-B).
    """

    satisfiable: bool
    dead_edges: tuple[tuple[str, str, str], ...]
    """(u, w, symbol): edges that repeat ``symbol`` and so can never be taken."""
    dead_nodes: tuple[str, ...]
    """Subgoal nodes that lie on no satisfiable path from v0 to vT."""

    def reasons(self) -> list[str]:
        out = []
        for sym in sorted({s for _, _, s in self.dead_edges}):
            out.append(
                f"'{sym};{sym}' can never be satisfied: the state that completes the first "
                f"{sym} still holds {sym}, so the next {sym} cannot start there"
            )
        if not self.satisfiable:
            out.append("no trace can complete this task: every branch needs such a repeat")
        elif self.dead_nodes:
            out.append(
                f"{len(self.dead_nodes)} of the FSM's nodes lie only on branches that can never "
                "be completed"
            )
        return out


def satisfiability(fsm: nx.DiGraph) -> Satisfiability:
    """Detect unsatisfiable formulas and dead branches (DESIGN.md section 2)."""
    dead = tuple(
        (u, w, fsm.nodes[w]["symbol"])
        for u, w in fsm.edges
        if "symbol" in fsm.nodes[u]
        and "symbol" in fsm.nodes[w]
        and fsm.nodes[u]["symbol"] == fsm.nodes[w]["symbol"]
    )
    live = fsm.copy()
    live.remove_edges_from((u, w) for u, w, _ in dead)
    start, end = initial_node(fsm), accepting_node(fsm)
    forward = nx.descendants(live, start) | {start}
    backward = nx.ancestors(live, end) | {end}
    alive = forward & backward
    dead_nodes = tuple(n for n in fsm.nodes if "symbol" in fsm.nodes[n] and n not in alive)
    return Satisfiability(end in forward, dead, dead_nodes)
