"""The run-time monitor: does a trace of label sets complete the task, and at which step?

The paper's semantics (Section III-B) over s_1..s_n: ``g`` holds iff n >= 2, g not in L(s_1),
g in L(s_n); ``p;q`` iff some 1 <= j < n has s_1..s_j |= p and s_j..s_n |= q (the boundary
state is shared); ``|`` either; ``&`` either order. On the compiled FSM this is:

    reached(v0, 1) = True
    reached(w, n)  = sym(w) in s_n  and  exists u -> w, j < n: reached(u, j) and sym(w) not in s_j

The inner condition is monotone in n, and depends on u only through reached(u, j), so the whole
state of a run is one bit per node, ``armed[w]``: "w's subgoal has started (some predecessor was
completed at a state that does not hold sym(w))". One step with label set s_n is

    reached = has & armed;   pred = reached @ edges;   armed |= pred & ~has;   done = pred[vT]

where ``has[w] = sym(w) in s_n``. The task completes at the first n where vT's predecessor is
reached. This is exactly the recursive definition (property-tested against a direct
implementation of it in ``tests/test_tl_semantics.py``), multi-symbol states included.

:class:`BatchMonitor` steps B runs at once with numpy; :class:`Monitor` is its one-run form.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from functools import lru_cache

import networkx as nx
import numpy as np

from gstlo_cli.tl.fsm import accepting_node, compile_fsm, initial_node, symbols_of
from gstlo_cli.tl.syntax import Formula, as_formula


class BatchMonitor:
    """Steps the FSM of a task over B runs at once.

    Label arrays are ``bool [B, S]`` with columns in the order of :attr:`symbols` (by default
    the FSM's own symbols, sorted; pass ``symbols`` to match an environment's columns; columns
    of symbols the FSM does not use are ignored).
    """

    def __init__(
        self, fsm: nx.DiGraph, batch_size: int, symbols: Sequence[str] | None = None
    ) -> None:
        self.symbols = tuple(symbols) if symbols is not None else symbols_of(fsm)
        missing = set(symbols_of(fsm)) - set(self.symbols)
        if missing:
            raise ValueError(
                f"the task uses symbols the label columns lack: {', '.join(sorted(missing))}"
            )
        nodes = list(fsm.nodes)
        index = {n: i for i, n in enumerate(nodes)}
        column = {s: i for i, s in enumerate(self.symbols)}
        self.nodes = tuple(nodes)
        self.batch_size = int(batch_size)
        self._start = index[initial_node(fsm)]
        self._end = index[accepting_node(fsm)]
        sym = np.array([column.get(fsm.nodes[n].get("symbol"), -1) for n in nodes], dtype=np.intp)
        self._has_symbol = sym >= 0
        self._sym = np.where(self._has_symbol, sym, 0)
        edges = np.zeros((len(nodes), len(nodes)), dtype=np.float32)
        for u, w in fsm.edges:
            edges[index[u], index[w]] = 1.0
        self._edges = edges
        self.armed = np.zeros((self.batch_size, len(nodes)), dtype=bool)
        self.completed = np.zeros(self.batch_size, dtype=bool)
        self.steps = np.zeros(self.batch_size, dtype=np.int64)

    def _has(self, labels: np.ndarray) -> np.ndarray:
        labels = np.asarray(labels, dtype=bool)
        if labels.shape != (self.batch_size, len(self.symbols)):
            raise ValueError(
                f"labels must have shape {(self.batch_size, len(self.symbols))}, not {labels.shape}"
            )
        return labels[:, self._sym] & self._has_symbol

    def reset(self, labels: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Start runs at their first state s_1 (``labels``); ``mask`` selects which runs."""
        has = self._has(labels)
        armed = self._edges[self._start].astype(bool)[None, :] & ~has
        if mask is None:
            self.armed[:] = armed
            self.completed[:] = False
            self.steps[:] = 1
        else:
            mask = np.asarray(mask, dtype=bool)
            self.armed[mask] = armed[mask]
            self.completed[mask] = False
            self.steps[mask] = 1

    def step(self, labels: np.ndarray) -> np.ndarray:
        """Advance every run by one state; True where a run completes the task at this state."""
        has = self._has(labels)
        reached = has & self.armed
        pred = (reached.astype(np.float32) @ self._edges) > 0
        self.armed |= pred & ~has
        done = pred[:, self._end] & ~self.completed
        self.completed |= done
        self.steps += 1
        return done

    def active_nodes(self, run: int = 0) -> tuple[str, ...]:
        """The nodes whose subgoal has started in ``run`` (for people and debugging)."""
        return tuple(n for n, a in zip(self.nodes, self.armed[run], strict=True) if a)


class Monitor:
    """The monitor of one run: ``reset(labels of s_1)``, then ``step(labels)`` per state."""

    def __init__(self, fsm: nx.DiGraph) -> None:
        self._batch = BatchMonitor(fsm, 1)
        self._column = {s: i for i, s in enumerate(self._batch.symbols)}
        self._row = np.zeros((1, len(self._batch.symbols)), dtype=bool)
        self.completed = False
        self.completed_at: int | None = None
        self.t = 0

    @property
    def symbols(self) -> tuple[str, ...]:
        return self._batch.symbols

    def _labels(self, labels: Iterable[str]) -> np.ndarray:
        self._row[:] = False
        for symbol in labels:
            col = self._column.get(symbol)
            if col is not None:
                self._row[0, col] = True
        return self._row

    def reset(self, labels: Iterable[str] = ()) -> None:
        self._batch.reset(self._labels(labels))
        self.completed = False
        self.completed_at = None
        self.t = 1

    def step(self, labels: Iterable[str]) -> bool:
        """True exactly at the state that completes the task."""
        if self.t == 0:
            raise RuntimeError("Monitor.step() before reset()")
        self.t += 1
        done = bool(self._batch.step(self._labels(labels))[0])
        if done:
            self.completed = True
            self.completed_at = self.t
        return done

    def active_nodes(self) -> tuple[str, ...]:
        return self._batch.active_nodes(0)


@lru_cache(maxsize=256)
def _cached_fsm(formula: Formula) -> nx.DiGraph:
    return compile_fsm(formula)


def first_completion(
    formula_or_text: Formula | str | nx.DiGraph, labels: Iterable[Iterable[str]]
) -> int | None:
    """The 1-based step n of the first prefix s_1..s_n that satisfies the formula, or None.

    ``labels`` holds the true label sets of s_1, s_2, ...
    """
    if isinstance(formula_or_text, nx.DiGraph):
        fsm = formula_or_text
    else:
        fsm = _cached_fsm(as_formula(formula_or_text))
    monitor = Monitor(fsm)
    for t, state in enumerate(labels, start=1):
        if t == 1:
            monitor.reset(state)
        elif monitor.step(state):
            return t
    return None
