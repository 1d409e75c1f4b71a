"""The exploration policy ``pi_exp``: a GRU policy trained by recurrent PPO (Section IV-C2).

``pi_exp`` finishes each episode after the first-occupancy features have guided the agent to
the working node's important state (Algorithm 1, lines 7-10). Its reward is the task's success
bit alone (R_F = 10 on the final step, Table I). The network is the CNN of Appendix E, a GRU
(64 units for letter/room, 256 for MiniHack), and linear actor and critic heads; the training
loop follows CleanRL's ``ppo_atari_lstm``: the recurrent state is multiplied by
``(1 - episode_start)`` at every step, advantages by GAE, and PPO epochs over minibatches of
whole sequence chunks re-run from their stored initial hidden states.

Decisions where the paper is vague:

- **Who controls a step.** The caller calls ``act`` on every environment at every vector step
  (one batched forward pass) and records every step with ``active`` True where ``pi_exp``'s
  action was taken. Steps guided by ``F_theta`` (``active`` False) are never trained on: they
  carry no policy, value or entropy loss and their rewards are ignored.
- **Hand-over.** Because the GRU runs on every step, at the hand-over ``pi_exp``'s state already
  summarises the guided prefix of the episode ("history dependent", Section IV-C2). PPO starts
  each training chunk at an active row from the hidden state stored there, so acting and the
  first epoch of training see the same state, and guided rows are never recomputed (gradients
  are truncated at the hand-over, as at every chunk start). To start ``pi_exp`` fresh at the
  hand-over instead, pass ``episode_start=True`` at that step (to ``act``, which stores it); GAE
  cuts on ``dones``, not on episode starts, so nothing else changes.
- **GAE with mixed control.** Advantages are computed per environment over its stored sequence.
  The lambda-trace of an active step continues only into an active step of the same episode; at
  a switch back to guided control the step bootstraps on the critic's value of the next state
  (one-step advantage). Episode ends (success or time limit) are terminal, as in CleanRL.
- **The last stored vector step** only supplies the bootstrap value of the step before it: it is
  kept, untrained, as the first step of the next rollout, so no extra forward pass is needed.
- **Gradient clipping** is 1.0 (Table I's "gradient clipping"); the clip range (0.2), epochs
  (4) and value clipping, which Table I omits, follow CleanRL.
- **Advantage normalisation** (``norm_adv``, on by default, as in CleanRL). The reward is the
  success bit alone and most rollouts hold no success; their advantages are then the critic's
  noise, and normalising them per minibatch makes full-size policy steps of it. In the 9 x 9
  runs of ``d&(b;c&f;a)&(e|g)`` the entropy fell from 1.39 to 0.65-0.9 while 0 to 3 % of the
  episodes succeeded, and on Room 11 x 11 ``(c|a|d)&(b;e)`` (300 k steps) ``pi_exp`` had 11
  successes against 35 for uniform random actions. ``norm_adv = False`` keeps the policy near
  uniform until successes come (43 there; over 2 M steps at least 3,470 of 11,791 episodes
  succeeded, against 27 of 9,607), but then learns from raw advantages of about R_F = 10, fast:
  a 9 x 9 run went from 1 % to 76 % success in 80 k steps (entropy 0.34 later). Grounding
  accuracy did not rise: Room, 6 tasks x seed 0, 0.27 both ways; Letter 9 x 9, 6 tasks x seed 0,
  0.71 both ways (per task up to 0.43 apart, either way); the quick setting fell from 1.00 to
  0.92. So normalisation stays on by default (README, benchmarks), except in Room since
  2026-12-18 (``norm_adv = None`` is decided per environment by ``LearnerConfig.for_env``):
  with proven states (``learn.proven``), which are read from the successes, the more successes
  of raw advantages paid there (docs/benchmarks.md, "Room with raw advantages"). A
  ``RecurrentPPO`` given none normalises.

Self-imitation (``sil_coef``, not in the paper, off by default; Oh et al. 2018, "Self-Imitation
Learning"). Why: on three of MiniHack's six protocol tasks ``pi_exp`` found at most two successes
in 2 M steps, and PPO, which learns from each rollout once, did not come back to them. With it,
``update`` takes ``demos``, the task's stored successes (``Demo``: the observations and actions
the learner kept in ``B_P``, and the success reward), and after the PPO epochs makes
``sil_updates`` gradient steps, each on ``sil_episodes`` of them drawn at random (the PPO
generator, so checkpoints resume it), on ``sil_coef x (-log pi(a_t|s_t) max(G_t - V(s_t), 0) +
sil_value_coef x 0.5 max(G_t - V(s_t), 0)^2)``. Decisions: each success is re-run whole from a
zero GRU state (the stored episode is the whole history, so the recurrent state is what it was
when acting, up to the weights); ``G_t = gamma^(T-1-t) R_F`` is the success reward alone
(a novelty bonus, which changes as counts grow, is not replayed), so ``V`` that a bonus raised
imitates less; only the steps from ``Demo.first`` on are trained, the steps ``pi_exp`` took
(the grounder passes the index after the last guided stage); no prioritised replay.

Speed (the same computation, made cheaper; ``bench/bench_learner.py`` measures it): ``update``
runs the CNN and the GRU's input projection once per distinct observation of a minibatch, and
the recurrence through ``_GRUSequence`` (the function of ``nn.GRU`` with a hand-written backward
pass); ``act`` keeps the input projection of every observation seen since the last update in a
per-observation cache (emptied by ``update``, ``clear`` and ``load_state_dict``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from gstlo_cli.learn.networks import Arch, ImageEncoder, adam, generator, paper_width, seeded
from gstlo_cli.learn.representation import ObsCache, unique_rows


@dataclass
class PPOConfig:
    """Hyperparameters of recurrent PPO for ``pi_exp`` (Table I; others from CleanRL)."""

    steps_per_update: int = 1024
    """Active (pi_exp-controlled) environment steps collected per update (Table I)."""
    minibatch_size: int = 256
    """Active steps per minibatch, rounded up to whole sequence chunks (Table I)."""
    gamma: float = 0.995
    """Discount (Table I)."""
    lr: float = 3e-4
    """Adam learning rate (Table I)."""
    gae_lambda: float = 0.95
    """GAE lambda (Table I)."""
    ent_coef: float = 0.01
    """Entropy bonus coefficient (Table I)."""
    vf_coef: float = 0.5
    """Value loss coefficient (Table I)."""
    max_grad_norm: float = 1.0
    """Gradient-norm clipping (Table I: 1.0)."""
    clip_coef: float = 0.2
    """PPO ratio clip range (not in Table I; CleanRL default)."""
    clip_vloss: bool = True
    """Clip the value update around the rollout's values (CleanRL default)."""
    norm_adv: bool | None = None
    """Normalise advantages within each minibatch (CleanRL default; with a sparse success
    reward it also amplifies the critic's noise: module docstring). None: a run decides by
    environment (``LearnerConfig.for_env``: raw advantages in Room only); a ``RecurrentPPO``
    given none normalises."""
    epochs: int = 4
    """Passes over the rollout per update (not in Table I; CleanRL default)."""
    seq_len: int = 64
    """Length of the sequence chunks of truncated back-propagation through time."""
    hidden_size: int | None = None
    """GRU units; None picks Appendix E's: 64 for letter/room, 256 for MiniHack
    (``networks.paper_width``). Runs before 2026-12-18 wrote 64 for every environment."""
    embed_dim: int = 512
    """CNN embedding size (Appendix E: 512)."""
    arch: Arch = "auto"
    """CNN family of Appendix E: "auto" picks by observation size (see networks.py)."""
    heads_see_embedding: bool = False
    """Feed the CNN embedding beside the GRU output to actor and critic (Appendix E is vague)."""
    adam_eps: float = 1e-5
    """Adam epsilon (CleanRL default)."""
    novelty_bonus: float = 0.0
    """beta of a count-based exploration bonus ``beta / sqrt(N(o))`` added to ``pi_exp``'s
    reward at each of its steps, ``N(o)`` the times this task's episodes reached the exact
    observation ``o`` so far (guided steps included). Not in the paper (0: the success reward
    alone, the paper's); ``Grounder`` keeps the counts (module docstring of ``learn.grounder``).
    """
    novelty_table_bits: int = 22
    """log2 of the size of the visit-count table of ``novelty_bonus`` (observations are counted
    by their 8-byte key modulo the size; two that share a slot share a count)."""
    novelty_episodic: bool = False
    """Pay ``novelty_bonus`` only at the first visit of ``o`` in the episode (NovelD's episodic
    restriction, Zhang et al. 2021); ``N(o)`` still counts every visit. False: at every step."""
    novelty_alpha: float = 0.0
    """NovelD's novelty difference (Zhang et al. 2021) for ``novelty_bonus``: the bonus of a
    step from ``o`` to ``o'`` becomes ``beta max(N(o')^-1/2 - alpha N(o)^-1/2, 0)``, so it pays
    for stepping into what is rarer than where the step began, not for lingering among rare
    views (NovelD's 0.5; 0: the plain count bonus). ``N(o)`` is read before this step's visits
    are counted, and 1 for a view never counted (an episode's first)."""
    change_bonus: float = 0.0
    """Reward per percent of the image's pixels that differ from the episode's first
    observation, paid as that percentage changes: a step from ``o`` to ``o'`` adds
    ``change_bonus x (C(o') - C(o))`` to ``pi_exp``'s reward, ``C`` the percentage (a pixel
    differs when a channel moves by more than ``change_tolerance``). Not in the paper (0: off);
    ``Grounder`` computes it from the observations alone (module docstring of
    ``learn.grounder``). Meant for maps seen whole from a fixed camera (MiniHack, Room), where
    a state differs from the start by what the agent changed; an egocentric view (Letter World)
    shifts at every move and makes it noise."""
    change_step_limit: float = 5.0
    """A step that moves ``change_bonus``'s percentage by more than this many points pays
    nothing for it (``C`` still follows the image): a change of much of the image at once is
    the view's, not the map's. In MiniHack rotten food can blind the hero, and NetHack then
    draws 94 % of the 80 x 80 image dark until sight returns; paid, that step was worth 465
    against the success's 10. A kicked stone moves 2 cells (under 1 %)."""
    change_tolerance: int = 24
    """A pixel counts as changed for ``change_bonus`` when one of its channels differs from the
    episode's first observation by more than this (0..254; above observation noise)."""
    sil_coef: float = 0.0
    """Weight of self-imitation learning (Oh et al. 2018) on the task's stored successes, added
    after the PPO epochs of every update (module docstring). Not in the paper (0: off, the
    paper's PPO alone)."""
    sil_updates: int = 4
    """Gradient steps of self-imitation per PPO update (with ``sil_coef`` > 0)."""
    sil_episodes: int = 4
    """Stored successes re-run, whole, in each self-imitation step."""
    sil_by_ending: bool = False
    """Draw self-imitation's successes evenly by how they end (their ``ending_key``: the task
    and the last image) from ``B_P`` and the ending reserve together, rather than uniformly
    from ``B_P``: a route that is taken often cannot crowd out the others (Grounder's
    ``_sil_demos``). The reserve is kept when ``agreement_states`` and ``agreement_by_ending``
    are on (the defaults); without it, ``B_P`` alone, by ending. False: uniform over ``B_P``,
    as before."""
    sil_value_coef: float = 0.01
    """Weight of self-imitation's value term ``0.5 max(G - V, 0)^2`` (Oh et al.: 0.01)."""


