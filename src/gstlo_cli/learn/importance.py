"""Importance function ``L_omega`` and the discovery of important states (Section IV-C1, eq. 5).

``L_omega : R^d -> [0, 1]`` is three fully connected layers of 64 units with a sigmoid output
(Appendix E), applied to ``f_theta(s)``. The return of a pre-processed segment ``tau~`` (``pre_FR``,
eq. 6) is ``R(tau~) = sum_t gamma^t L_omega(f_theta(tau~[t]))``, ``t = 1 .. len``. Eq. 5 as
printed is the probability that a positive segment's return beats a negative one's,
``exp(R_P) / (exp(R_P) + exp(R_N)) = sigmoid(R_P - R_N)``: it is *maximised*, so the loss here is
its negative log, ``softplus(R_N - R_P)``, averaged over random (positive, negative) pairs.

Decisions (the paper is silent or the probe of DESIGN.md section 5 showed a need):
- ``l1_penalty`` (default 0.05, 0 turns it off): ``+ l1_penalty * mean L_omega`` over the states
  of the batch's table, so only the few states that explain success keep a high importance.
- Candidates: distinct states of the positive segments with ``L_omega >= kappa`` that are not
  the working node's own state or an ancestor's; near-duplicates (cosine similarity >=
  ``similarity``) are merged, keeping the most important.
- Peaks (``peak_fraction``, default 0.5, 0 turns it off): a candidate must also be a local
  maximum of ``L_omega`` along the positive trajectories (at least as important as the states
  just before and after it) in at least that fraction of its visits. ``f_theta`` puts
  neighbouring cells close together, so the cells from which the runs step onto a subgoal
  inherit much of its importance; without this test they pass ``kappa`` too, and since they
  come *before* the subgoal on the way to it (and the subgoal that completes the task is the
  final state, which a cover does not count), the cover rule chose them (the 9 x 9 run of
  ``(f|a|d)&(b|g|c;e)`` expanded ``v0`` into two cells next to ``e``).
- Lift (``min_lift``, default 0, off): a candidate must also be visited by at least
  ``min_lift`` more of the node's positive trajectories (as a fraction) than of its negative
  ones. Eq. 5 with the L1 penalty on the table's mean saturates: every state that positives
  visit a little more often than negatives ends near 1, and the cells of the route that
  every run takes from the node, successful or not, passed ``kappa`` like the letters.
  Tried at 0.2 and not kept: on the 9 x 9 / 7-letter protocol (seed 0) the first three tasks
  ended at 0.43, 0.57 and 0.57 against 1.00, 0.71 and 0.57 without it. Where ``pi_exp``
  finishes from a node almost every time, the few (or borrowed) failures pass the next letter
  about as often as the successes, and the node of ``e`` in ``(f|a|d)&(b|g|c;e)`` was given up
  on with 3,974 successes and no candidate left.
- Tried and not kept: making every state on which two positives ended a candidate, whatever
  ``L_omega`` gives it (the success bit says the task was completed there, while eq. 5 may
  credit the cell before it more: 0.997 against 0.0 for ``c`` in a 7 x 7 run of ``(a;b)|c``).
  It made ``v0`` expand into the final states before ``L_omega`` had found the first subgoal
  (``b`` of ``a;b`` looked like a first subgoal), on the tiny ``a;b`` world as well.
- Which candidates come *next* to the working node (``next_rule``):
  ``"cover"`` (default): a minimal set of candidates such that (at least ``coverage`` of) the
  positive trajectories visit one of them before their final state; among equally small sets,
  those that reach the most positives (``cover_tie_break = "coverage"``), and among these the
  one that tends to come first (it occurs before the competitor's last visit most often). With
  ``"earliest"`` (the rule before 2026-12-15) coverage is not compared: the cell from which
  most runs step onto a letter reached 90 % of them like the letter, came first, and won.
  A candidate that *is* the final state (the subgoal that completes the task) becomes next only
  where the task's word lengths allow a completion at that depth, and a positive counts as
  ending on it only when it met no candidate on the way (b ends the a;b runs of (a;b)|c, but
  only after a). When no continuing cover exists, a minimal set of candidates each passed on
  the way *or* ending the task must reach ``coverage`` of the positives (the mixed {a, c} of
  (a;b)|c); among equally small sets, the one the runs meet first. Either way, a candidate that
  ends at least two of the positives the chosen set misses is added (the minority branch c of
  (a;b)|c when most successes go via a).
  ``"importance"``: every candidate is next (the paper's literal rule).
- ``skip_early_endings`` (default True): where the task's word lengths do not let a child at
  this depth complete the task, a positive that ends with no candidate on the way must have met
  a subgoal *before* the working node's state was reached (the FF path to a node passes letters
  the rebuild does not know yet: ``a`` on the way to ``g`` in ``(f|a|d)&((b|g|c);e)``, after
  which ``e`` alone completes). Such a run says nothing about what comes next here, and it is
  left out of the cover, whose coverage is then counted over the other positives. Without this,
  such runs kept every cover below ``coverage`` and the node was given up on.
- ``room_for_rest`` (default True): a candidate passed on the way is a *continuing* child, so
  the task needs at least ``rest`` more subgoals after it (the fewest that any longer word
  adds at that depth), and each takes at least one step (one subgoal per state). A visit
  counts as "passed on the way" only where the run goes on for at least ``rest`` steps after
  it. The cells from which the runs step onto a letter that completes the task at once are no
  subgoals, but they are visited in nearly every positive right before its end, and eq. 5
  gives them as much importance as the letter (both are in every positive; the 9 x 9 run of
  ``(g&e|d&b)&a&c|f`` expanded ``v0`` into ``f`` and two cells next to it, since their
  continuing cover beat the completing ``f``). With ``rest = 3`` there (the long branch needs
  3 more letters) those visits no longer count. Assumes one subgoal per step: turn it off for
  environments whose states can carry two labels at once.
- ``completing_first`` (default True): where a child may complete the task and may be followed
  by more subgoals, a candidate that ends at least two positives with no candidate on the way
  completes the task from here. Every positive that ends on it is then explained by it, also
  when it passed other candidates before (the cells next to ``f`` that the runs of
  ``(g&e|d&b)&a&c|f`` wander over before stepping onto it, even 3 or more steps before the end).
  The continuing cover is sought among the other positives only (at least two of them), and
  left out when no set reaches ``coverage`` of them. Before, such cells formed a continuing
  cover of 96 % of all runs and became children of ``v0``, and their nodes cost some 250 k steps
  of a 9 x 9 run. ``b`` of ``(a;b)|c`` always has ``a`` on the way, so it never completes alone.
- ``fill_branching`` (default False, tried and not kept on): a cover is a *minimal* set, but in
  a task with ``&`` every run passes every operand, so one letter may cover all runs although
  others come first in many of them (at the reopened ``v0`` of ``(f|a|d)&(b|g|c;e)``, ``c`` was
  on all 59 runs and the first letter of 33; ``d`` of 11, ``f`` of 7, ``a`` of 3). When the
  decision (with the children a reopened node has already) is smaller than the number of next
  symbols of every task prefix of that depth that has at least as many, it is filled up to the
  smallest such number with the candidates the runs meet first most often (each the first in at
  least 2 runs and ``FILL_MIN_FRACTION`` of them). A run counts for the letter it meets first
  only if it is done with that letter before it meets another candidate: ``e`` of ``c;e``, met
  before ``c``, comes again after ``c``. Such a node would otherwise be reopened later. Off by
  default: in the 9 x 9 run of ``(f|a|d)&(b|g|c;e)`` it filled ``v0`` with a cell next to ``e``
  (candidates met first include such cells as well as letters), and that run ended at 0.57
  against 0.86 without it (one seed, and the number of FF heads changed in the same run).
  Rerun on the 12 cells of seeds 3 and 4 of that protocol at 400 steps of eq. 5 per period
  (2026-12-17): 0.74 against 0.70 side by side (95 % bootstrap interval of the difference
  -0.15 to +0.20; 5 higher, 4 equal, 3 lower). It grounds every first letter at once where
  they are the candidates, and fills ``S_I`` with cells next to letters where those are
  (146 important states against 128, 62 and 59 of them letters).
- ``max_cover_size`` (default None): the largest set tried as a cover; None takes the task's
  branching at the node's depth (the most next symbols any prefix of that length has in the
  task language; 6 at ``v0`` of ``(f|a|d)&(b|g|c;e)``) but never fewer than ``MIN_COVER_SIZE``
  = 3, since a node may be followed, as the runs observe it, by a symbol of another branch
  (after ``a`` in ``(a;b)|c`` the runs end on ``b`` or on ``c``, though the task language has
  only ``b`` there); an int fixes it for every node.
- ``gamma`` (default 0.99): the paper gives none for eq. 5.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

from gstlo_cli.learn.networks import mlp
from gstlo_cli.learn.pre_fr import _unit, visits

NextRule = Literal["cover", "importance"]
DiscountBy = Literal["time", "position"]
CoverTieBreak = Literal["coverage", "earliest"]


@dataclass
class ImportanceConfig:
    """Hyperparameters of ``L_omega`` and of the discovery step (Section IV-C1, eq. 5)."""

    hidden_sizes: tuple[int, ...] = (64, 64, 64)
    """Fully connected layers before the sigmoid output (Appendix E: three of 64)."""
    gamma: float = 0.99
    """Discount of the segment returns of eq. 5 / 6 (the paper gives none)."""
    discount_by: DiscountBy = "time"
    """Exponent of gamma for a kept state: "time" since the segment's start (eq. 3 exactly) or
    "position" in the segment after repeats are removed (eq. 6 / 5 as printed)."""
    lr: float = 1e-3
    """Adam learning rate."""
    steps_per_round: int = 400
    """Gradient steps of eq. 5 per training period T (Algorithm 1, line 18; the paper gives no
    number). ``L_omega`` is reset at each new working node. Trained afresh on the stored
    trajectories of the working nodes of 6 checkpoints (9 x 9, 2026-12-16), the first state
    passed kappa after 3, 3, 3 and 7 rounds of 50 steps and not within 8 rounds at the other
    two nodes (a round is about 8 k environment steps there); with 400 steps, after 1, 1, 1, 1,
    2 and 5 rounds, spurious candidates (cells that are no letter) as early as true ones. In
    the learner, on the 24 cells of seeds 0 to 3 of the 9 x 9 / 7-letter protocol side by side,
    400 gave 0.78 against 0.68 with 50 (+0.10, 95 % bootstrap interval +0.01 to +0.18; 12
    higher, 7 equal, 5 lower). On Room 11 x 11 the two tasks that found the most states gave
    0.60 and 0.40 against 0.40 and 0.40, and two that never find one stayed at 0.00. 400 is
    the default since 2026-12-17; 50, the default before, is a config away
    (docs/benchmarks.md)."""
    pairs_per_step: int = 128
    """(positive, negative) segment pairs per gradient step."""
    l1_penalty: float = 0.05
    """Weight of the L1 penalty on mean importance (DESIGN.md section 5 probe); 0 turns it off."""
    kappa: float = 0.8
    """Importance threshold: a state with ``L_omega >= kappa`` is a candidate important state."""
    max_trajectories: int = 64
    """Positive and (separately) negative trajectories selected per training period (step 1)."""
    min_positive: int = 5
    """Conditioned positive trajectories needed before L_omega is trained at a working node."""
    next_rule: NextRule = "cover"
    """How discovered states are judged next to the working node (see module docstring)."""
    coverage: float = 0.9
    """Fraction of positive trajectories a "cover" set must reach before their final state."""
    cover_tie_break: CoverTieBreak = "coverage"
    """Among equally small covers: "coverage", those reaching the most positives first, then
    the one that comes first; "earliest", the one that comes first (module docstring)."""
    max_cover_size: int | None = None
    """Largest candidate set tried as a cover; None: the task's branching at the node's depth,
    at least ``MIN_COVER_SIZE``."""
    peak_fraction: float = 0.5
    """A candidate must be a local maximum of L_omega along the positive trajectories in at
    least this fraction of its visits (module docstring); 0 turns the test off."""
    min_lift: float = 0.0
    """A candidate must be visited by a larger fraction of the node's positive trajectories
    than of its negative ones, by at least this much (module docstring); 0 turns it off."""
    skip_early_endings: bool = True
    """Leave out of a continuing cover the positives that end with no candidate on the way at
    a depth where the task cannot end (module docstring)."""
    completing_first: bool = True
    """Where a child may complete the task, candidates that end at least two positives with no
    candidate on the way are completing children, and the positives ending on them are not
    asked for a continuing cover (module docstring)."""
    fill_branching: bool = False
    """Fill a decision up to the fewest children the task's shape allows at the node's depth,
    with the candidates the runs meet first most often (module docstring; off by default)."""
    room_for_rest: bool = True
    """A state passed on the way counts for a continuing child only where the run goes on for
    at least one step per subgoal that must still follow it (module docstring)."""
    reset_per_node: bool = True
    """Re-initialise L_omega whenever a new working node is chosen (its targets change)."""


class ImportanceNet(nn.Module):
    """``L_omega``: embeddings [N, d] -> importance [N] in [0, 1]."""

    def __init__(self, dim: int, hidden_sizes: tuple[int, ...] = (64, 64, 64)) -> None:
        super().__init__()
        self.body = mlp([dim, *hidden_sizes, 1])

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.body(z)).squeeze(-1)


def pad_segments(segments: list[np.ndarray], fill: int = -1) -> np.ndarray:
    """int64 [n, max_len] of the segments' entries, ``fill`` where a segment is shorter."""
    n = len(segments)
    width = max((len(s) for s in segments), default=0)
    out = np.full((n, max(width, 1)), fill, dtype=np.int64)
    for i, s in enumerate(segments):
        out[i, : len(s)] = s
    return out


