"""Proven states: observations that the success bits alone show to be subgoal states.

Not in the paper. Three rules, each needing nothing but the stored observations, the success bit
and the task formula. End states are exact in any deterministic environment; the other two are
exact where each symbol holds at one observation (Letter World, whose view changes with the
agent's cell alone). Where the view shows more than the agent's cell (Room's keys held,
MiniHack's eaten objects), one symbol holds at several observations, so a necessary or
before-end state may also be a cell that every route takes with the same view (a doorway).
One Room run took two such cells, so these two rules are on by default in Letter World only
(``LearnerConfig.necessary_states``, ``for_env``):

- **End states** (``end_states``). A success is an episode whose task completed exactly at its
  last step, and a task's monitor moves only at a state where some symbol holds
  (``tl.monitor``: a state with no labels changes nothing). So the last observation of every
  success is a state where a symbol holds, one that can end a word of the task
  (``ground.matching.last_symbols``: ``d``, ``a``, ``e`` or ``g`` of ``d&(b;c&f;a)&(e|g)``).
- **Necessary states** (``necessary_states``). A symbol that every word of the task holds
  (``ground.matching.necessary_symbols``: ``d``, ``b``, ``c``, ``f`` and ``a`` there) is visited
  by every success, so its state is among the observations that every stored success of the task
  visits. Other observations may be visited by all of them too (a doorway every route takes, or
  by chance when the successes are few), so the rule takes them only when there are no more of
  them than the task has necessary symbols: then, if each such symbol holds at one observation,
  they are exactly those symbols' states.
- **Before-end states** (``before_end_states``). The same for the successes that end at one end
  state: they all followed words that end in its symbol ``x``, so they all visit the symbols
  that every word ending in ``x`` holds (``necessary_symbols(fsm, ending=x)``, ``x``
  included: ``c``, ``e``, ``d``, ``b`` and ``f`` for ``x = d`` in ``c&((e;d)|(a;g))&(b;f)``).
  ``x`` is not known, but it is one of the task's last symbols, and not a necessary symbol when
  the end state is not among the observations every success visits (every success visits a
  necessary symbol's state). The rule takes the observations those successes all visit when
  there are no more of them than the fewest such symbols any possible ``x`` has (the grounder
  works this bound out from the task FSM): then they are exactly the states of ``x``'s.

Which symbol each proven state is, the matching decides (``ground.matching.extend``, by agreement
with the stored trajectories). Measured on the 30 final checkpoints of the 9 x 9 / 7-letter
protocol and the 6 of Room (docs/benchmarks.md, "Proven states").

Decisions:
- Proven states are read from ``B_P`` when they are asked for (the evaluation at each metrics
  step and at the end), and the grounder keeps those of the moment on a cadence of its own
  (``LearnerConfig.keep_proven_every``), since a success dropped from ``B_P`` (oldest first)
  takes its evidence with it. Neither changes anything the learner does (the
  label-blindness and resume tests hold as they were).
- Grouping: exact duplicates first (``unique_rows``); then, most frequent first, an image joins
  the first group whose representative's ``f_theta`` is at least ``similarity`` to its own (the
  rule the labeling function uses), else it starts a group. End states group only the ``limit``
  most frequent distinct final images (noisy pixels make every image distinct); necessary
  states are read from the latest ``limit`` successes of each task, by exact images (an image
  that differs in one pixel is another observation, so noise makes the rule find nothing rather
  than something wrong).
- Fixed starts: where every episode starts from one view (MiniHack), every success visits
  it, so it is among the common images of any set of successes; a set whose common images
  hold one that starts a success proves nothing (``provable``). Without this, the before-end
  rule took 8 start views in the two MiniHack checkpoints measured, whose end states are many
  images of one object, so that the few successes ending at one image shared little else.
- A group similar to an important state already known (``S_I``, or an end state for the
  necessary ones) is that state, not a new one.
- Cost: both rules over the 12,071 successes stored at the end of a 1 M-step 9 x 9 run took
  0.1 to 0.3 s (two other runs on the 2 cores), once per metrics line and once at the end.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from gstlo_cli.learn.buffers import Trajectory
from gstlo_cli.learn.representation import unique_rows

DEFAULT_LIMIT = 256
NECESSARY_LIMIT = 500


@dataclass
class ProvenState:
    """A group of observations that the stored successes show to be a subgoal state."""

    kind: str
    """``"end"``, ``"necessary"`` or ``"before_end"`` (module docstring)."""
    obs: np.ndarray
    """uint8 [H, W, C]: the group's representative."""
    embedding: np.ndarray
    """float32 [d]: ``f_theta`` of ``obs`` now."""
    episode_id: int
    """The latest stored success that holds the representative (for the evaluator)."""
    t: int
    """Index of the representative in that episode's observations."""
    tasks: tuple[int, ...]
    """Tasks (indices in the grounder's list) whose stored successes show it."""
    successes: int
    """Stored successes that show it (end there; for the other kinds, all those read)."""
    may_be: frozenset[str] = frozenset()
    """The symbols it may be, by its rule (set by the grounder from the task FSMs)."""


