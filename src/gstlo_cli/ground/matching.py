"""Matching rebuilt FSMs to task FSMs: which important state is which symbol (DESIGN.md 6).

A rebuilt FSM (Section IV-B) is a tree grown from ``v0`` whose nodes carry ``state``, an index
into the shared ordered set of important states ``S_I``. A *labeling* is a one-to-one map
``state -> symbol``. It fits when, read through it, every rebuilt FSM tells the same story as its
task's FSM (the paper's "structurally the same", Fig. 5), judged on languages, not graphs (the
rebuilt FSM is a tree, the compiled one may share nodes):

- every path v0 -> node, read as symbols, is a node of the task's tree of *observable
  completions* (see ``_Task``): the task language's words, and the completions through another
  branch that exploration also records (in ``(a;b)|c``, a run that met ``a`` first may complete
  on ``c``, so the node of ``a`` may have the children ``b`` and ``c``);
- every path joined to ``vT`` is a word that completes the task exactly at its end;
- every node that is fully discovered (expanded, out of the frontier) has children that may
  come next after its path, and (exact reading) at least the symbols the task language has next
  there (and is joined to ``vT`` iff its path completes the task). With
  ``exact_children=False`` only the upper bound is asked: a weaker reading used when no
  labeling fits exactly, and reported as such. Checked at every node, the exact reading makes a
  complete rebuilt FSM (empty frontier) hold every word of the task language.

Task languages are taken without their unsatisfiable words (a symbol twice in a row): no trace
can ever show them, so exploration can never rebuild them.

With several tasks, the important states are shared and one labeling must fit all of them: the
constraints are intersected, which is how ambiguity such as ``l;(w|g)`` (w and g cannot be told
apart) goes away. Every fitting labeling is returned; nothing is guessed.
"""

from __future__ import annotations

import dataclasses
import weakref
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import networkx as nx

from gstlo_cli.tl.fsm import accepting_node, initial_node, language, symbols_of

END = None  # the "next symbol" that stands for reaching vT

#: Stop the search after this many fitting labelings (reported as truncated).
MAX_LABELINGS = 10_000

#: Sets of important states ``match(erase=True)`` tries to read as no symbol, at most.
MAX_ERASURES = 2_000

#: Words ``_Task._extends`` may try for one symbol after one prefix before it takes the
#: symbol as observable there (reported as ``Matching.approximate``).
EXTENDS_BUDGET = 500


@dataclass(frozen=True)
class _Node:
    path: tuple[int, ...]  # important states along v0 -> node (the node's own last)
    children: tuple[int, ...]  # important states of its children
    accepting: bool  # joined to vT
    expanded: bool  # fully discovered: out of the frontier


