"""One separately trained option per learned subgoal: the FF ablation of Appendix C (Fig. 11).

GSTLO reaches its d-th important state by acting greedily on head d of the first-occupancy
features ``F_theta`` (one network, shared CNN, one head per subgoal). The ablation replaces them
by *options*: for every learned subgoal an independent Q-network (its own CNN of Appendix E and
two layers of 64), created when the subgoal is discovered and trained by DQN on its own subgoal
reward, ``r = 1`` on reaching the subgoal's important state (the option terminates there),
``0`` elsewhere:

    target_d = r_{t+1} + gamma (1 - r_{t+1}) (1 - done) max_a' Q_target,d(s_{t+1}, a').

The reward signal is the same indicator the grounder gives ``F_theta`` (``1[phi_d(s_{t+1}) >=
kappa]``), so the only difference the ablation measures is the paper's: separate learners per
subgoal, nothing shared, each starting from scratch when its subgoal appears, instead of FF heads
that share one representation trained on every subgoal.

``SubgoalOptions`` has the constructor and the ``act`` / ``update`` / ``state_dict`` /
``load_state_dict`` / ``sync_target`` methods of ``FirstOccupancy`` (same arguments), so the
grounder can swap it in; ``FFConfig`` gives its hyperparameters (``indicator`` is ignored: an
option's reward is always on the state it reaches). Each ``update`` does one gradient step for
every active option on the caller's batch.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from gstlo_cli.learn.first_occupancy import FFConfig
from gstlo_cli.learn.networks import ImageEncoder, mlp, seeded


class OptionNet(nn.Module):
    """Q-network of one option: uint8 images [B, H, W, C] -> Q values [B, n_actions]."""

    def __init__(self, obs_shape: tuple[int, int, int], n_actions: int, cfg: FFConfig) -> None:
        super().__init__()
        self.encoder = ImageEncoder(obs_shape, embed_dim=cfg.embed_dim, arch=cfg.arch)
        self.head = mlp([cfg.embed_dim, *cfg.hidden_sizes, n_actions])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(obs))


class SubgoalOptions:
    """``max_heads`` options, each a DQN on its own subgoal reward (module docstring)."""

    def __init__(
        self,
        obs_shape: tuple[int, int, int],
        n_actions: int,
        config: FFConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
    ) -> None:
        self.config = config if config is not None else FFConfig()
        if len(obs_shape) != 3:
            raise ValueError(f"SubgoalOptions: obs_shape must be (H, W, C), got {obs_shape}")
        if n_actions < 1 or self.config.max_heads < 1:
            raise ValueError("SubgoalOptions: n_actions and FFConfig.max_heads must be >= 1")
        self.obs_shape = tuple(int(x) for x in obs_shape)
        self.n_actions = int(n_actions)
        self.device = torch.device(device)
        self.seed = 0 if seed is None else int(seed)
        self._gen = torch.Generator()
        self._gen.manual_seed(self.seed)
        self.nets: list[OptionNet] = []
        self.targets: list[OptionNet] = []
        self.optimizers: list[torch.optim.Optimizer] = []
        self.n_updates: list[int] = []

    # -- options are created as subgoals appear ----------------------------------------------

    def _ensure(self, n: int) -> None:
        while len(self.nets) < n:
            d = len(self.nets)
            net = seeded(
                lambda: OptionNet(self.obs_shape, self.n_actions, self.config).to(self.device),
                self.seed * 1000 + d,
            )
            target = copy.deepcopy(net)
            target.requires_grad_(False)
            self.nets.append(net)
            self.targets.append(target)
            self.optimizers.append(torch.optim.Adam(net.parameters(), lr=self.config.lr))
            self.n_updates.append(0)

    def _obs(self, obs: np.ndarray) -> torch.Tensor:
        t = torch.as_tensor(np.asarray(obs))
        if t.dim() != 4 or tuple(t.shape[1:]) != self.obs_shape:
            raise ValueError(
                f"SubgoalOptions: expected observations [B, *{self.obs_shape}], "
                f"got {tuple(t.shape)}"
            )
        return t.to(self.device)

    # -- acting --------------------------------------------------------------------------------

    def clear_cache(self) -> None:
        """FF's interface; options keep no cache of values."""

    @torch.no_grad()
    def act(
        self,
        obs: np.ndarray,
        heads: np.ndarray,
        epsilon: float = 0.0,
        rng: np.random.Generator | None = None,
        cached: bool = False,
    ) -> np.ndarray:
        """Greedy action of option ``heads[i]`` for row ``i``; epsilon-random like FF's act.

        ``cached`` is accepted for FF's signature: options keep no value cache."""
        heads = np.asarray(heads)
        b = np.shape(obs)[0]
        if heads.ndim != 1 or heads.shape[0] != b:
            raise ValueError(f"SubgoalOptions.act: heads must be int [{b}], got {heads.shape}")
        if heads.size and (heads.min() < 0 or heads.max() >= self.config.max_heads):
            raise ValueError(
                f"SubgoalOptions.act: heads must lie in [0, {self.config.max_heads}), "
                f"got {heads.min()}..{heads.max()}"
            )
        actions = np.zeros(b, dtype=np.int64)
        if b:
            self._ensure(int(heads.max()) + 1)
            o = self._obs(obs)
            for d in np.unique(heads):
                rows = np.flatnonzero(heads == d)
                q = self.nets[int(d)](o[torch.as_tensor(rows, device=self.device)])
                actions[rows] = q.argmax(dim=1).cpu().numpy()
        if epsilon > 0.0:
            if rng is not None:
                explore = rng.random(b) < epsilon
                random_actions = rng.integers(0, self.n_actions, size=b)
            else:
                explore = (torch.rand(b, generator=self._gen) < epsilon).numpy()
                random_actions = torch.randint(0, self.n_actions, (b,), generator=self._gen).numpy()
            actions = np.where(explore, random_actions, actions).astype(np.int64)
        return actions

    # -- training ------------------------------------------------------------------------------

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
        """One DQN step of every active option on transitions ``(s_t, a_t, s_{t+1})``.

        ``next_reached`` bool [N, >= n_active_heads]: option ``d``'s reward (reaching its
        subgoal at ``s_{t+1}``). ``reached`` is accepted for FF's signature and unused.
        """
        cfg = self.config
        if not 1 <= n_active_heads <= cfg.max_heads:
            raise ValueError(
                f"SubgoalOptions.update: n_active_heads must lie in [1, {cfg.max_heads}], "
                f"got {n_active_heads}"
            )
        if next_reached is None:
            raise ValueError("SubgoalOptions.update: next_reached (the options' rewards) is needed")
        o, no = self._obs(obs), self._obs(next_obs)
        n = o.shape[0]
        bits = np.asarray(next_reached)
        if bits.ndim != 2 or bits.shape[0] != n or bits.shape[1] < n_active_heads:
            raise ValueError(
                f"SubgoalOptions.update: next_reached must be bool [{n}, >= {n_active_heads}], "
                f"got {bits.shape}"
            )
        a = torch.as_tensor(np.asarray(actions), dtype=torch.long, device=self.device)
        done = torch.as_tensor(np.asarray(next_done, dtype=np.float32), device=self.device)
        self._ensure(n_active_heads)
        losses = []
        for d in range(n_active_heads):
            r = torch.as_tensor(bits[:, d].astype(np.float32), device=self.device)
            with torch.no_grad():
                boot = self.targets[d](no).max(dim=1).values
            target = r + cfg.gamma * (1.0 - r) * (1.0 - done) * boot
            pred = self.nets[d](o)[torch.arange(n, device=self.device), a]
            loss = torch.mean((pred - target) ** 2)
            self.optimizers[d].zero_grad(set_to_none=True)
            loss.backward()
            if cfg.max_grad_norm is not None:
                nn.utils.clip_grad_norm_(self.nets[d].parameters(), cfg.max_grad_norm)
            self.optimizers[d].step()
            self.n_updates[d] += 1
            if self.n_updates[d] % cfg.target_update_every == 0:
                self.targets[d].load_state_dict(self.nets[d].state_dict())
            losses.append(float(loss.detach()))
        return {"option_loss": float(np.mean(losses)), "options": float(len(self.nets))}

    def sync_target(self) -> None:
        for net, target in zip(self.nets, self.targets, strict=True):
            target.load_state_dict(net.state_dict())

    # -- checkpoints ---------------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Every option's weights, target weights and optimizer state, as tensors."""
        return {
            "nets": [n.state_dict() for n in self.nets],
            "targets": [t.state_dict() for t in self.targets],
            "optimizers": [o.state_dict() for o in self.optimizers],
            "n_updates": torch.tensor(self.n_updates, dtype=torch.int64),
            "generator": self._gen.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.nets, self.targets, self.optimizers, self.n_updates = [], [], [], []
        self._ensure(len(state["nets"]))
        for d in range(len(state["nets"])):
            self.nets[d].load_state_dict(state["nets"][d])
            self.targets[d].load_state_dict(state["targets"][d])
            self.optimizers[d].load_state_dict(state["optimizers"][d])
        self.n_updates = [int(x) for x in state["n_updates"].tolist()]
        self._gen.set_state(state["generator"])