def segment_exponents(segment: np.ndarray, discount_by: DiscountBy) -> np.ndarray:
    """Exponents ``t`` of ``gamma^t`` for the kept indices of one ``pre_fr`` segment."""
    if discount_by == "time":
        return (segment - segment[0] + 1).astype(np.int64) if len(segment) else segment
    if discount_by == "position":
        return np.arange(1, len(segment) + 1, dtype=np.int64)
    raise ValueError(
        f"ImportanceConfig.discount_by must be 'time' or 'position', got {discount_by!r}"
    )


class Importance:
    """``L_omega`` with its optimiser: ``train`` on eq. 5, ``values`` for discovery."""

    def __init__(self, dim: int, config: ImportanceConfig | None = None, seed: int = 0) -> None:
        self.config = config if config is not None else ImportanceConfig()
        self.dim = int(dim)
        self.seed = int(seed)
        self.n_resets = 0
        self.reset()

    def reset(self) -> None:
        """Fresh weights (deterministic in ``seed`` and the number of resets)."""
        g = torch.Generator().manual_seed(self.seed * 1000 + self.n_resets)
        self.net = ImportanceNet(self.dim, tuple(self.config.hidden_sizes))
        with torch.no_grad():
            for p in self.net.parameters():
                if p.dim() > 1:
                    nn.init.kaiming_uniform_(p, a=5**0.5, generator=g)
                else:
                    p.uniform_(-0.05, 0.05, generator=g)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=self.config.lr, foreach=True)
        self.n_resets += 1

    @torch.no_grad()
    def values(self, embeddings: np.ndarray) -> np.ndarray:
        """``L_omega(f_theta(s))`` for rows of ``embeddings``: float32 [N]."""
        if len(embeddings) == 0:
            return np.zeros(0, dtype=np.float32)
        return self.net(torch.as_tensor(np.asarray(embeddings, dtype=np.float32))).numpy()

    def train(
        self,
        table: np.ndarray,
        positive: list[tuple[np.ndarray, np.ndarray]],
        negative: list[tuple[np.ndarray, np.ndarray]],
        rng: np.random.Generator,
        steps: int | None = None,
    ) -> dict[str, float]:
        """Gradient steps on eq. 5 (maximised; loss ``softplus(R_N - R_P)``) plus the L1 penalty.

        ``table``: float [U, d] embeddings of the distinct states; ``positive`` / ``negative``:
        pre-processed segments as ``(row ids into table, exponents of gamma)`` pairs.
        """
        cfg = self.config
        if not positive or not negative:
            return {}
        steps = cfg.steps_per_round if steps is None else steps
        z = torch.as_tensor(np.asarray(table, dtype=np.float32))
        pos = torch.as_tensor(pad_segments([p[0] for p in positive]))
        neg = torch.as_tensor(pad_segments([n[0] for n in negative]))
        disc_p = _discounts(pos, pad_segments([p[1] for p in positive], 0), cfg.gamma)
        disc_n = _discounts(neg, pad_segments([n[1] for n in negative], 0), cfg.gamma)
        loss_v = contrast_v = 0.0
        for _ in range(steps):
            ip = torch.as_tensor(rng.integers(0, len(positive), cfg.pairs_per_step))
            ineg = torch.as_tensor(rng.integers(0, len(negative), cfg.pairs_per_step))
            imp = self.net(z)  # [U]
            r_p = (imp[pos[ip].clamp(min=0)] * disc_p[ip]).sum(1)
            r_n = (imp[neg[ineg].clamp(min=0)] * disc_n[ineg]).sum(1)
            contrast = nn.functional.softplus(r_n - r_p).mean()
            loss = contrast + cfg.l1_penalty * imp.mean()
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            loss_v, contrast_v = float(loss.detach()), float(contrast.detach())
        with torch.no_grad():
            imp = self.net(z)
            r_p = (imp[pos.clamp(min=0)] * disc_p).sum(1)
            r_n = (imp[neg.clamp(min=0)] * disc_n).sum(1)
            win = float((r_p.mean() > r_n[:, None]).float().mean()) if len(r_n) else 0.0
        return {
            "importance_loss": loss_v,
            "importance_contrast": contrast_v,
            "importance_mean": float(imp.mean()),
            "importance_win_rate": win,
        }

    def state_dict(self) -> dict:
        return {
            "net": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "n_resets": self.n_resets,
        }

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.n_resets = int(state["n_resets"])