class _Task:
    """What a rebuilt FSM may show of one task: the tree of *observable completions*.

    Exploration records, after each node's path, the first important states that successful
    runs meet, until the task completes. Besides the words of the task language, that includes
    completions through another branch after a subgoal that did not help: in ``(a;b)|c`` a run
    that met ``a`` first may still complete on ``c``, so the node of ``a`` has children ``b``
    and ``c``. Precisely, ``x`` may follow a path ``P`` (not yet complete) when some completion
    ``P x v`` needs every one of its letters after ``P``: removing any of them from ``x v``
    leaves a word that never completes; and every symbol that comes next in a task word may
    follow too (the exact reading below asks for those). Words are sequences of one-symbol
    states (what a rebuilt path means), run through the task's monitor.

    The exact reading asks each fully discovered node for at least the task language's next
    symbols (where its path is a prefix of a task word) and at most the observable ones; the
    weaker reading only for at most the observable ones.

    Deciding "``x`` may follow ``P``" is a search over continuations that can grow
    exponentially when ``x`` may *not* follow (every progressing word of a 7-symbol ``&`` task
    is tried); a 9 x 9 run of ``c&((e;d)|(a;g))&(b;f)`` spent over 16 minutes in one
    evaluation. After ``EXTENDS_BUDGET`` words for one ``(P, x)`` the search stops and takes
    ``x`` as observable after ``P``: the upper bound on a node's children becomes looser (more
    labelings may fit, never fewer), and ``budget_hit`` says so (``Matching.approximate``).
    """

    def __init__(self, fsm: nx.DiGraph) -> None:
        self.symbols = symbols_of(fsm)
        start, self._end = initial_node(fsm), accepting_node(fsm)
        self._symbol = {n: d.get("symbol") for n, d in fsm.nodes(data=True)}
        self._succ = {n: tuple(fsm.successors(n)) for n in fsm}
        self._start = frozenset(self._succ[start])
        minimal: dict[tuple[str, ...], set] = {}
        for word in language(fsm, satisfiable_only=True):
            for i in range(len(word) + 1):
                minimal.setdefault(word[:i], set()).add(word[i] if i < len(word) else END)
        self.minimal_following = {k: frozenset(v) for k, v in minimal.items()}
        self._runs: dict[tuple[str, ...], tuple[frozenset, int | None]] = {(): (self._start, None)}
        self._following: dict[tuple[str, ...], frozenset] = {}
        self._member: dict[tuple[str, ...], bool] = {(): True}
        self._left = EXTENDS_BUDGET
        self.budget_hit = False
        """Some ``following`` answer was taken as observable when its search ran out."""

    # -- the word-level monitor (one-symbol states; empty states between them change nothing)

    def _step(self, armed: frozenset, x: str) -> tuple[frozenset, bool]:
        reached = [w for w in armed if self._symbol[w] == x]
        if not reached:
            return armed, False
        pred = {p for w in reached for p in self._succ[w]}
        done = self._end in pred
        return armed | {p for p in pred if self._symbol[p] != x}, done

    def run(self, word: tuple[str, ...]) -> tuple[frozenset, int | None]:
        """(armed nodes after ``word``, 1-based letter at which it first completes or None)."""
        got = self._runs.get(word)
        if got is None:
            armed, done_at = self.run(word[:-1])
            if done_at is None:
                armed, done = self._step(armed, word[-1])
                done_at = len(word) if done else None
            got = (armed, done_at)
            if len(self._runs) < 200_000:
                self._runs[word] = got
        return got

    def _completes(self, word: tuple[str, ...]) -> bool:
        armed = self._start
        for x in word:
            armed, done = self._step(armed, x)
            if done:
                return True
        return False

    def _needed(self, prefix: tuple[str, ...], rest: tuple[str, ...]) -> bool:
        """Every letter of ``rest`` is needed for ``prefix + rest`` to complete."""
        return not any(self._completes(prefix + rest[:i] + rest[i + 1 :]) for i in range(len(rest)))

    def _extends(self, prefix: tuple[str, ...], rest: tuple[str, ...]) -> bool:
        """Some completion ``prefix + rest + v`` needs every letter after ``prefix`` (or the
        search for it ran out of ``EXTENDS_BUDGET``: see the class docstring)."""
        self._left -= 1
        if self._left < 0:
            self.budget_hit = True
            return True
        word = prefix + rest
        armed, done_at = self.run(word)
        if done_at is not None:
            return done_at == len(word) and self._needed(prefix, rest)
        for y in self.symbols:
            if y == word[-1]:
                continue
            after, done = self._step(armed, y)
            if (done or after != armed) and self._extends(prefix, (*rest, y)):
                return True
        return False

    # -- what the matching asks

    def following(self, prefix: tuple[str, ...]) -> frozenset:
        """The symbols that may come next after ``prefix`` (``END`` when it completes)."""
        got = self._following.get(prefix)
        if got is None:
            armed, done_at = self.run(prefix)
            if done_at is not None:
                got = frozenset([END]) if done_at == len(prefix) else frozenset()
            else:
                nxt = set()
                for x in self.symbols:
                    if prefix and x == prefix[-1]:
                        continue
                    if x in self.minimal_following.get(prefix, ()):
                        # x is next in a task word: the exact reading asks for it there, so
                        # it may follow whatever the search below would say
                        nxt.add(x)
                        continue
                    after, done = self._step(armed, x)
                    self._left = EXTENDS_BUDGET
                    if (done or after != armed) and self._extends(prefix, (x,)):
                        nxt.add(x)
                got = frozenset(nxt)
            self._following[prefix] = got
        return got

    def is_prefix(self, path: tuple[str, ...]) -> bool:
        """``path`` is a node of the tree of observable completions."""
        got = self._member.get(path)
        if got is None:
            got = self.is_prefix(path[:-1]) and path[-1] in self.following(path[:-1])
            self._member[path] = got
        return got

    def is_word(self, path: tuple[str, ...]) -> bool:
        return self.is_prefix(path) and self.run(path)[1] == len(path)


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
    approximate: bool = False
    """Some "may follow" answer was taken as true when its search ran out (``_Task``)."""
    scores: list[float] = field(default_factory=list)
    """Agreement with the stored trajectories per labeling (see ``rank``), when known."""
    erased: int = 0
    """Important states each labeling reads as no symbol (``match(erase=True)``): 0 when some
    one-to-one map of every state fits. A state left out of a labeling is named nothing."""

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
    erase: bool = True,
    max_erasures: int = MAX_ERASURES,
) -> Matching:
    """All labelings under which ``rebuilt[i]`` (graph, frontier) fits ``tasks[i]``.

    ``exact_children=None`` tries the exact reading first and falls back to the weaker one when
    nothing fits (``Matching.exact`` tells which).

    ``erase`` (see ``Matching.erased``): when no labeling fits, the fewest important states are
    read as *no symbol* (the cells next to a letter that discovery also took), each rebuilt FSM
    is read without them (``erase_states``), and the labelings that fit then are returned. At
    most ``max_erasures`` sets of states are tried (``Matching.truncated`` when the search
    stopped there).
    """
    if len(rebuilt) != len(tasks):
        raise ValueError(f"{len(rebuilt)} rebuilt FSMs for {len(tasks)} tasks")
    if erase:
        result = match(
            rebuilt, tasks, exact_children=exact_children, max_labelings=max_labelings, erase=False
        )
        if result.fits:
            return result
        return _match_erasing(rebuilt, tasks, result, exact_children, max_labelings, max_erasures)
    if exact_children is None:
        result = match(
            rebuilt, tasks, exact_children=True, max_labelings=max_labelings, erase=False
        )
        if result.fits:
            return result
        return match(rebuilt, tasks, exact_children=False, max_labelings=max_labelings, erase=False)

    views = [_task_of(t) for t in tasks]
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

    # Each node is checked once, as soon as the states it reads are all assigned: its path
    # (is it a prefix, a word when joined to vT) and, when expanded, its path and children.
    # States are assigned in the order of ``states``, so the checks of a node fall at the
    # position of the last of its states; a partial labeling that passed the checks before
    # stays valid, and the search only runs the checks of the state it has just assigned.
    order = {s: i + 1 for i, s in enumerate(states)}
    checks: list[list[tuple[_Task, _Node, bool]]] = [[] for _ in range(len(states) + 1)]
    for task, tree in zip(views, trees, strict=True):
        for node in tree:
            checks[max((order[s] for s in node.path), default=0)].append((task, node, False))
            if node.expanded:
                reads = (*node.path, *node.children)
                checks[max((order[s] for s in reads), default=0)].append((task, node, True))

    def ok(position: int, assign: dict[int, str]) -> bool:
        for task, node, children in checks[position]:
            prefix = tuple(assign[s] for s in node.path)
            if not children:
                if not task.is_prefix(prefix):
                    return False
                if node.accepting and not task.is_word(prefix):
                    return False
                continue
            after = {assign[s] for s in node.children}
            if node.accepting:
                after.add(END)
            if not after <= task.following(prefix):
                return False
            # Exact: at least what the task language has next, and something at all.
            # With every node checked so, a complete tree holds every task word.
            if exact_children and (
                not after or not task.minimal_following.get(prefix, frozenset()) <= after
            ):
                return False
        return True

    found: list[dict[int, str]] = []
    truncated = False

    def search(i: int, assign: dict[int, str], used: set[str]) -> None:
        nonlocal truncated
        if truncated:
            return
        if i == len(states):
            found.append(dict(assign))
            if len(found) >= max_labelings:
                truncated = True
            return
        for symbol in symbols:
            if symbol in used:
                continue
            assign[states[i]] = symbol
            if ok(i + 1, assign):
                used.add(symbol)
                search(i + 1, assign, used)
                used.discard(symbol)
            del assign[states[i]]

    # A labeling is one-to-one and names every state: more states than symbols fit none.
    if len(states) <= len(symbols) and ok(0, {}):
        search(0, {}, set())
    return Matching(
        symbols=symbols,
        states=tuple(states),
        labelings=found,
        complete=complete,
        exact=bool(exact_children),
        truncated=truncated,
        approximate=any(v.budget_hit for v in views),
    )


