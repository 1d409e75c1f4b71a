"""Agreement states: the states that the stored success bits single out for each symbol.

Not in the paper. DESIGN.md section 6 asks that every labeling be checked against the stored
trajectories (the task monitor, run over the labels a labeling gives each stored state, must
give each trajectory's success bit) and that the agreement rank candidates. Here it searches:
among groups of stored observations, find the one-to-one map of symbols to groups that explains
the most stored trajectories, and claim each group of it that no other group (and no group at
all) could replace with the rest of the map held fixed. It needs nothing but the
stored observations, the success bits and the task formulas, like ``learn.proven``, and like
it changes nothing the learner does.

Why (docs/benchmarks.md, "Agreement states"): in Room the contrast of eq. 5 separates the
successes of the long tasks from their failures by the cells every success crosses (the way
through a lock) rather than by the letters, so ``S_I`` holds route cells. But a route cell in
a letter's place explains fewer stored trajectories: some success then completes too early,
too late or not at all. On 16 of the 18 final checkpoints of the "Other maps" runs, the true
letters' groups explain every stored trajectory read; moved one at a time to every other group
with the rest held fixed, a letter's group was the only one that still explained them all for
51 of those 80 letters (for the others another group ties with it, or the letter's views are
split over several groups).

The method:

- **Data.** Per task, its latest ``per_task`` stored successes and latest ``per_task`` stored
  failures (``B_P``, ``B_N``).
- **Candidates.** The distinct images (exact duplicates once) in order of how many of those
  successes visit them, the first ``candidates`` of them, grouped as ``learn.proven`` groups
  (most visited first, an image joins the first group whose head's ``f_theta`` is at least
  ``similarity`` to its own). Every stored observation is then the group whose head is most
  similar to it when at least ``similarity``, else no group: the labeling function's rule.
- **Score.** For a map of symbols to groups, each task's monitor runs over each trajectory's
  labels (a step's group's symbol, if mapped); a success is explained when the task completes
  exactly at its last step, a failure when it never completes (``ground.matching``'s
  ``trajectory_agreement``). The score is the mean over tasks of the fraction explained.
- **Search.** Coordinate ascent: each symbol in turn takes the group (or none) that scores
  best with the others fixed, until a sweep changes nothing. A map whose symbols are mostly
  wrong explains no success, whatever one symbol does, so each start first climbs a graded
  score in which an unexplained success earns half the fraction of its task FSM's depth that
  it reached; then climbs the score itself. Starts are random one-to-one maps from a generator
  seeded by the caller, ``restarts`` of them, stopping early at a score of 1 (all explained).
- **Views.** Where ``f_theta`` keeps several views of one state apart (a Room cell seen with
  and without a key), one group per symbol cannot explain every trajectory; so, after the
  ascent, a symbol takes one more group while that explains more, up to ``views`` groups;
  then, while the map explains less than everything, each symbol may replace one of its
  groups, drop one or take one more, whichever explains more (a wrong first view is otherwise
  never replaced).
- **Warm start.** A search may first climb from the map the one before it found
  (``previous``: its groups' head images, each now in the group it would be labelled with).
  A map that still explains every trajectory is then found again at once, and its claims are
  kept: online in Room, searches that started afresh lost a map that explained everything
  (docs/benchmarks.md). The random starts follow with the draws they would have had.
- **Claims.** For each group of the best map found that is the only best choice in its place
  (every other group, and none, scores lower with the rest fixed), the group's head is an
  agreement state. It ``may_be`` its symbol, and every other symbol whose groups it could
  join instead at the same score (with views, ``c`` of ``a|e;c|d|b`` and ``d`` both explain a
  success that ends on a view of ``c`` that nothing else sees). Renamings that keep every
  task's language (``ground.matching.symbol_orbits``: ``a`` and ``d`` of ``a&d``) keep the
  score too, so it also ``may_be`` every symbol of those symbols' orbits, and
  ``ground.matching.extend`` names it by agreement as it names proven states. A map that
  explains less than ``min_agreement`` of the trajectories claims nothing (by default all of
  them: in a deterministic environment the true map explains every stored trajectory, and the
  maps found below that on the Room checkpoints each claimed some state that is no letter of
  its symbols). Groups at ``similarity`` of a known state (``S_I``, proven states) are not
  claimed again.

- **Ties settled on everything stored** (``settle``; 2026-12-24, twelfth session). The search
  reads a sample (per task, ``per_task`` successes and as many failures), so a group that ties
  with others on that sample may be the only one that explains every stored trajectory. When
  the best map explains every trajectory read, each group that ties in its place is tried
  once more against everything stored (``B_P``, ``B_N`` and the reserve, each once), and so is
  each of the groups (or none) it tied with, in its place with the rest of the map fixed; if
  exactly one of them explains all of them, that group is claimed (it may be another group of
  the tie than the map's). The map, its heads (the next search's warm start) and every claim
  made without this are unchanged: this only adds claims, on more of the same evidence.
  Why (docs/benchmarks.md, "Ties settled on everything stored"): in Room's ``b&a|(d;e;c)``
  with seeds 1 and 2, the stored trajectories that tell ``e``'s cell from the cells beside
  it were in ``B_P`` (1 and 3 of them), but not among the 300 successes read.

Decisions: at most ``views`` groups per symbol; the search is local, so it may miss the best
map (restarts); it runs on a cadence of the learner's own (``LearnerConfig.agreement_every``),
whose result checkpoints save, and when a run is evaluated at its end, which a resumed run
makes again with the same draws (its generator is seeded by the run's seed and the step).
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field

import networkx as nx
import numpy as np

from gstlo_cli.learn.buffers import Trajectory, ending_key
from gstlo_cli.learn.proven import ProvenState, _group, is_known
from gstlo_cli.learn.representation import unique_rows
from gstlo_cli.tl.fsm import symbols_of

DEFAULT_CANDIDATES = 300
DEFAULT_PER_TASK = 300
DEFAULT_RESTARTS = 32
DEFAULT_MIN_AGREEMENT = 1.0
DEFAULT_VIEWS = 3
_SETTLE_SLICE = 256
"""Stored trajectories embedded at once when ties are settled on everything stored."""
_CHUNK = 24
"""Maps scored in one batched monitor run (memory: chunk x trajectories x labelled events)."""


Map = list[tuple[int, ...]]
"""A map of the search: for each symbol (in ``AgreementSearch.symbols`` order), its groups."""


def _as_map(assign: Sequence[int | tuple[int, ...]]) -> Map:
    return [tuple(g) if isinstance(g, tuple) else ((int(g),) if g >= 0 else ()) for g in assign]


def _taken(assign: Map, k: int) -> set[int]:
    """The groups of the symbols other than ``k``."""
    return {g for i, groups in enumerate(assign) if i != k for g in groups}


def _with(assign: Map, k: int, groups: tuple[int, ...]) -> Map:
    out = list(assign)
    out[k] = groups
    return out


class _MonitorTable:
    """The monitor of ``tl.monitor`` (one bit per FSM node: "its subgoal has started") as a
    table of transitions, filled as the trajectories meet them: a state is a set of armed
    nodes, and a labelled step's effect depends only on that set and the step's symbol. So a
    step of many trajectories at once is three look-ups instead of a matrix product; a task's
    reachable sets may be many (126,187 for ``(a;b)&(c;d)&(e;f)&g``), the stored runs meet
    few of them."""

    def __init__(
        self, node_col: np.ndarray, edges: np.ndarray, start: int, end: int, depth: np.ndarray,
        n_sym: int,
    ) -> None:  # fmt: skip
        self.has = np.array([node_col == k for k in range(n_sym)], dtype=bool).reshape(
            n_sym, len(node_col)
        )
        self.edges = edges.astype(bool)
        self.end = int(end)
        self.depth = depth
        self.n_sym = int(n_sym)
        self.index: dict[bytes, int] = {}
        self.states: list[np.ndarray] = []
        self.next = np.full((64, max(self.n_sym, 1)), -1, dtype=np.int64)
        self.done = np.zeros((64, max(self.n_sym, 1)), dtype=bool)
        self.deep = np.zeros((64, max(self.n_sym, 1)), dtype=np.float64)
        root = self.edges[start]
        self.init = np.array(
            [self._id(root)] + [self._id(root & ~self.has[k]) for k in range(self.n_sym)],
            dtype=np.int64,
        )
        """int [S + 1]: the state before the first event, by the first observation's symbol
        (index 0: none, ``k + 1``: symbol ``k``)."""

    def _id(self, armed: np.ndarray) -> int:
        key = armed.tobytes()
        i = self.index.get(key)
        if i is None:
            i = self.index[key] = len(self.states)
            self.states.append(armed.copy())
            if i >= len(self.next):
                extra = len(self.next)
                self.next = np.concatenate([self.next, np.full_like(self.next[:extra], -1)])
                self.done = np.concatenate([self.done, np.zeros_like(self.done[:extra])])
                self.deep = np.concatenate([self.deep, np.zeros_like(self.deep[:extra])])
        return i

    def step(self, cur: np.ndarray, sym: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For states ``cur`` and symbols ``sym`` (int [k] each): the next states, whether the
        task completes at this step, and the deepest node reached (for the graded score)."""
        nxt = self.next[cur, sym]
        missing = nxt < 0
        if missing.any():
            for pair in np.unique(cur[missing] * self.n_sym + sym[missing]).tolist():
                c, k = divmod(pair, self.n_sym)
                armed = self.states[c]
                reached = self.has[k] & armed
                pred = (reached[:, None] & self.edges).any(axis=0)
                j = self._id(armed | (pred & ~self.has[k]))
                self.next[c, k] = j
                self.done[c, k] = pred[self.end]
                self.deep[c, k] = self.depth[reached].max(initial=0.0)
            nxt = self.next[cur, sym]
        return nxt, self.done[cur, sym], self.deep[cur, sym]


