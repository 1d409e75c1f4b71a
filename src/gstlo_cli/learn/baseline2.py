"""Baseline-2 of the paper (Section V-A): Umili et al. (KR 2023), "Grounding LTLf specifications
in images", as the paper uses it.

A trainable CNN predicts, for every image, the probability that each task symbol holds; a
**fixed, non-trainable** automaton built from the task formula (the task FSM of
``gstlo_cli.tl.compile_fsm``) is run as a *fuzzy* automaton over those probabilities; the
probability that the run has completed the task by the last state of a trajectory is trained
with binary cross-entropy against the trajectory's success bit. Trajectories are collected by
the exploration policy ``pi_exp`` (the GRU recurrent PPO of ``learn.exploration``, on the success
reward R_F, every step under its control) and the network is retrained every ``K`` new
trajectories (``retrain_every``, K = 20 as in Appendix E). No pre_FR, no first-occupancy
features, no FSM rebuild: all symbols are grounded together. The labeling is read from the
classifier: the most probable symbol when its probability is >= 0.5, else no symbol.

The fuzzy automaton is the crisp monitor of ``tl/monitor.py`` with every Boolean operation
replaced by its product-t-norm counterpart (AND = product, NOT = 1 - x, OR = the dual
probabilistic sum a + b - ab, an n-ary OR over predecessors = 1 - prod(1 - x)). The crisp step

    reached = has & armed;  pred = OR_u reached[u] & edge[u, w];  armed |= pred & ~has;
    completed |= pred[vT]

becomes the same formulas over [0, 1]; on 0/1 symbol probabilities every quantity is the crisp
one, so the fuzzy acceptance equals the crisp monitor's completion (``tests/test_baseline2.py``
checks this on random formulas and traces). The OR over predecessors is computed as
``1 - exp(log(1 - reached) @ edges)`` (one matrix product per step, exact for 0/1 edges) with
``reached`` clipped at ``1 - 1e-6`` so that gradients stay finite: on one-hot inputs a completed
run has probability ``>= 1 - 1e-5`` instead of exactly 1.

Decisions where the paper is vague:

- **Symbol probabilities** (``Baseline2Config.classifier``): ``"softmax"`` (default) over the
  symbols plus "none", as Umili et al.'s mutually exclusive symbols (in Letter World, Room and
  MiniHack a state holds at most one symbol); ``"sigmoid"``: one independent probability per
  symbol (states with several symbols possible).
- **Training data** (``balance``): each gradient step draws half of its trajectories from the
  successful ones and half from the failed ones when both exist (default True); successes are
  rare early on, and plain sampling would train the classifier to predict "none" everywhere.
  False draws uniformly from the buffer.
- **A retraining** is ``updates_per_retrain`` Adam steps on minibatches of ``batch_trajectories``
  trajectories of the buffer (all trajectories kept so far, bounded in states).
- **Several tasks**: one vector environment and one ``pi_exp`` per task (as the GSTLO learner);
  the classifier is shared; each trajectory is run through the automaton of its own task.

The learner never reads ``info["labels"]`` nor ``info["agent_pos"]``: it uses observations, its
own actions, the success bit and the formulas; raw infos are handed to the optional observer.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import networkx as nx
import numpy as np
import torch
from torch import nn

from gstlo_cli.learn.buffers import Trajectory, TrajectoryBuffer, capacity_for
from gstlo_cli.learn.config import ConfigError, ConfigFile
from gstlo_cli.learn.exploration import PPOConfig
from gstlo_cli.learn.grounder import MetricsHook, Observer, final_obs, success_bits
from gstlo_cli.learn.networks import Arch, ImageEncoder
from gstlo_cli.learn.representation import unique_rows

Classifier = Literal["softmax", "sigmoid"]
CLIP = 1e-6


@dataclass
class Baseline2Config(ConfigFile):
    """Hyperparameters of Baseline-2 (Section V-A; CNN of Appendix E, pi_exp of Table I)."""

    classifier: Classifier = "softmax"
    """Symbol probabilities: "softmax" over symbols + none, or "sigmoid" per symbol."""
    retrain_every: int = 20
    """K: new trajectories between retrainings (Section V-A, Appendix E: K = 20)."""
    updates_per_retrain: int = 50
    """Adam steps per retraining (the paper does not say; 50 fits a tiny map's buffer in a few
    retrainings)."""
    batch_trajectories: int = 32
    """Trajectories per gradient step."""
    balance: bool = True
    """Draw successful and failed trajectories equally per step (see module docstring)."""
    lr: float = 1e-3
    """Adam learning rate of the classifier."""
    prior_logit: float = 3.0
    """Initial output bias towards "no symbol" (softmax: + on the none logit; sigmoid: - on
    every logit): symbol probabilities start near 0.05 instead of 1 / (S + 1). Without it the
    fuzzy automaton has an easy degenerate fit: symbols probable in *every* state, so that the
    first state "already holds" each subgoal and no run is ever armed (the paper's semantics
    require g not in s_1), which makes every trajectory look failed; 0 turns the prior off."""
    embed_dim: int = 512
    """CNN embedding size (Appendix E: 512)."""
    arch: Arch = "auto"
    """CNN family of Appendix E ("auto": by observation size)."""
    buffer_capacity_states: int = 200_000
    """Observations the trajectory buffer holds at most (oldest trajectories dropped)."""
    buffer_capacity_mib: float | None = 2048.0
    """Memory the buffer may take at most, in MiB of observations (None: no limit; see
    ``LearnerConfig.buffer_capacity_mib``)."""
    exploration: Literal["ppo", "random"] = "ppo"
    """The exploration policy collecting trajectories: recurrent PPO or uniform random."""
    success_reward: float = 10.0
    """R_F given to pi_exp for a successful episode (Table I)."""
    metrics_every: int = 5000
    """Environment steps between calls of the metrics hook."""
    max_episode_steps: int = 1000
    """Initial per-environment episode storage; grows if an episode is longer."""
    device: str = "cpu"
    """torch device."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """pi_exp and recurrent PPO (Section IV-C2, Table I)."""

    def validate(self) -> None:
        if self.classifier not in ("softmax", "sigmoid"):
            raise ConfigError("classifier", f"must be softmax or sigmoid, got {self.classifier!r}")
        if self.exploration not in ("ppo", "random"):
            raise ConfigError("exploration", f"must be ppo or random, got {self.exploration!r}")
        for name in (
            "retrain_every",
            "updates_per_retrain",
            "batch_trajectories",
            "embed_dim",
            "buffer_capacity_states",
            "metrics_every",
            "max_episode_steps",
        ):
            if getattr(self, name) < 1:
                raise ConfigError(name, f"must be >= 1, got {getattr(self, name)!r}")
        if self.buffer_capacity_mib is not None and not self.buffer_capacity_mib > 0:
            raise ConfigError("buffer_capacity_mib", "must be > 0 or none")
        if self.lr <= 0:
            raise ConfigError("lr", "must be > 0")


# -- the fuzzy automaton ---------------------------------------------------------------------


class FuzzyAutomaton:
    """The task FSM run over symbol probabilities with the product t-norm (module docstring).

    ``symbols`` gives the column order of the probability arrays (columns of symbols the FSM
    does not use are ignored). Nothing here is trainable.
    """

    def __init__(self, fsm: nx.DiGraph, symbols: Sequence[str], device: str = "cpu") -> None:
        from gstlo_cli.tl import accepting_node, initial_node, symbols_of

        self.symbols = tuple(symbols)
        missing = set(symbols_of(fsm)) - set(self.symbols)
        if missing:
            raise ValueError(
                f"FuzzyAutomaton: the task uses symbols the columns lack: {sorted(missing)}"
            )
        nodes = list(fsm.nodes)
        index = {n: i for i, n in enumerate(nodes)}
        column = {s: i for i, s in enumerate(self.symbols)}
        sym = np.array([column.get(fsm.nodes[n].get("symbol"), -1) for n in nodes])
        edges = np.zeros((len(nodes), len(nodes)), dtype=np.float32)
        for u, w in fsm.edges:
            edges[index[u], index[w]] = 1.0
        dev = torch.device(device)
        self.n_nodes = len(nodes)
        self._sym = torch.as_tensor(np.where(sym >= 0, sym, 0), dtype=torch.long, device=dev)
        self._has_symbol = torch.as_tensor(sym >= 0, dtype=torch.float32, device=dev)
        self._edges = torch.as_tensor(edges, device=dev)
        self._start_edges = self._edges[index[initial_node(fsm)]]
        self._end = index[accepting_node(fsm)]

    def completion(
        self, probs: torch.Tensor, lengths: torch.Tensor | np.ndarray | None = None
    ) -> torch.Tensor:
        """Probability that the run has completed the task by each state: [B, T].

        ``probs`` [B, T, S]: probability of each symbol in each state ``s_1 .. s_T``;
        ``lengths`` [B]: the true length of each (padded) trace; states past it change nothing,
        so column ``T - 1`` is the completion by each trace's last state.
        """
        if probs.dim() != 3 or probs.shape[2] != len(self.symbols):
            raise ValueError(
                f"FuzzyAutomaton: probs must be [B, T, {len(self.symbols)}], got "
                f"{tuple(probs.shape)}"
            )
        b, t_len, _ = probs.shape
        has = probs[:, :, self._sym] * self._has_symbol  # [B, T, N]
        armed = self._start_edges[None, :] * (1.0 - has[:, 0])
        completed = probs.new_zeros(b)
        out = [completed]
        valid = None
        if lengths is not None:
            lengths = torch.as_tensor(lengths, device=probs.device)
            valid = torch.arange(t_len, device=probs.device)[None, :] < lengths[:, None]
        for t in range(1, t_len):
            h = has[:, t]
            reached = (h * armed).clamp(max=1.0 - CLIP)
            pred = 1.0 - torch.exp(torch.log1p(-reached) @ self._edges)
            start = pred * (1.0 - h)
            new_armed = armed + start - armed * start
            done = pred[:, self._end]
            new_completed = completed + done - completed * done
            if valid is not None:
                keep = valid[:, t]
                new_armed = torch.where(keep[:, None], new_armed, armed)
                new_completed = torch.where(keep, new_completed, completed)
            armed, completed = new_armed, new_completed
            out.append(completed)
        return torch.stack(out, dim=1)


# -- the symbol classifier -------------------------------------------------------------------


class SymbolClassifier(nn.Module):
    """CNN of Appendix E -> per-symbol probabilities [N, S] (softmax with "none", or sigmoid)."""

    def __init__(
        self,
        obs_shape: tuple[int, int, int],
        n_symbols: int,
        kind: Classifier = "softmax",
        embed_dim: int = 512,
        arch: Arch = "auto",
        prior_logit: float = 3.0,
    ) -> None:
        super().__init__()
        self.kind = kind
        self.n_symbols = n_symbols
        self.encoder = ImageEncoder(obs_shape, embed_dim=embed_dim, arch=arch)
        self.out = nn.Linear(embed_dim, n_symbols + (1 if kind == "softmax" else 0))
        with torch.no_grad():  # the prior "a state holds no symbol" (see Baseline2Config)
            if kind == "softmax":
                self.out.bias[n_symbols] += prior_logit
            else:
                self.out.bias -= prior_logit

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        logits = self.out(self.encoder(obs))
        if self.kind == "softmax":
            return torch.softmax(logits, dim=-1)[:, : self.n_symbols]
        return torch.sigmoid(logits)


# -- the learner -----------------------------------------------------------------------------


class _Episodes:
    """Per-environment storage of the episodes in progress of one task."""

    def __init__(self, n: int, obs_shape: tuple[int, ...], length: int) -> None:
        self.n = n
        self.obs = np.zeros((n, *obs_shape), dtype=np.uint8)
        self.ep_obs = np.zeros((n, length + 1, *obs_shape), dtype=np.uint8)
        self.ep_act = np.zeros((n, length), dtype=np.int64)
        self.t = np.zeros(n, dtype=np.int64)
        self.ids = np.zeros(n, dtype=np.int64)
        self.hidden: Any = None

    def grow(self) -> None:
        length = self.ep_act.shape[1] * 2
        obs = np.zeros((self.n, length + 1, *self.ep_obs.shape[2:]), dtype=np.uint8)
        obs[:, : self.ep_obs.shape[1]] = self.ep_obs
        act = np.zeros((self.n, length), dtype=np.int64)
        act[:, : self.ep_act.shape[1]] = self.ep_act
        self.ep_obs, self.ep_act = obs, act


class Baseline2:
    """Baseline-2 over one vector environment per task (see the module docstring).

    Public surface as ``Grounder``'s where a run session uses it: ``run``, ``env_steps``,
    ``episodes``, ``success_rate``, ``done``, ``metrics()``, ``losses``, ``restart_episodes()``,
    ``state_dict()`` / ``load_state_dict()``, ``symbols``, ``task_fsms``; and ``predict(obs)``,
    the learned labeling.
    """

    def __init__(
        self,
        vec_envs: Any,
        tasks: Sequence[str],
        config: Baseline2Config | None = None,
        seed: int = 0,
        observer: Observer | None = None,
    ) -> None:
        from gstlo_cli.tl import compile_fsm, symbols_of

        self.config = cfg = config if config is not None else Baseline2Config()
        cfg.validate()
        envs = list(vec_envs) if isinstance(vec_envs, list | tuple) else [vec_envs]
        self.tasks = [str(t) for t in tasks]
        if not self.tasks:
            raise ValueError("Baseline2: tasks must name at least one formula")
        if len(envs) != len(self.tasks):
            raise ValueError(
                f"Baseline2: one vector environment per task is needed, got {len(envs)} "
                f"environments for {len(self.tasks)} tasks"
            )
        space = envs[0].single_observation_space
        if space.dtype != np.uint8 or len(space.shape) != 3:
            raise ValueError(
                f"Baseline2: observations must be uint8 images [H, W, C], got {space.dtype} "
                f"{space.shape}"
            )
        self.envs = envs
        self.seed = int(seed)
        self.observer = observer
        self.obs_shape = tuple(int(x) for x in space.shape)
        self.n_actions = int(envs[0].single_action_space.n)
        self.task_fsms = [compile_fsm(t) for t in self.tasks]
        self.symbols = tuple(sorted({s for f in self.task_fsms for s in symbols_of(f)}))
        self.automata = [FuzzyAutomaton(f, self.symbols, cfg.device) for f in self.task_fsms]
        self.rng = np.random.default_rng(self.seed)
        self.device = torch.device(cfg.device)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.classifier = SymbolClassifier(
                self.obs_shape,
                len(self.symbols),
                cfg.classifier,
                cfg.embed_dim,
                cfg.arch,
                cfg.prior_logit,
            ).to(self.device)
        self.optimizer = torch.optim.Adam(self.classifier.parameters(), lr=cfg.lr)
        self.explorers: list[Any] = []
        if cfg.exploration == "ppo":
            from gstlo_cli.learn.exploration import RecurrentPPO

            self.explorers = [
                RecurrentPPO(
                    self.obs_shape, self.n_actions, cfg.ppo, cfg.device, self.seed + 10 + k
                )
                for k in range(len(self.tasks))
            ]
        self.buffer = TrajectoryBuffer(
            capacity_for(cfg.buffer_capacity_states, cfg.buffer_capacity_mib, tuple(self.obs_shape))
        )
        self.env_steps = 0
        self.episodes = 0
        self.retrainings = 0
        self._next_episode_id = 0
        self._since_retrain = 0
        self._since_metrics = 0
        self._recent = [deque(maxlen=100) for _ in self.tasks]
        self._losses: dict[str, float] = {}
        self._runs: list[_Episodes] | None = None
        self._wall = 0.0

    # -- public views --------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        """Baseline-2 has no notion of being finished: it runs to its budget."""
        return False

    @property
    def success_rate(self) -> float:
        """Success over the last (up to) 100 episodes of each task, pooled."""
        bits = [b for d in self._recent for b in d]
        return float(np.mean(bits)) if bits else 0.0

    @property
    def losses(self) -> dict[str, float]:
        return dict(self._losses)

    def metrics(self) -> dict[str, Any]:
        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "retrainings": self.retrainings,
            "success_rate": self.success_rate,
            "done": False,
            "wall_seconds": self._wall,
            **self._losses,
        }

    @torch.no_grad()
    def probabilities(self, obs: np.ndarray) -> np.ndarray:
        """Per-symbol probabilities [N, S] (columns ``symbols``) of uint8 images [N, H, W, C]."""
        obs = np.asarray(obs, dtype=np.uint8)
        out = [
            self.classifier(torch.as_tensor(obs[i : i + 4096], device=self.device)).cpu().numpy()
            for i in range(0, len(obs), 4096)
        ]
        return np.concatenate(out) if out else np.zeros((0, len(self.symbols)), np.float32)

    def predict(self, obs: np.ndarray) -> list[str | None]:
        """The learned labeling: the most probable symbol if its probability >= 0.5, else None."""
        p = self.probabilities(obs)
        best = p.argmax(axis=1)
        keep = p[np.arange(len(p)), best] >= 0.5
        return [self.symbols[b] if k else None for b, k in zip(best, keep, strict=True)]

    # -- the loop ------------------------------------------------------------------------------

    def run(
        self,
        max_env_steps: int,
        on_metrics: MetricsHook | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> dict[str, Any]:
        """Run until ``env_steps >= max_env_steps`` (a total) or ``should_stop()``."""
        start = time.perf_counter()
        if self._runs is None:
            self._reset_all()
        try:
            while self.env_steps < max_env_steps:
                if should_stop is not None and should_stop():
                    break
                for k in range(len(self.tasks)):
                    self._step_task(k)
                if self._since_retrain >= self.config.retrain_every:
                    self._since_retrain = 0
                    self.retrain()
                if on_metrics is not None and self._since_metrics >= self.config.metrics_every:
                    self._since_metrics = 0
                    self._wall += time.perf_counter() - start
                    start = time.perf_counter()
                    on_metrics(self.metrics())
        finally:
            self._wall += time.perf_counter() - start
        return self.metrics()

    def restart_episodes(self) -> None:
        """Abandon the episodes in progress; the next ``run`` resets every environment with a
        seed derived from the run seed and the episodes so far (as ``Grounder``)."""
        self._runs = None
        for p in self.explorers:
            p.clear()

    def _reset_all(self) -> None:
        self._runs = []
        for k, env in enumerate(self.envs):
            seed = int(self.seed * 1_000_003 + self._next_episode_id * 7 + k) % (2**31 - 1)
            obs, infos = env.reset(seed=seed)
            run = _Episodes(env.num_envs, self.obs_shape, self.config.max_episode_steps)
            run.obs[:] = obs
            run.ep_obs[:, 0] = obs
            run.ids[:] = self._new_ids(env.num_envs)
            if self.explorers:
                run.hidden = self.explorers[k].initial_state(env.num_envs)
            self._runs.append(run)
            if self.observer is not None:
                self.observer.on_reset(k, run.ids.copy(), infos)

    def _new_ids(self, n: int) -> np.ndarray:
        ids = np.arange(self._next_episode_id, self._next_episode_id + n, dtype=np.int64)
        self._next_episode_id += n
        return ids

    def _step_task(self, k: int) -> None:
        run, env = self._runs[k], self.envs[k]
        n = run.n
        ppo = self.explorers[k] if self.explorers else None
        if ppo is not None:
            actions, run.hidden, extras = ppo.act(run.obs, run.hidden, run.t == 0)
        else:
            actions = self.rng.integers(0, self.n_actions, size=n)
        next_obs, rewards, term, trunc, infos = env.step(actions)
        ended = np.asarray(term, dtype=bool) | np.asarray(trunc, dtype=bool)
        success = success_bits(rewards, infos, ended)
        reached = np.array(next_obs, dtype=np.uint8, copy=True)
        if ended.any():
            reached[ended] = final_obs(infos, ended, next_obs)
        if run.t.max() + 1 >= run.ep_act.shape[1]:
            run.grow()
        rows = np.arange(n)
        run.ep_act[rows, run.t] = actions
        run.t += 1
        run.ep_obs[rows, run.t] = reached
        if ppo is not None:
            reward = np.where(success, self.config.success_reward, 0.0).astype(np.float32)
            ppo.record(run.obs, actions, reward, ended, np.ones(n, dtype=bool), extras)
        new_ids = np.full(n, -1, dtype=np.int64)
        if ended.any():
            new_ids[ended] = self._new_ids(int(ended.sum()))
        if self.observer is not None:
            self.observer.on_step(k, run.ids.copy(), run.t.copy(), ended, new_ids, infos)
        for i in np.flatnonzero(ended):
            t = int(run.t[i])
            self.buffer.add(
                Trajectory(
                    obs=run.ep_obs[i, : t + 1].copy(),
                    actions=run.ep_act[i, :t].copy(),
                    success=bool(success[i]),
                    task=k,
                    node="v0",
                    cond_index=0,
                    episode_id=int(run.ids[i]),
                )
            )
            self._recent[k].append(bool(success[i]))
            self.episodes += 1
            self._since_retrain += 1
        if ended.any():
            run.ids[ended] = new_ids[ended]
            run.t[ended] = 0
            run.ep_obs[ended, 0] = next_obs[ended]
        run.obs[:] = next_obs
        self.env_steps += n
        self._since_metrics += n
        if ppo is not None and ppo.ready():
            self._losses.update(ppo.update())

    # -- training ------------------------------------------------------------------------------

    def completion(self, trajectories: Sequence[Trajectory]) -> torch.Tensor:
        """Fuzzy probability [n] that each trajectory completed its task by its last state
        (differentiable in the classifier's weights)."""
        obs = np.concatenate([tr.obs for tr in trajectories])
        first, inverse = unique_rows(obs)
        probs = self.classifier(torch.as_tensor(obs[first], device=self.device))[
            torch.as_tensor(inverse, device=self.device)
        ]
        lengths = np.array([len(tr) for tr in trajectories])
        offsets = np.concatenate([[0], np.cumsum(lengths)])
        out = torch.zeros(len(trajectories), device=self.device)
        for k in sorted({tr.task for tr in trajectories}):
            idx = [j for j, tr in enumerate(trajectories) if tr.task == k]
            t_max = int(lengths[idx].max())
            rows = np.zeros((len(idx), t_max), dtype=np.int64)
            for r, j in enumerate(idx):
                span = np.arange(offsets[j], offsets[j + 1])
                rows[r, : len(span)] = span
                rows[r, len(span) :] = span[-1]
            padded = probs[torch.as_tensor(rows, device=self.device)]
            done = self.automata[k].completion(padded, lengths[idx])[:, -1]
            out = out.index_put((torch.as_tensor(idx, device=self.device),), done)
        return out

    def loss_on(self, trajectories: Sequence[Trajectory]) -> float:
        """Binary cross-entropy of ``trajectories`` (no gradient step): with ``balance``, the
        mean of the successful ones' and the failed ones' mean losses, as training weighs them."""
        pos = [tr for tr in trajectories if tr.success]
        neg = [tr for tr in trajectories if not tr.success]
        with torch.no_grad():
            if self.config.balance and pos and neg:
                return 0.5 * (float(self._bce(pos)) + float(self._bce(neg)))
            return float(self._bce(trajectories))

    def _bce(self, trajectories: Sequence[Trajectory]) -> torch.Tensor:
        """Binary cross-entropy of the fuzzy acceptance against the success bits. ``log(p +
        eps)`` rather than a clamped ``p``: a clamp has no gradient where the fuzzy automaton
        gives a success almost no chance, which is exactly where training must move it."""
        p = self.completion(trajectories)
        y = torch.as_tensor([float(tr.success) for tr in trajectories], device=self.device)
        return -(y * torch.log(p + CLIP) + (1.0 - y) * torch.log(1.0 - p + CLIP)).mean()

    def _minibatch(self) -> list[Trajectory]:
        cfg = self.config
        items = list(self.buffer)
        n = cfg.batch_trajectories
        if cfg.balance:
            pos = [tr for tr in items if tr.success]
            neg = [tr for tr in items if not tr.success]
            if pos and neg:
                half = n // 2
                ip = self.rng.integers(0, len(pos), size=half)
                ineg = self.rng.integers(0, len(neg), size=n - half)
                return [pos[i] for i in ip] + [neg[i] for i in ineg]
        return [items[i] for i in self.rng.integers(0, len(items), size=n)]

    def retrain(self) -> None:
        """One retraining of the classifier on the buffer (every K trajectories)."""
        if not len(self.buffer):
            return
        self.retrainings += 1
        losses = []
        for _ in range(self.config.updates_per_retrain):
            loss = self._bce(self._minibatch())
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            losses.append(float(loss.detach()))
        self._losses["b2_loss"] = float(np.mean(losses))
        self._losses["b2_positives"] = float(sum(tr.success for tr in self.buffer))

    # -- checkpoints ---------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything but the episodes in progress; tensors and JSON-able values only."""
        from gstlo_cli.learn.grounder import tensor_tree

        meta = {
            "config": self.config.to_dict(),
            "tasks": list(self.tasks),
            "seed": self.seed,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "retrainings": self.retrainings,
            "next_episode_id": self._next_episode_id,
            "since_retrain": self._since_retrain,
            "since_metrics": self._since_metrics,
            "recent": [list(map(bool, d)) for d in self._recent],
            "losses": dict(self._losses),
            "rng": self.rng.bit_generator.state,
            "wall_seconds": self._wall,
        }
        return {
            "meta": meta,
            "classifier": self.classifier.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "explorers": [p.state_dict(include_rollout=False) for p in self.explorers],
            "buffer": tensor_tree(self.buffer.state_dict()),
            "torch_rng": torch.get_rng_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        from gstlo_cli.learn.grounder import array_tree

        meta = state["meta"]
        if list(meta["tasks"]) != list(self.tasks):
            raise ValueError(
                f"Baseline2.load_state_dict: checkpoint tasks {meta['tasks']} differ from "
                f"{self.tasks}"
            )
        self.env_steps = int(meta["env_steps"])
        self.episodes = int(meta["episodes"])
        self.retrainings = int(meta["retrainings"])
        self._next_episode_id = int(meta["next_episode_id"])
        self._since_retrain = int(meta["since_retrain"])
        self._since_metrics = int(meta["since_metrics"])
        self._recent = [deque(d, maxlen=100) for d in meta["recent"]]
        self._losses = dict(meta["losses"])
        self.rng.bit_generator.state = meta["rng"]
        self._wall = float(meta["wall_seconds"])
        self.classifier.load_state_dict(state["classifier"])
        self.optimizer.load_state_dict(state["optimizer"])
        for p, s in zip(self.explorers, state["explorers"], strict=True):
            p.load_state_dict(s)
        self.buffer.load_state_dict(array_tree(state["buffer"]))
        torch.set_rng_state(state["torch_rng"])
        self._runs = None