def erase_states(
    graph: nx.DiGraph, frontier: Collection[str], erased: Collection[int]
) -> tuple[nx.DiGraph, list[str]]:
    """The rebuilt FSM read with the important states ``erased`` taken as no symbol.

    A node whose state is erased is contracted into its parent: its children become the
    parent's, its edge to ``vT`` the parent's, and a parent that gains the children of a node
    still in the frontier goes back to the frontier (its children are not all known). Siblings
    that then carry the same state are merged (children joined; in the frontier if either is).
    """
    start, end = initial_node(graph), accepting_node(graph)
    erased = set(erased)
    open_nodes = set(frontier) | {n for n, d in graph.nodes(data=True) if d.get("frontier")}
    out = nx.DiGraph(**graph.graph)
    out.add_node(start, **{k: v for k, v in graph.nodes[start].items() if k != "frontier"})
    out.add_node(end, **{k: v for k, v in graph.nodes[end].items() if k != "frontier"})
    new_frontier: set[str] = set()

    def visit(node: str, into: str) -> None:
        # Fold the children of ``node`` (erased, or kept as ``into``) into ``into``.
        if node in open_nodes:
            new_frontier.add(into)
        for child in graph.successors(node):
            if child == end:
                out.add_edge(into, end)
                continue
            state = int(graph.nodes[child]["state"])
            if state in erased:
                visit(child, into)
                continue
            same = [c for c in out.successors(into) if c != end and out.nodes[c]["state"] == state]
            if same:
                target = same[0]
            else:
                target = child
                out.add_node(child, state=state)
                out.add_edge(into, child)
            visit(child, target)

    visit(start, start)
    return out, sorted(new_frontier)


