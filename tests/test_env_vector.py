"""The batched core as a vector env: it must match the single environments step for step."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from gstlo_cli import envs
from gstlo_cli.envs import vector
from gstlo_cli.tl import first_completion


def _singles_rollout(name, n, seed, actions, task, options):
    """Run n single envs (seeds seed+i) by hand with SAME_STEP autoreset; batch the results."""
    singles = [envs.make(name, task, **options) for _ in range(n)]
    first = [env.reset(seed=seed + i) for i, env in enumerate(singles)]
    steps = []
    for row in actions:
        out = {k: [] for k in ("obs", "rew", "term", "trunc", "labels", "pos", "fobs", "flab")}
        out["success"] = []
        for env, a in zip(singles, row, strict=True):
            obs, rew, term, trunc, info = env.step(int(a))
            out["fobs"].append(obs)
            out["flab"].append(info["labels"])
            out["success"].append(info.get("success", False))
            out["rew"].append(rew)
            out["term"].append(term)
            out["trunc"].append(trunc)
            if term or trunc:
                obs, info = env.reset()
            out["obs"].append(obs)
            out["labels"].append(info["labels"])
            out["pos"].append(info["agent_pos"])
        steps.append(out)
    return first, steps


def _as_sets(array, symbols):
    return [frozenset(s for s, on in zip(symbols, row, strict=True) if on) for row in array]


CASES = [
    ("letter", None, {"max_steps": 15}),
    ("letter", "a;b", {"max_steps": 40, "size": 5, "letters": 3}),
    ("letter", "a|(b&c)", {"obs": "pixels", "noise": 3.0, "max_steps": 30, "size": 5}),
    ("room", "a;b", {"max_steps": 60, "size": 7, "letters": 3}),
    ("room", None, {"obs": "pixels", "cell_px": 3, "max_steps": 20, "layout_seed": 4}),
]


@pytest.mark.parametrize("name,task,options", CASES)
def test_vector_matches_single_envs_step_for_step(name, task, options):
    n, seed, horizon = 5, 11, 150
    actions = np.random.default_rng(seed).integers(0, 4, size=(horizon, n))
    first, steps = _singles_rollout(name, n, seed, actions, task, options)
    vec = envs.make_vector(name, n, task, **options)
    assert isinstance(vec, vector.GridVectorEnv)
    assert vec.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    symbols = vec.symbols
    obs, info = vec.reset(seed=seed)
    assert np.array_equal(obs, np.stack([o for o, _ in first]))
    assert _as_sets(info["labels"], symbols) == [i["labels"] for _, i in first]
    ended_total = successes = 0
    for row, want in zip(actions, steps, strict=True):
        obs, rew, term, trunc, info = vec.step(row)
        assert np.array_equal(obs, np.stack(want["obs"]))
        assert rew.tolist() == want["rew"]
        assert term.tolist() == want["term"] and trunc.tolist() == want["trunc"]
        assert _as_sets(info["labels"], symbols) == want["labels"]
        assert [tuple(p) for p in info["agent_pos"]] == want["pos"]
        ended = term | trunc
        assert info["_final_obs"].tolist() == ended.tolist()
        for i in np.flatnonzero(ended):
            assert np.array_equal(info["final_obs"][i], want["fobs"][i])
        assert _as_sets(info["final_info"]["labels"], symbols) == want["flab"]
        if task is not None:
            assert info["success"].tolist() == want["success"]
            successes += int(info["success"].sum())
        ended_total += int(ended.sum())
    assert ended_total >= n  # autoreset exercised
    if task is not None and "noise" not in options:
        assert successes > 0


def test_sync_vector_of_singles_has_the_same_layout():
    """The SyncVectorEnv path (used for MiniHack) gives the grid vector env's info layout."""
    n, seed = 4, 3
    options = {"max_steps": 25, "size": 5, "letters": 3}
    grid = envs.make_vector("letter", n, "a;b", **options)
    sync = vector.sync_vector(lambda: envs.make("letter", "a;b", **options), n, grid.symbols)
    o1, i1 = grid.reset(seed=seed)
    o2, i2 = sync.reset(seed=seed)
    assert np.array_equal(o1, o2) and np.array_equal(i1["labels"], i2["labels"])
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(120):
        a = rng.integers(0, 4, n)
        r1, r2 = grid.step(a), sync.step(a)
        for x, y in zip(r1[:4], r2[:4], strict=True):
            assert np.array_equal(x, y)
        for key in ("labels", "agent_pos", "success", "_final_obs"):
            assert np.array_equal(r1[4][key], r2[4][key]), key
        mask = r1[4]["_final_obs"]
        assert np.array_equal(r1[4]["final_obs"][mask], r2[4]["final_obs"][mask])
        for key in ("labels", "agent_pos", "success"):
            assert np.array_equal(r1[4]["final_info"][key], r2[4]["final_info"][key]), key
        ended += int(mask.sum())
    assert ended > 0


