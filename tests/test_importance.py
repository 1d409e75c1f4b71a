"""L_omega and the contrastive objective of eq. 5; candidate selection; which states come next."""

from __future__ import annotations

import numpy as np
import torch

from gstlo_cli.learn.importance import (
    Importance,
    ImportanceConfig,
    next_states,
    peaks,
    segment_exponents,
    select_candidates,
)
from gstlo_cli.learn.pre_fr import pre_fr

D = 12
torch.set_num_threads(1)


def onehot(states) -> np.ndarray:
    return np.eye(D, dtype=np.float32)[np.asarray(states)]


def random_walks(rng, n, length, must_contain=None, avoid=None):
    out = []
    while len(out) < n:
        w = rng.integers(1, 8, size=length).tolist()
        if avoid is not None and avoid in w:
            continue
        if must_contain is not None:
            w[int(rng.integers(1, length))] = must_contain
        out.append([0] + w)
    return out


def segments(walks, config):
    table = np.eye(D, dtype=np.float32)
    segs = []
    for w in walks:
        for s in pre_fr(onehot(w), None, 0.9):
            segs.append((np.asarray(w)[s], segment_exponents(s, config.discount_by)))
    return table, segs


def train(walks_pos, walks_neg, config, seed=0, steps=150):
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    imp = Importance(D, config, seed=seed)
    table, pos = segments(walks_pos, config)
    _, neg = segments(walks_neg, config)
    metrics = imp.train(table, pos, neg, rng, steps=steps)
    return imp, table, metrics


def test_the_state_only_positives_visit_becomes_important():
    rng = np.random.default_rng(0)
    pos = random_walks(rng, 40, 10, must_contain=9)
    neg = random_walks(rng, 40, 10, avoid=9)
    imp, table, metrics = train(pos, neg, ImportanceConfig())
    values = imp.values(table)
    assert values[9] >= 0.8
    assert np.all(np.delete(values, 9)[1:8] < 0.5)
    # eq. 5 is maximised: positives now out-score negatives.
    assert metrics["importance_win_rate"] > 0.95
    cands = select_candidates(table, values, 0.8, 0.9)
    assert cands.tolist() == [9]


def test_l1_penalty_is_switchable_and_lowers_mean_importance():
    rng = np.random.default_rng(1)
    pos = random_walks(rng, 40, 10, must_contain=9)
    neg = random_walks(rng, 40, 10, avoid=9)
    with_pen, table, m1 = train(pos, neg, ImportanceConfig(l1_penalty=0.2))
    without, _, m0 = train(pos, neg, ImportanceConfig(l1_penalty=0.0))
    assert with_pen.values(table).mean() < without.values(table).mean()


def test_select_candidates_merges_near_duplicates_and_excludes():
    table = onehot([1, 2, 3])
    table = np.concatenate([table, table[:1] + 0.01])  # row 3 ~ row 0
    values = np.array([0.95, 0.3, 0.9, 0.99])
    assert select_candidates(table, values, 0.8, 0.9).tolist() == [3, 2]
    assert select_candidates(table, values, 0.8, 0.9, exclude=table[2:3]).tolist() == [3]


def cfg(**kw) -> ImportanceConfig:
    return ImportanceConfig(**kw)


# Candidates a=1, b=2, c=3; other states 4..7; trajectories as symbol lists.
A, B, C = 1, 2, 3


def decide(trajs, cands=(A, B, C), **kw):
    return next_states(onehot(list(cands)), [onehot(t) for t in trajs], 0.9, cfg(), **kw)


def test_sequence_next_is_the_first_subgoal_even_with_revisits():
    # a;b;c: c also visited before a, b visited before a (early, harmless), but a always
    # comes before the b that precedes the final c.
    trajs = [
        [0, 4, A, 5, B, 6, C],
        [0, C, 4, A, B, 5, C],
        [0, B, 4, A, 6, B, C],
        [0, 5, A, 4, A, B, 7, C],
        [0, A, B, A, 6, B, C],
    ]
    d = decide(trajs)
    assert [[A, B, C][j] for j in d.next] == [A]
    assert not d.completing


def test_choice_needs_both_options():
    # (a|b);c
    trajs = [
        [0, 4, A, 5, C],
        [0, B, 6, C],
        [0, 5, C, 4, A, C],
        [0, 7, B, 4, C],
    ]
    d = decide(trajs)
    assert sorted([A, B, C][j] for j in d.next) == [A, B]