def _discounts(padded: torch.Tensor, exponents: np.ndarray, gamma: float) -> torch.Tensor:
    t = torch.as_tensor(exponents, dtype=torch.float32)
    return gamma**t * (padded >= 0).float()


def select_candidates(
    table: np.ndarray,
    importance: np.ndarray,
    kappa: float,
    similarity: float,
    exclude: np.ndarray | None = None,
) -> np.ndarray:
    """Row ids of ``table`` that are candidate important states, most important first.

    A row qualifies when ``importance >= kappa`` and it is not similar (cosine >= ``similarity``)
    to any row of ``exclude`` (the working node's state and its ancestors') nor to a more
    important candidate already chosen.
    """
    order = np.argsort(-importance, kind="stable")
    order = order[importance[order] >= kappa]
    if order.size == 0:
        return order.astype(np.int64)
    z = _unit(table[order])
    ok = np.ones(order.size, dtype=bool)
    if exclude is not None and len(exclude):
        ok &= ~((z @ _unit(exclude).T) >= similarity).any(axis=1)
    sim = z @ z.T >= similarity
    chosen: list[int] = []
    for i in range(order.size):
        if ok[i] and not any(sim[i, j] for j in chosen):
            chosen.append(i)
    return order[np.array(chosen, dtype=np.int64)] if chosen else order[:0]


