"""First-occupancy features ``F_theta`` of the important states (paper Appendix A, eq. 7, 8).

Head ``d`` of ``F_theta(s, a)`` estimates the discount at the time the agent first reaches the
``d``-th discovered important state ``s_hat_d`` after taking ``a`` in ``s`` (Section III-C,
eq. 4). The agent reaches ``s_hat_d`` by acting greedily on head ``d`` (Algorithm 1, line 8).
The network is the CNN of Appendix E, then two fully connected layers of 64 units, then one
output per (action, head); only the first ``|S_I|`` heads are trained (Appendix A).

Decisions where the paper is vague (each documented at the field or function that holds it):

- **Which state the indicator looks at** (``FFConfig.indicator``). Eq. 7 reads
  ``1[phi_d(s_t) >= kappa] + gamma (1 - 1[phi_d(s_t) >= kappa]) max_a' F_target,d(s_{t+1}, a')``.
  Taken literally (``"current"``), ``F_d(s, a) = 1`` for every ``a`` when ``s`` is the important
  state, and ``F_d(s, a) = gamma^(1 + dist(s'))`` elsewhere (``s'`` the successor): greedy
  actions are right at every state that is not the goal itself, but the goal signal must first
  be learned at the goal state's own outputs and then be bootstrapped one step back through the
  target network, and an important state seen only as the last state of episodes (the final
  subgoal ends a successful episode) is never trained as ``s_t`` at all. The default
  (``"next"``) puts the indicator on the successor:
  ``target = 1[phi_d(s_{t+1}) >= kappa] + gamma (1 - 1[...]) max_a' F_target,d(s_{t+1}, a')``,
  so ``F_d(s, a) = gamma^dist(s')``: the same greedy policy away from the goal, the goal's reward
  reaches its predecessors' actions directly, and the outputs at the goal state are never
  bootstrapped from. Both are kept; the tests train both on a grid world.
- **Pre-processing of Appendix A** (sub-trajectories with repeated state-action pairs removed).
  Not implemented: with the one-step TD target of eq. 7 the target of a transition
  ``(s_t, a_t, s_{t+1})`` does not depend on the sub-trajectory it was taken from, so the
  pre-processing only re-weights transitions (a transition at position ``i`` of a trajectory
  lies in up to ``i`` sub-trajectories, repeats counted once). The fixed point of the max-backup
  does not depend on those weights as long as every transition keeps a non-zero weight, and the
  "first" in first-occupancy is carried by the ``(1 - 1[...])`` factor, not by the data. The
  caller therefore samples plain transitions from ``B_P`` and ``B_N``.
- **Discount**: the paper gives none for ``F``; ``gamma = 0.95`` keeps the value gap between
  neighbouring distances (``gamma^k (1 - gamma)``) large enough for a network to rank actions
  over the path lengths of the paper's maps (``0.95^40 ~ 0.13``); 0.995 (PPO's) leaves gaps of
  0.5%.
- **Episode ends**: ``next_done`` stops the bootstrap beyond ``s_{t+1}``. Reaching a state is a
  property of the map's dynamics, not of the task, so a caller should pass ``False`` for episodes
  that ended by success or time limit (the map goes on) and ``True`` only where ``s_{t+1}`` is
  truly absorbing or absent.

Speed only (same values): ``update`` runs the online and target networks once per distinct
observation of the batch; ``act(..., cached=True)`` takes ``F_theta(s, .)`` of observations seen
since the last ``update`` from a cache.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

from gstlo_cli.learn.networks import Arch, ImageEncoder, adam, generator, mlp, seeded
from gstlo_cli.learn.representation import ObsCache, unique_rows

Indicator = Literal["next", "current"]


@dataclass
class FFConfig:
    """Hyperparameters of the first-occupancy features (Appendix A, E)."""

    gamma: float = 0.95
    """Discount of eq. 4 / 7 (paper gives none; see module docstring)."""
    lr: float = 1e-3
    """Adam learning rate (paper gives none)."""
    batch_size: int = 256
    """Transitions the caller samples from B_P and B_N per gradient step (Algorithm 1, line 23)."""
    updates_per_round: int = 20
    """Gradient steps per training period T of Algorithm 1 (lines 23-25); used by the caller."""
    target_update_every: int = 100
    """Gradient steps between copies of the online weights into the target network (eq. 7)."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Fully connected layers after the CNN (Appendix E: two layers of 64)."""
    embed_dim: int = 512
    """Size of the CNN embedding (Appendix E: 512)."""
    arch: Arch = "auto"
    """CNN family of Appendix E: "auto" picks by observation size (see networks.py)."""
    max_heads: int = 8
    """Number of output heads, |G|: the caller sets it to the number of task symbols."""
    epsilon_guide: float = 0.05
    """Chance of a uniform random action while guiding to an important state (caller's use)."""
    indicator: Indicator = "next"
    """Whose reached-bit enters eq. 7: "current" (s_t, the paper's literal form) or "next"."""
    avoid_completing: bool = True
    """While guiding (caller's use), never take an action that the learner has seen step onto
    an important state that completes the task (a node joined to ``vT``) and is neither the
    current target nor passed on the path, unless every action has (``Grounder``; paper
    silent). False: plain greedy on the head."""
    max_grad_norm: float | None = 10.0
    """Gradient-norm clipping of each step; None turns it off."""


