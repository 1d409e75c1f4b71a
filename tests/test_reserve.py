"""The reserve of successes kept by how they end (``buffers.EndingReserve``) and the agreement
search that reads them so (``agreement_states(by_ending=True)``).

The hand-made world is the corridor of ``tests/corridor.py``: 8 cells seen as an image with the
agent's cell lit, letters on some cells, success bits from the real task monitor.
"""

from __future__ import annotations

import numpy as np
import pytest

from corridor import CELLS, REP, path, walk_cells
from gstlo_cli.learn.agreement import _by_ending, agreement_states
from gstlo_cli.learn.buffers import EndingReserve, TrajectoryBuffer, ending_key
from gstlo_cli.tl import compile_fsm


def test_a_rare_ending_stays_in_the_reserve_after_a_fifo_of_the_same_size_drops_it():
    reserve, fifo = EndingReserve(100), TrajectoryBuffer(100)
    rare = [path([3, 4, 5, 6], episode=i) for i in range(3)]  # end on cell 6
    common = [path([3, 2, 1], episode=10 + i) for i in range(200)]  # end on cell 1
    for traj in rare + common:
        reserve.add(traj)
        fifo.add(traj)
    assert not any(int(np.argmax(t.obs[-1, 0, :, 0])) == 6 for t in fifo)
    held = list(reserve)
    assert [t.episode_id for t in held if t.episode_id < 10] == [0, 1, 2]
    assert reserve.n_states <= 100 and reserve.n_classes == 2
    # the largest class loses its oldest first: the common successes held are the latest
    mine = [t.episode_id for t in held if t.episode_id >= 10]
    assert mine == list(range(210 - len(mine), 210))
    assert [t.episode_id for t in held] == sorted(t.episode_id for t in held)


def test_the_reserve_is_a_fifo_when_no_ending_repeats_and_never_drops_what_it_adds():
    reserve = EndingReserve(10)
    for i in range(8):
        reserve.add(path([0, i % CELLS], episode=i))  # 8 endings, one each
    assert [t.episode_id for t in reserve] == [3, 4, 5, 6, 7]
    big = path(list(range(CELLS)) * 2, episode=9)  # longer than the capacity
    reserve.add(big)
    assert list(reserve) == [big]
    with pytest.raises(ValueError, match="only successes"):
        reserve.add(path([0, 1], episode=10, success=False))


def test_the_reserve_round_trips_through_its_state_dict():
    reserve = EndingReserve(40)
    for i in range(30):
        reserve.add(path([2, 3, 4] if i % 5 else [2, 1, 0, 7], episode=i, task=i % 2))
    again = EndingReserve(1)
    again.load_state_dict(reserve.state_dict())
    assert [t.episode_id for t in again] == [t.episode_id for t in reserve]
    assert again.n_states == reserve.n_states and again.n_classes == reserve.n_classes
    assert again.capacity_states == 40 and again.n_added == 30
    for a, b in zip(again, reserve, strict=True):
        assert ending_key(a) == ending_key(b)
        np.testing.assert_array_equal(a.obs, b.obs)
    # and it goes on dropping as the original would
    for r in (reserve, again):
        r.add(path([5, 4], episode=99))
    assert [t.episode_id for t in again] == [t.episode_id for t in reserve]


def test_reading_by_ending_takes_each_ending_in_turn_latest_first():
    trajs = [path([0, 1], episode=i) for i in range(6)] + [
        path([0, 5], episode=6 + i) for i in range(2)
    ]
    trajs.append(path([0, 7], episode=20))
    got = _by_ending(sorted(trajs, key=lambda t: t.episode_id), 5)
    # turn 1: the latest of each ending (20, 7, 5); turn 2: 6, 4
    assert [t.episode_id for t in got] == [4, 5, 6, 7, 20]
    assert len(_by_ending(trajs, 100)) == len(trajs)


def test_a_branch_whose_successes_are_old_is_placed_only_when_read_by_ending():
    """``b|(d;c)``: the successes by ``d;c`` are all older than the latest 40 successes, which end
    on ``b``. Read latest first, nothing places ``d`` and ``c``; read by ending, the search
    claims both, and ``b``."""
    formula = "b|(d;c)"
    letters = {1: "b", 4: "d", 6: "c"}
    walks = walk_cells(formula, letters, 900, seed=3, steps=10)
    by_c = [w for w in walks if w[1] and w[0][-1] == 6]
    by_b = [w for w in walks if w[1] and w[0][-1] == 1]
    fails = [w for w in walks if not w[1]]
    assert len(by_c) >= 10 and len(by_b) >= 40 and len(fails) >= 40
    ordered = by_c[:20] + by_b[-40:] + fails[-40:]
    trajs = [path(cells, episode=i, success=s) for i, (cells, s) in enumerate(ordered)]
    reserve = EndingReserve(10_000)
    for t in trajs:
        if t.success:
            reserve.add(t)
    fsm = compile_fsm(formula)

    def claims(**kw) -> dict[str, set[int]]:
        result = agreement_states(
            [*trajs, *reserve], [fsm], REP.embed, 0.99, np.random.default_rng(0), per_task=40, **kw
        )
        out: dict[str, set[int]] = {}
        for symbol, idx in result.claimed.items():
            out[symbol] = {int(np.argmax(result.states[i].obs[0, :, 0])) for i in idx}
        return out

    latest = claims()
    assert "d" not in latest and "c" not in latest
    assert claims(by_ending=True) == {"b": {1}, "d": {4}, "c": {6}}


FAST = (
    'exploration = "random"\nmetrics_every = 500\n'
    "[representation]\nwarmup_steps = 10\nbatch_size = 32\n"
    "[importance]\nsteps_per_round = 5\nmax_trajectories = 16\n"
    "[ff]\nupdates_per_round = 2\nbatch_size = 64\n"
)


def test_a_run_keeps_its_reserve_and_the_truth_of_its_episodes_through_a_checkpoint(tmp_path):
    """A real tiny run: every success goes to the reserve; after ``B_P`` drops them all, a
    checkpoint still holds the reserve and the evaluator's truth of its episodes (where an
    agreement state taken from them is judged); with ``agreement_by_ending`` off it holds
    none."""
    from gstlo_cli.evaluate.grounding import GroundJob, _make_session, run_session, start_run
    from gstlo_cli.learn.config import LearnerConfig

    job = GroundJob(
        env="letter",
        env_options={"size": 5, "letters": 2, "max_steps": 30},
        tasks=["a|b"],
        seed=3,
        steps=1200,
        num_envs=4,
        checkpoint_every=600,
    )
    config = LearnerConfig.from_toml("agreement_reserve_states = 200\n" + FAST)
    session = start_run(job, config, tmp_path / "run")
    run_session(session)
    g = session.grounder
    held = [(t.episode_id, len(t)) for t in g.reserve]
    assert held and g.reserve.n_states <= 200
    assert g.reserve.n_added == g.positive.n_added
    g.positive = TrajectoryBuffer(1)  # every success gone from B_P
    session.save_checkpoint()
    again = _make_session(job, config, tmp_path / "run")
    again.load_checkpoint()
    assert [(t.episode_id, len(t)) for t in again.grounder.reserve] == held
    for episode, n in held:  # each success ends on a letter, by the evaluator's record
        assert again.recorder.labels_at(episode, n - 1) & {"a", "b"}
    session.close()
    again.close()

    off = LearnerConfig.from_toml("agreement_by_ending = false\n" + FAST)
    session = start_run(job, off, tmp_path / "off")
    run_session(session)
    assert session.grounder.positive.n_added and not len(session.grounder.reserve)
    session.close()