@dataclass
class _TaskRuns:
    """One task's trajectories as sequences of group changes, for many maps at once."""

    fsm: nx.DiGraph
    columns: np.ndarray
    """int [S]: each symbol of the search (its own index) where this task uses it, else -1."""
    first: np.ndarray
    """int [N]: the group of each trajectory's first observation (G: none)."""
    ev_row: np.ndarray
    """int [V]: the trajectory of each event (a group entered after the first step,
    ``_compress``), in order of trajectory and time."""
    ev_time: np.ndarray
    """int [V]: the step index of each event."""
    by_group: list[np.ndarray]
    """For each group, the indices of its events."""
    last: np.ndarray
    """int [N]: the index of each trajectory's last step."""
    final: np.ndarray
    """int [N]: the group of each trajectory's last observation (G: none)."""
    success: np.ndarray
    node_col: np.ndarray
    """int [nodes]: the symbol (index into the search's symbols) of each FSM node, -1 for
    ``v0`` and ``vT``."""
    edges: np.ndarray
    """float32 [nodes, nodes]: the FSM's edges."""
    start: int
    end: int
    depth: np.ndarray
    """float [nodes]: the longest path from ``v0`` to each node."""
    max_depth: float
    table: _MonitorTable | None = None

    def __post_init__(self) -> None:
        self.table = _MonitorTable(
            self.node_col, self.edges, self.start, self.end, self.depth, len(self.columns)
        )


