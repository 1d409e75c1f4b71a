"""First-occupancy features F_theta (Appendix A, eq. 7, 8) on a tiny image grid world."""

from __future__ import annotations

import io
from collections import deque

import numpy as np
import pytest
import torch

from gstlo_cli.learn.first_occupancy import FFConfig, FirstOccupancy, FirstOccupancyNet

# A 5 x 5 grid with a wall across row 2 (gap at column 4): the two goals lie on either side,
# so greedy paths must find the gap.
SIZE = 5
WALL = np.zeros((SIZE, SIZE), dtype=bool)
WALL[2, :4] = True
MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)])  # up, down, left, right
GOALS = [(0, 0), (4, 0)]
FREE = np.argwhere(~WALL)
SMALL = {"embed_dim": 64}  # tiny encoder output for speed; the default (512) is checked apart


def step(pos: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Batched move; bumping into the edge or the wall stays put."""
    nxt = np.clip(pos + MOVES[actions], 0, SIZE - 1)
    blocked = WALL[nxt[:, 0], nxt[:, 1]]
    return np.where(blocked[:, None], pos, nxt)


def render(pos: np.ndarray) -> np.ndarray:
    """uint8 images [B, 5, 5, 3]: agent in channel 0, walls in channel 2."""
    obs = np.zeros((len(pos), SIZE, SIZE, 3), dtype=np.uint8)
    obs[:, :, :, 2] = WALL * 128
    obs[np.arange(len(pos)), pos[:, 0], pos[:, 1], 0] = 255
    return obs


def reached(pos: np.ndarray) -> np.ndarray:
    """The caller's indicator bits [B, len(GOALS)] (here from positions: this is a test)."""
    return np.stack([(pos[:, 0] == r) & (pos[:, 1] == c) for r, c in GOALS], axis=1)


def distances(goal: tuple[int, int]) -> np.ndarray:
    dist = np.full((SIZE, SIZE), -1)
    dist[goal] = 0
    queue = deque([goal])
    while queue:
        cell = queue.popleft()
        for move in MOVES:
            r, c = cell[0] + move[0], cell[1] + move[1]
            if 0 <= r < SIZE and 0 <= c < SIZE and not WALL[r, c] and dist[r, c] < 0:
                dist[r, c] = dist[cell] + 1
                queue.append((r, c))
    return dist


def random_walk_transitions(rng: np.random.Generator, walks: int = 200, length: int = 40):
    pos = FREE[rng.integers(len(FREE), size=walks)]
    s, a, s1 = [], [], []
    for _ in range(length):
        act = rng.integers(4, size=walks)
        nxt = step(pos, act)
        s.append(pos)
        a.append(act)
        s1.append(nxt)
        pos = nxt
    return np.concatenate(s), np.concatenate(a), np.concatenate(s1)


def train(indicator: str, updates: int, seed: int = 0) -> FirstOccupancy:
    # Tiny settings (64-d embedding, batches of 64) keep this test at a few seconds.
    cfg = FFConfig(indicator=indicator, max_heads=3, target_update_every=20, lr=2e-3, embed_dim=64)
    ff = FirstOccupancy((SIZE, SIZE, 3), 4, cfg, seed=seed)
    rng = np.random.default_rng(seed)
    s, a, s1 = random_walk_transitions(rng)
    obs, nobs = render(s), render(s1)
    r0, r1 = reached(s), reached(s1)
    done = np.zeros(len(s), dtype=bool)
    for _ in range(updates):
        i = rng.integers(len(s), size=64)
        ff.update(obs[i], a[i], nobs[i], r0[i], done[i], 2, next_reached=r1[i])
    return ff


def greedy_steps(ff: FirstOccupancy, head: int, starts: np.ndarray, limit: int) -> np.ndarray:
    """Steps the greedy policy of ``head`` needs from each start (limit + 1 when it fails)."""
    pos = starts.copy()
    taken = np.full(len(pos), limit + 1)
    for t in range(limit + 1):
        hit = reached(pos)[:, head] & (taken > limit)
        taken[hit] = t
        if (taken <= limit).all():
            break
        pos = step(pos, ff.act(render(pos), np.full(len(pos), head)))
    return taken


# The paper's literal form needs one more bootstrap hop (see the module docstring): more steps.
@pytest.mark.parametrize(("indicator", "updates"), [("next", 800), ("current", 1000)])
def test_greedy_heads_reach_their_goals_on_shortest_paths(indicator: str, updates: int) -> None:
    ff = train(indicator, updates)
    for head, goal in enumerate(GOALS):
        dist = distances(goal)[FREE[:, 0], FREE[:, 1]]
        taken = greedy_steps(ff, head, FREE, int(dist.max()) + 2)
        assert (taken <= dist + 2).all(), (
            f"head {head} ({indicator}): starts {FREE[taken > dist + 2].tolist()} missed"
        )
    vals = ff.values(render(FREE)).numpy()
    # F values approach gamma^distance: bounded by 1 and higher nearer the goal.
    assert vals[:, :, :2].max() < 1.2
    d0 = distances(GOALS[0])[FREE[:, 0], FREE[:, 1]]
    v0 = vals[:, :, 0].max(axis=1)
    assert np.corrcoef(d0, v0)[0, 1] < -0.9


def test_targets_follow_eq7() -> None:
    cfg = FFConfig(max_heads=2, gamma=0.5, indicator="next", **SMALL)
    ff = FirstOccupancy((SIZE, SIZE, 3), 4, cfg, seed=1)
    nobs = render(FREE[:3])
    boot = ff.target_net(torch.as_tensor(nobs)).max(dim=1).values.detach().numpy()
    nr = np.array([[True, False], [False, False], [False, True]])
    done = np.array([False, True, False])
    got = ff.targets(nobs, None, done, 2, next_reached=nr).numpy()
    want = nr + 0.5 * (1 - nr) * (1 - done[:, None]) * boot
    np.testing.assert_allclose(got, want, rtol=1e-6)

    ff.config.indicator = "current"
    r = np.array([[False, True], [False, False], [True, False]])
    got = ff.targets(nobs, r, done, 2).numpy()
    boot_cur = np.where(done[:, None], 0.0, boot)
    np.testing.assert_allclose(got, r + 0.5 * (1 - r) * boot_cur, rtol=1e-6)
    got = ff.targets(nobs, r, done, 2, next_reached=nr).numpy()
    boot_cur = np.where(done[:, None], nr, boot)
    np.testing.assert_allclose(got, r + 0.5 * (1 - r) * boot_cur, rtol=1e-6)
    with pytest.raises(ValueError, match="next_reached"):
        FirstOccupancy((SIZE, SIZE, 3), 4, FFConfig(max_heads=2, **SMALL)).targets(nobs, r, done, 2)


def _batch(seed: int, n: int = 32):
    rng = np.random.default_rng(seed)
    s = FREE[rng.integers(len(FREE), size=n)]
    a = rng.integers(4, size=n)
    s1 = step(s, a)
    bits = rng.random((n, 4)) < 0.3
    return render(s), a, render(s1), bits, np.zeros(n, dtype=bool)


def test_inactive_heads_get_no_training() -> None:
    cfg = FFConfig(max_heads=4, target_update_every=3, **SMALL)
    ff_a = FirstOccupancy((SIZE, SIZE, 3), 4, cfg, seed=3)
    ff_b = FirstOccupancy((SIZE, SIZE, 3), 4, cfg, seed=3)
    out_a = ff_a.net.output_layer
    rows = torch.arange(4 * 4).view(4, 4)  # [action, head] -> row of the output layer
    inactive = rows[:, 2:].reshape(-1)
    before_w = out_a.weight[inactive].detach().clone()
    before_b = out_a.bias[inactive].detach().clone()
    for k in range(10):
        obs, a, nobs, bits, done = _batch(k)
        other = bits.copy()
        other[:, 2:] = ~other[:, 2:]  # garbage in the inactive heads' bits changes nothing
        ff_a.update(obs, a, nobs, bits, done, 2, next_reached=bits)
        ff_b.update(obs, a, nobs, other, done, 2, next_reached=other)
    torch.testing.assert_close(out_a.weight[inactive], before_w, rtol=0, atol=0)
    torch.testing.assert_close(out_a.bias[inactive], before_b, rtol=0, atol=0)
    for pa, pb in zip(ff_a.net.parameters(), ff_b.net.parameters(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0)
    # The active heads did train.
    fresh = FirstOccupancy((SIZE, SIZE, 3), 4, cfg, seed=3)
    active = rows[:, :2].reshape(-1)
    assert not torch.equal(out_a.weight[active], fresh.net.output_layer.weight[active])


def test_target_network_is_copied_every_k_updates() -> None:
    cfg = FFConfig(max_heads=2, target_update_every=3, **SMALL)
    ff = FirstOccupancy((SIZE, SIZE, 3), 4, cfg, seed=4)

    def same() -> bool:
        return all(
            torch.equal(p, q)
            for p, q in zip(ff.net.parameters(), ff.target_net.parameters(), strict=True)
        )

    assert same()
    target_before = [p.clone() for p in ff.target_net.parameters()]
    for k in range(1, 7):
        obs, a, nobs, bits, done = _batch(10 + k)
        ff.update(obs, a, nobs, bits, done, 2, next_reached=bits)
        if k % 3 == 0:
            assert same(), f"target not synced after update {k}"
            target_before = [p.clone() for p in ff.target_net.parameters()]
        else:
            assert not same()
            assert all(
                torch.equal(p, q)
                for p, q in zip(ff.target_net.parameters(), target_before, strict=True)
            ), f"target moved between syncs at update {k}"
    assert not any(p.requires_grad for p in ff.target_net.parameters())


def test_seeded_training_is_deterministic_and_checkpoint_resumes() -> None:
    def run(ff: FirstOccupancy, ks: range) -> list[float]:
        losses = []
        for k in ks:
            obs, a, nobs, bits, done = _batch(k)
            losses.append(ff.update(obs, a, nobs, bits, done, 3, next_reached=bits)["ff_loss"])
        return losses

    cfg = FFConfig(max_heads=3, target_update_every=4, **SMALL)
    one = FirstOccupancy((SIZE, SIZE, 3), 4, cfg, seed=7)
    two = FirstOccupancy((SIZE, SIZE, 3), 4, cfg, seed=7)
    assert run(one, range(6)) == run(two, range(6))
    other = FirstOccupancy((SIZE, SIZE, 3), 4, cfg, seed=8)
    assert run(other, range(6)) != run(FirstOccupancy((SIZE, SIZE, 3), 4, cfg, seed=7), range(6))

    buf = io.BytesIO()
    torch.save(one.state_dict(), buf)
    buf.seek(0)
    resumed = FirstOccupancy((SIZE, SIZE, 3), 4, cfg, seed=99)
    resumed.load_state_dict(torch.load(buf, weights_only=True))
    assert resumed.n_updates == 6
    assert run(resumed, range(6, 12)) == run(one, range(6, 12))
    obs = render(FREE)
    heads = np.arange(len(FREE)) % 3
    np.testing.assert_array_equal(
        resumed.act(obs, heads, epsilon=0.5), one.act(obs, heads, epsilon=0.5)
    )


def test_act_is_greedy_per_row_and_epsilon_uses_rng() -> None:
    ff = FirstOccupancy((SIZE, SIZE, 3), 4, FFConfig(max_heads=3), seed=5)
    obs = render(FREE)
    heads = np.arange(len(FREE)) % 3
    vals = ff.values(obs).numpy()
    want = vals[np.arange(len(FREE)), :, heads].argmax(axis=1)
    np.testing.assert_array_equal(ff.act(obs, heads), want)
    many = np.repeat(obs[:1], 2000, axis=0)
    acts = ff.act(many, np.zeros(2000, dtype=int), epsilon=1.0, rng=np.random.default_rng(0))
    assert set(np.unique(acts)) == {0, 1, 2, 3}
    again = ff.act(many, np.zeros(2000, dtype=int), epsilon=1.0, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(acts, again)
    with pytest.raises(ValueError, match="heads"):
        ff.act(obs, np.full(len(FREE), 3))
    with pytest.raises(ValueError, match="observations"):
        ff.values(obs[:, :4])


def test_act_skips_forbidden_actions_unless_all_are() -> None:
    ff = FirstOccupancy((SIZE, SIZE, 3), 4, FFConfig(max_heads=3), seed=5)
    obs = render(FREE)
    heads = np.arange(len(FREE)) % 3
    vals = ff.values(obs).numpy()[np.arange(len(FREE)), :, heads]  # [B, A]
    forbid = np.zeros((len(FREE), 4), dtype=bool)
    forbid[np.arange(len(FREE)), vals.argmax(axis=1)] = True  # the greedy action
    forbid[0] = True  # every action of row 0
    second = np.where(forbid, -np.inf, vals).argmax(axis=1)
    got = ff.act(obs, heads, forbid=forbid)
    np.testing.assert_array_equal(got[1:], second[1:])
    assert got[0] == vals[0].argmax()
    assert (got[1:] != vals[1:].argmax(axis=1)).all()
    with pytest.raises(ValueError, match="forbid"):
        ff.act(obs, heads, forbid=forbid[:, :3])


def test_network_shape() -> None:
    net = FirstOccupancyNet((SIZE, SIZE, 3), n_actions=4, max_heads=6)
    out = net(torch.as_tensor(render(FREE[:7])))
    assert out.shape == (7, 4, 6)
    widths = [m.out_features for m in net.head if isinstance(m, torch.nn.Linear)]
    assert widths == [64, 64, 24]