def test_and_gives_both_orders():
    # a&b from v0: the final state is a or b
    trajs = [[0, 4, A, 5, B], [0, B, 6, A], [0, 7, A, B], [0, B, A]]
    d = decide(trajs, cands=(A, B))
    assert sorted([A, B][j] for j in d.next) == [A, B]


def test_completing_child_only_where_a_word_ends():
    # At the node of a in a;b: every positive ends on b, nothing comes before.
    trajs = [[A, 4, 5, B], [A, 6, B], [A, 5, 5, 7, B]]
    d = decide(trajs, cands=(B,))
    assert d.next == [0] and d.completing
    d = decide(trajs, cands=(B,), completing_allowed=False)
    assert d.next == []


def test_a_branch_that_completes_at_once_joins_a_continuing_one():
    # (a;b)|c from v0, most successes through c: a alone is passed on too few positives and c
    # alone ends too few, so the mixed set {a, c} is next.
    via_c = [[0, 4, C], [0, 5, 6, C], [0, 7, C], [0, 4, 4, C], [0, 6, C], [0, 5, C]]
    via_a = [[0, A, 4, B], [0, 5, A, 6, B], [0, A, B]]
    d = decide(via_c + via_a, cands=(A, B, C))
    assert sorted([A, B, C][j] for j in d.next) == [A, C] and d.completing
    # without completion at this depth (the words of a;b), c cannot end it: the runs that end
    # on c at once are left out (skip_early_endings), and a covers the rest
    d = decide(via_c + via_a, cands=(A, B, C), completing_allowed=False)
    assert [[A, B, C][j] for j in d.next] == [A] and not d.completing
    d = next_states(
        onehot([A, B, C]),
        [onehot(t) for t in via_c + via_a],
        0.9,
        cfg(skip_early_endings=False),
        completing_allowed=False,
    )
    assert d.next == []


def test_a_minority_branch_that_completes_is_kept():
    # (a;b)|c from v0, most successes through a: {a} covers >= 90 %, and the few that end on c
    # at once are added.
    via_a = [[0, A, 4, B], [0, 5, A, 6, B], [0, A, B], [0, 6, A, 7, B]] * 5
    via_c = [[0, 4, C], [0, 5, C]]
    d = decide(via_a + via_c, cands=(A, B, C))
    assert sorted([A, B, C][j] for j in d.next) == [A, C] and d.completing
    # b ends every run through a, but only after a: it is not next from here
    assert B not in [[A, B, C][j] for j in d.next]
    # a single such trajectory is not enough evidence
    d = decide(via_a + via_c[:1], cands=(A, B, C))
    assert [[A, B, C][j] for j in d.next] == [A] and not d.completing


def test_importance_rule_takes_every_candidate():
    d = next_states(onehot([A, B]), [onehot([0, A, B])], 0.9, cfg(next_rule="importance"))
    assert d.next == [0, 1]


def test_training_is_deterministic_given_a_seed():
    rng = np.random.default_rng(3)
    pos = random_walks(rng, 10, 6, must_contain=9)
    neg = random_walks(rng, 10, 6, avoid=9)
    a, table, ma = train(pos, neg, ImportanceConfig(), steps=20)
    b, _, mb = train(pos, neg, ImportanceConfig(), steps=20)
    assert ma == mb
    np.testing.assert_array_equal(a.values(table), b.values(table))


def test_peaks_keep_the_subgoal_and_drop_the_cell_before_it():
    # Rows: 0 start, X=4 the cell the runs step onto the subgoal from, L=1 the subgoal, 5/6
    # ordinary cells. f_theta puts X close to L, so X is important too, but less than L.
    X, L = 4, 1
    values = np.zeros(D, dtype=np.float32)
    values[[X, L, 5, 6]] = [0.85, 0.95, 0.2, 0.1]
    ends_on_l = [np.array([0, 5, X, L]), np.array([0, 6, 5, X, L])]
    passes_l = [np.array([0, X, L, 5, 6]), np.array([0, 6, X, L, X, 5])]
    passes_x = [np.array([0, 5, X, 6])]  # next to L without stepping on it
    seqs = ends_on_l + passes_l + passes_x
    top = peaks(values, seqs, 0.5)
    assert top[L] and not top[X]
    assert not top[[2, 3, 7]].any()  # never visited
    # X is a local maximum in one of its 6 visits (in passes_x only): a fraction of 0.15 keeps
    # it, 0.5 does not, and 0 keeps every row.
    assert peaks(values, seqs, 0.15)[X]
    assert peaks(values, seqs, 0.0).all()