def _compress(groups: np.ndarray, none: int) -> tuple[np.ndarray, np.ndarray]:
    """The steps after the first where a trajectory enters a group other than the last one it
    was in: (groups, step indices). A step in no group gives no labels and the monitor does
    nothing there, and a step with the labels of the last labelled step changes nothing
    (``tl.monitor``), so these events give the monitor's result under any map."""
    keep = int(groups[0]) if len(groups) and int(groups[0]) != none else None
    out_g: list[int] = []
    out_t: list[int] = []
    for t in range(1, len(groups)):
        x = int(groups[t])
        if x in (none, keep):
            continue
        keep = x
        out_g.append(x)
        out_t.append(t)
    return np.array(out_g, dtype=np.int64), np.array(out_t, dtype=np.int64)


class AgreementSearch:
    """The search of the module docstring over fixed groups; ``score`` is its objective."""

    def __init__(
        self,
        group_of_step: Sequence[Sequence[np.ndarray]],
        successes: Sequence[Sequence[bool]],
        task_fsms: Sequence[nx.DiGraph],
        n_groups: int,
    ) -> None:
        from gstlo_cli.tl.fsm import accepting_node, initial_node

        self.symbols = tuple(sorted(set().union(*(symbols_of(f) for f in task_fsms))))
        self.n_groups = int(n_groups)
        self.tasks: list[_TaskRuns] = []
        for fsm, trajs, wins in zip(task_fsms, group_of_step, successes, strict=True):
            if not len(trajs):
                continue
            comp = [_compress(np.asarray(g), self.n_groups) for g in trajs]
            nodes = list(fsm.nodes)
            index = {node: i for i, node in enumerate(nodes)}
            edges = np.zeros((len(nodes), len(nodes)), dtype=np.float32)
            for u, w in fsm.edges:
                edges[index[u], index[w]] = 1.0
            column = {x: i for i, x in enumerate(self.symbols)}
            longest = {node: 0 for node in nodes}
            for node in nx.topological_sort(fsm):
                for w in fsm.successors(node):
                    longest[w] = max(longest[w], longest[node] + 1)
            own = set(symbols_of(fsm))
            ev_row = np.concatenate(
                [np.full(len(c[0]), i, dtype=np.int64) for i, c in enumerate(comp)] + [[]]
            ).astype(np.int64)
            ev_group = np.concatenate([c[0] for c in comp] + [[]]).astype(np.int64)
            ev_time = np.concatenate([c[1] for c in comp] + [[]]).astype(np.int64)
            by = np.argsort(ev_group, kind="stable")
            bounds = np.searchsorted(ev_group[by], np.arange(self.n_groups + 1))
            self.tasks.append(
                _TaskRuns(
                    fsm=fsm,
                    columns=np.array(
                        [i if s in own else -1 for i, s in enumerate(self.symbols)], dtype=np.int64
                    ),
                    first=np.array([int(np.asarray(g)[0]) for g in trajs], dtype=np.int64),
                    ev_row=ev_row,
                    ev_time=ev_time,
                    by_group=[by[bounds[g] : bounds[g + 1]] for g in range(self.n_groups)],
                    last=np.array([len(g) - 1 for g in trajs], dtype=np.int64),
                    final=np.array([int(np.asarray(g)[-1]) for g in trajs], dtype=np.int64),
                    success=np.array(wins, dtype=bool),
                    node_col=np.array(
                        [column.get(fsm.nodes[node].get("symbol"), -1) for node in nodes],
                        dtype=np.int64,
                    ),
                    edges=edges,
                    start=index[initial_node(fsm)],
                    end=index[accepting_node(fsm)],
                    depth=np.array([longest[node] for node in nodes], dtype=np.float64),
                    max_depth=float(max(longest[accepting_node(fsm)] - 1, 1)),
                )
            )

        # for ``_start``: the last symbols, and the groups where stored successes end, the
        # most common first
        from gstlo_cli.ground.matching import last_symbols

        lasts = set().union(*(last_symbols(runs.fsm) for runs in self.tasks))
        self._lasts = [i for i, x in enumerate(self.symbols) if x in lasts]
        ends: dict[int, int] = {}
        for runs in self.tasks:
            final = np.where(runs.success, runs.final, self.n_groups)
            for group, count in zip(*np.unique(final, return_counts=True), strict=True):
                if group < self.n_groups:
                    ends[int(group)] = ends.get(int(group), 0) + int(count)
        self._ends = sorted(ends, key=lambda x: (-ends[x], x))

    def score(self, assign: Sequence[int | tuple[int, ...]], graded: bool = False) -> float:
        """Mean over tasks of the fraction of trajectories the map explains; ``assign[k]`` is
        the group of symbol ``k`` (-1: none) or a tuple of its groups. ``graded``: an
        unexplained success earns half the fraction of the FSM's depth it reached (module
        docstring)."""
        return float(self.scores([assign], graded)[0])

    def scores(
        self, assigns: Sequence[Sequence[int | tuple[int, ...]]], graded: bool = False
    ) -> np.ndarray:
        """``score`` of many maps at once (one batched monitor run per task and chunk)."""
        maps = [_as_map(a) for a in assigns]
        out = np.zeros(len(maps), dtype=np.float64)
        if not self.tasks:
            return out + 1.0
        for lo in range(0, len(maps), _CHUNK):
            out[lo : lo + _CHUNK] = self._scores(maps[lo : lo + _CHUNK], graded)
        return out

    def _scores(self, assigns: Sequence[Map], graded: bool) -> np.ndarray:
        a = len(assigns)
        col = np.full((a, self.n_groups + 1), -1, dtype=np.int64)
        for i, assign in enumerate(assigns):
            for k, groups in enumerate(assign):
                col[i, list(groups)] = k
        total = np.zeros(a, dtype=np.float64)
        for runs in self.tasks:
            n = len(runs.success)
            first = col[np.arange(a)[:, None], runs.first[None]].reshape(-1)
            first = np.where(first >= 0, runs.columns[np.maximum(first, 0)], -1)
            # The events of the mapped groups only (each group's events are indexed once),
            # in order of (map, trajectory, time); then those that repeat the labels of the
            # last labelled state (the first one included) are dropped: they change nothing
            # (``tl.monitor``; ``_compress``).
            idx, key, sym = [], [], []
            for i, assign in enumerate(assigns):
                for k, groups in enumerate(assign):
                    if runs.columns[k] < 0:
                        continue
                    for group in groups:
                        here = runs.by_group[group]
                        idx.append(here)
                        key.append(i * n + runs.ev_row[here])
                        sym.append(np.full(len(here), k, dtype=np.int64))
            if idx:
                idx, key, sym = np.concatenate(idx), np.concatenate(key), np.concatenate(sym)
            else:
                idx = key = sym = np.zeros(0, dtype=np.int64)
            t = runs.ev_time[idx]
            # each group's events are in order already, so a stable sort merges the runs
            order = np.argsort(key * (int(runs.last.max(initial=0)) + 1) + t, kind="stable")
            key, sym, t = key[order], sym[order], t[order]
            same_row = np.concatenate([[False], key[1:] == key[:-1]])
            before = np.where(same_row, np.concatenate([[-1], sym[:-1]]), first[key])
            keep = sym != before
            key, sym, t = key[keep], sym[keep], t[keep]
            count = np.bincount(key, minlength=a * n)
            width = max(int(count.max(initial=0)), 1)
            starts = np.concatenate([[0], np.cumsum(count)[:-1]])
            pos = np.arange(len(key)) - starts[key]
            # The monitor (``_MonitorTable``), stepped on the rows that still have events:
            # rows ranked by their number of events, so those with a j-th event are the first
            # ``active[j]``, and the j-th events of all rows lie side by side, in rank order,
            # from ``offset[j]`` on; the work is the events' number.
            order = np.argsort(-count, kind="stable")
            rank = np.empty_like(order)
            rank[order] = np.arange(len(order))
            first = first[order]
            active = len(order) - np.searchsorted(count[order][::-1], np.arange(width), "right")
            offset = np.concatenate([[0], np.cumsum(active)])
            slot = offset[pos] + rank[key]
            step_sym = np.empty_like(sym)
            step_sym[slot] = sym
            step_t = np.empty_like(t)
            step_t[slot] = t
            state = runs.table.init[first + 1]
            at = np.full(len(order), -1, dtype=np.int64)
            deep = np.zeros(len(order))
            for j in range(width):
                k = int(active[j])
                if k == 0:
                    break
                here = slice(int(offset[j]), int(offset[j + 1]))
                state[:k], done, reached = runs.table.step(state[:k], step_sym[here])
                if graded:
                    deep[:k] = np.maximum(deep[:k], reached)
                done &= at[:k] < 0
                at[:k][done] = step_t[here][done]
            at[order] = at.copy()
            deep[order] = deep.copy()
            success = np.tile(runs.success, a)
            last = np.tile(runs.last, a)
            value = np.where(success, at == last, at < 0).astype(np.float64)
            if graded:
                value += np.where(success & (at < 0), 0.5 * deep / runs.max_depth, 0.0)
            total += value.reshape(a, n).mean(axis=1)
        return total / len(self.tasks)

    def _trials(
        self, assign: Map, k: int, rest: tuple[int, ...] = ()
    ) -> tuple[list[int], list[Map]]:
        """Every group (and -1, none) symbol ``k`` may take beside its groups ``rest``, with
        the other symbols of ``assign`` fixed (one-to-one), and the maps that gives."""
        taken = _taken(assign, k) | set(rest)
        groups = [g for g in range(-1, self.n_groups) if g not in taken]
        trials = [_with(assign, k, (*rest, g) if g >= 0 else rest) for g in groups]
        return groups, trials

    def _additions(self, assign: Map, k: int) -> list[Map]:
        """The maps in which symbol ``k`` takes one more group beside its own (one-to-one)."""
        return self._trials(assign, k, assign[k])[1][1:]  # the first, -1, adds none

    def _better(
        self, assign: Map, best: float, trials: list[Map], graded: bool = False
    ) -> tuple[Map, float, bool]:
        """The best of ``trials`` if it scores more than ``best``, else ``assign``."""
        if not trials:
            return assign, best, False
        values = self.scores(trials, graded)
        i = int(np.argmax(values))
        if values[i] > best + 1e-12:
            return trials[i], float(values[i]), True
        return assign, best, False

    def _sweep_all(self, assign: Map, graded: bool) -> tuple[Map, float]:
        best = self.score(assign, graded)
        for _ in range(4 * len(self.symbols) + 4):
            changed = False
            for k in range(len(self.symbols)):
                assign, best, moved = self._better(assign, best, self._trials(assign, k)[1], graded)
                changed |= moved
            if not changed:
                break
        return assign, best

    def _grow(self, assign: Map, best: float, views: int) -> tuple[Map, float]:
        """Give symbols more groups (other views of one state that ``f_theta`` keeps apart,
        e.g. a cell seen with and without a key) while that explains more, up to ``views``
        groups a symbol."""
        for _ in range(len(self.symbols) * max(views - 1, 0)):
            if best >= 1.0 - 1e-12:
                break
            changed = False
            for k in range(len(self.symbols)):
                if not assign[k] or len(assign[k]) >= views:
                    continue
                assign, best, moved = self._better(assign, best, self._additions(assign, k))
                changed |= moved
            if not changed:
                break
        return assign, best

    def _polish(self, assign: Map, best: float, views: int) -> tuple[Map, float]:
        """After ``_grow``, while the map explains less than everything: each symbol in turn
        takes the best of replacing one of its groups (the rest kept), dropping one, or taking
        one more (up to ``views``), while that explains more. The ascent moves a symbol's
        groups all at once and ``_grow`` only adds, so a wrong first view, once a symbol has
        views, is never replaced otherwise."""
        for _ in range(8 * len(self.symbols)):
            if best >= 1.0 - 1e-12:
                break
            changed = False
            for k in range(len(self.symbols)):
                trials = []
                for group in assign[k]:
                    rest = tuple(g for g in assign[k] if g != group)
                    trials += self._trials(assign, k, rest)[1]
                if len(assign[k]) < views:
                    trials += self._additions(assign, k)
                assign, best, moved = self._better(assign, best, trials)
                changed |= moved
            if not changed:
                break
        return assign, best

    def other_symbols(self, assign: Map, k: int, group: int, value: float) -> list[int]:
        """The other symbols whose groups ``group`` may join instead of symbol ``k``'s, with
        the rest of ``assign`` fixed, and still score ``value`` (with views, a group's symbol
        may be open where the group is not)."""
        rest = tuple(g for g in assign[k] if g != group)
        others = [j for j in range(len(self.symbols)) if j != k]
        trials = [_with(_with(assign, k, rest), j, (*assign[j], group)) for j in others]
        values = self.scores(trials) if trials else np.zeros(0)
        return [j for j, v in zip(others, values, strict=True) if v > value - 1e-12]

    def best_choices(
        self, assign: Sequence[int | tuple[int, ...]], value: float
    ) -> list[list[list[int]]]:
        """For each symbol and each of its groups, every group (-1: none) that scores
        ``value`` in that group's place with the rest of ``assign`` fixed."""
        assign = _as_map(assign)
        out = []
        for k in range(len(self.symbols)):
            here = []
            for group in assign[k]:
                rest = tuple(g for g in assign[k] if g != group)
                groups, trials = self._trials(assign, k, rest)
                values = self.scores(trials)
                here.append([g for g, v in zip(groups, values, strict=True) if v > value - 1e-12])
            out.append(here)
        return out

    def _start(self, rng: np.random.Generator) -> list[int]:
        """A random one-to-one map in which the task's last symbols take groups where stored
        successes end, the most common first (a success ends where its task completed, at a
        state of a last symbol: ``learn.proven``'s end states), the other symbols random
        groups."""
        k = len(self.symbols)
        assign = [-1] * k
        order = [self._lasts[i] for i in rng.permutation(len(self._lasts))]
        for i, group in zip(order, self._ends, strict=False):
            assign[i] = group
        free = [g for g in rng.permutation(self.n_groups).tolist() if g not in assign]
        for i in range(k):
            if assign[i] < 0 and free:
                assign[i] = int(free.pop())
        return assign

    def run(
        self,
        rng: np.random.Generator,
        restarts: int,
        views: int = 1,
        start: Sequence[int | tuple[int, ...]] | None = None,
    ) -> tuple[Map, float]:
        """The best map of ``restarts`` starts (module docstring), then grown to up to
        ``views`` groups a symbol (``_grow``) and polished (``_polish``), and its score.
        ``start``: a map to climb from first (the last search's, ``agreement_states``'
        ``previous``; distinct groups, each below ``n_groups``); the random starts follow with
        the same draws, and are not made once a map explains everything. So the best map
        before growing scores at least what it would without ``start``; after growing it may
        score less (a tie keeps the map from ``start``, which may grow less)."""
        best_assign: Map = [()] * len(self.symbols)
        best = self.score(best_assign)
        if start is not None:
            assign, value = self._sweep_all(_as_map(start), graded=False)
            if value > best + 1e-12:
                best_assign, best = assign, value
        for _ in range(max(1, int(restarts))):
            if best >= 1.0 - 1e-12:
                break
            start = _as_map(self._start(rng))
            assign, _ = self._sweep_all(start, graded=True)
            assign, value = self._sweep_all(assign, graded=False)
            if value > best + 1e-12:
                best_assign, best = assign, value
        return self._polish(*self._grow(best_assign, best, views), views)


