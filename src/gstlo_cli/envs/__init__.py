"""The environments of the paper (Section V-B, Appendix B): Letter World, Room, MiniHack.

``make(name, task=None, **options)`` builds one environment; ``make_vector(name, num_envs,
task=None, **options)`` a vector of them (Letter and Room: the batched numpy core; MiniHack:
gymnasium's ``SyncVectorEnv``). With a task (formula text, ``Formula`` or FSM) the environment is
wrapped in :class:`TaskWrapper` (reward R_F = ``success_reward`` at completion, the episode ends
there or at the time limit, ``info["success"]``). Every other option goes to the environment;
impossible or unknown options raise :class:`EnvOptionError`.

The environments are also registered with gymnasium: ``gstlo/Letter-v0``, ``gstlo/Room-v0``,
``gstlo/MiniHack-v0`` (``gymnasium.make(id, task=..., **options)``; ``gymnasium.make_vec(id,
num_envs, vectorization_mode="vector_entry_point", ...)`` gives the batched core). Importing this
package imports neither torch nor MiniHack; ``minihack`` is imported only when asked for.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import networkx as nx

from gstlo_cli.envs.errors import EnvOptionError
from gstlo_cli.envs.wrappers import DEFAULT_SUCCESS_REWARD, TaskWrapper
from gstlo_cli.tl import Formula

ENV_NAMES = ("letter", "room", "minihack")
GYM_IDS = {"letter": "gstlo/Letter-v0", "room": "gstlo/Room-v0", "minihack": "gstlo/MiniHack-v0"}

Task = Formula | str | nx.DiGraph


def _env_class(name: str) -> type[gym.Env]:
    key = name.lower() if isinstance(name, str) else name
    if key == "letter":
        from gstlo_cli.envs.letter import LetterEnv

        return LetterEnv
    if key == "room":
        from gstlo_cli.envs.room import RoomEnv

        return RoomEnv
    if key == "minihack":
        try:
            from gstlo_cli.envs.minihack import MiniHackEnv
        except ImportError as error:
            raise EnvOptionError(
                "env", f"the minihack environment is not available: {error}"
            ) from error
        return MiniHackEnv
    raise EnvOptionError(
        "env", f"unknown environment {name!r}; choose one of {', '.join(ENV_NAMES)}"
    )


def make(
    name: str,
    task: Task | None = None,
    *,
    success_reward: float = DEFAULT_SUCCESS_REWARD,
    **options: Any,
) -> gym.Env:
    """One environment ``name`` (letter, room, minihack), wrapped in ``TaskWrapper`` if ``task``."""
    env = _env_class(name)(**options)
    if task is None:
        return env
    return TaskWrapper(env, task, success_reward=success_reward)


def make_vector(
    name: str,
    num_envs: int,
    task: Task | None = None,
    *,
    success_reward: float = DEFAULT_SUCCESS_REWARD,
    **options: Any,
) -> gym.vector.VectorEnv:
    """``num_envs`` environments ``name`` stepped together, autoreset mode SAME_STEP.

    Letter and Room: ``GridVectorEnv`` (numpy, with ``BatchMonitor`` for the task); MiniHack: a
    ``SyncVectorEnv`` of :func:`make` with the same info layout (see ``envs.vector``).
    """
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise EnvOptionError("num_envs", f"must be a positive integer, got {num_envs!r}")
    cls = _env_class(name)
    from gstlo_cli.envs import vector

    if name.lower() in ("letter", "room"):
        return vector.GridVectorEnv(cls(**options), num_envs, task, success_reward)
    probe = cls(**options)  # validates the options once and gives the symbols
    symbols = tuple(probe.unwrapped.symbols)
    probe.close()

    def make_one() -> gym.Env:
        return make(name, task, success_reward=success_reward, **options)

    return vector.sync_vector(make_one, num_envs, symbols)


def _gym_entry(name: str):
    def entry(task: Task | None = None, **kwargs: Any) -> gym.Env:
        return make(name, task, **kwargs)

    entry.__name__ = f"make_{name}"
    return entry


def _gym_vector_entry(name: str):
    def entry(num_envs: int = 1, task: Task | None = None, **kwargs: Any) -> gym.vector.VectorEnv:
        return make_vector(name, num_envs, task, **kwargs)

    entry.__name__ = f"make_{name}_vector"
    return entry


def _register() -> None:
    for name, env_id in GYM_IDS.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point=_gym_entry(name),
                vector_entry_point=_gym_vector_entry(name),
            )


_register()

__all__ = [
    "ENV_NAMES",
    "GYM_IDS",
    "EnvOptionError",
    "TaskWrapper",
    "make",
    "make_vector",
]
