"""End states: the last observations of stored successes, which are always subgoal states.

Why (not in the paper): a success is an episode whose task completed exactly at its last
step, and a task's monitor moves only at a state where some symbol holds (``tl.monitor``: a
state with no labels changes nothing). So the final observation of every success is a state
where a symbol holds; which one, the matching decides (``ground.matching.extend``). The rule
needs nothing but the observations and the success bit, and it is exact in a deterministic
environment. It finds the symbols that can end a word of the task (``d``, ``a``, ``e`` and
``g`` of ``d&(b;c&f;a)&(e|g)``); the others still come from the rebuilt FSM only.

On the 30 final checkpoints of the 9 x 9 / 7-letter protocol (docs/benchmarks.md, "End
states"), the stored successes of every run ended at letters only, and the letters they
ended at held on average 0.91 of the symbols against the rebuilt trees' 0.75.

Decisions:
- End states are read from ``B_P`` when they are asked for, not kept by the learner: they
  change nothing it learns (the label-blindness and resume tests hold as they were), and a
  success dropped from ``B_P`` (oldest first) takes its end state with it unless another
  stored success ends there.
- Grouping: exact duplicates first (``unique_rows``); then, most frequent first, an image
  joins the first group whose representative's ``f_theta`` is at least ``similarity`` to its
  own (the rule the labeling function uses), else it starts a group. Only the ``limit`` most
  frequent distinct images are grouped (noisy pixels make every image distinct).
- A group similar to an important state already in ``S_I`` is that state, not a new one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from gstlo_cli.learn.buffers import Trajectory
from gstlo_cli.learn.representation import unique_rows

DEFAULT_LIMIT = 256


@dataclass
class EndState:
    """A group of final observations of stored successes."""

    obs: np.ndarray
    """uint8 [H, W, C]: the group's representative (its most frequent image)."""
    embedding: np.ndarray
    """float32 [d]: ``f_theta`` of ``obs`` now."""
    episode_id: int
    """The latest stored success that ends at the representative (for the evaluator)."""
    t: int
    """Index of the representative in that episode's observations (its last)."""
    tasks: tuple[int, ...]
    """Tasks (indices in the grounder's list) with a stored success ending in the group."""
    successes: int
    """Stored successes that end in the group."""


def end_states(
    trajectories: Sequence[Trajectory],
    embed: Callable[[np.ndarray], np.ndarray],
    similarity: float,
    known: np.ndarray | None = None,
    limit: int = DEFAULT_LIMIT,
) -> list[EndState]:
    """The end states of the successes among ``trajectories``, most frequent first.

    ``embed``: observations uint8 [N, H, W, C] -> unit rows float32 [N, d] (``f_theta``);
    ``known``: float32 [K, d] embeddings of ``S_I``; groups similar to one of them are left out.
    Failures are ignored (they end at the time limit, anywhere).
    """
    wins = [tr for tr in trajectories if tr.success and len(tr.obs)]
    if not wins:
        return []
    last = np.stack([tr.obs[-1] for tr in wins])
    first, inverse = unique_rows(last)
    counts = np.bincount(inverse, minlength=len(first))
    order = np.argsort(-counts, kind="stable")[: max(1, int(limit))]
    z = np.asarray(embed(last[first[order]]), dtype=np.float32)
    group_of = np.full(len(order), -1, dtype=np.int64)
    heads: list[int] = []  # position in ``order`` of each group's representative
    for i in range(len(order)):
        if heads:
            sims = z[heads] @ z[i]
            best = int(np.argmax(sims))
            if sims[best] >= similarity:
                group_of[i] = best
                continue
        group_of[i] = len(heads)
        heads.append(i)
    out = []
    for g, h in enumerate(heads):
        if known is not None and len(known) and float(np.max(known @ z[h])) >= similarity:
            continue
        members = {int(order[i]) for i in np.flatnonzero(group_of == g)}
        rows = np.flatnonzero(np.isin(inverse, list(members)))
        rep_rows = np.flatnonzero(inverse == order[h])
        latest = wins[int(rep_rows[np.argmax([wins[r].episode_id for r in rep_rows])])]
        out.append(
            EndState(
                obs=last[first[order[h]]].copy(),
                embedding=z[h].copy(),
                episode_id=int(latest.episode_id),
                t=len(latest.obs) - 1,
                tasks=tuple(sorted({int(wins[r].task) for r in rows})),
                successes=len(rows),
            )
        )
    return out