@dataclass
class AgreementResult:
    """What one search found (for events and for people)."""

    states: list[ProvenState]
    agreement: float
    """The score of the best map found."""
    claimed: dict[str, list[int]]
    """symbol -> indices in ``states`` of the states claimed for it."""
    heads: dict[str, np.ndarray] = field(default_factory=dict)
    """symbol -> uint8 [n, H, W, C]: the head observations of its groups in the best map found
    (claims or not), for the next search to start from (``previous``); ``previous`` itself
    when no stored success was read (no search was made)."""
    settled: list[str] = field(default_factory=list)
    """The symbols of the claims that ``settle`` added (ties on the trajectories read that
    only one group survives on everything stored; module docstring)."""


def _by_ending(successes: list[Trajectory], n: int) -> list[Trajectory]:
    """Up to ``n`` of ``successes`` (oldest first) taken in turn from each ending
    (``buffers.ending_key``: the image in which the task completed), the latest of each first,
    then the next latest of each, and so on; the endings whose latest success is latest go
    first in each turn. Returned oldest first. So each way of completing a task that the stored
    successes show is read, however rare."""
    classes: dict[tuple[int, bytes], list[Trajectory]] = {}
    for tr in reversed(successes):
        classes.setdefault(ending_key(tr), []).append(tr)
    queues = list(classes.values())
    out: list[Trajectory] = []
    for turn in range(max((len(q) for q in queues), default=0)):
        out += [q[turn] for q in queues if turn < len(q)][: n - len(out)]
        if len(out) >= n:
            break
    return sorted(out, key=lambda tr: tr.episode_id)