@dataclass
class NextDecision:
    """Which candidates are next to the working node, and the evidence for it."""

    next: list[int]
    """Positions (into the candidate list) judged next to the working node."""
    completing: bool
    """True when some of them were chosen because they complete the task (final states)."""
    coverage: float
    """Fraction of positive trajectories the chosen set reaches."""


def next_states(
    candidates: np.ndarray,
    trajectories: list[np.ndarray],
    similarity: float,
    config: ImportanceConfig,
    completing_allowed: bool = True,
    continuing_allowed: bool = True,
    cover_size: int | None = None,
    start: np.ndarray | None = None,
    rest: int = 1,
    branchings: Sequence[int] = (),
    known: int = 0,
) -> NextDecision:
    """Decide which candidates come next to the working node (``next_rule``, module docstring).

    ``candidates``: float [C, d] embeddings; ``trajectories``: embeddings [T_i, d] of the
    positive trajectories conditioned on the working node, cut where its state was reached.
    ``completing_allowed`` / ``continuing_allowed``: whether the task's word lengths allow a
    child at this depth to complete the task / to be followed by more subgoals.
    ``cover_size``: the task's branching at this depth; the largest cover tried when
    ``config.max_cover_size`` is None is the larger of it and ``MIN_COVER_SIZE``. ``start``: the
    embedding of the working node's own important state; a positive that ends at it (or has no
    step after the cut) ended where the node was reached and says nothing about what comes
    next, so it is left out. ``rest``: the fewest subgoals a continuing child still needs
    (``room_for_rest``): a visit counts as passed on the way only with ``rest`` steps after it.
    ``branchings``: how many next symbols each task prefix of this depth has; ``known``: the
    children the node has already (a reopened node). With ``fill_branching``, a decision with
    fewer children than every prefix that could hold it is filled up with the candidates the
    runs meet first (module docstring).
    """
    trajectories = [
        z
        for z in trajectories
        if len(z) > 1 and (start is None or not visits(z[-1:], start, similarity).size)
    ]
    n_c = len(candidates)
    if n_c == 0 or not trajectories:
        return NextDecision([], False, 0.0)
    if config.next_rule == "importance":
        return NextDecision(list(range(n_c)), False, 1.0)
    if config.next_rule != "cover":
        raise ValueError(
            f"ImportanceConfig.next_rule must be 'cover' or 'importance', got {config.next_rule!r}"
        )
    cu = _unit(candidates)
    n_t = len(trajectories)
    first = np.full((n_t, n_c), np.inf)
    last = np.full((n_t, n_c), -np.inf)
    at_end = np.zeros((n_t, n_c), dtype=bool)
    room = max(1, int(rest)) if config.room_for_rest else 1
    for i, z in enumerate(trajectories):
        hit = _unit(z) @ cu.T >= similarity  # [T, C]
        at_end[i] = hit[-1]
        # neither the working node's own state nor the last `room` states (the final one
        # included): a continuing child needs `room` more steps for the subgoals after it
        body = hit[1 : len(hit) - room]
        if body.shape[0]:
            any_hit = body.any(axis=0)
            f = body.argmax(axis=0)
            lst = body.shape[0] - 1 - body[::-1].argmax(axis=0)
            first[i, any_hit] = f[any_hit] + 1
            last[i, any_hit] = lst[any_hit] + 1
    present = np.isfinite(first)
    if config.skip_early_endings and not completing_allowed:
        keep = present.any(axis=1)
        if not keep.any():
            return NextDecision([], False, 0.0)
        first, last, at_end, present = first[keep], last[keep], at_end[keep], present[keep]
    largest = config.max_cover_size or max(MIN_COVER_SIZE, cover_size or 0)
    largest = min(int(largest), n_c)
    # A positive "ends on" a candidate only when it met no candidate on the way: b ends the
    # a;b runs of (a;b)|c, but only after a, so b does not complete the task from here.
    final = at_end

    def fill(decision: NextDecision) -> NextDecision:
        if not config.fill_branching or not decision.next:
            return decision
        return _fill_branching(decision, first, last, final, completing_allowed, branchings, known)

    if continuing_allowed:
        at_end = at_end & ~present.any(axis=1, keepdims=True)
    ends_here = at_end if completing_allowed else np.zeros_like(at_end)
    alone = np.flatnonzero(at_end.sum(axis=0) >= 2) if completing_allowed else []
    if config.completing_first and continuing_allowed and len(alone):
        return fill(
            _completing_first(list(map(int, alone)), final, present, first, last, largest, config)
        )
    if continuing_allowed:
        for k in range(1, largest + 1):
            covers = _covers(present, k, config.coverage)
            if covers:
                best, cov = _earliest(covers, first, last, config.cover_tie_break)
                return fill(_with_completing_rest(list(best), present | ends_here, ends_here, cov))
    if completing_allowed:
        # A candidate reaches a positive where it is passed on the way (when more subgoals may
        # follow at this depth) or where it ends the task: c of (a;b)|c ends the task, a is
        # passed on the way to b, and neither kind alone may reach enough of the positives.
        end_time = np.array([len(z) - 1 for z in trajectories], dtype=float)[:, None]
        reach = np.where(at_end, end_time, np.inf)
        if continuing_allowed:
            reach = np.minimum(reach, first)
        reached = np.isfinite(reach)
        for k in range(1, largest + 1):
            covers = []
            for s, cov in _covers(reached, k, config.coverage):
                hit = reached[:, list(s)].any(axis=1)
                # the next subgoals are the first important states a run meets
                when = reach[:, list(s)].min(axis=1)[hit].mean()
                covers.append((s, cov, float(when)))
            if covers:
                if config.cover_tie_break == "coverage":
                    best, cov, _ = min(covers, key=lambda c: (-c[1], c[2], c[0]))
                else:
                    best, cov, _ = min(covers, key=lambda c: (c[2], -c[1], c[0]))
                return fill(_with_completing_rest(list(best), reached, ends_here, cov, True))
    return NextDecision([], False, 0.0)