def _group(z: np.ndarray, similarity: float) -> tuple[np.ndarray, list[int]]:
    """Greedy grouping of unit rows in order: (group of each row, the rows that head groups)."""
    group_of = np.full(len(z), -1, dtype=np.int64)
    heads: list[int] = []
    for i in range(len(z)):
        if heads:
            sims = z[heads] @ z[i]
            best = int(np.argmax(sims))
            if sims[best] >= similarity:
                group_of[i] = best
                continue
        group_of[i] = len(heads)
        heads.append(i)
    return group_of, heads


def is_known(z: np.ndarray, known: np.ndarray | None, similarity: float) -> bool:
    """The unit row ``z`` is at ``similarity`` of some row of ``known`` (the rule that makes
    two observations one state)."""
    return known is not None and len(known) > 0 and float(np.max(known @ z)) >= similarity


def end_states(
    trajectories: Sequence[Trajectory],
    embed: Callable[[np.ndarray], np.ndarray],
    similarity: float,
    known: np.ndarray | None = None,
    limit: int = DEFAULT_LIMIT,
) -> list[ProvenState]:
    """The end states of the successes among ``trajectories``, most frequent first.

    ``embed``: observations uint8 [N, H, W, C] -> unit rows float32 [N, d] (``f_theta``);
    ``known``: float32 [K, d] embeddings of known important states; groups similar to one of
    them are left out. Failures are ignored (they end at the time limit, anywhere).
    """
    wins = [tr for tr in trajectories if tr.success and len(tr.obs)]
    if not wins:
        return []
    last = np.stack([tr.obs[-1] for tr in wins])
    first, inverse = unique_rows(last)
    counts = np.bincount(inverse, minlength=len(first))
    order = np.argsort(-counts, kind="stable")[: max(1, int(limit))]
    z = np.asarray(embed(last[first[order]]), dtype=np.float32)
    group_of, heads = _group(z, similarity)
    out = []
    for g, h in enumerate(heads):
        if is_known(z[h], known, similarity):
            continue
        members = order[np.flatnonzero(group_of == g)]
        rows = np.flatnonzero(np.isin(inverse, members))
        rep_rows = np.flatnonzero(inverse == order[h])
        latest = wins[int(rep_rows[np.argmax([wins[r].episode_id for r in rep_rows])])]
        out.append(
            ProvenState(
                kind="end",
                obs=last[first[order[h]]].copy(),
                embedding=z[h].copy(),
                episode_id=int(latest.episode_id),
                t=len(latest.obs) - 1,
                tasks=tuple(sorted({int(wins[r].task) for r in rows})),
                successes=len(rows),
            )
        )
    return out


@dataclass
class Common:
    """What every one of some successes visits: distinct images, grouped."""

    obs: np.ndarray
    """uint8 [M, H, W, C]: the images every one of them visits (exact duplicates once)."""
    embedding: np.ndarray
    """float32 [M, d]."""
    heads: list[int]
    """The image that represents each group."""
    t: np.ndarray
    """int [M]: where each image is in the latest of those successes."""
    latest: Trajectory
    successes: int
    starts: bool = False
    """Some of these images is the first observation of one of the successes."""

    def groups(self) -> int:
        return len(self.heads)

    def holds(self, z: np.ndarray, similarity: float) -> bool:
        """Some image here is at ``similarity`` of the unit row ``z``."""
        return is_known(z, self.embedding, similarity)

    def states(
        self, kind: str, task: int, known: np.ndarray | None, similarity: float
    ) -> list[ProvenState]:
        """One proven state per group, less the groups similar to ``known``."""
        out = []
        for h in self.heads:
            if is_known(self.embedding[h], known, similarity):
                continue
            out.append(
                ProvenState(
                    kind=kind,
                    obs=self.obs[h].copy(),
                    embedding=self.embedding[h].copy(),
                    episode_id=int(self.latest.episode_id),
                    t=int(self.t[h]),
                    tasks=(int(task),),
                    successes=self.successes,
                )
            )
        return out