def _match_erasing(
    rebuilt: Sequence[tuple[nx.DiGraph, Collection[str]]],
    tasks: Sequence[nx.DiGraph],
    unerased: Matching,
    exact_children: bool | None,
    max_labelings: int,
    max_erasures: int,
) -> Matching:
    """``match(erase=True)`` when nothing fits as it is: the fewest states read as no symbol.

    Sets of ``k`` states are tried for ``k = 1, 2, ...`` (at least as many as there are states
    beyond the symbols); the first ``k`` at which some labeling fits gives every labeling that
    fits with some ``k``-set erased (the exact reading first, as ``match``).

    The search stops early where the answer can no longer change: once more than
    ``max_labelings`` fit under the exact reading, and, once more than that many fit under the
    weaker one only, the sets left are tried under the exact reading alone (one exact fit would
    replace every weaker one). When ``max_erasures`` sets have been tried, the labelings found
    at that ``k`` so far are returned, marked ``truncated``; with none, nothing fits.
    """
    import itertools

    states, symbols = unerased.states, unerased.symbols
    readings = (True, False) if exact_children is None else (exact_children,)
    tried = 0
    for k in range(max(1, len(states) - len(symbols)), len(states)):
        found: dict[bool, list[dict[int, str]]] = {True: [], False: []}
        approximate = stopped = False
        for erased in itertools.combinations(states, k):
            if tried >= max_erasures:
                stopped = True
                break
            tried += 1
            views = [erase_states(g, f, erased) for g, f in rebuilt]
            for reading in readings:
                if not reading and found[True]:
                    break  # an exact fit is known: weaker ones would be dropped
                if not reading and len(found[False]) > max_labelings:
                    break  # enough weaker fits: only an exact one could change the answer
                got = match(
                    views,
                    tasks,
                    exact_children=reading,
                    max_labelings=max_labelings,
                    erase=False,
                )
                approximate |= got.approximate
                found[reading] += got.labelings
                if got.fits:
                    break
            if len(found[readings[0]]) > max_labelings:
                break  # the first reading's answer is full: nothing later can change it
        if found[True] or found[False]:
            exact = bool(found[True])
            labelings = found[exact]
            return Matching(
                symbols=symbols,
                states=states,
                labelings=labelings[:max_labelings],
                complete=unerased.complete,
                exact=exact,
                truncated=stopped or len(labelings) > max_labelings,
                approximate=approximate,
                erased=k,
            )
        if stopped:
            return dataclasses.replace(unerased, truncated=True)
    return unerased