FILL_MIN_FRACTION = 0.05
"""``fill_branching`` adds a candidate only when it is met first in at least 2 runs and this
fraction of them."""


def _fill_branching(
    decision: NextDecision,
    first: np.ndarray,
    last: np.ndarray,
    final: np.ndarray,
    completing_allowed: bool,
    branchings: Sequence[int],
    known: int,
) -> NextDecision:
    """``fill_branching``: add the candidates met first most often until the node has as many
    children as the fewest any task prefix of its depth could have (one with at least as many
    next symbols as it has now)."""
    have = len(decision.next) + known
    need = min((n for n in branchings if n >= have), default=have)
    if need <= have:
        return decision
    when = first
    if completing_allowed:
        # the final state comes after every state passed on the way
        when = np.minimum(first, np.where(final, 1e9, np.inf))
    # A letter met first counts only when the run is done with it before it meets another
    # candidate: e of c;e, met before c, is met again after c (here or at the end).
    latest = np.where(final, 1e9, last)
    counts = np.zeros(first.shape[1], dtype=np.int64)
    for i in np.flatnonzero(np.isfinite(when).any(axis=1)):
        j = int(np.argmin(when[i]))
        others = np.delete(when[i], j)
        if not others.size or latest[i, j] < others.min():
            counts[j] += 1
    floor = max(2, FILL_MIN_FRACTION * len(first))
    order = [int(j) for j in np.argsort(-counts, kind="stable") if counts[j] >= floor]
    extra = [j for j in order if j not in decision.next][: need - have]
    if not extra:
        return decision
    chosen = decision.next + extra
    reached = np.isfinite(when[:, chosen]).any(axis=1)
    return NextDecision(chosen, decision.completing, max(decision.coverage, float(reached.mean())))