def trajectories_read(
    trajectories: Collection[Trajectory], n_tasks: int, per_task: int, by_ending: bool
) -> list[Trajectory]:
    """What a search reads of ``trajectories`` (distinct episodes): per task, its latest
    ``per_task`` successes (or that many by how they end, ``_by_ending``) and its latest
    ``per_task`` failures."""
    n = max(1, int(per_task))
    chosen: list[Trajectory] = []
    for k in range(n_tasks):
        for success in (True, False):
            mine = sorted(
                (tr for tr in trajectories if tr.task == k and tr.success == success),
                key=lambda tr: tr.episode_id,
            )
            chosen += _by_ending(mine, n) if success and by_ending else mine[-n:]
    return chosen


def agreement_states(
    trajectories: Sequence[Trajectory],
    task_fsms: Sequence[nx.DiGraph],
    embed,
    similarity: float,
    rng: np.random.Generator,
    known: np.ndarray | None = None,
    orbits: Mapping[str, frozenset[str]] | None = None,
    candidates: int = DEFAULT_CANDIDATES,
    per_task: int = DEFAULT_PER_TASK,
    restarts: int = DEFAULT_RESTARTS,
    min_agreement: float = DEFAULT_MIN_AGREEMENT,
    views: int = DEFAULT_VIEWS,
    previous: Mapping[str, np.ndarray] | None = None,
    by_ending: bool = False,
    settle: bool = False,
) -> AgreementResult:
    """The agreement states of the stored ``trajectories`` (module docstring; a trajectory
    given twice, by ``episode_id``, is read once).

    ``embed``: observations uint8 [N, H, W, C] -> unit rows float32 [N, d] (``f_theta``);
    ``known``: float32 [K, d] embeddings of the known important states; ``orbits``: symbol ->
    the symbols no run can name apart from it (``symbol_orbits``; computed when not given);
    ``previous``: the ``heads`` of an earlier search. Each head joins the group it would be
    labelled with now (the nearest head at ``similarity``, by today's ``f_theta``), unless it
    is in no group or an earlier symbol (in ``symbols`` order) took that group, and that map
    is the search's first start (``AgreementSearch.run``). ``by_ending``: each task's
    successes are read by how they end (``_by_ending``), not only the latest. ``settle``: a
    group that ties on the trajectories read is claimed when it alone explains every stored
    trajectory (module docstring, "Ties settled on everything stored").
    """
    unique = {tr.episode_id: tr for tr in trajectories if len(tr.obs)}
    chosen = trajectories_read(unique.values(), len(task_fsms), per_task, by_ending)
    wins = [tr for tr in chosen if tr.success]
    if not wins:
        return AgreementResult([], 0.0, {}, dict(previous or {}))
    allobs = np.concatenate([tr.obs for tr in chosen])
    first, inverse = unique_rows(allobs)
    offsets = np.concatenate([[0], np.cumsum([len(tr.obs) for tr in chosen])])
    visits = np.zeros(len(first), dtype=np.int64)
    for j, tr in enumerate(chosen):
        if tr.success:
            visits[np.unique(inverse[offsets[j] : offsets[j + 1]])] += 1
    order = np.argsort(-visits, kind="stable")[: max(1, int(candidates))]
    order = order[visits[order] > 0]
    z_unique = np.asarray(embed(allobs[first]), dtype=np.float32)
    _, heads = _group(z_unique[order], similarity)
    head_rows = order[np.asarray(heads, dtype=np.int64)]
    head_z = z_unique[head_rows]
    n_groups = len(heads)

    def nearest_group(z: np.ndarray) -> np.ndarray:
        """int [n]: the group each embedding is labelled with (-1: none): the group whose head
        is most similar, when at least ``similarity``."""
        s = z @ head_z.T
        g = s.argmax(axis=1)
        return np.where(s[np.arange(len(g)), g] >= similarity, g, -1)

    group_of_unique = nearest_group(z_unique)
    group_of_obs = np.where(group_of_unique >= 0, group_of_unique, n_groups)[inverse]

    per_task_groups, per_task_wins = _per_task(chosen, group_of_obs, offsets, len(task_fsms))
    search = AgreementSearch(per_task_groups, per_task_wins, task_fsms, n_groups)
    start = None
    if previous:
        start, used = [], set()
        for symbol in search.symbols:
            obs = previous.get(symbol)
            mine: list[int] = []
            if obs is not None and len(obs):
                for g in nearest_group(np.asarray(embed(np.asarray(obs)), dtype=np.float32)):
                    if g >= 0 and int(g) not in used:
                        used.add(int(g))
                        mine.append(int(g))
            start.append(tuple(mine))
    assign, value = search.run(rng, restarts, views, start=start)
    heads = {
        symbol: allobs[first[head_rows[list(groups)]]].copy()
        for symbol, groups in zip(search.symbols, assign, strict=True)
        if groups
    }
    if value < min_agreement:
        return AgreementResult([], value, {}, heads)
    if orbits is None:
        from gstlo_cli.ground.matching import symbol_orbits

        orbits = symbol_orbits(task_fsms)
    choices = search.best_choices(assign, value)
    full: AgreementSearch | None = None
    settled: dict[tuple[int, int], int] = {}
    if settle and value >= 1.0 - 1e-12:
        tied = [
            (k, group, alternatives)
            for k in range(len(search.symbols))
            for group, alternatives in zip(assign[k], choices[k], strict=True)
            if alternatives != [group]
        ]
        read = {tr.episode_id for tr in chosen}
        others = [tr for tr in unique.values() if tr.episode_id not in read]
        if tied and others:
            full = _search_everything(
                per_task_groups, per_task_wins, others, embed, nearest_group, task_fsms, n_groups
            )
            settled = _settle(full, assign, tied)
    states: list[ProvenState] = []
    claimed: dict[str, list[int]] = {}
    settled_symbols: list[str] = []
    for k, symbol in enumerate(search.symbols):
        done: set[int] = set()
        for group, alternatives in zip(assign[k], choices[k], strict=True):
            here, by, score = assign, search, value
            if alternatives != [group]:
                if (k, group) not in settled:
                    continue
                # the one group of the tie that explains everything stored, in this place
                rest = tuple(g for g in assign[k] if g != group)
                group = settled[(k, group)]
                here, by, score = _with(assign, k, (*rest, group)), full, 1.0
            if group in done or is_known(head_z[group], known, similarity):
                continue
            done.add(group)
            if by is full and symbol not in settled_symbols:
                settled_symbols.append(symbol)
            # the latest stored success that holds the head, for the evaluator's look-up
            head = head_rows[group]
            j = max(
                (
                    i
                    for i, tr in enumerate(chosen)
                    if tr.success and np.any(inverse[offsets[i] : offsets[i + 1]] == head)
                ),
                key=lambda i: chosen[i].episode_id,
            )
            t = int(np.flatnonzero(inverse[offsets[j] : offsets[j + 1]] == head)[0])
            names = [symbol] + [search.symbols[i] for i in by.other_symbols(here, k, group, score)]
            claimed.setdefault(symbol, []).append(len(states))
            states.append(
                ProvenState(
                    kind="agreement",
                    obs=chosen[j].obs[t].copy(),
                    embedding=head_z[group].copy(),
                    episode_id=int(chosen[j].episode_id),
                    t=t,
                    tasks=tuple(i for i, f in enumerate(task_fsms) if symbol in symbols_of(f)),
                    successes=int(visits[head]),
                    may_be=frozenset().union(*(orbits.get(x, {x}) for x in names)),
                )
            )
    return AgreementResult(states, value, claimed, heads, settled_symbols)


