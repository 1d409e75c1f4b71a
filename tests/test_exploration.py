"""The exploration policy pi_exp: GRU policy and recurrent PPO (Section IV-C2, Table I)."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from gstlo_cli.learn.exploration import (
    Demo,
    PPOConfig,
    RecurrentPolicy,
    RecurrentPPO,
    compute_gae,
)

N_CELLS = 7
OBS_SHAPE = (3, N_CELLS, 3)
TINY = {"hidden_size": 8, "embed_dim": 32, "steps_per_update": 64, "minibatch_size": 32}


class Corridor:
    """B corridors of N_CELLS as 3 x N images; start left, reward 10 at the right end.

    Actions: 0 left, 1 right, 2 stay. The first ``guided`` steps of each episode are meant to
    be taken by someone else (the test's stand-in for the FF guide).
    """

    def __init__(self, n_envs: int, limit: int = 14) -> None:
        self.n_envs, self.limit = n_envs, limit
        self.pos = np.zeros(n_envs, dtype=int)
        self.t = np.zeros(n_envs, dtype=int)

    def obs(self) -> np.ndarray:
        out = np.zeros((self.n_envs, *OBS_SHAPE), dtype=np.uint8)
        out[:, :, -1, 1] = 200
        out[np.arange(self.n_envs), 1, self.pos, 0] = 255
        return out

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        self.pos = np.clip(self.pos + np.array([-1, 1, 0])[actions], 0, N_CELLS - 1)
        self.t += 1
        success = self.pos == N_CELLS - 1
        done = success | (self.t >= self.limit)
        self.pos[done] = 0
        self.t[done] = 0
        return self.obs(), 10.0 * success, done, success


def collect(ppo: RecurrentPPO, env: Corridor, steps: int, guided: int, rng, train: bool = True):
    """Run the act/record loop; return the success bit of every finished episode."""
    obs = env.obs()
    hidden = ppo.initial_state(env.n_envs)
    start = np.ones(env.n_envs, dtype=bool)
    results = []
    for _ in range(steps):
        actions, new_hidden, extras = ppo.act(obs, hidden, start)
        active = env.t >= guided
        taken = np.where(active, actions, rng.integers(3, size=env.n_envs))
        next_obs, reward, done, success = env.step(taken)
        ppo.record(obs, taken, reward, done, active, extras)
        if train and ppo.ready():
            ppo.update()
        results.extend(success[done].tolist())
        obs, hidden, start = next_obs, new_hidden, done
    return np.array(results)


def test_hidden_state_is_reset_at_episode_start() -> None:
    torch.manual_seed(0)
    pol = RecurrentPolicy(OBS_SHAPE, 3, hidden_size=8, embed_dim=16)
    obs = torch.as_tensor(Corridor(4).obs())
    h = torch.randn(4, 8)
    start = torch.tensor([True, False, True, False])
    logits, value, h1 = pol.step(obs, h, start)
    _, _, h_zero = pol.step(obs, torch.zeros(4, 8), start)
    torch.testing.assert_close(h1[start], h_zero[start])
    assert not torch.allclose(h1[~start], h_zero[~start])
    # unroll applies the same mask at every step of a sequence
    seq = obs[None].repeat(3, 1, 1, 1, 1)
    starts = torch.tensor([[False] * 4, [True, False, False, True], [False] * 4])
    first_only = torch.zeros_like(starts)
    first_only[0] = start
    for starts_ in (starts, first_only):  # the step-by-step path and the fused path
        logits_u, values_u = pol.unroll(seq, h, starts_)
        hh = h
        for t in range(3):
            lg, v, hh = pol.step(seq[t], hh, starts_[t])
            torch.testing.assert_close(logits_u[t], lg)
            torch.testing.assert_close(values_u[t], v)


def test_gae_equals_direct_sum() -> None:
    rng = np.random.default_rng(0)
    t_len, b, gamma, lam = 9, 3, 0.9, 0.8
    rewards = rng.normal(size=(t_len, b))
    values = rng.normal(size=(t_len + 1, b))
    dones = np.zeros((t_len, b), dtype=bool)
    dones[3, 0] = dones[6, 1] = True
    active = np.ones((t_len + 1, b), dtype=bool)
    active[5, 2] = False  # a switch back to guided control in env 2
    adv, ret = compute_gae(rewards, values, dones, active, gamma, lam)

    want = np.zeros((t_len, b))
    for e in range(b):
        for t in range(t_len):
            total, weight = 0.0, 1.0
            for k in range(t, t_len):
                boot = 0.0 if dones[k, e] else gamma * values[k + 1, e]
                total += weight * (rewards[k, e] + boot - values[k, e])
                if dones[k, e] or not active[k + 1, e]:
                    break
                weight *= gamma * lam
            want[t, e] = total
    np.testing.assert_allclose(adv, want, rtol=1e-10)
    np.testing.assert_allclose(ret, want + values[:-1], rtol=1e-10)
    # Hand-checked entries: the terminal step has no bootstrap; the step before a switch
    # bootstraps on the next value but stops the trace.
    assert adv[3, 0] == pytest.approx(rewards[3, 0] - values[3, 0])
    assert adv[4, 2] == pytest.approx(rewards[4, 2] + gamma * values[5, 2] - values[4, 2])


def test_chunked_replay_reproduces_acting() -> None:
    cfg = PPOConfig(**{**TINY, "seq_len": 5})
    ppo = RecurrentPPO(OBS_SHAPE, 3, cfg, seed=1)
    collect(ppo, Corridor(3, limit=6), 23, guided=2, rng=np.random.default_rng(1), train=False)
    ro = ppo.store.stacked()
    assert ro.episode_starts[1:].any()  # episodes restart inside chunks
    act = ro.active
    # Every row in chunks of seq_len (guided rows included)...
    log_probs, values = ppo.evaluate_store(active_only=False)
    # At guided steps the stored log-prob is of pi_exp's own sample, not of the taken action.
    np.testing.assert_allclose(log_probs[act], ro.log_probs[act], atol=1e-5)
    np.testing.assert_allclose(values, ro.values, atol=1e-5)
    # ...and update's chunks: runs of active rows only, each from its stored hidden state.
    log_probs, values = ppo.evaluate_store(active_only=True)
    np.testing.assert_allclose(log_probs[act], ro.log_probs[act], atol=1e-5)
    np.testing.assert_allclose(values[act], ro.values[act], atol=1e-5)
    assert (values[~act] == 0).all()


def test_chunks_cover_active_runs_exactly() -> None:
    ppo = RecurrentPPO(OBS_SHAPE, 3, PPOConfig(**{**TINY, "seq_len": 3}), seed=0)
    mask = np.array([[1, 0], [1, 1], [0, 1], [1, 1], [1, 1], [1, 1], [1, 0], [1, 1]], dtype=bool)
    no_breaks = np.zeros_like(mask)
    env_idx, start_idx, length = ppo._chunks(mask, no_breaks)
    got = sorted(zip(env_idx.tolist(), start_idx.tolist(), length.tolist(), strict=True))
    assert got == [(0, 0, 2), (0, 3, 3), (0, 6, 2), (1, 1, 3), (1, 4, 2), (1, 7, 1)]
    breaks = no_breaks.copy()
    breaks[4, 0] = breaks[1, 1] = breaks[6, 1] = True  # episode starts; row 6 of env 1 is guided
    env_idx, start_idx, length = ppo._chunks(mask, breaks)
    got = sorted(zip(env_idx.tolist(), start_idx.tolist(), length.tolist(), strict=True))
    assert got == [(0, 0, 2), (0, 3, 1), (0, 4, 3), (0, 7, 1), (1, 1, 3), (1, 4, 2), (1, 7, 1)]


def _rollout_pair(seed: int):
    """Two PPOs with one seed, fed the same rollout except at guided (inactive) steps."""
    cfg = PPOConfig(**{**TINY, "seq_len": 4, "epochs": 2})
    one = RecurrentPPO(OBS_SHAPE, 3, cfg, seed=seed)
    two = RecurrentPPO(OBS_SHAPE, 3, cfg, seed=seed)
    collect(one, Corridor(4, limit=8), 30, guided=3, rng=np.random.default_rng(seed), train=False)
    two.load_state_dict(one.state_dict(include_rollout=False))  # same sampler state too
    rng = np.random.default_rng(99)
    for row in one.store.rows:
        obs, actions, lp, values, rewards, dones, active, starts, hidden = row
        actions = np.where(active, actions, rng.integers(3, size=actions.shape))
        lp = np.where(active, lp, rng.normal(size=lp.shape)).astype(np.float32)
        rewards = np.where(active, rewards, rng.normal(size=rewards.shape) * 10)
        rewards = rewards.astype(np.float32)
        two.store.add((obs, actions, lp, values, rewards, dones, active, starts, hidden))
    return one, two


def test_inactive_steps_are_not_trained_on() -> None:
    one, two = _rollout_pair(seed=2)
    assert (~np.stack([r[6] for r in one.store.rows])).sum() > 10
    s1, s2 = one.update(), two.update()
    assert s1 == s2
    for p, q in zip(one.policy.parameters(), two.policy.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)

    # ...while a change at an active step does change the update.
    three, four = _rollout_pair(seed=2)
    row = list(four.store.rows[5])
    row[4] = np.where(row[6], row[4] + 5.0, row[4]).astype(np.float32)
    assert row[6].any()
    four.store.rows[5] = tuple(row)
    three.update(), four.update()
    assert any(
        not torch.equal(p, q)
        for p, q in zip(three.policy.parameters(), four.policy.parameters(), strict=True)
    )


def test_ready_counts_active_steps_and_update_keeps_last_row() -> None:
    ppo = RecurrentPPO(OBS_SHAPE, 3, PPOConfig(**TINY), seed=3)
    env, rng = Corridor(4), np.random.default_rng(3)
    collect(ppo, env, 10, guided=2, rng=rng, train=False)
    active = np.stack([r[6] for r in ppo.store.rows])
    assert ppo.n_stored_active() == active[:-1].sum()
    assert ppo.ready() == (active[:-1].sum() >= 64)
    last = ppo.store.rows[-1]
    stats = ppo.update()
    assert stats["ppo_active_steps"] == active[:-1].sum()
    assert len(ppo.store) == 1 and ppo.store.rows[0] is last
    with pytest.raises(RuntimeError, match="no active steps"):
        ppo.update()


def test_seeded_training_is_deterministic_and_checkpoint_resumes() -> None:
    def run(seed: int, steps: int = 40) -> tuple[RecurrentPPO, np.ndarray]:
        ppo = RecurrentPPO(OBS_SHAPE, 3, PPOConfig(**TINY), seed=seed)
        res = collect(ppo, Corridor(4), steps, guided=2, rng=np.random.default_rng(seed))
        return ppo, res

    a, res_a = run(4)
    b, res_b = run(4)
    np.testing.assert_array_equal(res_a, res_b)
    assert a.n_updates >= 1
    for p, q in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)

    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    c = RecurrentPPO(OBS_SHAPE, 3, PPOConfig(**TINY), seed=123)
    c.load_state_dict(torch.load(buf, weights_only=True))
    assert c.n_updates == a.n_updates and len(c.store) == len(a.store)
    for _ in range(70):  # keep recording the same data into both until both update
        row = a.store.rows[-1]
        a.store.add(row)
        c.store.add(tuple(x.copy() for x in row))
    assert a.update() == c.update()
    obs = Corridor(4).obs()
    h = a.initial_state(4)
    start = np.ones(4, dtype=bool)
    np.testing.assert_array_equal(a.act(obs, h, start)[0], c.act(obs, h, start)[0])


def test_ppo_raises_success_on_a_sparse_corridor() -> None:
    cfg = PPOConfig(**{**TINY, "steps_per_update": 128, "lr": 1e-3, "seq_len": 16})
    ppo = RecurrentPPO(OBS_SHAPE, 3, cfg, seed=0)
    env, rng = Corridor(8), np.random.default_rng(0)
    before = collect(ppo, env, 100, guided=2, rng=rng, train=False)
    ppo.clear()
    collect(ppo, env, 400, guided=2, rng=rng)  # 3,200 environment steps of training
    after = collect(ppo, env, 100, guided=2, rng=rng, train=False)
    assert before.mean() < 0.4
    assert after.mean() > before.mean() + 0.3, (before.mean(), after.mean())


def _action_probs(ppo: RecurrentPPO) -> np.ndarray:
    """pi_exp's action distribution at the first step of an episode, in every corridor cell."""
    cells = Corridor(N_CELLS)
    cells.pos = np.arange(N_CELLS)
    obs = cells.obs()
    start = torch.ones(N_CELLS, dtype=torch.bool)
    with torch.no_grad():
        logits, _, _ = ppo.policy.step(torch.as_tensor(obs), ppo.initial_state(N_CELLS), start)
    return torch.softmax(logits, dim=-1).numpy()


def test_normalised_advantages_move_the_policy_without_any_success() -> None:
    """Rollouts without a single success (3 steps cannot reach the end of the corridor) carry
    advantages that are only the critic's noise. With ``norm_adv = False`` the policy stays
    where it was; normalising them (the default) turns the noise into full-size policy steps,
    and the same 49 updates move it more than five times as far (about 12 times with this
    seed; module docstring)."""
    moved = {}
    for norm in (False, True, None):
        ppo = RecurrentPPO(OBS_SHAPE, 3, PPOConfig(**{**TINY, "norm_adv": norm}), seed=0)
        before = _action_probs(ppo)
        res = collect(ppo, Corridor(8, limit=3), 400, guided=0, rng=np.random.default_rng(0))
        assert res.size > 0 and res.sum() == 0 and ppo.n_updates >= 40
        moved[norm] = 0.5 * np.abs(_action_probs(ppo) - before).sum(axis=1).max()
    assert moved[False] < 0.005, moved
    assert moved[True] > 5 * moved[False], moved
    assert moved[None] == moved[True]  # none, where no environment decides it, normalises


def test_bad_input_is_named() -> None:
    ppo = RecurrentPPO(OBS_SHAPE, 3, PPOConfig(**TINY), seed=0)
    obs = Corridor(2).obs()
    with pytest.raises(ValueError, match="observations"):
        ppo.act(obs[:, :2], ppo.initial_state(2), np.zeros(2, dtype=bool))
    with pytest.raises(ValueError, match="episode_start"):
        ppo.act(obs, ppo.initial_state(3), np.zeros(2, dtype=bool))
    _, _, extras = ppo.act(obs, ppo.initial_state(2), np.zeros(2, dtype=bool))
    with pytest.raises(ValueError, match="active"):
        ppo.record(obs, np.zeros(2, int), np.zeros(2), np.zeros(2, bool), np.zeros(3, bool), extras)


def test_the_gru_takes_appendix_e_s_size_for_the_observation():
    """64 units for letter/room images, 256 for MiniHack's 160 x 160 (Appendix E), unless set."""
    from gstlo_cli.learn.config import ConfigError, LearnerConfig

    small = RecurrentPPO((9, 9, 3), 4, PPOConfig(embed_dim=32), seed=0)
    assert small.hidden_size == 64 and small.policy.gru.hidden_size == 64
    assert small.initial_state(2).shape == (2, 64)
    big = RecurrentPPO((160, 160, 3), 8, PPOConfig(embed_dim=32), seed=0)
    assert big.hidden_size == 256 and big.policy.gru.hidden_size == 256
    assert RecurrentPPO((160, 160, 3), 8, PPOConfig(**TINY), seed=0).policy.gru.hidden_size == 8
    # "none" in a run's config.toml, and a bad size is refused by name
    config = LearnerConfig()
    assert config.ppo.hidden_size is None and "hidden_size = " in config.to_toml()
    assert LearnerConfig.from_toml(config.to_toml()).ppo.hidden_size is None
    with pytest.raises(ConfigError, match="ppo.hidden_size"):
        LearnerConfig.from_dict({"ppo": {"hidden_size": 0}}).validate()


def _corridor_demo(first: int = 0) -> Demo:
    """One success of the corridor: six steps right from the left end (reward 10)."""
    env = Corridor(1)
    obs = [env.obs()[0]]
    for _ in range(N_CELLS - 1):
        o, _, _, _ = env.step(np.array([1]))
        obs.append(o[0])
    # the last observation is the reset one; the episode's end is the right end
    obs[-1] = obs[-1].copy()
    obs[-1][1, :, 0] = 0
    obs[-1][1, -1, 0] = 255
    return Demo(np.stack(obs), np.ones(N_CELLS - 1, dtype=np.int64), first, 10.0)


def _demo_log_prob(ppo: RecurrentPPO, demo) -> np.ndarray:
    """log pi of the demo's actions at each of its steps, the episode run from a zero state."""
    o = torch.as_tensor(demo.obs[:-1][:, None])
    starts = torch.zeros(o.shape[:2], dtype=torch.bool)
    with torch.no_grad():
        logits, _ = ppo.policy.unroll(o, ppo.initial_state(1), starts)
    lp = torch.log_softmax(logits[:, 0], -1)
    return lp[torch.arange(len(demo.actions)), torch.as_tensor(demo.actions)].numpy()


def _idle_rollout(ppo: RecurrentPPO) -> None:
    """Record a rollout with no success: stay put for the whole episode, 40 steps of 2 envs."""
    env = Corridor(2, limit=3)
    obs, hidden, start = env.obs(), ppo.initial_state(2), np.ones(2, dtype=bool)
    for _ in range(40):
        _, hidden, extras = ppo.act(obs, hidden, start)
        taken = np.full(2, 2)
        nxt, reward, done, _ = env.step(taken)
        ppo.record(obs, taken, reward, done, np.ones(2, dtype=bool), extras)
        obs, start = nxt, done


def test_self_imitation_raises_the_stored_successes_actions_and_only_those_it_may() -> None:
    """``sil_coef``: an update given a stored success makes its actions likelier at the steps
    from ``first`` on (the critic starts below the return, so ``max(G - V, 0) > 0``); with
    ``first`` past the last step, or ``sil_coef = 0``, the demos change nothing."""
    demo = _corridor_demo()
    results = {}
    for coef, first in ((0.0, 0), (1.0, 0), (1.0, N_CELLS - 1)):
        cfg = PPOConfig(**{**TINY, "sil_coef": coef, "sil_updates": 8, "lr": 1e-3})
        ppo = RecurrentPPO(OBS_SHAPE, 3, cfg, seed=0)
        before = _demo_log_prob(ppo, demo)
        _idle_rollout(ppo)
        stats = ppo.update([demo._replace(first=first)])
        results[(coef, first)] = (_demo_log_prob(ppo, demo) - before, stats)
    gain, stats = results[(1.0, 0)]
    base, plain = results[(0.0, 0)]
    assert stats["ppo_sil_adv"] > 0 and "ppo_sil_policy_loss" in stats
    assert "ppo_sil_adv" not in plain
    assert (gain > base + 0.005).all(), (gain, base)  # every step of the success gained
    skipped, stats = results[(1.0, N_CELLS - 1)]
    assert "ppo_sil_adv" not in stats
    np.testing.assert_allclose(skipped, base, atol=1e-6)  # nothing trained: PPO's change alone


def test_self_imitation_draws_its_successes_by_their_weights() -> None:
    """``Demo.weight`` (``sil_by_ending``): a success of weight 0 beside one of weight 1 is never
    drawn, so the update equals the one given the weighted success alone."""
    demo = _corridor_demo()
    other = demo._replace(actions=np.zeros_like(demo.actions))  # the same views, other actions
    changes = []
    for demos in ([demo], [demo._replace(weight=0.5), other._replace(weight=0.0)]):
        cfg = PPOConfig(**{**TINY, "sil_coef": 1.0, "sil_updates": 4, "sil_episodes": 1})
        ppo = RecurrentPPO(OBS_SHAPE, 3, cfg, seed=0)
        before = _demo_log_prob(ppo, demo)
        _idle_rollout(ppo)
        ppo.update(demos)
        changes.append(_demo_log_prob(ppo, demo) - before)
    np.testing.assert_allclose(changes[1], changes[0], atol=1e-6)
