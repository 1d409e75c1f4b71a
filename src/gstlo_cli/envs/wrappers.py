"""The task wrapper: a temporal-logic task on top of any labelled gymnasium environment.

Paper Section III-B (task semantics, completion at the first satisfying prefix) and Table I
(satisfaction reward R_F = 10). The wrapped environment must put the true label set of each
state in ``info["labels"]`` (an iterable of symbol names); the wrapper feeds it to
``gstlo_cli.tl.Monitor`` and never shows it to anyone else.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import networkx as nx

from gstlo_cli.tl import Formula, Monitor, as_formula, compile_fsm, symbols_of

DEFAULT_SUCCESS_REWARD = 10.0


def task_fsm(task: Formula | str | nx.DiGraph) -> nx.DiGraph:
    """The FSM of a task given as text, formula or an already compiled FSM."""
    return task if isinstance(task, nx.DiGraph) else compile_fsm(as_formula(task))


def check_task_symbols(fsm: nx.DiGraph, available: tuple[str, ...] | None, where: str) -> None:
    """Raise ``ValueError`` naming the task's symbols that ``available`` lacks."""
    if available is None:
        return
    missing = sorted(set(symbols_of(fsm)) - set(available))
    if missing:
        raise ValueError(
            f"the task {fsm.graph.get('formula', '')!r} uses symbols {', '.join(missing)} that "
            f"{where} does not have (its symbols: {', '.join(available) or 'none'})"
        )


def env_time_limit(env: gym.Env) -> int | None:
    """The environment's own time limit: ``unwrapped.max_steps`` or the spec's, if any."""
    limit = getattr(env.unwrapped, "max_steps", None)
    if limit is None and env.spec is not None:
        limit = env.spec.max_episode_steps
    return limit


class TaskWrapper(gym.Wrapper):
    """A task formula on a labelled environment.

    - reward: ``success_reward`` (the paper's R_F, default 10) on the step that completes the
      task, 0 otherwise (the environment's own reward is dropped: the paper's reward is the
      binary episodic success, Table I);
    - ``terminated`` at completion (or when the environment terminates by itself);
    - ``truncated`` at the environment's own time limit, or after ``max_steps`` steps of this
      wrapper when given (required when the environment has no limit of its own);
    - ``info["success"]``: True exactly on the completing step (False on reset).

    Raises ``ValueError`` when the task uses symbols the environment's ``symbols`` lacks.
    """

    def __init__(
        self,
        env: gym.Env,
        task: Formula | str | nx.DiGraph,
        success_reward: float = DEFAULT_SUCCESS_REWARD,
        max_steps: int | None = None,
    ) -> None:
        super().__init__(env)
        self.fsm = task_fsm(task)
        self.task = self.fsm.graph.get("formula", str(task))
        available = getattr(env.unwrapped, "symbols", None)
        where = f"the environment {type(env.unwrapped).__name__}"
        check_task_symbols(self.fsm, None if available is None else tuple(available), where)
        if max_steps is not None and (isinstance(max_steps, bool) or max_steps < 1):
            raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
        if max_steps is None and env_time_limit(env) is None:
            raise ValueError(
                f"{env} has no time limit of its own; pass max_steps to TaskWrapper so that "
                "episodes that never complete the task end"
            )
        self.success_reward = float(success_reward)
        self.max_steps = max_steps
        self.monitor = Monitor(self.fsm)
        self._elapsed = 0

    @staticmethod
    def _labels(info: dict[str, Any]) -> Any:
        try:
            return info["labels"]
        except KeyError:
            raise KeyError(
                "TaskWrapper needs the environment to put the state's labels in info['labels']"
            ) from None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.monitor.reset(self._labels(info))
        self._elapsed = 0
        return obs, {**info, "success": False}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, _, terminated, truncated, info = self.env.step(action)
        self._elapsed += 1
        success = self.monitor.step(self._labels(info))
        terminated = bool(terminated or success)
        out_of_time = self.max_steps is not None and self._elapsed >= self.max_steps
        truncated = not terminated and bool(truncated or out_of_time)
        reward = self.success_reward if success else 0.0
        return obs, reward, terminated, truncated, {**info, "success": success}