def test_vector_success_agrees_with_first_completion():
    n, task = 8, "a;(b|c)"
    vec = envs.make_vector("letter", n, task, size=5, letters=4, max_steps=40)
    obs, info = vec.reset(seed=0)
    traces = [[s] for s in _as_sets(info["labels"], vec.symbols)]
    rng = np.random.default_rng(2)
    checked = 0
    for _ in range(400):
        obs, rew, term, trunc, info = vec.step(rng.integers(0, 4, n))
        final = _as_sets(info["final_info"]["labels"], vec.symbols)
        for i in range(n):
            traces[i].append(final[i])
            if term[i] or trunc[i]:
                done_at = first_completion(task, traces[i])
                assert (done_at is not None) == bool(term[i]) == bool(info["success"][i])
                if done_at is not None:
                    assert done_at == len(traces[i]) and rew[i] == 10.0
                checked += 1
                traces[i] = [_as_sets(info["labels"][i : i + 1], vec.symbols)[0]]
    assert checked > 20


def test_vector_spaces_seeds_and_errors():
    vec = envs.make_vector("room", 3, obs="pixels")
    assert vec.observation_space.shape == (3, 88, 88, 3)
    assert vec.single_observation_space.shape == (88, 88, 3)
    assert list(vec.action_space.nvec) == [4, 4, 4]
    with pytest.raises(RuntimeError):
        vec.step(np.zeros(3, dtype=int))
    o1, _ = vec.reset(seed=[5, 9, 2])
    single = envs.make("room", obs="pixels")
    assert np.array_equal(o1[1], single.reset(seed=9)[0])
    with pytest.raises(ValueError, match="integers in 0..3"):
        vec.step(np.array([0, 1, 4]))
    with pytest.raises(ValueError, match="integers in 0..3"):
        vec.step(np.array([0, 1]))
    with pytest.raises(ValueError, match="seeds"):
        vec.reset(seed=[1, 2])
    with pytest.raises(ValueError, match="z"):
        envs.make_vector("letter", 2, "a;z")
    unseeded = envs.make_vector("letter", 4)
    obs, _ = unseeded.reset()
    assert obs.shape == (4, 9, 9, 3)


def test_gymnasium_make_vec_uses_the_batched_core():
    vec = gym.make_vec(
        "gstlo/Letter-v0", num_envs=6, vectorization_mode="vector_entry_point", task="a"
    )
    assert isinstance(vec, vector.GridVectorEnv) and vec.num_envs == 6
    vec.reset(seed=0)
    vec.step(np.zeros(6, dtype=int))


def test_minihack_vector_has_the_same_info_layout(tmp_path, monkeypatch):
    pytest.importorskip("gstlo_cli.envs.minihack")
    monkeypatch.chdir(tmp_path)  # NLE writes files into the working directory
    n = 2
    vec = envs.make_vector("minihack", n, "apple", max_steps=6)
    single = envs.make("minihack", "apple", max_steps=6)
    obs, info = vec.reset(seed=4)
    s_obs, s_info = single.reset(seed=5)  # environment 1 of the vector is seeded 4 + 1
    assert np.array_equal(obs[1], s_obs)
    assert info["labels"].shape == (n, len(vec.symbols)) and info["labels"].dtype == bool
    assert info["agent_pos"].shape == (n, 2) and tuple(info["agent_pos"][1]) == s_info["agent_pos"]
    rng = np.random.default_rng(0)
    for t in range(6):
        actions = rng.integers(0, vec.single_action_space.n, n)
        obs, rew, term, trunc, info = vec.step(actions)
        s_obs, s_rew, s_term, s_trunc, s_info = single.step(int(actions[1]))
        assert (rew[1], term[1], trunc[1]) == (s_rew, s_term, s_trunc)
        assert info["success"][1] == s_info["success"]
        if t == 5:
            assert trunc.all() and info["_final_obs"].all()
            assert np.array_equal(info["final_obs"][1], s_obs)
            assert info["final_obs"].shape == (n, *vec.single_observation_space.shape)
