"""The evaluator's TruthRecorder: the symbols that held in each ended episode."""

from __future__ import annotations

import numpy as np

from gstlo_cli.evaluate.observer import TruthRecorder


def _info(labels, final_labels=None):
    labels = np.asarray(labels, dtype=bool)
    info = {"labels": labels, "agent_pos": np.zeros((len(labels), 2), dtype=np.int64)}
    if final_labels is not None:
        final = np.asarray(final_labels, dtype=bool)
        info["final_info"] = {"labels": final, "agent_pos": np.zeros((len(final), 2), np.int64)}
    return info


def test_symbols_per_episode_counts_the_distinct_symbols_of_each_ended_episode():
    r = TruthRecorder(("a", "b", "c"))
    assert r.symbols_per_episode is None  # nothing ended yet
    r.on_reset(0, np.array([0, 1]), _info([[1, 0, 0], [0, 0, 0]]))
    no = np.zeros(2, dtype=bool)
    r.on_step(
        0, np.array([0, 1]), np.array([1, 1]), no, np.array([-1, -1]), _info([[1, 0, 0], [0, 1, 0]])
    )
    r.on_step(
        0, np.array([0, 1]), np.array([2, 2]), no, np.array([-1, -1]), _info([[0, 0, 0], [0, 1, 0]])
    )
    # env 0 ends on c (a, c: 2 symbols); env 1 goes on; env 0's next episode starts on b
    ended = np.array([True, False])
    r.on_step(
        0,
        np.array([0, 1]),
        np.array([3, 3]),
        ended,
        np.array([2, -1]),
        _info([[0, 1, 0], [0, 0, 1]], final_labels=[[0, 0, 1], [0, 0, 0]]),
    )
    assert r.symbols_per_episode == 2.0
    # env 1 ends with nothing new (b, c: 2); env 0's episode 2 ends having seen b only (1)
    r.on_step(
        0,
        np.array([2, 1]),
        np.array([1, 4]),
        np.array([True, True]),
        np.array([3, 4]),
        _info([[0, 0, 0], [0, 0, 0]], final_labels=[[0, 0, 0], [0, 0, 0]]),
    )
    assert r.symbols_per_episode == (2 + 2 + 1) / 3
    # a checkpoint keeps the counts; the episodes in progress restart
    s = TruthRecorder(("a", "b", "c"))
    s.load_state_dict(r.state_dict())
    assert s.symbols_per_episode == r.symbols_per_episode
    # the window is the last 100 episodes
    for i in range(100):
        r.on_step(
            0,
            np.array([3, 4]),
            np.array([1, 1]),
            np.array([True, True]),
            np.array([5 + 2 * i, 6 + 2 * i]),
            _info([[1, 1, 1], [1, 1, 1]], final_labels=[[1, 1, 1], [1, 1, 1]]),
        )
    assert r.symbols_per_episode == 3.0


def test_labels_by_image_joins_the_labels_of_every_stored_step_that_shows_the_image():
    from gstlo_cli.learn.buffers import Trajectory

    # Two episodes of three states over 2 x 2 images. Episode 0: the hero steps on the orange
    # (state 1, no label yet), eats it (state 2, the same image, "o" holds). Episode 1 shows the
    # image of state 1 once more without eating, and one image of its own where "m" holds.
    on_orange = np.full((2, 2, 3), 7, dtype=np.uint8)
    start = np.zeros((2, 2, 3), dtype=np.uint8)
    other = np.full((2, 2, 3), 9, dtype=np.uint8)
    r = TruthRecorder(("o", "m"))
    r.on_reset(0, np.array([0, 1]), _info([[0, 0], [0, 0]]))
    no = np.zeros(2, dtype=bool)
    r.on_step(
        0, np.array([0, 1]), np.array([1, 1]), no, np.array([-1, -1]), _info([[0, 0], [0, 0]])
    )
    r.on_step(
        0, np.array([0, 1]), np.array([2, 2]), no, np.array([-1, -1]), _info([[1, 0], [0, 1]])
    )
    trajs = [
        Trajectory(
            np.stack([start, on_orange, on_orange]), np.zeros(2, np.int64), True, 0, "v0", -1, 0
        ),
        Trajectory(
            np.stack([start, on_orange, other]), np.zeros(2, np.int64), False, 0, "v0", -1, 1
        ),
    ]
    assert r.labels_at(0, 1) == frozenset()  # the step alone: no symbol
    unseen = np.full((2, 2, 3), 200, dtype=np.uint8)
    got = r.labels_by_image(trajs, [on_orange, start, other, unseen])
    assert got == [frozenset({"o"}), frozenset(), frozenset({"m"}), frozenset()]
    # one pixel off is another image
    near = on_orange.copy()
    near[0, 0, 0] += 1
    assert r.labels_by_image(trajs, [near]) == [frozenset()]
    # the vectorised lookup agrees with labels_at, and is 0 where nothing is recorded
    masks = r.masks_at(np.array([0, 0, 1, 1, 5]), np.array([2, 1, 2, 0, 0]))
    assert masks.tolist() == [1, 0, 2, 0, 0]
    # the keys a caller caches are used as given
    fake = {0: np.array([1, 2, 3]), 1: np.array([4, 5, 6])}
    assert r.labels_by_image(trajs, [on_orange], lambda tr: fake[tr.episode_id]) == [frozenset()]
    assert r.labels_by_image([], [on_orange]) == [frozenset()]