def _search_everything(
    read_groups: list[list[np.ndarray]],
    read_wins: list[list[bool]],
    others: list[Trajectory],
    embed,
    nearest_group,
    task_fsms: Sequence[nx.DiGraph],
    n_groups: int,
) -> AgreementSearch:
    """An ``AgreementSearch`` over the trajectories read (per task, their steps' groups and
    success bits, as the search had them) and ``others``, whose observations join the same
    groups by the labeling function's rule (``nearest_group``). ``others`` are embedded a
    slice at a time, each distinct image once, so the whole store is never copied at once."""
    groups = [list(g) for g in read_groups]
    wins = [list(w) for w in read_wins]
    for lo in range(0, len(others), _SETTLE_SLICE):
        part = others[lo : lo + _SETTLE_SLICE]
        obs = np.concatenate([tr.obs for tr in part])
        first, inverse = unique_rows(obs)
        g = nearest_group(np.asarray(embed(obs[first]), dtype=np.float32))
        g = np.where(g >= 0, g, n_groups)[inverse]
        bounds = np.concatenate([[0], np.cumsum([len(tr.obs) for tr in part])])
        more_groups, more_wins = _per_task(part, g, bounds, len(task_fsms))
        for k in range(len(task_fsms)):
            groups[k] += more_groups[k]
            wins[k] += more_wins[k]
    return AgreementSearch(groups, wins, task_fsms, n_groups)