_TASKS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _task_of(fsm: nx.DiGraph) -> _Task:
    """The ``_Task`` of a task FSM, kept while the FSM lives: its lazily grown tree and caches
    serve every later matching against the same FSM (a run matches at every metrics step).
    Task FSMs are not changed after compiling; a changed graph would need a new one."""
    view = _TASKS.get(fsm)
    if view is None:
        view = _TASKS[fsm] = _Task(fsm)
    return view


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
    return _CompiledRuns(list(trajectories)).agreement(labeling, formula_fsm)


class _CompiledRuns:
    """Stored trajectories in the form the monitor needs, for many labelings at once.

    The monitor (``tl.monitor``) does nothing at a state with no labels, and a state with the
    labels of the step before (not the first step, which only ``reset`` reads) changes nothing
    either. So a trajectory is kept as its first step's states, then only the steps whose
    states differ from the last kept ones, with their times; every labeling is then run over
    all trajectories at once with ``BatchMonitor``. A labeling costs a few dozen batched steps
    instead of a Python loop over every step of every trajectory (``rank`` scores thousands of
    labelings when matching erases states).
    """

    def __init__(self, trajectories: Sequence[tuple[Sequence[Iterable[int]], bool]]) -> None:
        import numpy as np

        firsts, events, times = [], [], []
        self.n_steps = np.array([len(s) for s, _ in trajectories], dtype=np.int64)
        self.success = np.array([bool(ok) for _, ok in trajectories], dtype=bool)
        for states_per_step, _ in trajectories:
            steps = [tuple(sorted(set(x))) for x in states_per_step]
            firsts.append(steps[0] if steps else ())
            ev, tt, last = [], [], None
            for t, here in enumerate(steps[1:], start=2):
                if here and here != last:
                    ev.append(here)
                    tt.append(t)
                if here:
                    last = here
            events.append(ev)
            times.append(tt)
        n = len(trajectories)
        width = max([len(f) for f in firsts] + [len(x) for ev in events for x in ev] + [1])
        length = max([len(ev) for ev in events] + [1])
        self.first = np.full((n, width), -1, dtype=np.int64)
        self.events = np.full((n, length, width), -1, dtype=np.int64)
        self.times = np.zeros((n, length), dtype=np.int64)
        for i, (f, ev, tt) in enumerate(zip(firsts, events, times, strict=True)):
            self.first[i, : len(f)] = f
            for j, x in enumerate(ev):
                self.events[i, j, : len(x)] = x
            self.times[i, : len(tt)] = tt
        top = max(int(self.first.max(initial=-1)), int(self.events.max(initial=-1)))
        self.n_states = top + 1

    def agreement(self, labeling: Mapping[int, str], formula_fsm: nx.DiGraph) -> float:
        import numpy as np

        from gstlo_cli.tl.monitor import BatchMonitor

        n = len(self.success)
        if not n:
            return 1.0
        monitor = BatchMonitor(formula_fsm, n)
        column = {s: i for i, s in enumerate(monitor.symbols)}
        col = np.full(self.n_states + 1, -1, dtype=np.int64)  # the last entry stands for -1
        for state, symbol in labeling.items():
            if 0 <= state < self.n_states and symbol in column:
                col[state] = column[symbol]
        n_sym = len(monitor.symbols)

        def labels(states: np.ndarray) -> np.ndarray:
            # states: int [n, width] (-1 pad) -> bool [n, symbols]
            cols = col[np.where(states >= 0, states, self.n_states)]
            out = np.zeros((n, n_sym + 1), dtype=bool)
            rows = np.repeat(np.arange(n), cols.shape[1])
            out[rows, np.where(cols >= 0, cols, n_sym).ravel()] = True
            return out[:, :n_sym]

        monitor.reset(labels(self.first))
        completed_at = np.zeros(n, dtype=np.int64)
        for j in range(self.events.shape[1]):
            done = monitor.step(labels(self.events[:, j]))
            new = done & (completed_at == 0)
            completed_at[new] = self.times[new, j]
        reached = (completed_at == self.n_steps) & (completed_at > 0)
        agree = np.where(self.success, reached, completed_at == 0)
        return float(agree.mean())


def rank(
    matching: Matching,
    task_fsms: Sequence[nx.DiGraph],
    trajectories_per_task: Sequence[Sequence[tuple[Sequence[Iterable[int]], bool]]],
) -> Matching:
    """Score every fitting labeling by its mean agreement with the stored trajectories."""
    compiled = [
        (fsm, _CompiledRuns(list(trajs)))
        for fsm, trajs in zip(task_fsms, trajectories_per_task, strict=True)
        if trajs
    ]
    scores = []
    for labeling in matching.labelings:
        parts = [runs.agreement(labeling, fsm) for fsm, runs in compiled]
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