class FirstOccupancyNet(nn.Module):
    """``F_theta``: uint8 images [B, H, W, C] -> features [B, n_actions, max_heads] (App. E)."""

    def __init__(
        self,
        obs_shape: tuple[int, int, int],
        n_actions: int,
        max_heads: int,
        hidden_sizes: tuple[int, ...] = (64, 64),
        embed_dim: int = 512,
        arch: Arch = "auto",
    ) -> None:
        super().__init__()
        self.n_actions = n_actions
        self.max_heads = max_heads
        self.encoder = ImageEncoder(obs_shape, embed_dim=embed_dim, arch=arch)
        self.head = mlp([embed_dim, *hidden_sizes, n_actions * max_heads])

    @property
    def output_layer(self) -> nn.Linear:
        """The last linear layer; its rows are laid out action-major: row ``a * max_heads + d``."""
        return self.head[-1]

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.head(self.encoder(obs))
        return out.view(-1, self.n_actions, self.max_heads)


class FirstOccupancy:
    """Learner of ``F_theta`` by TD with a target network (Appendix A, eq. 7, 8).

    ``values`` gives ``F_theta(s, .)`` for every head; ``act`` is the greedy policy of one head
    per row (Algorithm 1, line 8); ``update`` does one gradient step of eq. 8 on a batch of
    transitions sampled by the caller.
    """

    def __init__(
        self,
        obs_shape: tuple[int, int, int],
        n_actions: int,
        config: FFConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
    ) -> None:
        self.config = config = config if config is not None else FFConfig()
        if len(obs_shape) != 3:
            raise ValueError(f"FirstOccupancy: obs_shape must be (H, W, C), got {obs_shape}")
        if n_actions < 1 or config.max_heads < 1:
            raise ValueError(
                f"FirstOccupancy: n_actions ({n_actions}) and FFConfig.max_heads "
                f"({config.max_heads}) must be >= 1"
            )
        if config.indicator not in ("next", "current"):
            raise ValueError(
                f"FFConfig.indicator must be 'next' or 'current', got {config.indicator!r}"
            )
        if config.target_update_every < 1:
            raise ValueError("FFConfig.target_update_every must be >= 1")
        self.obs_shape = tuple(int(x) for x in obs_shape)
        self.n_actions = int(n_actions)
        self.device = torch.device(device)
        self._gen = generator(seed)
        self.net = seeded(self._build_net, seed)
        self.target_net = copy.deepcopy(self.net)
        self.target_net.requires_grad_(False)
        self.optimizer = adam(self.net.parameters(), config.lr, self.device)
        self.n_updates = 0
        self._cache = ObsCache()

    def _build_net(self) -> FirstOccupancyNet:
        cfg = self.config
        return FirstOccupancyNet(
            self.obs_shape,
            self.n_actions,
            cfg.max_heads,
            tuple(cfg.hidden_sizes),
            cfg.embed_dim,
            cfg.arch,
        ).to(self.device)

    # -- inference ---------------------------------------------------------------------------

    def _obs_tensor(self, obs: np.ndarray | torch.Tensor, what: str) -> torch.Tensor:
        t = torch.as_tensor(obs)
        if t.dim() != 4 or tuple(t.shape[1:]) != self.obs_shape:
            raise ValueError(
                f"FirstOccupancy.{what}: expected observations [B, *{self.obs_shape}], "
                f"got {tuple(t.shape)}"
            )
        return t.to(self.device)

    @torch.no_grad()
    def values(self, obs: np.ndarray | torch.Tensor) -> torch.Tensor:
        """``F_theta(s, a)`` of every action and head: float tensor [B, n_actions, max_heads]."""
        return self.net(self._obs_tensor(obs, "values"))

    def clear_cache(self) -> None:
        """Forget the values ``act(..., cached=True)`` kept (``update`` and ``load_state_dict``
        do this themselves)."""
        self._cache.clear()

    def act(
        self,
        obs: np.ndarray,
        heads: np.ndarray,
        epsilon: float = 0.0,
        rng: np.random.Generator | None = None,
        cached: bool = False,
        forbid: np.ndarray | None = None,
    ) -> np.ndarray:
        """Greedy action of head ``heads[i]`` for row ``i`` (Appendix A), one forward pass.

        ``forbid``: bool [B, n_actions], actions not to take greedily; a row whose actions are
        all forbidden is unrestricted. The random actions of ``epsilon`` ignore it.

        With probability ``epsilon`` a row takes a uniform random action instead, drawn from
        ``rng`` (or from the learner's own seeded generator when ``rng`` is None). ``cached``:
        take ``F_theta(s, .)`` of an observation seen since the last ``update`` from a cache
        (the same values; the network is run only on new observations).
        """
        heads = np.asarray(heads)
        if heads.ndim != 1 or heads.shape[0] != np.shape(obs)[0]:
            raise ValueError(
                f"FirstOccupancy.act: heads must be int [B] with B = {np.shape(obs)[0]}, "
                f"got shape {heads.shape}"
            )
        if heads.size and (heads.min() < 0 or heads.max() >= self.config.max_heads):
            raise ValueError(
                f"FirstOccupancy.act: heads must lie in [0, {self.config.max_heads}), "
                f"got {heads.min()}..{heads.max()}"
            )
        if cached:
            self._obs_tensor(obs, "act")
            vals = torch.from_numpy(
                self._cache.lookup(np.asarray(obs), lambda o: self.values(o).cpu().numpy())
            )
        else:
            vals = self.values(obs)  # [B, A, H]
        idx = torch.as_tensor(heads, dtype=torch.long, device=vals.device)
        per_head = vals[torch.arange(vals.shape[0], device=vals.device), :, idx]  # [B, A]
        if forbid is not None:
            mask = torch.as_tensor(np.asarray(forbid, dtype=bool), device=vals.device)
            if tuple(mask.shape) != tuple(per_head.shape):
                raise ValueError(
                    f"FirstOccupancy.act: forbid must be bool {tuple(per_head.shape)}, "
                    f"got {tuple(mask.shape)}"
                )
            mask = mask & ~mask.all(dim=1, keepdim=True)
            per_head = per_head.masked_fill(mask, float("-inf"))
        actions = per_head.argmax(dim=1).cpu().numpy().astype(np.int64)
        if epsilon > 0.0:
            b = actions.shape[0]
            if rng is not None:
                explore = rng.random(b) < epsilon
                random_actions = rng.integers(0, self.n_actions, size=b)
            else:
                explore = (torch.rand(b, generator=self._gen) < epsilon).numpy()
                random_actions = torch.randint(0, self.n_actions, (b,), generator=self._gen).numpy()
            actions = np.where(explore, random_actions, actions).astype(np.int64)
        return actions

    # -- training ----------------------------------------------------------------------------

    def _bits(self, bits: np.ndarray, n: int, n_active: int, what: str) -> torch.Tensor:
        arr = np.asarray(bits)
        if arr.ndim != 2 or arr.shape[0] != n or arr.shape[1] < n_active:
            raise ValueError(
                f"FirstOccupancy.update: {what} must be bool [N={n}, >= n_active_heads="
                f"{n_active}], got shape {arr.shape}"
            )
        return torch.as_tensor(arr[:, :n_active].astype(np.float32), device=self.device)

    def targets(
        self,
        next_obs: np.ndarray | torch.Tensor,
        reached: np.ndarray | None,
        next_done: np.ndarray,
        n_active_heads: int,
        next_reached: np.ndarray | None = None,
    ) -> torch.Tensor:
        """TD targets of eq. 7 for the first ``n_active_heads`` heads: float [N, n_active_heads].

        ``indicator == "current"`` (paper's literal form):
        ``r_t + gamma (1 - r_t) B`` with ``r_t = reached`` (bits of ``s_t``) and ``B`` the target
        network's ``max_a' F(s_{t+1}, a')``, or, where ``next_done``, ``next_reached`` if given
        (the last state's own bit) else 0 (no ``s_{t+1}``).
        ``indicator == "next"``:
        ``r_{t+1} + gamma (1 - r_{t+1}) (1 - next_done) max_a' F(s_{t+1}, a')``
        with ``r_{t+1} = next_reached`` (required).
        """
        cfg = self.config
        nobs = self._obs_tensor(next_obs, "update(next_obs)")
        n = nobs.shape[0]
        done = np.asarray(next_done, dtype=bool)
        if done.shape != (n,):
            raise ValueError(
                f"FirstOccupancy.update: next_done must be bool [{n}], got {done.shape}"
            )
        done_t = torch.as_tensor(done.astype(np.float32), device=self.device)[:, None]
        with torch.no_grad():
            boot = _forward_unique(self.target_net, nobs).max(dim=1).values[:, :n_active_heads]
        if cfg.indicator == "current":
            if reached is None:
                raise ValueError("FirstOccupancy.update: indicator 'current' needs reached (s_t)")
            r = self._bits(reached, n, n_active_heads, "reached")
            end = (
                self._bits(next_reached, n, n_active_heads, "next_reached")
                if next_reached is not None
                else torch.zeros_like(boot)
            )
            boot = done_t * end + (1.0 - done_t) * boot
            return r + cfg.gamma * (1.0 - r) * boot
        if next_reached is None:
            raise ValueError(
                "FirstOccupancy.update: indicator 'next' needs next_reached, the bits "
                "1[phi_d(s_{t+1}) >= kappa] of next_obs (or set FFConfig.indicator='current')"
            )
        r1 = self._bits(next_reached, n, n_active_heads, "next_reached")
        return r1 + cfg.gamma * (1.0 - r1) * (1.0 - done_t) * boot

    def update(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        next_obs: np.ndarray,
        reached: np.ndarray | None,
        next_done: np.ndarray,
        n_active_heads: int,
        next_reached: np.ndarray | None = None,
    ) -> dict[str, float]:
        """One gradient step of eq. 8 on transitions ``(s_t, a_t, s_{t+1})``; returns metrics.

        ``reached`` / ``next_reached``: bool [N, >= n_active_heads], the caller's
        ``1[phi_d(.) >= kappa]`` of ``obs`` / ``next_obs`` (see ``targets`` for which one each
        indicator mode reads). Only heads ``0 .. n_active_heads - 1`` enter the loss, so the
        output rows of the other heads get no gradient. The target network is refreshed every
        ``target_update_every`` calls.
        """
        cfg = self.config
        if not 1 <= n_active_heads <= cfg.max_heads:
            raise ValueError(
                f"FirstOccupancy.update: n_active_heads must lie in [1, {cfg.max_heads}], "
                f"got {n_active_heads}"
            )
        o = self._obs_tensor(obs, "update(obs)")
        n = o.shape[0]
        a = np.asarray(actions)
        if a.shape != (n,) or (n and (a.min() < 0 or a.max() >= self.n_actions)):
            raise ValueError(
                f"FirstOccupancy.update: actions must be int [{n}] in [0, {self.n_actions}), "
                f"got shape {a.shape}"
            )
        target = self.targets(next_obs, reached, next_done, n_active_heads, next_reached)
        a_t = torch.as_tensor(a, dtype=torch.long, device=self.device)
        pred = _forward_unique(self.net, o)[
            torch.arange(n, device=self.device), a_t, :n_active_heads
        ]
        loss = torch.mean((pred - target) ** 2)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(self.net.parameters(), cfg.max_grad_norm)
        self.optimizer.step()
        self._cache.clear()
        self.n_updates += 1
        if self.n_updates % cfg.target_update_every == 0:
            self.sync_target()
        return {
            "ff_loss": float(loss.detach()),
            "ff_pred_mean": float(pred.detach().mean()),
            "ff_target_mean": float(target.mean()),
        }

    def sync_target(self) -> None:
        """Copy the online weights into the target network (the delayed ``theta_bar`` of eq. 7)."""
        self.target_net.load_state_dict(self.net.state_dict())

    # -- checkpoints -------------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Weights, target weights, optimizer state, counters and RNG state, as tensors.

        Loadable with ``torch.load(..., weights_only=True)``.
        """
        return {
            "net": self.net.state_dict(),
            "target_net": self.target_net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "n_updates": torch.tensor(self.n_updates, dtype=torch.int64),
            "generator": self._gen.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore what ``state_dict`` saved (same obs shape, actions and config)."""
        self._cache.clear()
        self.net.load_state_dict(state["net"])
        self.target_net.load_state_dict(state["target_net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.n_updates = int(state["n_updates"])
        self._gen.set_state(state["generator"])


def _forward_unique(net: nn.Module, obs: torch.Tensor) -> torch.Tensor:
    """``net(obs)`` with the network run once per distinct observation of the batch (a
    speed-up: the same values, and through the gather's backward the same gradients)."""
    first, inverse = unique_rows(obs.cpu().numpy())
    if len(first) == obs.shape[0]:
        return net(obs)
    dev = obs.device
    return net(obs[torch.as_tensor(first, device=dev)])[torch.as_tensor(inverse, device=dev)]
