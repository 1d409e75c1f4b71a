"""The task wrapper: success exactly when the formula's monitor completes, on any labelled env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from gstlo_cli import envs
from gstlo_cli.envs.wrappers import TaskWrapper
from gstlo_cli.tl import compile_fsm, first_completion, parse


class ButtonsEnv(gym.Env):
    """A tiny labelled env: action i lights symbol ``SYMBOLS[i]`` (the last action lights none).

    The observation is the last action as a 1x1 image. No time limit of its own.
    """

    SYMBOLS = ("x", "y", "z")

    def __init__(self, with_labels: bool = True) -> None:
        self.observation_space = gym.spaces.Box(0, 255, (1, 1, 3), dtype=np.uint8)
        self.action_space = gym.spaces.Discrete(len(self.SYMBOLS) + 1)
        self.symbols = self.SYMBOLS
        self.with_labels = with_labels

    def _obs(self, a: int) -> np.ndarray:
        return np.full((1, 1, 3), 60 * a, dtype=np.uint8)

    def _info(self, a: int) -> dict:
        if not self.with_labels:
            return {}
        return {"labels": frozenset(self.SYMBOLS[a : a + 1])}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self._obs(3), self._info(3)

    def step(self, action):
        a = int(action)
        return self._obs(a), 1.0, False, False, self._info(a)


FORMULAS = ["x", "x;y", "x|y", "x&y", "(x;y)|(z;x)", "x;y;z", "x&y&z", "(x|z);y"]


@pytest.mark.parametrize("formula", FORMULAS)
def test_success_agrees_with_first_completion_on_recorded_labels(formula):
    env = TaskWrapper(ButtonsEnv(), formula, max_steps=12)
    rng = np.random.default_rng(len(formula))
    successes = 0
    for episode in range(80):
        _, info = env.reset(seed=episode)
        trace = [info["labels"]]
        assert info["success"] is False
        while True:
            _, reward, terminated, truncated, info = env.step(int(rng.integers(4)))
            trace.append(info["labels"])
            expected = first_completion(formula, trace)
            assert info["success"] == (expected == len(trace))
            assert reward == (10.0 if info["success"] else 0.0)
            if info["success"]:
                assert terminated and not truncated
                successes += 1
            if terminated or truncated:
                break
        if not info["success"]:
            assert truncated and len(trace) == 13
            assert first_completion(formula, trace) is None
    assert successes > 10


def test_wrapper_on_letter_world_agrees_with_first_completion():
    formula = "a;(b|c)"
    env = envs.make("letter", formula, size=5, letters=4, max_steps=50, success_reward=3.5)
    rng = np.random.default_rng(0)
    outcomes = set()
    for episode in range(60):
        _, info = env.reset(seed=episode)
        trace = [info["labels"]]
        while True:
            _, reward, terminated, truncated, info = env.step(int(rng.integers(4)))
            trace.append(info["labels"])
            if terminated or truncated:
                break
        done_at = first_completion(formula, trace)
        assert info["success"] == (done_at is not None) == terminated
        assert reward == (3.5 if terminated else 0.0)
        assert truncated == (done_at is None)
        outcomes.add(info["success"])
    assert outcomes == {True, False}


def test_task_given_as_formula_or_fsm_and_success_reward():
    for task in (parse("x;y"), compile_fsm("x;y"), "x ; y"):
        env = TaskWrapper(ButtonsEnv(), task, success_reward=2.0, max_steps=5)
        env.reset(seed=0)
        assert env.step(0)[1] == 0.0
        _, reward, terminated, _, info = env.step(1)
        assert reward == 2.0 and terminated and info["success"]


def test_first_state_holding_the_first_symbol_never_completes_it():
    class StartOnX(ButtonsEnv):
        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return self._obs(0), self._info(0)

    env = TaskWrapper(StartOnX(), "x", max_steps=4)
    env.reset(seed=0)
    results = [env.step(0) for _ in range(4)]
    assert not any(r[4]["success"] for r in results) and results[-1][3]


def test_time_limits():
    env = TaskWrapper(ButtonsEnv(), "x;y", max_steps=3)
    env.reset(seed=0)
    assert [env.step(3)[3] for _ in range(3)] == [False, False, True]
    with pytest.raises(ValueError, match="no time limit"):
        TaskWrapper(ButtonsEnv(), "x")
    letter = envs.make("letter", "a;b", max_steps=4)  # the env's own limit is used
    letter.reset(seed=0)
    truncs = [letter.step(0)[3] for _ in range(4)]
    assert truncs[-1] and not any(truncs[:-1])
    tighter = TaskWrapper(envs.make("letter", max_steps=50), "a;b", max_steps=2)
    tighter.reset(seed=0)
    assert [tighter.step(0)[3] for _ in range(2)] == [False, True]


def test_symbols_the_env_lacks_are_named():
    with pytest.raises(ValueError, match=r"symbols q, w .*LetterEnv"):
        envs.make("letter", "a;(q|w)")
    with pytest.raises(ValueError, match="symbols h"):
        envs.make("room", "a;h")  # room has a..e
    with pytest.raises(KeyError, match="labels"):
        env = TaskWrapper(ButtonsEnv(with_labels=False), "x", max_steps=3)
        env.reset(seed=0)


def test_check_env_passes_with_a_task():
    check_env(TaskWrapper(ButtonsEnv(), "x;y", max_steps=10))
    check_env(envs.make("room", "a&b"))