def _completing_first(
    completes: list[int],
    final: np.ndarray,
    present: np.ndarray,
    first: np.ndarray,
    last: np.ndarray,
    largest: int,
    config: ImportanceConfig,
) -> NextDecision:
    """``completing_first``: ``completes`` each ended at least two positives with no candidate
    on the way, so they complete the task from here. Every positive that ends on one of them is
    explained by it, whatever it passed on the way; the continuing cover is sought among the
    others (at least two), and is left out when none reaches ``coverage`` of them."""
    explained = final[:, completes].any(axis=1)
    covered = explained.copy()
    chosen = list(completes)
    rest = ~explained
    if rest.sum() >= 2:
        for k in range(1, largest + 1):
            covers = _covers(present[rest], k, config.coverage)
            if covers:
                best, _ = _earliest(covers, first[rest], last[rest], config.cover_tie_break)
                chosen = [int(j) for j in best] + [j for j in chosen if j not in best]
                covered |= present[:, list(best)].any(axis=1)
                break
    return NextDecision(chosen, True, float(covered.mean()))


def _with_completing_rest(
    chosen: list[int],
    reached_by: np.ndarray,
    ends_here: np.ndarray,
    coverage: float,
    completing: bool = False,
) -> NextDecision:
    """``chosen``, plus the candidates that end the task on positives ``chosen`` misses.

    A minority branch that completes at once (c of (a;b)|c when most successes go through a)
    would otherwise be lost. A candidate is added when at least two missed positives end on it.
    """
    reached = reached_by[:, chosen].any(axis=1)
    missed = ~reached
    completing = completing or bool(ends_here[reached][:, chosen].any())
    if missed.sum() >= 2:
        counts = ends_here[missed].sum(axis=0)
        extra = [int(j) for j in np.argsort(-counts, kind="stable") if counts[j] >= 2]
        extra = [j for j in extra if j not in chosen]
        if extra:
            chosen = chosen + extra
            coverage = float((reached | ends_here[:, extra].any(axis=1)).mean())
            completing = True
    return NextDecision(chosen, completing, coverage)


