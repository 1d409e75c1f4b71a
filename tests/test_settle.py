"""Ties of the agreement search settled on everything stored (``learn.agreement``, "Ties
settled on everything stored"): hand-made walks on the corridor world of ``corridor``."""

from __future__ import annotations

import numpy as np

from corridor import REP, path
from gstlo_cli.learn.agreement import agreement_states
from gstlo_cli.tl import compile_fsm

FSM = compile_fsm("a;b")  # a on cell 2, b on cell 6


def cell_of(state) -> int:
    return int(np.argmax(state.obs[0, :, 0]))


def store(extra_old: list[tuple[list[int], bool]] = ()):
    """Old walks (lower episode ids) that tell ``a``'s cell apart, then the walks read: the
    latest 3 successes, which all run 0 -> 6, and the latest 3 failures, which turn back."""
    old = [
        ([1, 2, 3, 4, 5, 6], True),  # from 1: a cannot be on 1 (the first state does not count)
        ([3, 4, 5, 6, 7], False),  # reaches b without a: a is on none of 4, 5
        ([4, 3, 4, 5, 6, 7], False),  # nor on 3
        *extra_old,
    ]
    trajs = [path(cells, episode=i, success=win) for i, (cells, win) in enumerate(old)]
    n = len(trajs)
    trajs += [path([0, 1, 2, 1, 0], episode=n + i, success=False) for i in range(3)]
    trajs += [path([0, 1, 2, 3, 4, 5, 6], episode=n + 3 + i) for i in range(3)]
    return trajs


def search(trajs, settle: bool):
    return agreement_states(
        trajs, [FSM], REP.embed, 0.9, np.random.default_rng(0), per_task=3, settle=settle
    )


def claims(result) -> dict[str, list[int]]:
    return {s: [cell_of(result.states[i]) for i in ix] for s, ix in result.claimed.items()}


def test_a_tie_on_the_walks_read_is_settled_by_the_walks_stored():
    trajs = store()
    # on the walks read, a could be any cell that every success passes before b
    before = search(trajs, settle=False)
    assert before.agreement == 1.0 and claims(before) == {"b": [6]} and before.settled == []
    after = search(trajs, settle=True)
    assert claims(after) == {"b": [6], "a": [2]} and after.settled == ["a"]
    assert sorted(after.states[after.claimed["a"][0]].may_be) == ["a"]
    # the map found, and so the next search's warm start, is the same
    assert before.heads.keys() == after.heads.keys()
    assert all(np.array_equal(before.heads[s], after.heads[s]) for s in before.heads)
    # the settled state is an image of a success read that holds it (the evaluator's look-up)
    state = after.states[after.claimed["a"][0]]
    tr = next(t for t in trajs if t.episode_id == state.episode_id)
    assert tr.success and np.array_equal(tr.obs[state.t], state.obs)


def test_without_the_walks_that_tell_them_apart_the_tie_stays():
    trajs = store()[1:]  # without the success from cell 1, a may still be on 1 or 2
    after = search(trajs, settle=True)
    assert claims(after) == {"b": [6]} and after.settled == []


def test_a_stored_walk_that_no_map_explains_settles_nothing_and_removes_no_claim():
    # an old failure that runs 0 -> 6: no place of a explains it with b on 6
    trajs = store(extra_old=[([0, 1, 2, 3, 4, 5, 6], False)])
    after = search(trajs, settle=True)
    assert after.agreement == 1.0  # on the walks read
    assert claims(after) == {"b": [6]} and after.settled == []
