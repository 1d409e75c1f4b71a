"""Random satisfiable tasks for experiments ("6 random tasks", "10 unseen tasks", Section V).

A task is drawn as a random formula tree with exactly ``subgoals`` symbol occurrences: the root
operator is ``;`` with probability ``p_then`` (else ``|`` or ``&`` equally), each operator node
splits its occurrences among 2 or 3 children, and a child never repeats its parent's operator
(so every chain prints as one n-ary node). Symbols are drawn without replacement while the pool
lasts (``distinct``), else with replacement. Unsatisfiable draws (``a;a``) and duplicates are
rejected. Everything comes from ``random.Random(seed)``: the same call gives the same tasks.
"""

from __future__ import annotations

import random
from collections.abc import Sequence

from gstlo_cli.tl.fsm import compile_fsm, fsm_size, satisfiability
from gstlo_cli.tl.syntax import And, Formula, Or, Symbol, Then

_OPS = {";": Then, "|": Or, "&": And}


def _split(rng: random.Random, total: int) -> list[int]:
    arity = rng.choice([2, 3]) if total >= 3 else 2
    cuts = sorted(rng.sample(range(1, total), arity - 1))
    return [b - a for a, b in zip([0, *cuts], [*cuts, total], strict=True)]


def _tree(rng: random.Random, count: int, parent: str | None, p_then: float) -> list | str:
    if count == 1:
        return "leaf"
    choices = [op for op in _OPS if op != parent]
    if ";" in choices and rng.random() < p_then:
        op = ";"
    else:
        op = rng.choice([c for c in choices if c != ";"] or choices)
    return [op, *(_tree(rng, part, op, p_then) for part in _split(rng, count))]


def _fill(shape, leaves: list[str]) -> Formula:
    if shape == "leaf":
        return Symbol(leaves.pop())
    op, *children = shape
    return _OPS[op](tuple(_fill(c, leaves) for c in children))


def sample_task(
    rng: random.Random,
    symbols: Sequence[str],
    subgoals: int,
    *,
    distinct: bool = True,
    p_then: float = 0.5,
    max_fsm_nodes: int = 5000,
) -> Formula:
    """One random satisfiable formula with ``subgoals`` symbol occurrences."""
    if subgoals < 1:
        raise ValueError("subgoals must be at least 1")
    if not symbols:
        raise ValueError("at least one symbol is needed")
    if len(set(symbols)) == 1 and subgoals > 1:
        raise ValueError(
            f"one symbol ({symbols[0]}) cannot make a satisfiable {subgoals}-subgoal task"
        )
    pool = sorted(set(symbols))
    for _ in range(10_000):
        shape = _tree(rng, subgoals, None, p_then)
        if distinct and subgoals <= len(pool):
            leaves = rng.sample(pool, subgoals)
        else:
            leaves = [rng.choice(pool) for _ in range(subgoals)]
        formula = _fill(shape, leaves)
        if fsm_size(formula) <= max_fsm_nodes and satisfiability(compile_fsm(formula)).satisfiable:
            return formula
    raise ValueError("could not draw a satisfiable task with these settings")


def sample_tasks(
    symbols: Sequence[str],
    n: int,
    subgoals: int,
    seed: int = 0,
    *,
    distinct: bool = True,
    p_then: float = 0.5,
    exclude: Sequence[Formula | str] = (),
) -> list[Formula]:
    """``n`` different random satisfiable tasks, reproducible by ``seed``.

    ``exclude`` lists tasks not to draw (for "unseen" tasks). Raises ValueError when there are
    not enough different tasks.
    """
    rng = random.Random(seed)
    seen = {str(t) for t in exclude}
    tasks: list[Formula] = []
    for _ in range(max(1000, 50 * n)):
        if len(tasks) == n:
            break
        task = sample_task(rng, symbols, subgoals, distinct=distinct, p_then=p_then)
        if str(task) not in seen:
            seen.add(str(task))
            tasks.append(task)
    if len(tasks) < n:
        raise ValueError(
            f"found only {len(tasks)} different {subgoals}-subgoal tasks over "
            f"{', '.join(sorted(set(symbols)))}; asked for {n}"
        )
    return tasks