def test_peaks_keep_two_subgoals_passed_one_after_the_other():
    # a;b with cells in between: both are peaks, the cells between are not.
    values = np.zeros(D, dtype=np.float32)
    values[[A, B, 4, 5]] = [0.9, 0.92, 0.5, 0.6]
    top = peaks(values, [np.array([0, 4, A, 5, 4, B]), np.array([0, A, 4, 5, B])], 0.5)
    assert top[A] and top[B] and not top[4]


def test_covers_match_brute_force():
    import itertools

    from gstlo_cli.learn.importance import _covers

    rng = np.random.default_rng(7)
    hits = rng.random((90, 7)) < 0.3
    for k in (1, 2, 3):
        want = [
            (s, float(hits[:, list(s)].any(axis=1).mean()))
            for s in itertools.combinations(range(7), k)
            if hits[:, list(s)].any(axis=1).mean() >= 0.6
        ]
        got = _covers(hits, k, 0.6)
        assert [s for s, _ in got] == [s for s, _ in want]
        np.testing.assert_allclose([c for _, c in got], [c for _, c in want])
    # Sparse and dense columns, coverages with and without a cover: the pruned walk returns
    # exactly what checking every subset does, in the same order.
    for trial in range(40):
        n_c = int(rng.integers(1, 13))
        hits = rng.random((int(rng.integers(1, 60)), n_c)) < rng.choice([0.05, 0.2, 0.5])
        coverage = float(rng.choice([0.3, 0.6, 0.9, 1.0]))
        for k in range(1, min(n_c, 5) + 1):
            want = [
                (s, float(hits[:, list(s)].any(axis=1).mean()))
                for s in itertools.combinations(range(n_c), k)
                if hits[:, list(s)].any(axis=1).sum() >= coverage * len(hits)
            ]
            got = _covers(hits, k, coverage)
            assert [s for s, _ in got] == [s for s, _ in want], (trial, k)
            np.testing.assert_allclose([c for _, c in got], [c for _, c in want])


def test_a_cover_may_be_as_large_as_the_task_branching():
    # (a|b|c|d);e from v0: each of the four first subgoals is passed by a quarter of the runs
    # (D4 = 8 is the fourth candidate; every run ends on e = 10).
    D4, E = 8, 10
    trajs = [[0, 4, s, 5, E] for s in (A, B, C, D4)] * 3
    cands = (A, B, C, D4)
    assert decide(trajs, cands=cands).next == []  # no cover of at most 3 reaches 90 %
    assert decide(trajs, cands=cands, cover_size=2).next == []  # never fewer than 3 either
    d = decide(trajs, cands=cands, cover_size=4)
    assert sorted(d.next) == [0, 1, 2, 3]
    # an int in the config fixes the size whatever the task says
    fixed = next_states(
        onehot(list(cands)),
        [onehot(t) for t in trajs],
        0.9,
        cfg(max_cover_size=3),
        cover_size=4,
    )
    assert fixed.next == []


def test_branching_by_depth_follows_the_task_language():
    from gstlo_cli.learn.grounder import branching_by_depth
    from gstlo_cli.tl import compile_fsm, language

    b = branching_by_depth(language(compile_fsm("(f|a|d)&(b|g|c;e)")))
    # (f|a|d)&((b|g|c);e). v0: any of f, a, d, b, g, c; after a: b, g or c; after c, e: f, a
    # or d
    assert b == {0: 6, 1: 3, 2: 3}
    assert branching_by_depth(language(compile_fsm("a;b;c"))) == {0: 1, 1: 1, 2: 1}


def test_runs_that_end_too_early_are_left_out_of_a_continuing_cover():
    # At the node of g (depth 1) of (f|a|d)&((b|g|c);e) no word ends at depth 2. Runs whose FF
    # path passed a on the way to g end on e with nothing between; the others pass e and end
    # on a left letter (f = 4 here). e = 5, g = 0 the node's own state.
    G, E, F = 0, 5, 4
    through = [[G, 6, E, 7, F], [G, E, 6, F], [G, 7, E, F]] * 2
    early = [[G, 6, E], [G, E], [G, 7, 6, E], [G, 6, 7, E]]
    trajs = [onehot(t) for t in through + early]
    d = next_states(onehot([E, F]), trajs, 0.9, cfg(), completing_allowed=False)
    assert d.next == [0] and d.coverage == 1.0
    off = next_states(
        onehot([E, F]), trajs, 0.9, cfg(skip_early_endings=False), completing_allowed=False
    )
    assert off.next == []  # e is on the way in 6 of 10 runs only


