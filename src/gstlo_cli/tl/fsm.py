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
    if isinstance(formula, Symbol):
        return 1
    assert isinstance(formula, _Nary)
    sizes = [fsm_size(p) for p in formula.parts]
    if isinstance(formula, And):
        return sum(sizes) * 2 ** (len(sizes) - 1)
    return sum(sizes)


def compile_fsm(formula_or_text: Formula | str) -> nx.DiGraph:
    """The FSM of a formula (text or AST). Raises FormulaSyntaxError / FormulaTooLargeError."""
    formula = as_formula(formula_or_text)
    size = fsm_size(formula)
    if size > MAX_FSM_NODES:
        raise FormulaTooLargeError(
            f"the FSM of this formula would have {size} nodes (limit {MAX_FSM_NODES}); "
            "an n-ary '&' of k operands copies each operand 2^(k-1) times"
        )
    # Nodes and edges are collected in lists and handed to networkx once: adding them one at a
    # time costs more than the whole compilation.
    nodes: list[tuple[str, dict]] = [(INITIAL, {})]
    edges: list[tuple[str, str]] = []
    counter = iter(range(1, size + 1))

    def connect(sources: list[str], targets: list[str]) -> None:
        edges.extend((u, w) for u in sources for w in targets)

    def build(node: Formula) -> tuple[list[str], list[str]]:
        if isinstance(node, Symbol):
            name = f"v{next(counter)}"
            nodes.append((name, {"symbol": node.name}))
            return [name], [name]
        if isinstance(node, Then):
            entries, exits = build(node.parts[0])
            for part in node.parts[1:]:
                part_entries, part_exits = build(part)
                connect(exits, part_entries)
                exits = part_exits
            return entries, exits
        if isinstance(node, Or):
            entries, exits = [], []
            for part in node.parts:
                part_entries, part_exits = build(part)
                entries += part_entries
                exits += part_exits
            return entries, exits
        assert isinstance(node, And)
        k = len(node.parts)
        # state_exits[S]: the nodes a run can be in right after completing the subset S
        state_exits: dict[int, list[str]] = {0: []}
        entries = []
        for subset in sorted(range(2**k - 1), key=lambda s: (s.bit_count(), s)):
            for i in range(k):
                if subset >> i & 1:
                    continue
                part_entries, part_exits = build(node.parts[i])
                if subset == 0:
                    entries += part_entries
                else:
                    connect(state_exits[subset], part_entries)
                state_exits.setdefault(subset | 1 << i, []).extend(part_exits)
        return entries, state_exits[2**k - 1]

    entries, exits = build(formula)
    connect([INITIAL], entries)
    nodes.append((ACCEPTING, {}))
    connect(exits, [ACCEPTING])
    graph = nx.DiGraph(initial=INITIAL, accepting=ACCEPTING, formula=str(formula))
    graph.add_nodes_from(nodes)
    graph.add_edges_from(edges)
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
