"""The naive POMDP approach of the paper's introduction: a recurrent PPO agent on the episodic
task reward alone, for the success-rate comparison (Fig. 8). It grounds nothing.

The agent is sb3-contrib's ``RecurrentPPO`` (``CnnLstmPolicy``), a well-kept implementation, on
the same vector environment and reward as every other method: the task wrapper's R_F = 10 on
the completing step, 0 elsewhere. Hyperparameters follow Table I where it speaks (1024
environment steps per update, minibatch 256, discount 0.995, learning rate 3e-4, GAE 0.95,
entropy 0.01, value 0.5, gradient clipping 1.0); 4 epochs and clip range 0.2 as our own
``pi_exp``. The image encoder is the CNN of Appendix E (``networks.ImageEncoder``, as a
Stable-Baselines3 features extractor), followed by sb3-contrib's LSTM (64 units for letter and
room, 256 for MiniHack; sb3-contrib offers an LSTM, not the GRU of our ``pi_exp``) and linear
actor and critic heads (``net_arch=[]``).

Step accounting: every environment step counts (``env_steps`` = sb3's ``num_timesteps``).
``run(max_env_steps)`` stops at the first vector step that reaches the budget; when that is not
the end of a rollout, the partial rollout is dropped untrained and the episodes in progress are
abandoned (the next ``run`` resets the environments, as after ``restart_episodes``), so at most
one rollout of steps per ``run`` call is collected without being learned from.

The learner never reads ``info["labels"]`` nor ``info["agent_pos"]``: the adapter hands sb3 only
observations, rewards, episode ends and the ending observation.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import VecEnv

from gstlo_cli.learn.config import ConfigError, ConfigFile
from gstlo_cli.learn.grounder import MetricsHook, Observer, final_obs, success_bits
from gstlo_cli.learn.networks import Arch, ImageEncoder, paper_width


@dataclass
class NaivePPOConfig(ConfigFile):
    """Hyperparameters of the naive recurrent-PPO agent (Table I; sb3-contrib names)."""

    steps_per_update: int = 1024
    """Environment steps per rollout over all parallel environments (Table I)."""
    minibatch_size: int = 256
    """Minibatch size (Table I)."""
    gamma: float = 0.995
    lr: float = 3e-4
    gae_lambda: float = 0.95
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 1.0
    clip_coef: float = 0.2
    epochs: int = 4
    hidden_size: int | None = None
    """LSTM units; None picks Appendix E's GRU size: 64 letter/room, 256 MiniHack
    (``networks.paper_width``)."""
    embed_dim: int = 512
    """CNN embedding size (Appendix E)."""
    arch: Arch = "auto"
    metrics_every: int = 5000
    """Environment steps between calls of the metrics hook."""
    device: str = "cpu"

    def validate(self) -> None:
        if self.hidden_size is not None and self.hidden_size < 1:
            raise ConfigError("hidden_size", f"must be >= 1 or none, got {self.hidden_size!r}")
        for name in ("steps_per_update", "minibatch_size", "epochs", "embed_dim"):
            if getattr(self, name) < 1:
                raise ConfigError(name, f"must be >= 1, got {getattr(self, name)!r}")
        if self.metrics_every < 1:
            raise ConfigError("metrics_every", "must be >= 1")
        if not 0.0 <= self.gamma <= 1.0 or not 0.0 <= self.gae_lambda <= 1.0:
            raise ConfigError("gamma", "gamma and gae_lambda must lie in [0, 1]")
        if self.lr <= 0:
            raise ConfigError("lr", "must be > 0")


class EncoderExtractor(BaseFeaturesExtractor):
    """Appendix E's CNN as an SB3 features extractor (input: SB3's scaled CHW float images)."""

    def __init__(
        self, observation_space: gym.spaces.Box, embed_dim: int = 512, arch: Arch = "auto"
    ) -> None:
        super().__init__(observation_space, embed_dim)
        c, h, w = observation_space.shape
        self.encoder = ImageEncoder((h, w, c), embed_dim=embed_dim, arch=arch)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        # SB3 already divided by 255 and the adapter made the images channel-first.
        return self.encoder.head(self.encoder.conv(observations))


class _Adapter(VecEnv):
    """Our gymnasium vector env (autoreset SAME_STEP) as an SB3 ``VecEnv``, channel-first."""

    def __init__(self, env: Any, learner: NaivePPO, task: int) -> None:
        self.env = env
        self.learner = learner
        self.task = task
        h, w, c = env.single_observation_space.shape
        space = gym.spaces.Box(0, 255, (c, h, w), dtype=np.uint8)
        self.render_mode = None
        super().__init__(env.num_envs, space, env.single_action_space)
        self._actions: np.ndarray | None = None
        self.t = np.zeros(env.num_envs, dtype=np.int64)
        self.ids = np.zeros(env.num_envs, dtype=np.int64)

    def reset(self) -> np.ndarray:
        obs, infos = self.env.reset(seed=self.learner._reset_seed(self.task))
        self.t[:] = 0
        self.ids[:] = self.learner._new_ids(self.num_envs)
        if self.learner.observer is not None:
            self.learner.observer.on_reset(self.task, self.ids.copy(), infos)
        return np.ascontiguousarray(obs.transpose(0, 3, 1, 2))

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.int64)

    def step_wait(self):
        obs, rewards, term, trunc, infos = self.env.step(self._actions)
        term = np.asarray(term, dtype=bool)
        ended = term | np.asarray(trunc, dtype=bool)
        success = success_bits(rewards, infos, ended)
        out_infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        self.t += 1
        new_ids = np.full(self.num_envs, -1, dtype=np.int64)
        if ended.any():
            final = final_obs(infos, ended, obs)
            for j, i in enumerate(np.flatnonzero(ended)):
                out_infos[i] = {
                    "terminal_observation": np.ascontiguousarray(final[j].transpose(2, 0, 1)),
                    "TimeLimit.truncated": bool(not term[i]),
                }
            new_ids[ended] = self.learner._new_ids(int(ended.sum()))
        if self.learner.observer is not None:
            self.learner.observer.on_step(
                self.task, self.ids.copy(), self.t.copy(), ended, new_ids, infos
            )
        self.learner._episodes_ended(self.task, success[ended])
        self.ids[ended] = new_ids[ended]
        self.t[ended] = 0
        chw = np.ascontiguousarray(obs.transpose(0, 3, 1, 2))
        return chw, np.asarray(rewards, dtype=np.float32), ended, out_infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        if attr_name == "render_mode":
            return [None] * self.num_envs
        raise AttributeError(attr_name)

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        raise AttributeError(attr_name)

    def env_method(self, method_name: str, *args: Any, indices: Any = None, **kw: Any) -> list:
        raise AttributeError(method_name)

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * self.num_envs


class _Hook(BaseCallback):
    def __init__(self, learner: NaivePPO) -> None:
        super().__init__()
        self.learner = learner

    def _on_step(self) -> bool:
        return self.learner._on_vector_step()


class NaivePPO:
    """sb3-contrib RecurrentPPO on the success reward, with the run surface of ``Grounder``.

    One task (one vector environment): the naive agent has no way to share anything between
    tasks, so a job with several tasks is refused with a clear error.
    """

    def __init__(
        self,
        vec_envs: Any,
        tasks: Sequence[str],
        config: NaivePPOConfig | None = None,
        seed: int = 0,
        observer: Observer | None = None,
    ) -> None:
        from sb3_contrib import RecurrentPPO

        from gstlo_cli.tl import compile_fsm, symbols_of

        self.config = cfg = config if config is not None else NaivePPOConfig()
        cfg.validate()
        envs = list(vec_envs) if isinstance(vec_envs, list | tuple) else [vec_envs]
        self.tasks = [str(t) for t in tasks]
        if len(self.tasks) != 1 or len(envs) != 1:
            raise ValueError(
                f"NaivePPO: exactly one task and one vector environment, got {len(self.tasks)} "
                f"tasks and {len(envs)} environments"
            )
        self.seed = int(seed)
        self.observer = observer
        self.task_fsms = [compile_fsm(t) for t in self.tasks]
        self.symbols = tuple(sorted({s for f in self.task_fsms for s in symbols_of(f)}))
        self.env_steps_target = 0
        self.episodes = 0
        self._next_episode_id = 0
        self._recent = [deque(maxlen=100) for _ in self.tasks]
        self._since_metrics = 0
        self._losses: dict[str, float] = {}
        self._wall = 0.0
        self._hook: MetricsHook | None = None
        self._stop: Callable[[], bool] | None = None
        self.adapter = _Adapter(envs[0], self, 0)
        n_steps = max(1, cfg.steps_per_update // self.adapter.num_envs)
        self.model = RecurrentPPO(
            "CnnLstmPolicy",
            self.adapter,
            learning_rate=cfg.lr,
            n_steps=n_steps,
            batch_size=cfg.minibatch_size,
            n_epochs=cfg.epochs,
            gamma=cfg.gamma,
            gae_lambda=cfg.gae_lambda,
            clip_range=cfg.clip_coef,
            ent_coef=cfg.ent_coef,
            vf_coef=cfg.vf_coef,
            max_grad_norm=cfg.max_grad_norm,
            policy_kwargs={
                "features_extractor_class": EncoderExtractor,
                "features_extractor_kwargs": {"embed_dim": cfg.embed_dim, "arch": cfg.arch},
                "lstm_hidden_size": (
                    cfg.hidden_size
                    if cfg.hidden_size is not None
                    else paper_width(envs[0].single_observation_space.shape)
                ),
                "net_arch": [],
            },
            seed=self.seed,
            device=cfg.device,
            verbose=0,
        )
        self.n_steps = n_steps

    # -- the surface a run session uses ------------------------------------------------------

    @property
    def env_steps(self) -> int:
        return int(self.model.num_timesteps)

    @property
    def done(self) -> bool:
        return False

    @property
    def success_rate(self) -> float:
        bits = [b for d in self._recent for b in d]
        return float(np.mean(bits)) if bits else 0.0

    @property
    def losses(self) -> dict[str, float]:
        return dict(self._losses)

    def metrics(self) -> dict[str, Any]:
        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "success_rate": self.success_rate,
            "done": False,
            "wall_seconds": self._wall,
            **self._losses,
        }

    def predict(self, obs: np.ndarray) -> list[str | None]:
        """The naive agent grounds nothing: no state gets a symbol."""
        return [None] * len(obs)

    def run(
        self,
        max_env_steps: int,
        on_metrics: MetricsHook | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> dict[str, Any]:
        """Learn until ``env_steps >= max_env_steps`` (a total) or ``should_stop()``."""
        if self.env_steps >= max_env_steps:
            return self.metrics()
        start = time.perf_counter()
        self._hook, self._stop, self.env_steps_target = on_metrics, should_stop, max_env_steps
        self._start = start
        self._cut = False
        try:
            self.model.learn(
                total_timesteps=max_env_steps - self.env_steps,
                callback=_Hook(self),
                reset_num_timesteps=False,
            )
        finally:
            self._wall += time.perf_counter() - self._start
            self._hook = self._stop = None
        if self._cut:
            self.restart_episodes()
        log = getattr(self.model.logger, "name_to_value", {})
        for key in ("train/loss", "train/entropy_loss", "train/value_loss", "train/approx_kl"):
            if key in log:
                self._losses["sb3_" + key.split("/")[1]] = float(log[key])
        return self.metrics()

    def restart_episodes(self) -> None:
        """Abandon the episodes in progress: the next ``run`` resets the environments."""
        self.model._last_obs = None

    # -- callbacks from the adapter and SB3 --------------------------------------------------

    def _reset_seed(self, task: int) -> int:
        return int(self.seed * 1_000_003 + self._next_episode_id * 7 + task) % (2**31 - 1)

    def _new_ids(self, n: int) -> np.ndarray:
        ids = np.arange(self._next_episode_id, self._next_episode_id + n, dtype=np.int64)
        self._next_episode_id += n
        return ids

    def _episodes_ended(self, task: int, success: np.ndarray) -> None:
        self.episodes += int(len(success))
        self._recent[task].extend(bool(s) for s in success)

    def _on_vector_step(self) -> bool:
        self._since_metrics += self.adapter.num_envs
        if self._hook is not None and self._since_metrics >= self.config.metrics_every:
            self._since_metrics = 0
            self._wall += time.perf_counter() - self._start
            self._start = time.perf_counter()
            self._hook(self.metrics())
        if self._stop is not None and self._stop():
            self._cut = True
            return False
        # The rollout buffer gets this step after the callback: pos == n_steps - 1 means the
        # rollout is complete with it, so SB3 trains on it and stops by itself.
        if (
            self.env_steps >= self.env_steps_target
            and self.model.rollout_buffer.pos < self.n_steps - 1
        ):
            self._cut = True
            return False
        return True

    # -- checkpoints -------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Policy and optimizer weights, counters; tensors and JSON-able values only."""
        meta = {
            "config": self.config.to_dict(),
            "tasks": list(self.tasks),
            "seed": self.seed,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "n_updates": int(self.model._n_updates),
            "next_episode_id": self._next_episode_id,
            "since_metrics": self._since_metrics,
            "recent": [list(map(bool, d)) for d in self._recent],
            "losses": dict(self._losses),
            "wall_seconds": self._wall,
        }
        return {
            "meta": meta,
            "policy": self.model.policy.state_dict(),
            "optimizer": self.model.policy.optimizer.state_dict(),
            "torch_rng": torch.get_rng_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        meta = state["meta"]
        if list(meta["tasks"]) != list(self.tasks):
            raise ValueError(
                f"NaivePPO.load_state_dict: checkpoint tasks {meta['tasks']} differ from "
                f"{self.tasks}"
            )
        self.model.policy.load_state_dict(state["policy"])
        self.model.policy.optimizer.load_state_dict(state["optimizer"])
        self.model.num_timesteps = int(meta["env_steps"])
        self.model._n_updates = int(meta["n_updates"])
        self.episodes = int(meta["episodes"])
        self._next_episode_id = int(meta["next_episode_id"])
        self._since_metrics = int(meta["since_metrics"])
        self._recent = [deque(d, maxlen=100) for d in meta["recent"]]
        self._losses = dict(meta["losses"])
        self._wall = float(meta["wall_seconds"])
        torch.set_rng_state(state["torch_rng"])
        self.restart_episodes()