def _layer_init(layer: nn.Linear, std: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, 0.0)
    return layer


def _gru_cell(
    gi: torch.Tensor, h: torch.Tensor, w_hh: torch.Tensor, b_hh: torch.Tensor
) -> torch.Tensor:
    """One step of ``nn.GRU`` (gate order r, z, n) from the input projection ``gi``."""
    hs = h.shape[1]
    rz = torch.sigmoid(torch.addmm(gi[:, : 2 * hs] + b_hh[: 2 * hs], h, w_hh[: 2 * hs].t()))
    gh_n = torch.addmm(b_hh[2 * hs :], h, w_hh[2 * hs :].t())
    n = torch.tanh(torch.addcmul(gi[:, 2 * hs :], rz[:, :hs], gh_n))
    return torch.lerp(n, h, rz[:, hs:])


class _GRUSequence(torch.autograd.Function):
    """The recurrence of ``nn.GRU`` (one layer, PyTorch's gate order r, z, n) over [L, M] from
    precomputed input projections, with a hand-written backward pass.

    The same function as ``nn.GRU``: ``r, z = sigmoid(gi_rz + gh_rz)``,
    ``n = tanh(gi_n + r * gh_n)``, ``h' = (1 - z) n + z h`` with ``gh = h W_hh^T + b_hh``.
    A speed-up only: on a CPU, autograd through ``nn.GRU`` records a dozen small operations
    per time step; here the backward pass is five per step, the gates' derivative factors and
    the weight gradients being computed for the whole sequence at once.
    """

    @staticmethod
    def forward(ctx, gi, h0, w_hh, b_hh):  # noqa: ANN001, ANN205
        length, m, _ = gi.shape
        hs = h0.shape[1]
        # One addmm per step gives r and z's pre-activations (gi and b_hh folded into its
        # input) and W_hn h + b_hn, which enters n through r.
        base = torch.cat(
            [gi[..., : 2 * hs] + b_hh[: 2 * hs], b_hh[2 * hs :].expand(length, m, hs)], dim=2
        ).unbind(0)
        gi_n = gi[..., 2 * hs :].unbind(0)
        w_t = w_hh.t()
        h = h0
        outs, rzs, ns, ghns = [], [], [], []
        for t in range(length):
            pre = torch.addmm(base[t], h, w_t)
            rz = torch.sigmoid(pre[:, : 2 * hs])
            gh_n = pre[:, 2 * hs :]
            n = torch.tanh(torch.addcmul(gi_n[t], rz[:, :hs], gh_n))
            h = torch.lerp(n, h, rz[:, hs:])
            outs.append(h)
            rzs.append(rz)
            ns.append(n)
            ghns.append(gh_n)
        out = torch.stack(outs)
        ctx.save_for_backward(h0, w_hh, out, torch.stack(rzs), torch.stack(ns), torch.stack(ghns))
        return out

    @staticmethod
    def backward(ctx, grad_out):  # noqa: ANN001, ANN205
        h0, w_hh, out, rz, n, gh_n = ctx.saved_tensors
        length, m, hs = out.shape
        h_prev = torch.cat([h0[None], out[:-1]])
        r, z = rz[..., :hs], rz[..., hs:]
        a = (1 - z) * (1 - n * n)  # d pre_n / d h
        # d gi / d h for the gates r, z, n, and d gh / d h (gh_n enters through r * gh_n).
        k = torch.cat([a * gh_n * r * (1 - r), (h_prev - n) * z * (1 - z), a], dim=2)
        k_hh = torch.cat([k[..., : 2 * hs], a * r], dim=2)
        k_hh_t, z_t, g = k_hh.unbind(0), z.unbind(0), grad_out.unbind(0)
        d_h: list = [None] * length  # total gradient reaching h_t
        d_gh: list = [None] * length
        dh = torch.zeros_like(h0)
        for t in range(length - 1, -1, -1):
            dh = dh + g[t]
            d_h[t] = dh
            d_gh[t] = torch.cat([dh, dh, dh], dim=1) * k_hh_t[t]
            dh = torch.addmm(dh * z_t[t], d_gh[t], w_hh)
        d_all = torch.stack(d_h)
        d_gi = torch.cat([d_all, d_all, d_all], dim=2) * k
        d_gh_all = torch.stack(d_gh).view(length * m, 3 * hs)
        d_w = d_gh_all.t() @ h_prev.reshape(length * m, hs)
        return d_gi, dh, d_w, d_gh_all.sum(0)


