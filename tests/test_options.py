"""Options of the FF ablation (Appendix C, Fig. 11): one DQN per subgoal reaches its subgoal."""

from __future__ import annotations

import io

import numpy as np
import torch

from gstlo_cli.envs import make_vector
from gstlo_cli.learn.first_occupancy import FFConfig
from gstlo_cli.learn.options import SubgoalOptions

CFG = FFConfig(embed_dim=32, hidden_sizes=(32,), lr=3e-3, gamma=0.9, target_update_every=25)


def _transitions(env, steps, rng):
    obs, info = env.reset(seed=0)
    col = env.symbols.index("a")
    out = []
    for _ in range(steps):
        a = rng.integers(0, 4, size=env.num_envs)
        nxt, _, term, trunc, info = env.step(a)
        ended = term | trunc
        reached_obs = np.where(ended[:, None, None, None], info["final_obs"], nxt)
        labels = np.where(ended[:, None], info["final_info"]["labels"], info["labels"])
        out.append((obs, a, reached_obs, labels[:, col]))
        obs = nxt
    return [np.concatenate(x) for x in zip(*out, strict=True)]


def _hit_rate(env, policy, horizon=6):
    obs, info = env.reset(seed=123)
    col = env.symbols.index("a")
    hit = info["labels"][:, col].copy()
    for _ in range(horizon):
        obs, _, _, _, info = env.step(policy(obs))
        hit |= info["labels"][:, col]
    return hit.mean()


def test_an_option_learns_to_reach_its_subgoal():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    env = make_vector("letter", 32, size=5, letters=2, layout_seed=3)
    obs, act, nxt, bit = _transitions(env, 60, rng)
    options = SubgoalOptions(env.single_observation_space.shape, 4, CFG, seed=0)
    for _ in range(120):
        i = rng.integers(0, len(obs), size=64)
        options.update(obs[i], act[i], nxt[i], None, np.zeros(64, bool), 1, bit[i][:, None])
    greedy = _hit_rate(env, lambda o: options.act(o, np.zeros(len(o), np.int64)))
    random = _hit_rate(env, lambda o: rng.integers(0, 4, size=len(o)))
    assert greedy > random + 0.25, (greedy, random)
    buf = io.BytesIO()
    torch.save(options.state_dict(), buf)
    buf.seek(0)
    again = SubgoalOptions(env.single_observation_space.shape, 4, CFG, seed=5)
    again.load_state_dict(torch.load(buf, weights_only=True))
    heads = np.zeros(len(obs[:50]), np.int64)
    np.testing.assert_array_equal(again.act(obs[:50], heads), options.act(obs[:50], heads))


def test_gstlo_options_method_runs_through_the_grounder(tmp_path):
    """The Fig. 11 ablation: the grounder guides with one option per subgoal instead of FF."""
    from gstlo_cli.envs import make_vector
    from gstlo_cli.learn.config import LearnerConfig
    from gstlo_cli.learn.grounder import Grounder
    from gstlo_cli.learn.options import SubgoalOptions

    config = LearnerConfig(guidance="options", exploration="random")
    config.validate()
    env = make_vector("letter", 4, "a;b", size=5, letters=2, max_steps=30)
    grounder = Grounder([env], ["a;b"], config, seed=0)
    assert isinstance(grounder.ff, SubgoalOptions)
    grounder.run(2000)
    assert grounder.env_steps >= 2000
    env.close()