MIN_COVER_SIZE = 3
"""The smallest "largest cover" when it follows the task's branching (module docstring)."""

MAX_TIED_COVERS = 64
"""``_earliest`` compares covers pairwise: beyond this many, only the best covering are compared."""


def _covers(hits: np.ndarray, k: int, coverage: float) -> list[tuple[tuple[int, ...], float]]:
    """Every ``k``-subset of the columns of ``hits`` (bool [runs, candidates]) whose union
    reaches at least ``coverage`` of the runs, with that fraction, in combinations order.

    The runs a candidate reaches are one Python int used as a bit set, so a union is ``|`` and
    its size ``int.bit_count``: the large branchings of ``v0`` (6 next symbols, 20 candidates
    give 38,760 sets) stay cheap. The subsets are walked in combinations order, and a partial
    one is dropped (with every subset that extends it) when its union and the largest columns
    that could still join it together cannot reach the coverage: the answer is the same as
    checking every subset, but where no cover exists (a MiniHack ``v0`` had 871 candidates,
    each reaching few runs) little is walked. Before, 50 such candidates and sizes up to 6
    took 58 s in this function.
    """
    n_t, n_c = hits.shape
    if k < 1 or k > n_c:
        return []
    weights = 1 << np.arange(n_t, dtype=object)
    cols = [int(weights[hits[:, j]].sum()) for j in range(n_c)]
    sizes = [c.bit_count() for c in cols]
    need = coverage * n_t
    # best[j][r]: the sum of the r largest column sizes among columns j, j + 1, ... (r <= k)
    best = [[0] * (k + 1) for _ in range(n_c + 1)]
    top: list[int] = []
    for j in range(n_c - 1, -1, -1):
        top = sorted([*top, sizes[j]], reverse=True)[:k]
        row = best[j]
        for r in range(1, k + 1):
            row[r] = row[r - 1] + (top[r - 1] if r <= len(top) else 0)
    out: list[tuple[tuple[int, ...], float]] = []
    chosen: list[int] = []

    def walk(first: int, union: int) -> None:
        left = k - len(chosen)
        if left == 0:
            c = union.bit_count()
            if c >= need:
                out.append((tuple(chosen), c / n_t))
            return
        for j in range(first, n_c - left + 1):
            if union.bit_count() + best[j][left] < need:
                return  # best[j'] <= best[j] for every later j': they fall short too
            chosen.append(j)
            walk(j + 1, union | cols[j])
            chosen.pop()

    walk(0, 0)
    return out