#: Agreement evaluations ``extend`` may spend naming proven states, over all base labelings.
EXTEND_BUDGET = 20_000


def last_symbols(formula_fsm: nx.DiGraph) -> frozenset[str]:
    """The symbols that can end a word of the task (the subgoals joined to ``vT``)."""
    end = accepting_node(formula_fsm)
    return frozenset(formula_fsm.nodes[u]["symbol"] for u in formula_fsm.predecessors(end))


def necessary_symbols(formula_fsm: nx.DiGraph, ending: str | None = None) -> frozenset[str]:
    """The symbols every word of the task holds; with ``ending``, every word that ends in it
    (``ending`` included; empty when no word ends in it)."""
    start, end = initial_node(formula_fsm), accepting_node(formula_fsm)
    nodes = formula_fsm.nodes
    targets = [end] if ending is None else []
    if ending is not None:
        targets = [u for u in formula_fsm.predecessors(end) if nodes[u].get("symbol") == ending]
        if not targets:
            return frozenset()
    out = set(symbols_of(formula_fsm))
    for target in targets:
        here = set()
        for symbol in out:
            keep = [n for n, d in nodes(data=True) if n == target or d.get("symbol") != symbol]
            if not nx.has_path(formula_fsm.subgraph(keep), start, target):
                here.add(symbol)
        out = here | ({ending} if ending is not None else set())
    return frozenset(out)


def extend(
    matching: Matching,
    allowed: Mapping[int, Collection[str]],
    task_fsms: Sequence[nx.DiGraph],
    trajectories_per_task: Sequence[Sequence[tuple[Sequence[Iterable[int]], bool]]],
    budget: int = EXTEND_BUDGET,
) -> Matching:
    """Name the proven states ``allowed`` holds (``learn.proven``: important-state indices
    that no rebuilt FSM holds, each with the symbols it may be) by agreement with the stored
    trajectories (DESIGN.md 6: "use it to rank candidates").

    An end state ended stored successes of some tasks, so its symbol can end a word of each of
    them (``last_symbols``); a necessary or before-end state is one of the symbols its rule
    names (``necessary_symbols``); the caller says which (``learn.proven.ProvenState.may_be``).
    For every fitting labeling (the empty one when none fits), each proven state gets one of
    its symbols that the labeling leaves unnamed, or none, one-to-one; every
    such extension is scored with ``rank``'s agreement, and the labeling is kept with each of
    its best-scoring extensions (ties kept: a state whose symbol the runs cannot tell stays a
    candidate of several symbols, or of none, and is not named). The agreement is that of the
    extended labeling itself, so a symbol that nothing names keeps it below 1.

    When the extensions of all labelings would take more than ``budget`` evaluations, nothing
    is extended and ``Matching.truncated`` is set.
    """
    import itertools

    extras = sorted(int(x) for x in allowed)
    if not extras:
        return matching
    compiled = [
        (fsm, _CompiledRuns(list(trajs)))
        for fsm, trajs in zip(task_fsms, trajectories_per_task, strict=True)
        if trajs
    ]
    allowed = {int(x): frozenset(v) for x, v in allowed.items()}
    bases = matching.labelings or [{}]

    def options(base: Mapping[int, str]) -> list[list[str | None]]:
        free = set(matching.symbols) - set(base.values())
        return [[None, *sorted(allowed[x] & free)] for x in extras]

    total = 0
    for base in bases:
        n = 1
        for o in options(base):
            n *= len(o)
        total += n
    if total > budget:
        return dataclasses.replace(matching, truncated=True)

    def score(labeling: Mapping[int, str]) -> float:
        parts = [runs.agreement(labeling, fsm) for fsm, runs in compiled]
        return sum(parts) / len(parts) if parts else 1.0

    labelings: list[dict[int, str]] = []
    scores: list[float] = []
    for base in bases:
        best: list[dict[int, str]] = []
        top = -1.0
        for choice in itertools.product(*options(base)):
            named = [s for s in choice if s is not None]
            if len(named) != len(set(named)):
                continue
            lab = dict(base) | {x: s for x, s in zip(extras, choice, strict=True) if s is not None}
            value = score(lab)
            if value > top + 1e-12:
                top, best = value, [lab]
            elif value > top - 1e-12:
                best.append(lab)
        labelings += best
        scores += [top] * len(best)
    return dataclasses.replace(
        matching,
        states=tuple(matching.states) + tuple(x for x in extras if x not in matching.states),
        labelings=labelings,
        scores=scores,
    )


