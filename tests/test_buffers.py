"""B_P / B_N: storage, capacity in observations, selection and reproducible sampling."""

from __future__ import annotations

import numpy as np
import pytest

from gstlo_cli.learn.buffers import (
    Trajectory,
    TrajectoryBuffer,
    capacity_for,
    choose,
    sample_transitions,
)


def traj(length: int, eid: int, success=False, node="v0", cond=0) -> Trajectory:
    obs = np.full((length, 2, 2, 3), eid % 256, dtype=np.uint8)
    obs[:, 0, 0, 0] = np.arange(length)
    return Trajectory(
        obs=obs,
        actions=np.arange(length - 1) % 4,
        success=success,
        task=0,
        node=node,
        cond_index=cond,
        episode_id=eid,
    )


def test_capacity_drops_oldest_first():
    buf = TrajectoryBuffer(capacity_states=10)
    for e in range(4):
        buf.add(traj(4, e))
    assert [t.episode_id for t in buf] == [2, 3]
    assert buf.n_states == 8 and buf.n_added == 4
    buf.add(traj(30, 9))  # larger than capacity: kept alone
    assert [t.episode_id for t in buf] == [9]


def test_capacity_for_limits_states_and_memory():
    # Letter World 9 x 9 grid: 300,000 states are 70 MiB, under the memory limit
    assert capacity_for(300_000, 2048.0, (9, 9, 3)) == 300_000
    # MiniHack's 160 x 160 pixels: 2 GiB hold 27,962 of them, not 300,000 (23 GiB)
    assert capacity_for(300_000, 2048.0, (160, 160, 3)) == 2048 * 2**20 // (160 * 160 * 3)
    assert capacity_for(300_000, None, (160, 160, 3)) == 300_000
    assert capacity_for(300_000, 1e-9, (160, 160, 3)) == 1  # never below one state


def test_select_by_node_and_condition():
    buf = TrajectoryBuffer(100)
    buf.add(traj(3, 0, node="v0"))
    buf.add(traj(3, 1, node="n1", cond=1))
    buf.add(traj(3, 2, node="n1", cond=-1))
    assert [t.episode_id for t in buf.select(node="n1", conditioned=True)] == [1]
    assert [t.episode_id for t in buf.select(node="n1")] == [1, 2]


def test_sampling_is_reproducible_and_transitions_are_consistent():
    buf = TrajectoryBuffer(1000)
    for e in range(5):
        buf.add(traj(6, e))
    a = [t.episode_id for t in buf.sample(8, np.random.default_rng(3))]
    b = [t.episode_id for t in buf.sample(8, np.random.default_rng(3))]
    assert a == b
    obs, act, nxt = sample_transitions(list(buf), 50, np.random.default_rng(0))
    assert obs.shape == (50, 2, 2, 3) and act.shape == (50,)
    # next_obs is the step after obs in the same trajectory.
    assert np.all(nxt[:, 0, 0, 0] == obs[:, 0, 0, 0] + 1)
    assert np.all(nxt[:, 1, 1, 0] == obs[:, 1, 1, 0])
    assert np.all(act == obs[:, 0, 0, 0] % 4)
    assert len(choose(list(range(10)), 3, np.random.default_rng(0))) == 3


def test_state_dict_round_trip_and_validation():
    buf = TrajectoryBuffer(100)
    buf.add(traj(3, 0, success=True))
    other = TrajectoryBuffer(1)
    other.load_state_dict(buf.state_dict())
    (t,) = list(other)
    assert t.success and t.episode_id == 0 and other.capacity_states == 100
    with pytest.raises(ValueError, match="actions must have"):
        Trajectory(np.zeros((3, 2, 2, 3), np.uint8), np.zeros(3, np.int64), False, 0, "v0", 0, 0)
    with pytest.raises(ValueError, match="cond_index"):
        traj(3, 0, cond=5)


def test_packed_state_keeps_every_field_through_a_checkpoint(tmp_path):
    import torch

    from gstlo_cli.learn.grounder import array_tree, tensor_tree

    buf = TrajectoryBuffer(1000)
    for e, length in enumerate([1, 4, 7, 2]):
        t = traj(length, e, success=e % 2 == 1, node=f"n{e}", cond=-1 if e == 2 else 0)
        t.stage_indices = np.arange(e, dtype=np.int64)
        t.novel = e == 3
        buf.add(t)
    torch.save(tensor_tree(buf.state_dict()), tmp_path / "b.pt")
    back = TrajectoryBuffer(1)
    back.load_state_dict(array_tree(torch.load(tmp_path / "b.pt", weights_only=False)))
    assert back.n_states == buf.n_states == 14 and back.n_added == 4
    assert back.capacity_states == 1000
    for a, b in zip(buf, back, strict=True):
        assert a.to_dict().keys() == b.to_dict().keys()
        for key, value in a.to_dict().items():
            assert np.array_equal(value, b.to_dict()[key]), key
    # each trajectory's images in memory of their own: dropping one frees it
    loaded = [t.obs for t in back]
    assert not any(np.shares_memory(a, b) for i, a in enumerate(loaded) for b in loaded[i + 1 :])
    # saved without a copy: the state holds the buffer's own arrays
    assert all(a is t.obs for a, t in zip(buf.state_dict()["obs"], buf, strict=True))
    # the one concatenated array of checkpoints before 2026-12-25 ("packed/1") still loads
    v1 = buf.state_dict() | {"format": "packed/1", "obs": np.concatenate([t.obs for t in buf])}
    older = TrajectoryBuffer(1)
    older.load_state_dict(v1)
    for a, b in zip(buf, older, strict=True):
        assert np.array_equal(a.obs, b.obs) and b.obs.base is None  # copies, not views
    # the list of Trajectory.to_dict of older checkpoints still loads
    old = {"capacity_states": 50, "n_added": 4, "items": [t.to_dict() for t in buf]}
    again = TrajectoryBuffer(1)
    again.load_state_dict(old)
    assert [t.episode_id for t in again] == [0, 1, 2, 3] and again.n_states == 14
    empty = TrajectoryBuffer(5)
    empty.load_state_dict(TrajectoryBuffer(7).state_dict())
    assert len(empty) == 0 and empty.capacity_states == 7
    with pytest.raises(ValueError, match="inconsistent lengths"):
        bad = buf.state_dict()
        bad["lengths"] = bad["lengths"] + 1
        TrajectoryBuffer(1).load_state_dict(bad)
    with pytest.raises(ValueError, match="inconsistent lengths"):
        TrajectoryBuffer(1).load_state_dict(v1 | {"lengths": v1["lengths"] + 1})