def _per_task(
    trajs: Sequence[Trajectory], group_of_obs: np.ndarray, offsets: np.ndarray, n_tasks: int
) -> tuple[list[list[np.ndarray]], list[list[bool]]]:
    """Per task, the group of each step of its trajectories among ``trajs`` (trajectory ``j``'s
    steps are ``group_of_obs[offsets[j]:offsets[j + 1]]``) and their success bits."""
    groups: list[list[np.ndarray]] = [[] for _ in range(n_tasks)]
    wins: list[list[bool]] = [[] for _ in range(n_tasks)]
    for j, tr in enumerate(trajs):
        groups[tr.task].append(group_of_obs[offsets[j] : offsets[j + 1]])
        wins[tr.task].append(bool(tr.success))
    return groups, wins


def _settle(
    full: AgreementSearch, assign: Map, tied: list[tuple[int, int, list[int]]]
) -> dict[tuple[int, int], int]:
    """For each ``(symbol, group)`` slot of ``tied`` (with the groups, -1 none, that tie in
    its place on the trajectories read, itself among them), the one of those groups that
    alone explains every trajectory of ``full`` in that place, the rest of ``assign`` fixed;
    slots where none or several do, or where only "none" does, are left out. The groups that
    scored lower on the trajectories read explain fewer of them, and so fewer of ``full``'s,
    which holds them all."""
    out: dict[tuple[int, int], int] = {}
    for k, group, alternatives in tied:
        rest = tuple(g for g in assign[k] if g != group)
        trials = [_with(assign, k, (*rest, g) if g >= 0 else rest) for g in alternatives]
        values = full.scores(trials)
        alone = [g for g, v in zip(alternatives, values, strict=True) if v >= 1.0 - 1e-12]
        if len(alone) == 1 and alone[0] >= 0:
            out[(k, group)] = alone[0]
    return out