def test_runs_that_end_where_the_node_was_reached_say_nothing():
    # At the node of b;e (state 0) the next subgoal d = 8 ends 7 runs; 3 runs succeeded at the
    # node's own state (arrival fired one cell early, then they stepped onto it) and 1 had no
    # step after the cut. Counted, they keep d below 90 %; left out, d covers every run.
    N, Dd = 0, 8
    ends_d = [[N, 4, 5, Dd], [N, 6, Dd], [N, 5, 7, Dd]] * 2 + [[N, 4, Dd]]
    at_node = [[4, N], [5, N], [6, 4, N], [N]]
    trajs = [onehot(t) for t in ends_d + at_node]
    cand = onehot([Dd, A])
    d = next_states(cand, trajs, 0.9, cfg(), continuing_allowed=False, start=onehot([N])[0])
    assert d.next == [0] and d.completing and d.coverage == 1.0
    d = next_states(cand, trajs, 0.9, cfg(), continuing_allowed=False)
    assert d.next == []  # only the empty cut is dropped: 7 of 10


def test_a_cover_may_be_larger_than_the_task_branching():
    # (a;b)|c at the node of a (state 0): the task language has only b after a (branching 1),
    # but the runs end on b (B) or on c (C), which completes the task whatever came before.
    trajs = [[0, 4, B], [0, 5, 6, B], [0, 4, C], [0, B]] * 3
    d = next_states(
        onehot([B, C]),
        [onehot(t) for t in trajs],
        0.9,
        cfg(),
        continuing_allowed=False,
        cover_size=1,
    )
    assert sorted(d.next) == [0, 1] and d.completing


def test_cells_right_before_a_completing_letter_are_no_continuing_children():
    # v0 of (g&e|d&b)&a&c|f: the successes end on f (F) and step onto it from one of its
    # neighbours X = 4 or Y = 5, which eq. 5 made important too. {X, Y} passes on the way in
    # every run and would be chosen as continuing children; but the long branch needs 3 more
    # letters after its first, and no run goes on for 3 steps after X or Y.
    F, X, Y = 8, 4, 5
    trajs = [[0, 6, X, F], [0, 7, 6, Y, F], [0, X, F], [0, 6, Y, F], [0, 7, X, F]] * 2
    cands = onehot([F, X, Y])
    runs = [onehot(t) for t in trajs]
    d = next_states(cands, runs, 0.9, cfg(), rest=3)
    assert d.next == [0] and d.completing and d.coverage == 1.0
    # rest = 1 (or the rule off) keeps the old reading: X and Y cover every run on the way
    old = next_states(cands, runs, 0.9, cfg(), rest=1)
    off = next_states(cands, runs, 0.9, cfg(room_for_rest=False), rest=3)
    assert sorted(old.next) == sorted(off.next) and {1, 2} <= set(old.next)


def test_a_subgoal_with_room_for_the_rest_still_counts():
    # a;b;c|f at v0 (rest = 2 after a): runs through a go on for 2 steps or more, so a stays a
    # continuing child; one that met a only right before ending (a, then f) does not count.
    F = 8
    trajs = [[0, A, 4, B, C], [0, 5, A, B, C], [0, A, 6, 7, B, C]] * 3 + [[0, 4, A, F]]
    d = next_states(onehot([A, F]), [onehot(t) for t in trajs], 0.9, cfg(), rest=2)
    assert d.next == [0] and d.coverage == 0.9


def test_runs_ending_on_a_letter_that_completes_alone_need_no_continuing_cover():
    # v0 of (g&e|d&b)&a&c|f: the runs that end on f (F) wander over its neighbours X, Y first,
    # some 3 or more steps before the end; others reach f with no candidate on the way, so f
    # completes alone, and it explains all of them. The few runs of the long branch start
    # with g (G): the continuing cover is sought among those only.
    F, X, Y, G = 8, 4, 5, 9
    to_f = [[0, X, 6, 7, X, F], [0, 6, Y, 7, 6, Y, F], [0, X, 7, 6, 7, F], [0, Y, 6, 7, 10, F]]
    alone = [[0, 6, 7, F], [0, 7, 10, F]]
    long = [[0, 6, G, 7, 10, 6, 11], [0, G, 6, 7, 10, 11], [0, 7, G, 10, 6, 7, 11]]
    trajs = [onehot(t) for t in to_f * 5 + alone + long]
    cands = onehot([F, X, Y, G])
    d = next_states(cands, trajs, 0.9, cfg(), rest=3)
    assert sorted(d.next) == [0, 3] and d.completing and d.coverage == 1.0
    # without the rule, {X, Y} is a continuing cover of 20 of 25 runs, f joins as completing
    old = next_states(cands, trajs, 0.9, cfg(completing_first=False, coverage=0.8), rest=3)
    assert {1, 2} <= set(old.next)
    # with too few runs left over, no continuing child is guessed from them
    d = next_states(cands, [onehot(t) for t in to_f * 5 + alone + long[:1]], 0.9, cfg(), rest=3)
    assert d.next == [0]


