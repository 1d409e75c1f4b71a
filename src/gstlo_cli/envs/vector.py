"""Vector environments: the batched grid core as a gymnasium ``VectorEnv``, and label arrays for
any vector of labelled environments (MiniHack).

Autoreset mode ``SAME_STEP``: when an episode ends, the returned observation is already the next
episode's first one; the ending observation is in ``info["final_obs"]`` (an array ``[B, H, W,
3]``, valid where ``info["_final_obs"]``) and the ending step's info in ``info["final_info"]``.

Info (arrays over the batch):

- ``labels`` bool ``[B, S]`` (columns ``env.symbols``) and ``agent_pos`` int ``[B, 2]``: of the
  returned observation (so of the new episode's first state where an episode ended);
- ``success`` bool ``[B]``: the episode ended at this step by completing the task (with a task);
- ``final_info``: ``labels``, ``agent_pos``, ``success`` (and ``keys_held``) of the ending state.

With a task the reward is R_F on the completing step (paper Table I), computed by
``gstlo_cli.tl.BatchMonitor`` for all B runs at once.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import networkx as nx
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from gymnasium.vector.utils import batch_space

from gstlo_cli.envs.grid_core import BatchedGridCore, draw_key, next_episode_keys
from gstlo_cli.envs.grid_env import GridEnv
from gstlo_cli.envs.wrappers import DEFAULT_SUCCESS_REWARD, check_task_symbols, task_fsm
from gstlo_cli.tl import BatchMonitor, Formula


def seeds_for(seed: int | Sequence[int], num_envs: int) -> list[int]:
    """Per-environment seeds: ``seed + i`` (gymnasium's convention) or an explicit list."""
    if isinstance(seed, int | np.integer):
        return [int(seed) + i for i in range(num_envs)]
    seeds = [int(s) for s in seed]
    if len(seeds) != num_envs:
        raise ValueError(f"got {len(seeds)} seeds for {num_envs} environments")
    return seeds


class GridVectorEnv(VectorEnv):
    """``num_envs`` copies of a Letter World or Room map stepped together by numpy.

    Environment ``i`` of a vector reset with ``seed=s`` follows exactly the episodes of the
    single environment reset with ``seed=s + i`` (then ``reset()`` after each episode), with the
    same observations (noise included), labels and rewards.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        template: GridEnv,
        num_envs: int,
        task: Formula | str | nx.DiGraph | None = None,
        success_reward: float = DEFAULT_SUCCESS_REWARD,
    ) -> None:
        self.single_env = template  # the map and evaluator helpers (render_map, describe, ...)
        self.num_envs = int(num_envs)
        self.symbols = template.symbols
        self.core = BatchedGridCore(
            template.tables, self.num_envs, template.max_steps, template.noise
        )
        self.single_observation_space = template.observation_space
        self.single_action_space = template.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.success_reward = float(success_reward)
        self.monitor: BatchMonitor | None = None
        self.fsm: nx.DiGraph | None = None
        if task is not None:
            self.fsm = task_fsm(task)
            check_task_symbols(self.fsm, self.symbols, f"the {template.map.name} map")
            self.monitor = BatchMonitor(self.fsm, self.num_envs, symbols=self.symbols)
        self._started = False

    def reset(
        self,
        *,
        seed: int | Sequence[int] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        everyone = np.ones(self.num_envs, dtype=bool)
        if seed is not None:
            if isinstance(seed, int | np.integer):
                self._np_random, self._np_random_seed = seeding.np_random(int(seed))
            seeds = seeds_for(seed, self.num_envs)
            keys = np.array([draw_key(seeding.np_random(s)[0]) for s in seeds], dtype=np.uint64)
        elif self._started:
            keys = next_episode_keys(self.core.keys)
        else:
            keys = self.np_random.integers(0, 2**63, size=self.num_envs, dtype=np.int64)
            keys = keys.astype(np.uint64)
        self.core.reset(everyone, keys)
        self._started = True
        labels = self.core.labels()
        if self.monitor is not None:
            self.monitor.reset(labels)
        info = {
            "labels": labels,
            "agent_pos": self.core.positions(),
            "keys_held": self.core.keys_held(),
        }
        if self.monitor is not None:
            info["success"] = np.zeros(self.num_envs, dtype=bool)
        return self.core.observe(), info

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,) or actions.min() < 0 or actions.max() > 3:
            raise ValueError(
                f"actions must be {self.num_envs} integers in 0..3, got shape {actions.shape}"
            )
        core = self.core
        core.step(actions.astype(np.int64, copy=False))
        labels = core.labels()
        if self.monitor is not None:
            success = self.monitor.step(labels)
        else:
            success = np.zeros(self.num_envs, dtype=bool)
        terminated = success.copy()
        truncated = core.truncated() & ~terminated
        rewards = np.where(success, self.success_reward, 0.0)
        ended = terminated | truncated
        obs = core.observe()
        final_info = {"labels": labels, "agent_pos": core.positions(), "success": success}
        final_info["keys_held"] = core.keys_held()
        final_obs = obs
        if ended.any():
            core.reset(ended, next_episode_keys(core.keys[ended]))
            obs = obs.copy()
            obs[ended] = core.observe(ended)
            labels = core.labels()
            if self.monitor is not None:
                self.monitor.reset(labels, mask=ended)
        info = {
            "labels": labels,
            "agent_pos": core.positions(),
            "keys_held": core.keys_held(),
            "final_obs": final_obs,
            "_final_obs": ended,
            "final_info": final_info,
            "_final_info": ended,
        }
        if self.monitor is not None:
            info["success"] = success
        return obs, rewards, terminated, truncated, info


def labels_array(label_sets: Sequence[Any], symbols: Sequence[str]) -> np.ndarray:
    """Bool ``[B, S]`` from B label sets (columns ``symbols``)."""
    column = {s: i for i, s in enumerate(symbols)}
    out = np.zeros((len(label_sets), len(symbols)), dtype=bool)
    for row, labels in enumerate(label_sets):
        for symbol in labels or ():
            if symbol in column:
                out[row, column[symbol]] = True
    return out


class LabelArrays(VectorWrapper):
    """Gives a ``SyncVectorEnv`` (SAME_STEP) of labelled environments the info layout of
    ``GridVectorEnv``: label sets become bool ``[B, S]`` arrays, positions ``[B, 2]`` arrays,
    ``final_obs`` one array, and ``success`` the ending step's success (gymnasium puts the next
    episode's reset info at the top level and the step's info in ``final_info``)."""

    def __init__(self, env: VectorEnv, symbols: Sequence[str]) -> None:
        super().__init__(env)
        self.symbols = tuple(symbols)

    def _convert(self, info: dict[str, Any], rows: np.ndarray | None = None) -> dict[str, Any]:
        """Label sets -> bool arrays, positions -> int arrays (``rows``: the valid ones)."""
        out = dict(info)
        valid = np.ones(self.num_envs, dtype=bool) if rows is None else rows
        if "labels" in info:
            sets = [info["labels"][i] if valid[i] else () for i in range(self.num_envs)]
            out["labels"] = labels_array(sets, self.symbols)
        if "agent_pos" in info:
            out["agent_pos"] = np.array(
                [
                    tuple(info["agent_pos"][i]) if valid[i] else (-1, -1)
                    for i in range(self.num_envs)
                ],
                dtype=np.int64,
            )
        return out

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        return obs, self._convert(info)

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        obs, rewards, terminated, truncated, info = self.env.step(actions)
        ended = np.logical_or(terminated, truncated)
        out = self._convert(info)
        final_obs = obs.copy()
        for i in np.flatnonzero(ended):
            final_obs[i] = info["final_obs"][i]
        # Where no episode ended, the step's info is the top-level one.
        step_info = {k: out[k].copy() for k in ("labels", "agent_pos", "success") if k in out}
        if ended.any():
            ending = self._convert(info["final_info"], rows=ended)
            for key in step_info:
                if key in ending:
                    step_info[key][ended] = np.asarray(ending[key])[ended]
        out["final_obs"], out["_final_obs"] = final_obs, ended
        out["final_info"], out["_final_info"] = step_info, ended
        if "success" in out:
            out["success"] = step_info["success"] & ended
        return obs, rewards, terminated, truncated, out


def sync_vector(
    make_one: Callable[[], gym.Env], num_envs: int, symbols: Sequence[str]
) -> VectorEnv:
    """A ``SyncVectorEnv`` (SAME_STEP) of ``make_one()`` with ``GridVectorEnv``'s info layout."""
    env = gym.vector.SyncVectorEnv(
        [make_one] * num_envs, autoreset_mode=AutoresetMode.SAME_STEP, copy=True
    )
    return LabelArrays(env, symbols)
