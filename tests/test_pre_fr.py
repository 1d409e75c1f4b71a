"""pre_FR (eq. 3, 6) on hand-made trajectories of one-hot 'embeddings'."""

from __future__ import annotations

import numpy as np
import pytest

from gstlo_cli.learn.pre_fr import first_occurrences, pre_fr, visits


def onehot(states: list[int], d: int = 8) -> np.ndarray:
    return np.eye(d, dtype=np.float32)[states]


def test_segments_start_at_each_visit_and_drop_repeats():
    #        0  1  2  3  4  5  6  7  8  9
    traj = [0, 1, 2, 1, 3, 0, 4, 4, 0, 5]
    z = onehot(traj)
    segs = pre_fr(z, z[0], threshold=0.9)
    assert [s.tolist() for s in segs] == [[0, 1, 2, 4], [5, 6], [8, 9]]


def test_states_before_the_first_visit_are_discarded():
    traj = [3, 2, 0, 1, 1, 2]
    z = onehot(traj)
    segs = pre_fr(z, onehot([0])[0], threshold=0.9)
    assert [s.tolist() for s in segs] == [[2, 3, 5]]


def test_no_visit_no_segment_and_v0_whole_trajectory():
    z = onehot([1, 2, 1, 3])
    assert pre_fr(z, onehot([0])[0], 0.9) == []
    (whole,) = pre_fr(z, None, 0.9)
    assert whole.tolist() == [0, 1, 3]


def test_disabled_is_baseline_1_whole_trajectory():
    z = onehot([0, 1, 0, 1])
    (seg,) = pre_fr(z, z[0], 0.9, enabled=False)
    assert seg.tolist() == [0, 1, 2, 3]


def test_similarity_not_equality_decides_repeats():
    rng = np.random.default_rng(0)
    base = onehot([0, 1, 2, 1, 2, 3])
    noisy = base + 0.05 * rng.standard_normal(base.shape).astype(np.float32)
    (seg,) = pre_fr(noisy, noisy[0], threshold=0.9)
    assert seg.tolist() == [0, 1, 2, 5]
    # A threshold above the noise level sees every state as new.
    (seg,) = pre_fr(noisy, None, threshold=0.99999)
    assert seg.tolist() == [0, 1, 2, 3, 4, 5]


def test_mc_fr_of_eq_3_equals_sum_over_segments_eq_6():
    """F^MC(s, s'; tau) of eq. 3 (direct, on symbols) equals the sum of eq. 6 over segments."""
    rng = np.random.default_rng(1)
    gamma = 0.9
    for _ in range(50):
        traj = [0] + rng.integers(0, 5, size=int(rng.integers(1, 25))).tolist()
        z = onehot(traj)
        for target in range(5):
            direct = 0.0
            for t, st in enumerate(traj):
                if st != 0:
                    continue
                seen = set()
                for k in range(0, len(traj) - t):
                    # eq. 3 sums over visits of s up to the next visit of s (the segment).
                    if k > 0 and traj[t + k] == 0:
                        break
                    if traj[t + k] == target and target not in seen:
                        direct += gamma ** (k + 1)
                    seen.add(traj[t + k])
            segs = pre_fr(z, z[0], 0.9)
            # Discount by time since the segment's start (the index arrays keep it).
            via = sum(gamma ** (i - seg[0] + 1) for seg in segs for i in seg if traj[i] == target)
            assert via == pytest.approx(direct)


def test_helpers():
    z = onehot([0, 1, 0, 2, 1])
    assert visits(z, z[0], 0.9).tolist() == [0, 2]
    assert first_occurrences(z, 0.9).tolist() == [True, True, False, True, False]
    with pytest.raises(ValueError, match="embeddings must be"):
        pre_fr(np.zeros(3), None, 0.9)
    with pytest.raises(ValueError, match="start must be"):
        pre_fr(z, np.zeros(3), 0.9)