class RecurrentPolicy(nn.Module):
    """CNN -> GRU -> actor logits and critic value (Appendix E)."""

    def __init__(
        self,
        obs_shape: tuple[int, int, int],
        n_actions: int,
        hidden_size: int = 64,
        embed_dim: int = 512,
        arch: Arch = "auto",
        heads_see_embedding: bool = False,
    ) -> None:
        super().__init__()
        self.encoder = ImageEncoder(obs_shape, embed_dim=embed_dim, arch=arch)
        self.gru = nn.GRU(embed_dim, hidden_size)  # time-major; one step at a time in act
        for name, param in self.gru.named_parameters():
            if "bias" in name:
                nn.init.constant_(param, 0.0)
            else:
                nn.init.orthogonal_(param, 1.0)
        self.hidden_size = hidden_size
        self.heads_see_embedding = heads_see_embedding
        head_in = hidden_size + (embed_dim if heads_see_embedding else 0)
        self.actor = _layer_init(nn.Linear(head_in, n_actions), 0.01)
        self.critic = _layer_init(nn.Linear(head_in, 1), 1.0)

    def _heads(self, h: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        feats = torch.cat([h, x], dim=-1) if self.heads_see_embedding else h
        return self.actor(feats), self.critic(feats).squeeze(-1)

    def step(
        self, obs: torch.Tensor, hidden: torch.Tensor, episode_start: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step for a batch: (logits [B, A], value [B], new hidden [B, H]).

        The incoming hidden state is zeroed where ``episode_start`` (CleanRL's ``1 - done``).
        """
        return self.step_embedded(self.encoder(obs), hidden, episode_start)

    def step_embedded(
        self, x: torch.Tensor, hidden: torch.Tensor, episode_start: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``step`` from CNN embeddings [B, embed_dim] already computed."""
        return self.step_projected(self.project(x), hidden, episode_start, x)

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """The GRU's input projection ``x W_ih^T + b_ih`` of CNN embeddings: [..., 3 hidden]."""
        return nn.functional.linear(x, self.gru.weight_ih_l0, self.gru.bias_ih_l0)

    def step_projected(
        self,
        gi: torch.Tensor,
        hidden: torch.Tensor,
        episode_start: torch.Tensor,
        x: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``step`` from the GRU's input projections [B, 3 hidden] (``project``); ``x``, the
        embeddings, is needed only when ``heads_see_embedding``."""
        h_in = hidden * (1.0 - episode_start.float())[:, None]
        h = _gru_cell(gi, h_in, self.gru.weight_hh_l0, self.gru.bias_hh_l0)
        logits, value = self._heads(h, x)
        return logits, value, h

    def unroll(
        self, obs: torch.Tensor, hidden: torch.Tensor, episode_start: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run sequences [L, M, H, W, C] from initial states [M, hidden]: logits, values [L, M].

        Sequences whose episode starts lie only on their first row run through the fused GRU
        in one call; otherwise the state is masked step by step.
        """
        length, m = obs.shape[:2]
        x = self.encoder(obs.reshape(length * m, *obs.shape[2:])).view(length, m, -1)
        return self.unroll_embedded(x, hidden, episode_start)

    def unroll_embedded(
        self,
        x: torch.Tensor,
        hidden: torch.Tensor,
        episode_start: torch.Tensor,
        index: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``unroll`` from CNN embeddings already computed: [L, M, embed_dim], or, with
        ``index`` (long [L, M]), the rows [U, embed_dim] that ``index`` picks (each distinct
        observation once; the GRU's input projection is then also computed once per row)."""
        length, m = episode_start.shape
        keep = 1.0 - episode_start.float()
        h = hidden * keep[0][:, None]
        gru = self.gru
        if not bool(episode_start[1:].any()):
            gi = nn.functional.linear(x, gru.weight_ih_l0, gru.bias_ih_l0)
            if index is not None:
                gi = gi[index]
            out = _GRUSequence.apply(gi, h, gru.weight_hh_l0, gru.bias_hh_l0)
            if index is not None and self.heads_see_embedding:
                x = x[index]
        else:
            if index is not None:
                x = x[index]
            steps = [gru(x[:1], h[None])[0][0]]
            for t in range(1, length):
                steps.append(gru(x[t : t + 1], (steps[-1] * keep[t][:, None])[None])[0][0])
            out = torch.stack(steps)
        return self._heads(out, x)


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    active: np.ndarray,
    gamma: float,
    gae_lambda: float,
) -> tuple[np.ndarray, np.ndarray]:
    """GAE per environment column with mixed control (see the module docstring).

    ``rewards``, ``dones``: [T, B] for the trained steps; ``values``, ``active``: [T + 1, B], the
    last row being the step that supplies the bootstrap value. ``dones[t]`` means the episode
    ended with step ``t``. Returns (advantages, returns), both [T, B]; entries of inactive steps
    are meaningless and must be masked by the caller.
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    t_len = rewards.shape[0]
    if values.shape[0] != t_len + 1 or np.shape(active)[0] != t_len + 1:
        raise ValueError(
            f"compute_gae: values and active need T + 1 = {t_len + 1} rows, got "
            f"{values.shape[0]} and {np.shape(active)[0]}"
        )
    nonterminal = 1.0 - np.asarray(dones, dtype=np.float64)
    next_active = np.asarray(active, dtype=np.float64)[1:]
    adv = np.zeros_like(rewards)
    last = np.zeros(rewards.shape[1:], dtype=np.float64)
    for t in range(t_len - 1, -1, -1):
        delta = rewards[t] + gamma * values[t + 1] * nonterminal[t] - values[t]
        last = delta + gamma * gae_lambda * nonterminal[t] * next_active[t] * last
        adv[t] = last
    return adv, adv + values[:-1]


class Demo(NamedTuple):
    """A stored success for self-imitation (``PPOConfig.sil_coef``)."""

    obs: np.ndarray
    """uint8 [T, H, W, C]: the episode's observations, the final one included."""
    actions: np.ndarray
    """int64 [T - 1]: the actions taken."""
    first: int
    """The first step trained on (the steps before it were guided)."""
    reward: float
    """The success reward received on the last step."""
    weight: float = 1.0
    """How likely it is drawn, relative to the others (``sil_by_ending``); all 1: uniform."""


class Rollout(NamedTuple):
    """The stored rollout as arrays with a leading time axis [T, B, ...]."""

    obs: np.ndarray
    actions: np.ndarray
    log_probs: np.ndarray
    values: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    active: np.ndarray
    episode_starts: np.ndarray
    hidden_in: np.ndarray


class RolloutStore:
    """Per-vector-step storage for recurrent PPO, every environment at every step."""

    FIELDS = Rollout._fields

    def __init__(self) -> None:
        self.rows: list[tuple[np.ndarray, ...]] = []
        self._n_active = 0  # running total, so ready() costs nothing per step

    def __len__(self) -> int:
        return len(self.rows)

    def add(self, row: tuple[np.ndarray, ...]) -> None:
        self.rows.append(row)
        self._n_active += int(row[6].sum())

    def n_trainable(self) -> int:
        """Active steps among all rows but the last (which only supplies a bootstrap value)."""
        if not self.rows:
            return 0
        return self._n_active - int(self.rows[-1][6].sum())

    def stacked(self) -> Rollout:
        return Rollout(*(np.stack(col) for col in zip(*self.rows, strict=True)))

    def keep_last(self) -> None:
        self.rows = self.rows[-1:]
        self._n_active = sum(int(row[6].sum()) for row in self.rows)

    def clear(self) -> None:
        self.rows = []
        self._n_active = 0


class RecurrentPPO:
    """Recurrent PPO on the success reward for ``pi_exp`` (Section IV-C2, Table I).

    Per vector step: ``actions, hidden, extras = ppo.act(obs, hidden, episode_start)`` for every
    environment, take ``actions`` where ``pi_exp`` controls, step the environments, then
    ``ppo.record(obs, taken_actions, rewards, dones, active, extras)``; when ``ppo.ready()``,
    ``ppo.update()``.
    """

    def __init__(
        self,
        obs_shape: tuple[int, int, int],
        n_actions: int,
        config: PPOConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
    ) -> None:
        self.config = config = config if config is not None else PPOConfig()
        if len(obs_shape) != 3:
            raise ValueError(f"RecurrentPPO: obs_shape must be (H, W, C), got {obs_shape}")
        if n_actions < 1:
            raise ValueError(f"RecurrentPPO: n_actions must be >= 1, got {n_actions}")
        if config.seq_len < 1 or config.minibatch_size < 1 or config.steps_per_update < 1:
            raise ValueError("PPOConfig: seq_len, minibatch_size and steps_per_update must be >= 1")
        self.obs_shape = tuple(int(x) for x in obs_shape)
        self.n_actions = int(n_actions)
        self.hidden_size = (
            int(config.hidden_size) if config.hidden_size is not None else paper_width(obs_shape)
        )
        if self.hidden_size < 1:
            raise ValueError(f"PPOConfig: hidden_size must be >= 1, got {self.hidden_size}")
        self.device = torch.device(device)
        self._gen = generator(seed)
        self._seed = seed
        self.policy = seeded(self._build_policy, seed)
        self.optimizer = adam(self.policy.parameters(), config.lr, self.device, config.adam_eps)
        self.store = RolloutStore()
        self.n_updates = 0
        self.n_resets = 0
        # CNN embeddings of the observations acted on since the policy last changed.
        self._enc_cache = ObsCache()

    def _build_policy(self) -> RecurrentPolicy:
        cfg = self.config
        return RecurrentPolicy(
            self.obs_shape,
            self.n_actions,
            self.hidden_size,
            cfg.embed_dim,
            cfg.arch,
            cfg.heads_see_embedding,
        ).to(self.device)

    # -- acting ------------------------------------------------------------------------------

    def initial_state(self, batch_size: int) -> torch.Tensor:
        """Zero GRU state [batch_size, hidden_size]."""
        return torch.zeros(batch_size, self.hidden_size, device=self.device)

    def _check_obs(self, obs: np.ndarray, what: str) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.ndim != 4 or tuple(obs.shape[1:]) != self.obs_shape:
            raise ValueError(
                f"RecurrentPPO.{what}: expected observations [B, *{self.obs_shape}], "
                f"got {obs.shape}"
            )
        return obs

    @torch.no_grad()
    def act(
        self,
        obs: np.ndarray,
        hidden: torch.Tensor,
        episode_start: np.ndarray,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, torch.Tensor, dict[str, np.ndarray]]:
        """Sample (or, ``deterministic``, take the most likely) actions for every environment.

        ``hidden`` [B, hidden_size] is the state returned by the previous call (or
        ``initial_state``); ``episode_start`` [B] marks observations that begin an episode
        (the state is zeroed there). Returns (actions [B], new hidden, extras) where extras
        holds what ``record`` stores: ``hidden_in``, ``episode_start``, ``log_prob``, ``value``.
        """
        obs = self._check_obs(obs, "act")
        b = obs.shape[0]
        start = np.asarray(episode_start, dtype=bool)
        if start.shape != (b,) or tuple(hidden.shape) != (b, self.hidden_size):
            raise ValueError(
                f"RecurrentPPO.act: episode_start must be bool [{b}] and hidden "
                f"[{b}, {self.hidden_size}], got {start.shape} and {tuple(hidden.shape)}"
            )
        hidden = hidden.to(self.device)
        dev = self.device
        # The CNN and the GRU's input projection run only on observations not seen since the
        # last update (same values).
        pol = self.policy
        see = pol.heads_see_embedding

        def embed(o: np.ndarray) -> np.ndarray:
            x = pol.encoder(torch.as_tensor(o, device=dev))
            return (torch.cat([pol.project(x), x], 1) if see else pol.project(x)).cpu().numpy()

        cached = torch.from_numpy(self._enc_cache.lookup(obs, embed)).to(dev)
        gi = cached[:, : 3 * pol.hidden_size]
        logits, value, new_hidden = pol.step_projected(
            gi,
            hidden,
            torch.as_tensor(start, device=dev),
            cached[:, 3 * pol.hidden_size :] if see else None,
        )
        log_probs = torch.log_softmax(logits, dim=-1)
        if deterministic:
            actions = logits.argmax(dim=-1)
        else:
            actions = torch.multinomial(log_probs.exp().cpu(), 1, generator=self._gen)[:, 0]
            actions = actions.to(self.device)
        log_prob = log_probs.gather(1, actions[:, None])[:, 0]
        extras = {
            "hidden_in": hidden.cpu().numpy().astype(np.float32),
            "episode_start": start.copy(),
            "log_prob": log_prob.cpu().numpy().astype(np.float32),
            "value": value.cpu().numpy().astype(np.float32),
        }
        return actions.cpu().numpy().astype(np.int64), new_hidden, extras

    # -- storage -----------------------------------------------------------------------------

    def record(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        dones: np.ndarray,
        active: np.ndarray,
        extras: dict[str, np.ndarray],
    ) -> None:
        """Store one vector step of every environment.

        ``obs`` is what ``act`` saw, ``actions`` what was taken (pi_exp's where ``active``, the
        guide's elsewhere), ``rewards``/``dones`` what the step returned (``dones`` True where
        the episode ended with this step, by success or time limit), ``active`` [B] True where
        pi_exp controlled the step, ``extras`` what ``act`` returned for this step.
        """
        obs = self._check_obs(obs, "record")
        b = obs.shape[0]
        cols = {
            "actions": np.asarray(actions, dtype=np.int64),
            "rewards": np.asarray(rewards, dtype=np.float32),
            "dones": np.asarray(dones, dtype=bool),
            "active": np.asarray(active, dtype=bool),
        }
        for name, col in cols.items():
            if col.shape != (b,):
                raise ValueError(
                    f"RecurrentPPO.record: {name} must have shape [{b}], got {col.shape}"
                )
        missing = {"hidden_in", "episode_start", "log_prob", "value"} - set(extras)
        if missing:
            raise ValueError(f"RecurrentPPO.record: extras lacks {sorted(missing)} (pass act's)")
        if extras["value"].shape != (b,):
            raise ValueError("RecurrentPPO.record: extras come from an act call of another batch")
        if self.store.rows and self.store.rows[-1][0].shape != obs.shape:
            raise ValueError("RecurrentPPO.record: the number of environments changed mid-rollout")
        self.store.add(
            (
                obs.copy(),
                cols["actions"],
                extras["log_prob"],
                extras["value"],
                cols["rewards"],
                cols["dones"],
                cols["active"],
                extras["episode_start"],
                extras["hidden_in"],
            )
        )

    def n_stored_active(self) -> int:
        """Active steps ready for training (all stored rows but the last)."""
        return self.store.n_trainable()

    def ready(self) -> bool:
        """True once at least ``steps_per_update`` trainable active steps are stored."""
        return self.n_stored_active() >= self.config.steps_per_update

    def clear(self) -> None:
        """Drop the stored rollout (e.g. when the environments are reset out of turn)."""
        self.store.clear()
        self._enc_cache.clear()

    def reset(self) -> None:
        """Fresh policy weights and optimiser, empty rollout (seeded by the construction seed
        and the number of resets, so a run stays reproducible)."""
        self.n_resets += 1
        seed = None if self._seed is None else int(self._seed) + 7919 * self.n_resets
        self.policy = seeded(self._build_policy, seed)
        self.optimizer = adam(
            self.policy.parameters(), self.config.lr, self.device, self.config.adam_eps
        )
        self.clear()

    # -- training ----------------------------------------------------------------------------

    def _chunks(
        self, mask: np.ndarray, breaks: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(env, start, length) of the chunks that cover the True rows of ``mask`` [T, B].

        Each run of consecutive True rows of an env column, cut again before every row of
        ``breaks`` (episode starts), is split into pieces of at most ``seq_len`` rows. A piece
        is re-run from the hidden state stored at its first row, so rows outside the mask
        (guided steps) are never recomputed, and no piece has an episode start after its first
        row, so the fused GRU runs it in one call.
        """
        seq = self.config.seq_len
        t_len = mask.shape[0]
        prev = np.zeros_like(mask)
        prev[1:] = mask[:-1]
        begin = mask & (~prev | breaks)
        flat_begin = begin.T.ravel()  # env-major: segments never cross env columns
        seg_of_row = np.cumsum(flat_begin)[mask.T.ravel()] - 1
        lengths = np.bincount(seg_of_row, minlength=int(flat_begin.sum()))
        run_b, run_t = np.divmod(np.flatnonzero(flat_begin), t_len)
        pieces = (lengths + seq - 1) // seq
        env_idx = np.repeat(run_b, pieces)
        first = np.repeat(run_t, pieces)
        offset = np.arange(pieces.sum()) - np.repeat(np.cumsum(pieces) - pieces, pieces)
        start_idx = first + offset * seq
        length = np.minimum(seq, np.repeat(run_t + lengths, pieces) - start_idx)
        return env_idx, start_idx, length

    @staticmethod
    def _chunk_index(
        env_idx: np.ndarray, start_idx: np.ndarray, length: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Time and env indices [L, M] of chunks (padded to the longest) and their valid mask."""
        steps = np.arange(int(length.max()))[:, None]
        valid = steps < length[None, :]
        tt = start_idx[None, :] + np.minimum(steps, length[None, :] - 1)
        return tt, np.broadcast_to(env_idx, tt.shape), valid

    @staticmethod
    def _obs_ids(ro: Rollout) -> tuple[np.ndarray, np.ndarray]:
        """Distinct observations of the rollout, uint8 [U, H, W, C], and the id of each row's
        observation [T, B] (exact duplicates share one id)."""
        flat = ro.obs.reshape(-1, *ro.obs.shape[2:])
        first, inverse = unique_rows(flat)
        return flat[first], inverse.reshape(ro.obs.shape[:2])

    def _unroll(
        self,
        ro: Rollout,
        tt: np.ndarray,
        bb: np.ndarray,
        obs_ids: tuple | None = None,
        valid: np.ndarray | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Re-run chunks [L, M] of the rollout. The CNN runs once per distinct observation of
        the chunks (padding rows repeat a chunk's last row, and agents revisit states): the
        same values and, through the gather's backward, the same gradients as running it on
        every row, for a fraction of the work. ``valid``: the chunks' real rows; padding rows
        get no episode start, so a padded chunk still runs through the fused recurrence (its
        real rows, which come first, are unaffected)."""
        dev = self.device
        uniq, ids = obs_ids if obs_ids is not None else self._obs_ids(ro)
        used, inv = np.unique(ids[tt, bb], return_inverse=True)
        x = self.policy.encoder(torch.as_tensor(uniq[used], device=dev))
        index = torch.as_tensor(inv.reshape(tt.shape), device=dev)
        h0 = torch.as_tensor(ro.hidden_in[tt[0], bb[0]], device=dev)
        starts = ro.episode_starts[tt, bb]
        if valid is not None:
            starts = starts & valid
        return self.policy.unroll_embedded(x, h0, torch.as_tensor(starts, device=dev), index)

    @torch.no_grad()
    def evaluate_store(self, active_only: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Log-probs of the stored actions and values [T, B], re-run in chunks as ``update`` does.

        ``active_only``: the chunks of ``update`` (active rows only, 0 elsewhere); otherwise
        every row in chunks of ``seq_len``. Before any gradient step they equal what ``act``
        returned: a check that re-runs from stored hidden states reproduce the recurrence.
        """
        ro = self.store.stacked()
        mask = ro.active if active_only else np.ones_like(ro.active)
        tt, bb, valid = self._chunk_index(*self._chunks(mask, ro.episode_starts))
        logits, values = self._unroll(ro, tt, bb, valid=valid)
        lp = torch.log_softmax(logits, -1).gather(
            -1, torch.as_tensor(ro.actions[tt, bb], device=self.device)[..., None]
        )
        out_lp = np.zeros(ro.actions.shape, dtype=np.float32)
        out_v = np.zeros(ro.actions.shape, dtype=np.float32)
        out_lp[tt[valid], bb[valid]] = lp[..., 0].cpu().numpy()[valid]
        out_v[tt[valid], bb[valid]] = values.cpu().numpy()[valid]
        return out_lp, out_v

    def update(self, demos: list[Demo] | None = None) -> dict[str, float]:
        """GAE and PPO epochs over the stored rollout; keeps only its last step afterwards.

        ``demos``: stored successes for self-imitation (``sil_coef`` > 0; module docstring)."""
        cfg = self.config
        if len(self.store) < 2 or self.store.n_trainable() == 0:
            raise RuntimeError(
                "RecurrentPPO.update: no active steps stored (record steps with active=True)"
            )
        ro = self.store.stacked()
        adv, ret = compute_gae(
            ro.rewards[:-1], ro.values, ro.dones[:-1], ro.active, cfg.gamma, cfg.gae_lambda
        )
        # The last row only supplies the bootstrap value.
        env_idx, start_idx, length = self._chunks(ro.active[:-1], ro.episode_starts[:-1])
        obs_ids = self._obs_ids(ro)

        dev = self.device
        stats: dict[str, list[float]] = {
            k: [] for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac")
        }
        for _ in range(cfg.epochs):
            order = torch.randperm(len(env_idx), generator=self._gen).numpy()
            begin = np.cumsum(length[order]) - length[order]
            groups = begin // cfg.minibatch_size
            for g in np.unique(groups):
                sel = order[groups == g]
                tt, bb, valid = self._chunk_index(env_idx[sel], start_idx[sel], length[sel])
                mask = torch.as_tensor(valid, device=dev)
                logits, values = self._unroll(ro, tt, bb, obs_ids, valid)
                log_probs = torch.log_softmax(logits, dim=-1)
                actions = torch.as_tensor(ro.actions[tt, bb], device=dev)
                new_lp = log_probs.gather(-1, actions[..., None])[..., 0][mask]
                entropy = -(log_probs.exp() * log_probs).sum(-1)[mask]
                old_lp = torch.as_tensor(ro.log_probs[tt, bb], device=dev)[mask]
                old_v = torch.as_tensor(ro.values[tt, bb], device=dev)[mask]
                mb_adv = torch.as_tensor(adv[tt, bb], dtype=torch.float32, device=dev)[mask]
                mb_ret = torch.as_tensor(ret[tt, bb], dtype=torch.float32, device=dev)[mask]
                new_v = values[mask]

                log_ratio = new_lp - old_lp
                ratio = log_ratio.exp()
                if cfg.norm_adv is not False and mb_adv.numel() > 1:
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                pg_loss = torch.max(
                    -mb_adv * ratio,
                    -mb_adv * torch.clamp(ratio, 1 - cfg.clip_coef, 1 + cfg.clip_coef),
                ).mean()
                if cfg.clip_vloss:
                    v_clipped = old_v + torch.clamp(new_v - old_v, -cfg.clip_coef, cfg.clip_coef)
                    v_loss = (
                        0.5 * torch.max((new_v - mb_ret) ** 2, (v_clipped - mb_ret) ** 2).mean()
                    )
                else:
                    v_loss = 0.5 * ((new_v - mb_ret) ** 2).mean()
                ent = entropy.mean()
                loss = pg_loss - cfg.ent_coef * ent + cfg.vf_coef * v_loss

                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.max_grad_norm)
                self.optimizer.step()
                with torch.no_grad():
                    stats["policy_loss"].append(float(pg_loss))
                    stats["value_loss"].append(float(v_loss))
                    stats["entropy"].append(float(ent))
                    stats["approx_kl"].append(float(((ratio - 1) - log_ratio).mean()))
                    stats["clipfrac"].append(
                        float(((ratio - 1.0).abs() > cfg.clip_coef).float().mean())
                    )

        act_mask = ro.active[:-1]
        y_true, y_pred = ret[act_mask], ro.values[:-1][act_mask]
        var = float(np.var(y_true))
        out = {f"ppo_{k}": float(np.mean(v)) for k, v in stats.items()}
        # 0.0 rather than NaN when the returns are constant, so metrics stay valid JSON.
        out["ppo_explained_variance"] = (
            0.0 if var == 0 else float(1 - np.var(y_true - y_pred) / var)
        )
        out["ppo_active_steps"] = float(act_mask.sum())
        # the success reward and any novelty bonus (LearnerConfig.ppo.novelty_bonus) per step
        out["ppo_reward_mean"] = float(ro.rewards[:-1][act_mask].mean()) if act_mask.any() else 0.0
        out["ppo_episodes_ended"] = float((ro.dones[:-1] & act_mask).sum())
        if cfg.sil_coef > 0 and demos:
            out.update(self._self_imitation(demos))
        self.n_updates += 1
        self.store.keep_last()
        self._enc_cache.clear()
        return out

    def _self_imitation(self, demos: list[Demo]) -> dict[str, float]:
        """``sil_updates`` gradient steps of self-imitation on ``demos`` (module docstring)."""
        cfg = self.config
        dev = self.device
        stats: dict[str, list[float]] = {"sil_policy_loss": [], "sil_value_loss": [], "sil_adv": []}
        for _ in range(cfg.sil_updates):
            k = min(cfg.sil_episodes, len(demos))
            weights = [float(d.weight) for d in demos]
            if all(w == 1.0 for w in weights):
                pick = torch.randperm(len(demos), generator=self._gen)[:k].numpy()
            else:  # sil_by_ending: drawn by weight, without replacement
                w = torch.as_tensor(weights, dtype=torch.float64)
                pick = torch.multinomial(w, k, replacement=False, generator=self._gen).numpy()
            chosen = [demos[int(i)] for i in pick]
            lens = np.array([len(d.actions) for d in chosen])
            offsets = np.cumsum(lens) - lens
            # the demos' rows of their concatenation [L, k]; rows past an episode's end
            # repeat its last acted-on row (masked out)
            rows, _, in_episode = self._chunk_index(np.arange(k), offsets, lens)
            steps = rows - offsets[None, :]
            firsts = np.array([max(0, int(d.first)) for d in chosen])
            valid = in_episode & (steps >= firsts[None, :])
            if not valid.any():
                continue
            flat = np.concatenate([d.obs[: len(d.actions)] for d in chosen])
            uniq_first, inverse = unique_rows(flat)
            index = torch.as_tensor(inverse[rows], device=dev)
            x = self.policy.encoder(torch.as_tensor(flat[uniq_first], device=dev))
            starts = torch.zeros(rows.shape, dtype=torch.bool, device=dev)
            logits, values = self.policy.unroll_embedded(x, self.initial_state(k), starts, index)
            rewards = np.array([float(d.reward) for d in chosen])
            ret = rewards[None, :] * cfg.gamma ** (lens[None, :] - 1 - steps)
            actions = np.concatenate([d.actions for d in chosen])[rows]
            mask = torch.as_tensor(valid, device=dev)
            log_probs = torch.log_softmax(logits, dim=-1)
            lp = log_probs.gather(-1, torch.as_tensor(actions, device=dev)[..., None])[..., 0]
            gap = (torch.as_tensor(ret, dtype=torch.float32, device=dev) - values).clamp(min=0)
            gap = gap[mask]
            p_loss = -(lp[mask] * gap.detach()).mean()
            v_loss = 0.5 * (gap**2).mean()
            loss = cfg.sil_coef * (p_loss + cfg.sil_value_coef * v_loss)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.max_grad_norm)
            self.optimizer.step()
            stats["sil_policy_loss"].append(float(p_loss.detach()))
            stats["sil_value_loss"].append(float(v_loss.detach()))
            stats["sil_adv"].append(float(gap.detach().mean()))
        return {f"ppo_{k}": float(np.mean(v)) for k, v in stats.items() if v}

    # -- checkpoints -------------------------------------------------------------------------

    def state_dict(self, include_rollout: bool = True) -> dict:
        """Weights, optimizer state, counters, RNG state and (optionally) the stored rollout.

        Tensors only: loadable with ``torch.load(..., weights_only=True)``. Saving the rollout
        lets a resumed run continue exactly; leave it out for small checkpoints.
        """
        state = {
            "policy": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "n_updates": torch.tensor(self.n_updates, dtype=torch.int64),
            "n_resets": torch.tensor(self.n_resets, dtype=torch.int64),
            "generator": self._gen.get_state(),
        }
        if include_rollout and len(self.store):
            ro = self.store.stacked()
            state["rollout"] = {
                k: torch.from_numpy(np.ascontiguousarray(v))
                for k, v in zip(Rollout._fields, ro, strict=True)
            }
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore what ``state_dict`` saved; without a saved rollout the store is emptied."""
        self._enc_cache.clear()
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.n_updates = int(state["n_updates"])
        self.n_resets = int(state.get("n_resets", 0))
        self._gen.set_state(state["generator"])
        self.store.clear()
        if "rollout" in state:
            cols = [state["rollout"][k].numpy() for k in Rollout._fields]
            for t in range(cols[0].shape[0]):
                self.store.add(tuple(col[t].copy() for col in cols))