def test_a_decision_is_filled_up_to_the_task_branching_with_the_letters_met_first():
    # v0 of a&b&c (3 next symbols): every run passes all three letters, so {a} alone covers
    # them; b and c are each met first in some runs and fill the decision up to 3.
    Cc = 3
    runs = [[0, A, 4, B, 5, Cc], [0, 4, B, A, 5, Cc], [0, Cc, 5, A, 4, B], [0, B, Cc, 4, A, 6]] * 3
    trajs = [onehot(t) for t in runs]
    cands = onehot([A, B, Cc, 7])
    on = cfg(fill_branching=True)
    d = next_states(
        cands, trajs, 0.9, on, continuing_allowed=True, completing_allowed=False, branchings=[3]
    )
    assert sorted(d.next) == [0, 1, 2] and d.coverage == 1.0
    plain = next_states(cands, trajs, 0.9, cfg(), completing_allowed=False, branchings=[3])
    assert len(plain.next) == 1
    # a reopened node that has 2 children already needs 1 more (the cover's); a prefix with as
    # many next symbols as the decision has asks for nothing more
    d = next_states(cands, trajs, 0.9, on, completing_allowed=False, branchings=[3], known=2)
    assert len(d.next) == 1
    d = next_states(cands, trajs, 0.9, on, completing_allowed=False, branchings=[3], known=1)
    assert len(d.next) == 2
    d = next_states(cands, trajs, 0.9, on, completing_allowed=False, branchings=[1, 3])
    assert len(d.next) == 1


def test_a_letter_met_first_and_again_later_does_not_fill_the_decision():
    # v0 of a;e with 2 next symbols somewhere else in the task: runs meet e (E) before a,
    # then e again after a (e must follow a). e is met first in 4 of 10 runs, but each run
    # comes back to it, so it is no next symbol.
    E = 5
    runs = [[0, E, 4, A, 6, E], [0, 4, E, A, 7, E]] * 2 + [[0, A, 4, 6, E]] * 6
    d = next_states(
        onehot([A, E]),
        [onehot(t) for t in runs],
        0.9,
        cfg(fill_branching=True),
        completing_allowed=False,
        branchings=[2],
    )
    assert d.next == [0]


def test_among_equally_small_covers_the_one_reaching_more_runs_wins():
    # a;b;c from v0. X = 4 is the cell the runs step onto a from, in 9 runs of 10 (the 10th
    # comes from another side), and it passed kappa like a (f_theta puts them close). Both
    # {X} and {a} reach 90 % of the runs before their end; X comes first. The old rule
    # ("earliest") took X; "coverage" takes a, which every run passes.
    X = 4
    trajs = [[0, 5, X, A, 6, B, 7, C] for _ in range(9)] + [[0, 6, A, 5, B, 7, C]]
    cands = (X, A, B, C)
    names = ["X", "a", "b", "c"]
    rule = lambda tie: next_states(  # noqa: E731
        onehot(list(cands)), [onehot(t) for t in trajs], 0.9, cfg(cover_tie_break=tie)
    )
    assert [names[j] for j in rule("coverage").next] == ["a"]
    assert [names[j] for j in rule("earliest").next] == ["X"]


def test_lift_keeps_what_successes_visit_more_often_than_failures():
    from gstlo_cli.learn.importance import lift

    # row 1: the letter, in every success and 1 failure of 4; row 2: the route cell every run
    # takes; row 3: visited by failures only.
    pos = [np.array([0, 2, 1, 4]), np.array([0, 2, 5, 1]), np.array([0, 2, 1, 2, 1])]
    neg = [np.array([0, 2, 3]), np.array([0, 2, 5, 3]), np.array([0, 2, 1]), np.array([0, 3])]
    gain = lift(6, pos, neg)
    assert np.allclose(gain[[1, 2, 3]], [1 - 0.25, 1 - 0.75, -0.75])
    assert gain[1] >= 0.5 > gain[2]
    # without failures, the fraction of successes that visit the row
    assert np.allclose(lift(6, pos, [])[[1, 4]], [1.0, 1 / 3]) and lift(6, [], []).sum() == 0
