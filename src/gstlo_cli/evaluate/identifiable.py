"""Which symbols could success bits single out on a grid map at all? (the evaluator's view)

Not in the paper. A symbol ``s`` of a task is *replaceable* on a map when its letter, moved to
another cell ``X`` (a cell of floor, a key or a lock; every other letter stays), changes no walk's
outcome: every walk from a start state completes the task at the same step under both
labelings, or under neither. No stored trajectory, however much is explored, can then tell
``X`` from ``s``'s cell, and a method that claims only what the success bits single out
(``learn.agreement``) cannot ground ``s``.

Room's layout 0 shows how thin the line can be. ``d`` of ``b&a|(d;e;c)`` is the cell in front
of the green lock, the only way into ``e``'s room from the top rooms, so a walk from the top
rooms that reaches ``e`` has passed, before it, the green key's cell, the doorway between the
top rooms and its two sides, ``d``, the lock and the cell below it. From such starts alone
``d`` could move to any of those six cells (``tests/test_identifiable.py``). It is singled
out only by walks that start on a side of the doorway (a symbol held at a walk's first state
cannot be its first subgoal, paper III-B) or in ``e``'s room, which the stored runs of a
trained policy hardly ever are (docs/benchmarks.md).

The check is a breadth-first search over (map state, the task monitor under the true labels,
the monitor under the moved labels), the monitor being ``learn.agreement``'s transition table
over sets of armed FSM nodes; a state where one completes and the other does not tells the two
apart. Only single moves are tried, so the replaceable symbols are some of those that cannot be
grounded, and ``ceiling`` (the fraction of a task's symbols that are not replaceable) is an
upper bound on the grounding accuracy of such a method. It reads the true map: evaluator only.
"""

from __future__ import annotations

from collections.abc import Sequence

import networkx as nx
import numpy as np

from gstlo_cli.envs.grid_core import GridTables
from gstlo_cli.envs.render import FLOOR, KEY, LOCK
from gstlo_cli.tl.fsm import accepting_node, initial_node, symbols_of


def _table(fsm: nx.DiGraph, symbols: Sequence[str]):
    from gstlo_cli.learn.agreement import _MonitorTable

    nodes = list(fsm.nodes)
    index = {node: i for i, node in enumerate(nodes)}
    edges = np.zeros((len(nodes), len(nodes)), dtype=np.float32)
    for u, w in fsm.edges:
        edges[index[u], index[w]] = 1.0
    column = {x: i for i, x in enumerate(symbols)}
    node_col = np.array(
        [column.get(fsm.nodes[node].get("symbol"), -1) for node in nodes], dtype=np.int64
    )
    return _MonitorTable(
        node_col,
        edges,
        index[initial_node(fsm)],
        index[accepting_node(fsm)],
        np.zeros(len(nodes), dtype=np.float64),
        len(symbols),
    )


def _step(table, cur: np.ndarray, sym: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The monitor's next states and completions; a state with no symbol changes nothing."""
    nxt, done = cur.copy(), np.zeros(len(cur), dtype=bool)
    some = sym >= 0
    if some.any():
        nxt[some], done[some], _ = table.step(cur[some], sym[some])
    return nxt, done


def _distinguishable(
    tables: GridTables, table, first: np.ndarray, second: np.ndarray, starts: np.ndarray
) -> bool:
    """Some walk from ``starts`` completes the task at a step under one labeling (the task
    symbol's index of each map state, -1: none) and not under the other."""
    m1, m2 = table.init[first[starts] + 1], table.init[second[starts] + 1]
    env = starts
    seen: set[tuple[int, int, int]] = set(zip(env.tolist(), m1.tolist(), m2.tolist(), strict=True))
    while len(env):
        nxt = tables.next_state[env].ravel()
        n1, d1 = _step(table, np.repeat(m1, 4), first[nxt])
        n2, d2 = _step(table, np.repeat(m2, 4), second[nxt])
        if (d1 != d2).any():
            return True
        keep = ~d1
        rows = np.unique(np.stack([nxt[keep], n1[keep], n2[keep]], axis=1), axis=0)
        fresh = [r for r in map(tuple, rows.tolist()) if r not in seen]
        seen.update(fresh)
        if not fresh:
            break
        env, m1, m2 = (np.array(col, dtype=np.int64) for col in zip(*fresh, strict=True))
    return False


def replacements(
    tables: GridTables, fsm: nx.DiGraph, starts: np.ndarray | None = None
) -> dict[str, list[tuple[int, int]]]:
    """For each symbol of the task, the cells (row, col) its letter could move to with no walk's
    outcome changed (module docstring); an empty list: the success bits can single it out.
    ``starts``: the map states walks start from (default: the map's start cells, no key held)."""
    symbols = sorted(symbols_of(fsm))
    table = _table(fsm, symbols)
    m = tables.map
    n2 = m.size * m.size
    task_index = np.array([symbols.index(x) if x in symbols else -1 for x in m.symbols])
    letter = tables.letter_of_state
    truth = np.where(letter >= 0, task_index[np.maximum(letter, 0)], -1)
    cell = np.arange(tables.n_states) % n2
    if starts is None:
        starts = np.concatenate(m.start_groups)
    starts = np.unique(np.asarray(starts, dtype=np.int64))
    floor = np.flatnonzero(np.isin(m.kind.ravel(), [FLOOR, KEY, LOCK]))
    out: dict[str, list[tuple[int, int]]] = {}
    for k, symbol in enumerate(symbols):
        own = np.flatnonzero(truth == k)
        if not len(own):  # not on the map: nothing to move
            out[symbol] = []
            continue
        home = cell[own]
        found = []
        for x in floor:
            moved = truth.copy()
            moved[np.isin(cell, home)] = -1
            moved[cell == x] = k
            if not _distinguishable(tables, table, truth, moved, starts):
                found.append((int(x) // m.size, int(x) % m.size))
        out[symbol] = found
    return out


def ceiling(tables: GridTables, fsm: nx.DiGraph, starts: np.ndarray | None = None) -> float:
    """The fraction of the task's symbols that no single move can replace: an upper bound on
    the grounding accuracy of a method that claims only what the success bits single out."""
    found = replacements(tables, fsm, starts)
    return sum(not cells for cells in found.values()) / max(1, len(found))