def symbol_orbits(task_fsms: Sequence[nx.DiGraph]) -> dict[str, frozenset[str]]:
    """symbol -> the symbols some renaming that keeps every task's language maps it to.

    A renaming ``sigma`` (a permutation of the tasks' symbols) *keeps* the tasks when
    ``{sigma(w) : w in L(t)} == L(t)`` for every task ``t`` (satisfiable words only, as in
    matching). If ``l`` is the true labeling, ``sigma . l`` fits exactly what ``l`` fits, so no
    run, however complete, can tell ``x`` from ``sigma(x)``: the orbit of ``x`` is the set of
    symbols its true state can be named as (``l;(w|g)``: ``w`` and ``g`` share one).

    Found by search, one renaming per pair at most: a symbol only goes to one with the same
    signature (how often it stands at each place of each word length, per task), and a
    partial renaming on the symbols ``A`` is pruned unless it maps each language read on ``A``
    alone onto the language read on its image.
    """
    symbols = sorted(set().union(*(symbols_of(t) for t in task_fsms))) if task_fsms else []
    langs = [frozenset(language(t, satisfiable_only=True)) for t in task_fsms]
    views: dict[frozenset[str], list[frozenset[tuple]]] = {}

    def read_on(keep: frozenset[str]) -> list[frozenset[tuple]]:
        if keep not in views:
            views[keep] = [
                frozenset(tuple(s for s in w if s in keep) for w in lang) for lang in langs
            ]
        return views[keep]

    def signature(x: str) -> tuple:
        parts = []
        for lang in langs:
            places: dict[tuple[int, int], int] = {}
            for w in lang:
                for i, s in enumerate(w):
                    if s == x:
                        places[(len(w), i)] = places.get((len(w), i), 0) + 1
            parts.append(tuple(sorted(places.items())))
        return tuple(parts)

    sig = {x: signature(x) for x in symbols}

    def keeps(assign: dict[str, str]) -> bool:
        source = read_on(frozenset(assign))
        image = read_on(frozenset(assign.values()))
        return all(
            frozenset(tuple(assign[s] for s in w) for w in src) == img
            for src, img in zip(source, image, strict=True)
        )

    def renaming_exists(x: str, y: str) -> bool:
        order = [x, *(s for s in symbols if s != x)]

        def search(i: int, assign: dict[str, str]) -> bool:
            if i == len(order):
                return True
            s = order[i]
            for t in [y] if i == 0 else symbols:
                if t in assign.values() or sig[t] != sig[s]:
                    continue
                assign[s] = t
                if keeps(assign) and search(i + 1, assign):
                    return True
                del assign[s]
            return False

        return search(0, {})

    orbit: dict[str, set[str]] = {x: {x} for x in symbols}
    for i, x in enumerate(symbols):
        for y in symbols[i + 1 :]:
            if y in orbit[x] or sig[x] != sig[y]:
                continue
            if renaming_exists(x, y):  # orbits are classes: merge the two
                joined = orbit[x] | orbit[y]
                for z in joined:
                    orbit[z] = joined
    return {x: frozenset(v) for x, v in orbit.items()}


def naming_ceiling(task_fsms: Sequence[nx.DiGraph]) -> float:
    """The naming accuracy of a perfect run: every symbol's true state found and every task's
    FSM rebuilt whole (DESIGN.md 7's naming accuracy is then bounded by the tasks alone).

    The labelings that fit are then the true one renamed by every ``sigma`` that keeps the
    tasks (``symbol_orbits``), and a symbol is named right in a fraction ``1 / |orbit|`` of
    them (orbit-stabiliser), so the ceiling is the mean of ``1 / |orbit(x)|`` over the tasks'
    symbols: 2/3 for ``l;(w|g)``, 1 for ``a;b``, 1/3 for ``a&b&c``.
    """
    orbits = symbol_orbits(task_fsms)
    if not orbits:
        return 0.0
    return sum(1 / len(o) for o in orbits.values()) / len(orbits)
