"""Matching rebuilt FSMs to task FSMs: which important state is which symbol (DESIGN.md 6).

A rebuilt FSM (Section IV-B) is a tree grown from ``v0`` whose nodes carry ``state``, an index
into the shared ordered set of important states ``S_I``. A *labeling* is a one-to-one map
``state -> symbol``. It fits when, read through it, every rebuilt FSM tells the same story as its
task's FSM (the paper's "structurally the same", Fig. 5), judged on languages, not graphs (the
rebuilt FSM is a tree, the compiled one may share nodes):

- every path v0 -> node, read as symbols, is a prefix of a word of the task language;
- every path joined to ``vT`` is a whole word;
- every node that is fully discovered (expanded, out of the frontier) has as children exactly
  the symbols that may come next after its prefix (and is joined to ``vT`` iff its prefix is a
  whole word). With ``exact_children=False`` children need only be a subset: a weaker reading
  used when no labeling fits exactly, and reported as such;
- when a rebuilt FSM is complete (empty frontier), its language equals the task language (in
  the weaker reading: is contained in it; leaves already have to be whole words).

Task languages are taken without their unsatisfiable words (a symbol twice in a row): no trace
can ever show them, so exploration can never rebuild them.

With several tasks, the important states are shared and one labeling must fit all of them: the
constraints are intersected, which is how ambiguity such as ``l;(w|g)`` (w and g cannot be told
apart) goes away. Every fitting labeling is returned; nothing is guessed.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import networkx as nx

from gstlo_cli.tl.fsm import accepting_node, initial_node, language, symbols_of

END = None  # the "next symbol" that stands for reaching vT

#: Stop the search after this many fitting labelings (reported as truncated).
MAX_LABELINGS = 10_000


@dataclass(frozen=True)
class _Node:
    path: tuple[int, ...]  # important states along v0 -> node (the node's own last)
    children: tuple[int, ...]  # important states of its children
    accepting: bool  # joined to vT
    expanded: bool  # fully discovered: out of the frontier


@dataclass(frozen=True)
class _Task:
    words: frozenset[tuple[str, ...]]
    prefixes: frozenset[tuple[str, ...]]
    following: Mapping[tuple[str, ...], frozenset]  # prefix -> next symbols (END for a word)


def _task_view(fsm: nx.DiGraph) -> _Task:
    words = frozenset(language(fsm, satisfiable_only=True))
    following: dict[tuple[str, ...], set] = {}
    for word in words:
        for i in range(len(word) + 1):
            following.setdefault(word[:i], set()).add(word[i] if i < len(word) else END)
    return _Task(words, frozenset(following), {k: frozenset(v) for k, v in following.items()})


def _tree_view(graph: nx.DiGraph, frontier: Collection[str]) -> list[_Node]:
    start, end = initial_node(graph), accepting_node(graph)
    frontier = set(frontier) | {n for n, d in graph.nodes(data=True) if d.get("frontier")}
    out = []
    paths = {start: ()}
    for node in nx.topological_sort(graph):
        if node == end:
            continue
        if node != start:
            parents = [p for p in graph.predecessors(node) if p in paths]
            if not parents:
                continue
            paths[node] = (*paths[parents[0]], int(graph.nodes[node]["state"]))
        succ = [s for s in graph.successors(node) if s != end]
        out.append(
            _Node(
                path=paths[node],
                children=tuple(int(graph.nodes[s]["state"]) for s in succ),
                accepting=graph.has_edge(node, end),
                expanded=node not in frontier,
            )
        )
    return out


@dataclass
class Matching:
    """Every labeling under which the rebuilt FSMs fit the task FSMs."""

    symbols: tuple[str, ...]
    """All symbols of the tasks."""
    states: tuple[int, ...]
    """Important-state indices used by the rebuilt FSMs, in order of first appearance."""
    labelings: list[dict[int, str]]
    complete: bool
    """Every rebuilt FSM has an empty frontier."""
    exact: bool = True
    """False when only the weaker reading (children a subset of what may come next) fits."""
    truncated: bool = False
    scores: list[float] = field(default_factory=list)
    """Agreement with the stored trajectories per labeling (see ``rank``), when known."""

    @property
    def fits(self) -> bool:
        return bool(self.labelings)

    def candidates(self) -> dict[str, list[int]]:
        """symbol -> the important states some fitting labeling gives it (sorted)."""
        out: dict[str, set[int]] = {s: set() for s in self.symbols}
        for labeling in self.labelings:
            for state, symbol in labeling.items():
                out[symbol].add(state)
        return {s: sorted(v) for s, v in out.items()}

    def named(self) -> dict[str, int]:
        """Symbols that every fitting labeling gives the same important state."""
        if not self.labelings:
            return {}
        out = {}
        for symbol, states in self.candidates().items():
            if len(states) == 1 and all(symbol in lab.values() for lab in self.labelings):
                out[symbol] = states[0]
        return out

    @property
    def unambiguous(self) -> bool:
        """Exactly one labeling fits and it names every symbol."""
        return len(self.labelings) == 1 and set(self.labelings[0].values()) == set(self.symbols)

    def best(self) -> dict[int, str] | None:
        """The labeling with the highest trajectory agreement (the first when tied or unscored)."""
        if not self.labelings:
            return None
        if not self.scores:
            return self.labelings[0]
        best = max(range(len(self.labelings)), key=lambda i: (self.scores[i], -i))
        return self.labelings[best]


def match(
    rebuilt: Sequence[tuple[nx.DiGraph, Collection[str]]],
    tasks: Sequence[nx.DiGraph],
    *,
    exact_children: bool | None = None,
    max_labelings: int = MAX_LABELINGS,
) -> Matching:
    """All labelings under which ``rebuilt[i]`` (graph, frontier) fits ``tasks[i]``.

    ``exact_children=None`` tries the exact reading first and falls back to the weaker one when
    nothing fits (``Matching.exact`` tells which).
    """
    if len(rebuilt) != len(tasks):
        raise ValueError(f"{len(rebuilt)} rebuilt FSMs for {len(tasks)} tasks")
    if exact_children is None:
        result = match(rebuilt, tasks, exact_children=True, max_labelings=max_labelings)
        if result.fits:
            return result
        return match(rebuilt, tasks, exact_children=False, max_labelings=max_labelings)

    views = [_task_view(t) for t in tasks]
    trees = [_tree_view(g, f) for g, f in rebuilt]
    complete = all(
        not (set(f) | {n for n, d in g.nodes(data=True) if d.get("frontier")}) for g, f in rebuilt
    )
    symbols = tuple(sorted(set().union(*(symbols_of(t) for t in tasks))))
    states: list[int] = []
    for tree in trees:
        for node in tree:
            for s in (*node.path, *node.children):
                if s not in states:
                    states.append(s)

    def ok(assign: dict[int, str], final: bool) -> bool:
        for task, tree, (graph, frontier) in zip(views, trees, rebuilt, strict=True):
            for node in tree:
                if not all(s in assign for s in node.path):
                    continue
                prefix = tuple(assign[s] for s in node.path)
                if prefix not in task.prefixes:
                    return False
                if node.accepting and prefix not in task.words:
                    return False
                if node.expanded and all(s in assign for s in node.children):
                    after = {assign[s] for s in node.children}
                    if node.accepting:
                        after.add(END)
                    allowed = task.following[prefix]
                    if exact_children and after != allowed:
                        return False
                    if not after <= allowed:
                        return False
            if (
                final
                and not frontier
                and not any(d.get("frontier") for _, d in graph.nodes(data=True))
            ):
                rebuilt_words = {
                    tuple(assign[s] for s in node.path) for node in tree if node.accepting
                }
                if exact_children and rebuilt_words != set(task.words):
                    return False
        return True

    found: list[dict[int, str]] = []
    truncated = False

    def search(i: int, assign: dict[int, str], used: set[str]) -> None:
        nonlocal truncated
        if truncated:
            return
        if i == len(states):
            if ok(assign, final=True):
                found.append(dict(assign))
                if len(found) >= max_labelings:
                    truncated = True
            return
        for symbol in symbols:
            if symbol in used:
                continue
            assign[states[i]] = symbol
            if ok(assign, final=False):
                used.add(symbol)
                search(i + 1, assign, used)
                used.discard(symbol)
            del assign[states[i]]

    search(0, {}, set())
    return Matching(
        symbols=symbols,
        states=tuple(states),
        labelings=found,
        complete=complete,
        exact=bool(exact_children),
        truncated=truncated,
    )


def trajectory_agreement(
    labeling: Mapping[int, str],
    formula_fsm: nx.DiGraph,
    trajectories: Iterable[tuple[Sequence[Iterable[int]], bool]],
) -> float:
    """Fraction of stored trajectories whose success bit the labeling explains (DESIGN.md 6).

    Each trajectory is (important states that hold at each step, success bit). Its states are
    read through ``labeling`` and run through the task monitor: a success must complete exactly
    at its last state, a failure must not complete. The true labeling agrees on every trajectory
    of a deterministic environment.
    """
    from gstlo_cli.tl.monitor import Monitor

    total = agree = 0
    for states_per_step, success in trajectories:
        monitor = Monitor(formula_fsm)
        completed_at = None
        for t, states in enumerate(states_per_step, start=1):
            labels = [labeling[s] for s in states if s in labeling]
            if t == 1:
                monitor.reset(labels)
            elif monitor.step(labels):
                completed_at = t
                break
        n = len(states_per_step)
        total += 1
        agree += (completed_at == n) if success else (completed_at is None)
    return agree / total if total else 1.0


def rank(
    matching: Matching,
    task_fsms: Sequence[nx.DiGraph],
    trajectories_per_task: Sequence[Sequence[tuple[Sequence[Iterable[int]], bool]]],
) -> Matching:
    """Score every fitting labeling by its mean agreement with the stored trajectories."""
    scores = []
    for labeling in matching.labelings:
        parts = [
            trajectory_agreement(labeling, fsm, trajs)
            for fsm, trajs in zip(task_fsms, trajectories_per_task, strict=True)
            if trajs
        ]
        scores.append(sum(parts) / len(parts) if parts else 1.0)
    matching.scores = scores
    return matching


def naming_accuracy(matching: Matching, truth: Mapping[int, Collection[str]]) -> float:
    """Expected fraction of symbols named correctly over all fitting labelings (DESIGN.md 7).

    ``truth[state]`` holds the symbols true in that important state (from the evaluator).
    A symbol with no state in a labeling counts as wrong; no fitting labeling scores 0.
    """
    if not matching.labelings or not matching.symbols:
        return 0.0
    total = 0.0
    for labeling in matching.labelings:
        right = sum(1 for s, g in labeling.items() if g in truth.get(s, ()))
        total += right / len(matching.symbols)
    return total / len(matching.labelings)


def grounding_accuracy(symbols: Sequence[str], important_truth: Iterable[Collection[str]]) -> float:
    """Fraction of symbols that some discovered important state truly is (paper Section V-B).

    ``important_truth`` gives, per important state, the symbols true in it (evaluator side).
    This counts discovery; :func:`naming_accuracy` counts naming.
    """
    if not symbols:
        return 0.0
    found = set().union(*map(set, important_truth)) if important_truth else set()
    return sum(1 for s in symbols if s in found) / len(symbols)


def node_correspondence(
    rebuilt: nx.DiGraph, task_fsm: nx.DiGraph, labeling: Mapping[int, str]
) -> dict[str, list[str]]:
    """rebuilt node -> the task FSM nodes a run is in after the same symbols (for people)."""
    start = initial_node(task_fsm)
    out: dict[str, list[str]] = {}
    current = {initial_node(rebuilt): {start}}
    for node in nx.topological_sort(rebuilt):
        if node not in current:
            continue
        here = current[node]
        out[node] = sorted(here - {start}) if node != initial_node(rebuilt) else [start]
        for child in rebuilt.successors(node):
            if child == accepting_node(rebuilt):
                continue
            symbol = labeling.get(int(rebuilt.nodes[child]["state"]))
            nxt = {
                w
                for u in here
                for w in task_fsm.successors(u)
                if symbol is not None and task_fsm.nodes[w].get("symbol") == symbol
            }
            current[child] = nxt
    return out