def visited_by_all(
    wins: Sequence[Trajectory],
    embed: Callable[[np.ndarray], np.ndarray],
    similarity: float,
    limit: int = NECESSARY_LIMIT,
) -> Common | None:
    """The images that each of the latest ``limit`` of ``wins`` visits (by episode id), grouped;
    None when there are no trajectories or no such image."""
    wins = sorted((tr for tr in wins if len(tr.obs)), key=lambda tr: tr.episode_id)[
        -max(1, int(limit)) :
    ]
    if not wins:
        return None
    allobs = np.concatenate([tr.obs for tr in wins])
    first, inverse = unique_rows(allobs)
    offsets = np.concatenate([[0], np.cumsum([len(tr.obs) for tr in wins])])
    common: set[int] | None = None
    for j in range(len(wins)):
        seen = set(inverse[offsets[j] : offsets[j + 1]].tolist())
        common = seen if common is None else common & seen
        if not common:
            return None
    ids = np.array(sorted(common), dtype=np.int64)
    z = np.asarray(embed(allobs[first[ids]]), dtype=np.float32)
    _, heads = _group(z, similarity)
    at = inverse[offsets[-2] : offsets[-1]]
    first_seen = {int(inverse[o]) for o in offsets[:-1]}
    return Common(
        starts=bool(first_seen & common),
        obs=allobs[first[ids]],
        embedding=z,
        heads=heads,
        t=np.array([int(np.flatnonzero(at == i)[0]) for i in ids], dtype=np.int64),
        latest=wins[-1],
        successes=len(wins),
    )


def successes_of(trajectories: Sequence[Trajectory], task: int) -> list[Trajectory]:
    return [tr for tr in trajectories if tr.success and tr.task == task and len(tr.obs)]


def necessary_states(
    trajectories: Sequence[Trajectory],
    task: int,
    necessary: int,
    embed: Callable[[np.ndarray], np.ndarray],
    similarity: float,
    known: np.ndarray | None = None,
    limit: int = NECESSARY_LIMIT,
    common: Common | None = None,
) -> list[ProvenState]:
    """The observations every stored success of ``task`` visits (its latest ``limit``
    successes), grouped; none when there are more groups than ``necessary`` (the number of
    symbols every word of the task holds), no such symbol, or one of them starts a success
    (``provable``). Groups similar to ``known`` are left out after the count. ``common``:
    ``visited_by_all`` of those successes when the caller has it already."""
    if necessary < 1:
        return []
    if common is None:
        common = visited_by_all(successes_of(trajectories, task), embed, similarity, limit)
    if not provable(common, necessary):
        return []
    return common.states("necessary", task, known, similarity)


def provable(common: Common | None, bound: int) -> bool:
    """The rule may take these common images: some, no more groups than ``bound``, and none
    that starts one of the successes (where every episode starts from one view, every success
    visits it; then the symbols' states cannot all be among so few, and the rule is off)."""
    return common is not None and not common.starts and 1 <= common.groups() <= bound


def before_end_states(
    trajectories: Sequence[Trajectory],
    task: int,
    end: ProvenState,
    bound: int,
    embed: Callable[[np.ndarray], np.ndarray],
    similarity: float,
    known: np.ndarray | None = None,
    limit: int = NECESSARY_LIMIT,
) -> list[ProvenState]:
    """The observations every stored success of ``task`` that ends at the end state's image
    visits, grouped; none when there are more groups than ``bound`` (module docstring: the
    fewest symbols that every word ending in a symbol ``end`` may be holds, that symbol
    included) or one of them starts a success (``provable``). Groups similar to ``known``
    (``end`` itself among them) are left out after the count."""
    if bound < 1:
        return []
    wins = successes_of(trajectories, task)
    if not wins:
        return []
    # The successes that end at exactly the end state's image (so it is among the images
    # they all visit, and counts towards the bound).
    mine = [tr for tr in wins if np.array_equal(tr.obs[-1], end.obs)]
    common = visited_by_all(mine, embed, similarity, limit)
    if not provable(common, bound):
        return []
    return common.states("before_end", task, known, similarity)