def lift(n_rows: int, positive: list[np.ndarray], negative: list[np.ndarray]) -> np.ndarray:
    """float [n_rows]: fraction of ``positive`` sequences (row ids) that visit each row minus
    the fraction of ``negative`` ones (``min_lift``)."""
    out = np.zeros(n_rows, dtype=np.float64)
    for seqs, sign in ((positive, 1.0), (negative, -1.0)):
        if not seqs:
            continue
        seen = np.zeros(n_rows, dtype=np.float64)
        for seq in seqs:
            seen[np.unique(np.asarray(seq, dtype=np.int64))] += 1.0
        out += sign * seen / len(seqs)
    return out


def peaks(values: np.ndarray, sequences: list[np.ndarray], fraction: float) -> np.ndarray:
    """bool [U]: rows of the table that are local maxima of ``values`` in at least ``fraction``
    of their visits along ``sequences`` (row ids in time order; ``peak_fraction``).

    A visit is a local maximum when its value is at least that of the states just before and
    just after it (a sequence's ends compare with their one neighbour). Rows never visited are
    False; ``fraction <= 0`` makes every row True.
    """
    n = len(values)
    if fraction <= 0:
        return np.ones(n, dtype=bool)
    visits = np.zeros(n, dtype=np.int64)
    tops = np.zeros(n, dtype=np.int64)
    for seq in sequences:
        seq = np.asarray(seq, dtype=np.int64)
        if seq.size == 0:
            continue
        v = values[seq]
        top = np.ones(seq.size, dtype=bool)
        top[1:] &= v[1:] >= v[:-1]
        top[:-1] &= v[:-1] >= v[1:]
        np.add.at(visits, seq, 1)
        np.add.at(tops, seq[top], 1)
    return (visits > 0) & (tops >= fraction * visits)


def _earliest(
    covers: list[tuple[tuple[int, ...], float]],
    first: np.ndarray,
    last: np.ndarray,
    tie_break: CoverTieBreak = "coverage",
) -> tuple[tuple[int, ...], float]:
    """Among equally small covers, the one whose first visit precedes the others' last visit
    most often (a prerequisite is always visited before what depends on it); with
    ``tie_break = "coverage"`` only the covers that reach the most positives are compared."""
    if tie_break == "coverage":
        most = max(c for _, c in covers)
        covers = [c for c in covers if c[1] >= most]
    elif tie_break != "earliest":
        raise ValueError(
            f"ImportanceConfig.cover_tie_break must be 'coverage' or 'earliest', got {tie_break!r}"
        )
    if len(covers) == 1:
        return covers[0]
    if len(covers) > MAX_TIED_COVERS:
        covers = sorted(covers, key=lambda c: -c[1])[:MAX_TIED_COVERS]
    scores = []
    for s, _ in covers:
        f_s = first[:, list(s)].min(axis=1)
        score = 0.0
        for s2, _ in covers:
            if s2 == s:
                continue
            l_o = last[:, list(s2)].max(axis=1)
            both = np.isfinite(f_s) & np.isfinite(l_o)
            score += float((f_s[both] < l_o[both]).mean()) if both.any() else 0.0
        scores.append(score)
    return covers[int(np.argmax(scores))]
