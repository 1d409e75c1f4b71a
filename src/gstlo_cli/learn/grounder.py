"""The loop of Algorithm 1 (Appendix D) over vector environments: grounding subgoals online.

``Grounder(vec_env, tasks, config, seed, observer)`` runs ``B`` parallel episodes per task. Each
episode (Section IV-B, Fig. 4) first follows the FF heads along the rebuilt FSM's path
``v0 -> working node`` (arrival at an important state = cosine similarity of ``f_theta`` >=
``config.similarity``; ``config.stage_step_limit`` steps per stage; on failure the episode goes
on with ``pi_exp`` and is *not* conditioned on the working node), then uses ``pi_exp`` (GRU,
recurrent PPO, or uniform random actions) until it ends. Trajectories go to ``B_P`` or ``B_N``
by their success bit. Every ``T`` completed episodes a training period runs (lines 13-29):
``f_theta`` by InfoNCE; per task, the trajectories conditioned on its working node are cut at
the node's state, pre-processed by ``pre_FR`` and used to train ``L_omega`` (eq. 5); states with
importance >= kappa are discovered (new ones join the shared ``S_I``); then ``F_theta`` (eq. 7, 8).
``pi_exp`` is updated whenever its rollout holds enough steps (Table I). After ``K`` conditioned
trajectories without discovery the working node is expanded (lines 30-35).

What the learner reads from the environment: observations, actions it took, the reward and the
``success`` bit (``info["success"]``, ``info["final_info"]["success"]`` or reward > 0) and the
ending observation ``info["final_obs"]``. Never ``info["labels"]`` nor ``info["agent_pos"]``:
all raw infos are handed, untouched, to the optional ``observer`` (the evaluator's side).

Several tasks: one vector environment per task (same map), stepped in turn, so every task gets
the same number of episodes in parallel; ``S_I``, ``f_theta`` and ``F_theta`` are shared; each
task has its own rebuilt FSM, ``L_omega`` and ``pi_exp`` (a policy without the task as input
cannot serve two tasks).

Decisions where the paper is vague are documented on ``LearnerConfig`` fields and here:
- A node is *next* to the working node by the rule of ``importance.next_states``; the task FSM
  is used only for the shape of its language, never for which symbol is which: word lengths
  (a child that completes the task must sit at a depth some word has; a node deeper than the
  longest word gets no children; a continuing child needs room for the fewest subgoals still
  to come, ``importance.room_for_rest``), the branching by depth (``branching_by_depth``: how
  many next states a cover may have there) and how many next symbols each prefix has
  (``rebuild.prefix_shape``).
- Reopening (``reopen_incomplete``): once a task's frontier is empty, the nodes with fewer
  children than every task prefix of their depth could have (``RebuiltFSM.incomplete_nodes``)
  go back to the frontier once, ``pi_exp`` is re-initialised (``reopen_reset_policy``), and at
  such a node a success counts (as PPO reward and as a positive of eq. 5) only when, after the
  node's state, it visited none of the node's children known then (``Trajectory.novel``).
  Known limit: a branch whose words all pass a known child later (``g`` then ``c`` after
  ``d`` in ``d;(f|c&(g|b|a&e))``, where ``c`` is known) can never be such a success.
- Growing the trees again (``restart_unmatched``): when every task's tree is closed and no
  labeling fits them under the exact reading of ``ground.matching`` (the learner may use the
  task FSMs and its own trees, nothing else), the trees are logged (event ``restarted``) and
  replaced by fresh ones from ``v0``, ``pi_exp`` is re-initialised, and ``S_I``, the FF heads,
  ``f_theta`` and the buffers are kept (the paper stops at the first complete tree). Node
  names go on from the old tree's, so stored runs conditioned on old nodes are never taken
  for new ones; ``v0`` is the same node in every tree and keeps its runs.
- Candidates (importance >= kappa) are kept per working node and join ``S_I`` only when the
  node is expanded and they are chosen as its next states, so early spurious candidates never
  take one of the ``|G| + 2`` FF heads.
- ``pi_exp`` acts (one batched GRU step) on every environment at every step and its GRU state
  is reset only at episode starts; only its own steps are trained (``active`` mask).
- A working node is closed (expanded) only when it is stale (K conditioned trajectories without
  a new next state), has at least ``min_positive_per_node`` conditioned positives, and
  ``next_states`` names at least one child; it is joined to ``vT`` when at least
  ``leaf_fraction`` of the episodes that reached its state succeeded right there; it is given up
  on (``dead_ends``) after ``max_node_trajectories`` conditioned trajectories, or sooner (not
  ``v0``) when it has had enough positives and candidates, and ``max_stale_trajectories``
  trajectories brought no new candidate while no next state could be chosen among them; a
  reopened node, when its first ``max_stale_trajectories`` conditioned trajectories held fewer
  than ``importance.min_positive`` successes that avoided its known children.
- Guidance around completing states (``ff.avoid_completing``): the FF heads lead to their
  state by the shortest way, which may cross a state that completes the task (a node joined to
  ``vT``): ``d;(f|c&(g|b|a&e))`` ends at ``f`` on the way from ``c`` to ``g`` after ``d``. Such an
  episode ends with success before it reaches the working node and teaches nothing about it
  (in the 18 runs of the 9 x 9 protocol, 37 % of the episodes that missed their node below
  ``v0`` ended so). The grounder remembers, by observation (an 8-byte BLAKE2b key) and action,
  which important states its guided steps landed on, and while guiding it does not take an
  action seen to land on a completing state that is neither the target nor passed on the path,
  unless every action has. Only completing states are avoided: avoiding every known state
  also blocked the cells around a target (a 9 x 9 run held three cells next to ``d`` in
  ``S_I``, and 53 of 198 episodes then missed ``d`` itself).
- Negatives at a node: once ``pi_exp`` finishes the task from the working node every time, no
  conditioned failure is left to contrast with (a 9 x 9 run held 2,898 conditioned successes
  and 1 failure at its node, which was then given up on); failures stored for other nodes that
  pass the node's path in order are then used too (``borrow_negatives``).
- Positives at a node (``borrow_positives``): the successes from which the parent chose the
  node as a child pass its state and show what comes after it, but only the node's own
  conditioned trajectories used to count, so every new node waited for ``pi_exp`` to succeed
  from there again (one node of a 9 x 9 run waited 355 k steps for 19 successes). With the
  option, stored successes of the task that pass the node's path in order are cut at its state
  and used as positives too, and they count towards ``min_positive_per_node``; never at a
  reopened node, whose positives must avoid its known children.
- Checkpoints: ``state_dict`` holds everything but the episodes in progress (an environment's
  state cannot be saved in general). After ``load_state_dict`` the next ``run`` resets every
  environment with a seed derived from the run seed and the number of episodes so far;
  ``restart_episodes()`` does the same to a running grounder, so an uninterrupted run that calls
  it at each checkpoint follows exactly the path of a resumed one.
- Exploration bonus (``ppo.novelty_bonus``, not in the paper, 0 by default): ``pi_exp``'s
  reward at each step adds ``beta / sqrt(N(o))``, ``N(o)`` the times this task's episodes
  reached the exact observation ``o`` (guided steps included), counted in a table of
  ``2 ** ppo.novelty_table_bits`` slots by the observation's 8-byte key (``obs_keys``), kept
  through restarts and saved in checkpoints. It reads nothing but the observations. Why: in
  three of MiniHack's six protocol tasks uniform random actions never succeed, so the success
  reward alone gives PPO nothing; a state where food was eaten or a stone kicked shows a map
  seen more rarely, so the count bonus pays for changing it. With observation noise every image
  is new and the bonus is ``beta`` at every step: no lead. ``ppo.novelty_episodic`` (off by
  default) pays it only at an observation's first visit in the episode (NovelD's episodic
  restriction): going back and forth earns nothing, covering the map (and, after a meal or a
  kick, covering it again in its changed state) does. ``ppo.novelty_alpha`` (0 by default)
  pays NovelD's novelty difference, ``beta max(N(o')^-1/2 - alpha N(o)^-1/2, 0)``: in MiniHack
  the step that leaves a cell whose food was just eaten, or kicks a stone, steps into a map
  rarer than the one it left, while wandering a map already changed pays little.
- Change bonus (``ppo.change_bonus``, not in the paper, 0 by default): ``pi_exp``'s reward at
  each step adds ``coef x (C(o') - C(o))``, ``C`` the percentage of the image's pixels that
  differ from the episode's first observation (``_changed``; ``run.changed`` holds ``C`` of
  each row's current observation, 0 at an episode's start). Summed over an episode it pays
  ``coef x C`` of the observation where ``pi_exp`` handed back (its last), less ``C`` where it
  took over: it pays for leaving the map changed. A step that moves ``C`` by more than
  ``ppo.change_step_limit`` points (5) pays nothing: in MiniHack, rotten food can blind the
  hero, and NetHack then draws 94 % of the image dark (measured: a jump from 1.0 to 94.0 and,
  17 steps later, back to 1.4); paid, the one step was worth 465 against the success's 10.
  It is not potential-based shaping in the sense of Ng et al. (1999): nothing is taken back at
  the episode's end, since the point is to favour episodes that change the map. Why: on
  MiniHack's tasks that need five or six objects in one episode (protocol tasks 1 and 5) no
  setting of the count bonus, NovelD or self-imitation gave one success in 2 M steps; the
  count bonus pays for any rare view, and a view is rare as much for where the hero stands as
  for what it ate. Measured with uniform random actions (80 x 80 images, 60 episodes): an
  episode's last image differs from its first in 1.3 % of the pixels when it touched no
  object (the hero's start cell and its cell now), 1.7 % after one object and 1.8 to 2.7 %
  after two to four. It reads nothing but the observations.
- Self-imitation (``ppo.sil_coef``, not in the paper, 0 by default; ``learn.exploration``'s
  docstring): every PPO update of task ``k`` also imitates task ``k``'s stored successes where
  their return beats the critic (``_sil_demos``). It reads ``B_P``, what the learner kept;
  with ``ppo.sil_by_ending`` (off by default) also the ending reserve, and it draws the
  successes evenly by how they end. Why: on MiniHack's ``rock|pancake&meat&(apple|orange|
  stone)`` every success kicked the rock from 600 k steps on with self-imitation (0.17),
  where the default's slower start had ended successes at four objects (0.67); ``B_P`` is a
  FIFO and was all rock, while the reserve keeps each ending as long as a larger one exists.
- Speed: per-step arrival detection, FF guidance and the FF targets read ``f_theta`` and
  ``F_theta`` through per-observation caches, emptied when those networks change and by
  ``restart_episodes`` / ``load_state_dict`` (so a resumed run recomputes what an uninterrupted
  one recomputes, and the two stay identical).
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from gstlo_cli.learn.buffers import (
    EndingReserve,
    Trajectory,
    TrajectoryBuffer,
    capacity_for,
    choose,
    ending_key,
    sample_transitions,
)
from gstlo_cli.learn.config import LearnerConfig
from gstlo_cli.learn.importance import (
    Importance,
    NextDecision,
    lift,
    next_states,
    peaks,
    segment_exponents,
    select_candidates,
)
from gstlo_cli.learn.pre_fr import pre_fr
from gstlo_cli.learn.rebuild import VT, RebuiltFSM, prefix_shape
from gstlo_cli.learn.representation import Representation, unique_rows

MetricsHook = Callable[[dict[str, Any]], None]


class Observer:
    """The evaluator's window on a run (override what you need; every method is a no-op here).

    Episode ids are unique over the whole run (all tasks). State ``t`` of an episode is its
    ``t``-th observation (0 = the reset observation); a stored trajectory's ``obs[t]`` is that
    state, and an important state's provenance ``(episode_id, t)`` points at one.
    """

    def on_reset(self, task: int, episode_ids: np.ndarray, infos: dict) -> None:
        """Every environment of task ``task`` was reset: state 0 of ``episode_ids[i]``;
        ``infos`` is the vector env's raw reset info."""

    def on_step(
        self,
        task: int,
        episode_ids: np.ndarray,
        steps: np.ndarray,
        ended: np.ndarray,
        new_episode_ids: np.ndarray,
        infos: dict,
    ) -> None:
        """One vector step of task ``task``: env ``i`` reached state ``steps[i]`` of episode
        ``episode_ids[i]``; where ``ended[i]`` that was its last state and the returned
        observation is state 0 of ``new_episode_ids[i]`` (-1 elsewhere). ``infos``: raw."""

    def on_important_state(self, index: int, episode_id: int, t: int, task: int) -> None:
        """``S_I[index]`` was discovered; its observation is state ``t`` of ``episode_id``."""


@dataclass
class ImportantState:
    """One entry of ``S_I``: a representative observation and where it came from."""

    index: int
    obs: np.ndarray
    """uint8 [H, W, C]."""
    episode_id: int
    t: int
    task: int
    node: str
    """The working node it was discovered next to."""
    env_steps: int
    """Environment steps when it was discovered."""


class _TaskRun:
    """Per-environment state of the episodes of one task (numpy arrays over the B envs)."""

    def __init__(self, n: int, obs_shape: tuple[int, ...], length: int, max_depth: int) -> None:
        self.n = n
        self.obs = np.zeros((n, *obs_shape), dtype=np.uint8)
        self.ep_obs = np.zeros((n, length + 1, *obs_shape), dtype=np.uint8)
        self.ep_act = np.zeros((n, length), dtype=np.int64)
        self.t = np.zeros(n, dtype=np.int64)
        self.episode_ids = np.zeros(n, dtype=np.int64)
        self.path = np.zeros((n, max(max_depth, 1)), dtype=np.int64)
        self.path_len = np.zeros(n, dtype=np.int64)
        self.stage = np.zeros(n, dtype=np.int64)
        self.stage_steps = np.zeros(n, dtype=np.int64)
        self.stage_idx = np.full((n, max(max_depth, 1)), -1, dtype=np.int64)
        self.failed = np.zeros(n, dtype=bool)
        self.touched = np.zeros(n, dtype=bool)
        self.cond_index = np.full(n, -1, dtype=np.int64)
        self.node = np.array(["v0"] * n, dtype=object)
        self.hidden: Any = None
        self.changed = np.zeros(n, dtype=np.float64)
        """Percent of the pixels of ``obs`` that differ from the episode's first observation
        (``ppo.change_bonus``; 0 when it is off)."""
        self.ep_keys: np.ndarray | None = None
        """int64 [n, length + 1]: the keys of ``ep_obs`` (only with ``ppo.novelty_episodic``)."""

    def grow(self) -> None:
        length = self.ep_act.shape[1] * 2
        self.ep_obs = _widened(self.ep_obs, length + 1)
        self.ep_act = _widened(self.ep_act, length)
        if self.ep_keys is not None:
            self.ep_keys = _widened(self.ep_keys, length + 1)


def _widened(a: np.ndarray, width: int) -> np.ndarray:
    """``a`` [n, w, ...] copied into zeros [n, width, ...] (``width >= w``)."""
    out = np.zeros((a.shape[0], width, *a.shape[2:]), dtype=a.dtype)
    out[:, : a.shape[1]] = a
    return out


class Grounder:
    """Algorithm 1 over one vector environment per task (see the module docstring)."""

    def __init__(
        self,
        vec_env: Any,
        tasks: Sequence[str],
        config: LearnerConfig | None = None,
        seed: int = 0,
        observer: Observer | None = None,
    ) -> None:
        from gstlo_cli.tl import compile_fsm, language, symbols_of

        cfg = (config if config is not None else LearnerConfig()).resolved()
        self.config = cfg
        cfg.validate()
        envs = list(vec_env) if isinstance(vec_env, list | tuple) else [vec_env]
        tasks = [str(t) for t in tasks]
        if not tasks:
            raise ValueError("Grounder: tasks must name at least one formula")
        if len(envs) != len(tasks):
            raise ValueError(
                f"Grounder: one vector environment per task is needed, got {len(envs)} "
                f"environments for {len(tasks)} tasks"
            )
        self.envs = envs
        self.tasks = tasks
        self.seed = int(seed)
        self.observer = observer
        space = envs[0].single_observation_space
        if space.dtype != np.uint8 or len(space.shape) != 3:
            raise ValueError(
                f"Grounder: observations must be uint8 images [H, W, C], got {space.dtype} "
                f"{space.shape}"
            )
        self.obs_shape = tuple(int(x) for x in space.shape)
        self.n_actions = int(envs[0].single_action_space.n)
        for k, e in enumerate(envs):
            if tuple(e.single_observation_space.shape) != self.obs_shape:
                raise ValueError(f"Grounder: environment {k} has another observation shape")
            if int(e.single_action_space.n) != self.n_actions:
                raise ValueError(f"Grounder: environment {k} has another action space")
        self.task_fsms = [compile_fsm(t) for t in tasks]
        self.symbols = tuple(sorted({s for f in self.task_fsms for s in symbols_of(f)}))
        words = [language(f) for f in self.task_fsms]
        self.word_lengths = [sorted({len(w) for w in ws}) for ws in words]
        self.shapes = [prefix_shape(ws) for ws in words]
        self.branching = [_most_next_by_depth(s) for s in self.shapes]
        self.max_depth = max(max(w) for w in self.word_lengths)
        self.n_heads = cfg.max_important_states or len(self.symbols) + max(2, len(self.symbols))

        self.rng = np.random.default_rng(self.seed)
        torch.manual_seed(self.seed)
        device = cfg.device
        self.representation = Representation(self.obs_shape, cfg.representation, device, self.seed)
        from gstlo_cli.learn.first_occupancy import FirstOccupancy

        ff_cfg = dataclasses.replace(cfg.ff, max_heads=self.n_heads)
        if cfg.guidance == "options":
            from gstlo_cli.learn.options import SubgoalOptions

            self.ff = SubgoalOptions(self.obs_shape, self.n_actions, ff_cfg, device, self.seed + 1)
        else:
            self.ff = FirstOccupancy(self.obs_shape, self.n_actions, ff_cfg, device, self.seed + 1)
        self.explorers: list[Any] = []
        if cfg.exploration == "ppo":
            from gstlo_cli.learn.exploration import RecurrentPPO

            for k in range(len(tasks)):
                self.explorers.append(
                    RecurrentPPO(
                        self.obs_shape, self.n_actions, cfg.ppo, device, self.seed + 10 + k
                    )
                )
        self.importance = [
            Importance(self.representation.dim, cfg.importance, seed=self.seed + 100 + k)
            for k in range(len(tasks))
        ]
        self.rebuilt = [RebuiltFSM(cfg.rounds_without_discovery) for _ in tasks]
        capacity = capacity_for(
            cfg.buffer_capacity_states, cfg.buffer_capacity_mib, tuple(self.obs_shape)
        )
        self.positive = TrajectoryBuffer(capacity)
        self.negative = TrajectoryBuffer(capacity)
        self.reserve = EndingReserve(
            capacity_for(
                cfg.agreement_reserve_states, cfg.agreement_reserve_mib, tuple(self.obs_shape)
            )
        )
        """Successes kept by how they end, for the agreement search only
        (``config.agreement_by_ending``); the learner never reads it."""
        self.S_I: list[ImportantState] = []
        self._si_emb = np.zeros((0, self.representation.dim), dtype=np.float32)
        self.env_steps = 0
        self.episodes = 0
        self.rounds = 0
        self._next_episode_id = 0
        self._since_round = 0
        self._since_metrics = 0
        self.kept: list[Any] = []
        """Proven states kept as the run goes (``config.keep_proven_every``)."""
        self._next_keep = int(cfg.keep_proven_every)
        self.agreed: list[Any] = []
        """Agreement states of the last search (``learn.agreement``, ``config.agreement_*``)."""
        self._agreed_at = -1
        """``env_steps`` of the last agreement search (-1: none yet)."""
        self._next_agree = int(cfg.agreement_every)
        self._agree_heads: dict[str, np.ndarray] = {}
        """symbol -> uint8 [n, H, W, C]: the last search's best map, where the next starts."""
        self._rules: tuple[list[Any], list[Any], list[dict[str, Any]]] | None = None
        self._orbits: dict[str, frozenset[str]] | None = None
        self._recent = [deque(maxlen=100) for _ in tasks]
        self._node_stats = [{"arrivals": 0, "leaf_hits": 0, "positives": 0} for _ in tasks]
        # node -> its _node_stats, for frontier nodes put back unclosed (node_turn_steps)
        self._carried: list[dict[str, dict[str, int]]] = [{} for _ in tasks]
        self._pending: list[list[ImportantState]] = [[] for _ in tasks]
        self._ff_finished = False
        self.restarts = 0
        """Times the trees were grown again (``restart_unmatched``)."""
        self._landings: dict[tuple[int, int], int] = {}
        """(observation key, action) -> bit set of the important states (indices into S_I) the
        guided runs were seen to step onto by that action (``ff.avoid_completing``)."""
        self._visits: list[np.ndarray] = (
            [np.zeros(1 << cfg.ppo.novelty_table_bits, dtype=np.int32) for _ in tasks]
            if cfg.ppo.novelty_bonus > 0 and self.explorers
            else []
        )
        """Per task: visit counts of the observations its episodes reached, by key slot
        (``ppo.novelty_bonus``)."""
        self._losses: dict[str, float] = {}
        self._runs: list[_TaskRun] | None = None
        self._period = cfg.train_every * sum(int(e.num_envs) for e in envs)
        self._wall = 0.0
        self.log: list[dict[str, Any]] = []
        """Discovery / expansion events in order (JSON-able)."""

    # -- public views --------------------------------------------------------------------------

    @property
    def important_states(self) -> list[dict[str, Any]]:
        """``S_I`` in order: ``{"index", "obs" (uint8 [H,W,C]), "embedding" (float [d]),
        "episode_id", "t", "task", "node", "env_steps"}``."""
        return [
            {**dataclasses.asdict(s), "embedding": self._si_emb[s.index].copy()} for s in self.S_I
        ]

    @property
    def rebuilt_fsms(self) -> list[Any]:
        """One ``networkx.DiGraph`` per task (nodes carry ``state`` = index into ``S_I``)."""
        return [r.graph for r in self.rebuilt]

    @property
    def working_node(self) -> list[str | None]:
        """The working node of each task's rebuilt FSM (None once fully rebuilt)."""
        return [r.working_node for r in self.rebuilt]

    @property
    def frontier(self) -> list[list[str]]:
        return [list(r.frontier) for r in self.rebuilt]

    @property
    def done(self) -> bool:
        """Every task's rebuilt FSM is fully rebuilt (empty frontier)."""
        return all(r.done for r in self.rebuilt)

    @property
    def success_rate(self) -> float:
        """Success over the last (up to) 100 episodes of each task, pooled."""
        bits = [b for d in self._recent for b in d]
        return float(np.mean(bits)) if bits else 0.0

    @property
    def losses(self) -> dict[str, float]:
        return dict(self._losses)

    def proven_states(self) -> list[Any]:
        """``learn.proven``: the proven states of the successes stored now (``_proven_now``),
        then those kept from earlier (``config.keep_proven_every``) that are none of them nor
        in ``S_I``, then the agreement states of the last search (``learn.agreement``) that
        are none of those, all with their embeddings of now. They change nothing the learner
        does."""
        out = self._proven_and_kept()
        return self._add_new(out, self.agreed if self.config.agreement_states else [])

    def _add_new(self, out: list[Any], more: list[Any]) -> list[Any]:
        """``out`` and then those of ``more`` (proven or agreement states) that are neither in
        ``S_I`` nor like one before them, with their embeddings of now."""
        if not more:
            return out
        from gstlo_cli.learn.proven import is_known

        sim = self.config.similarity
        z = self.representation.embed(np.stack([p.obs for p in more]))
        for p, e in zip(more, z, strict=True):
            if is_known(e, np.concatenate([self._si_emb, *(q.embedding[None] for q in out)]), sim):
                continue
            out.append(dataclasses.replace(p, embedding=e))
        return out

    def refresh_agreement(self) -> None:
        """Search again (``learn.agreement``) unless the last search was at this step (a run
        evaluated at its end; ``config.agreement_states``)."""
        if self.config.agreement_states and self._agreed_at != self.env_steps:
            self._agree()

    def _agree(self) -> None:
        """The agreement search over the stored trajectories now; its own generator, seeded by
        the run's seed and the step, so the learner's draws are untouched and a resumed run
        finds what the uninterrupted one finds."""
        from gstlo_cli.ground.matching import symbol_orbits
        from gstlo_cli.learn.agreement import agreement_states

        cfg = self.config
        if self._orbits is None:
            self._orbits = symbol_orbits(self.task_fsms)
        known = self._proven_and_kept()
        known_z = np.concatenate([self._si_emb, *(p.embedding[None] for p in known)])
        result = agreement_states(
            [*self.positive, *self.negative, *self.reserve],
            self.task_fsms,
            self.representation.embed,
            cfg.similarity,
            np.random.default_rng([self.seed, self.env_steps]),
            known=known_z,
            orbits=self._orbits,
            candidates=cfg.agreement_candidates,
            per_task=cfg.agreement_trajectories,
            restarts=cfg.agreement_restarts,
            min_agreement=cfg.agreement_min,
            views=cfg.agreement_views,
            previous=self._agree_heads if cfg.agreement_warm else None,
            by_ending=cfg.agreement_by_ending,
            settle=cfg.agreement_settle,
        )
        self._agree_heads = result.heads
        self.agreed = [dataclasses.replace(p, obs=p.obs.copy()) for p in result.states]
        self._agreed_at = self.env_steps
        self._event(
            0,
            "agreement",
            score=round(result.agreement, 6),
            claimed=sorted(result.claimed),
            settled=result.settled,
            states=len(self.agreed),
        )

    def _proven_and_kept(self) -> list[Any]:
        """The proven states of now and the kept ones (``proven_states`` less agreement)."""
        out = self._proven_now()
        cfg = self.config
        # only those of the rules on now (a run's config may be changed before a resume)
        kept = [
            p for p in self.kept if (cfg.end_states if p.kind == "end" else cfg.necessary_states)
        ]
        return self._add_new(out, kept)

    def _keep_proven(self) -> None:
        """Keep the proven states of now that are none of those kept (``keep_proven_every``):
        a state proven once stays a subgoal state, though its successes leave ``B_P``."""
        from gstlo_cli.learn.proven import is_known

        sim = self.config.similarity
        now = self._proven_now()
        if not now:
            return
        kept = (
            self.representation.embed(np.stack([p.obs for p in self.kept]))
            if self.kept
            else np.zeros((0, self.representation.dim), dtype=np.float32)
        )
        for p in now:
            if is_known(p.embedding, kept, sim):
                continue
            self.kept.append(dataclasses.replace(p, obs=p.obs.copy()))
            kept = np.concatenate([kept, p.embedding[None]])
            self._event(p.tasks[0], "kept_proven", rule=p.kind, kept=len(self.kept))

    def _symbol_rules(self) -> tuple[list[Any], list[Any], list[dict[str, Any]]]:
        """Per task: its last symbols, its necessary symbols, and for each last symbol the
        symbols every word ending in it holds (``ground.matching``; computed once, the task
        FSMs do not change)."""
        if self._rules is None:
            from gstlo_cli.ground.matching import last_symbols, necessary_symbols

            lasts = [last_symbols(f) for f in self.task_fsms]
            self._rules = (
                lasts,
                [necessary_symbols(f) for f in self.task_fsms],
                [
                    {x: necessary_symbols(f, ending=x) for x in last}
                    for f, last in zip(self.task_fsms, lasts, strict=True)
                ],
            )
        return self._rules

    def _proven_now(self) -> list[Any]:
        """The end states (``config.end_states``), then the necessary and before-end states
        (``config.necessary_states``) of the successes stored now, less those already in
        ``S_I``, each with the symbols it may be (``may_be``, from the task FSMs)."""
        from gstlo_cli.learn.proven import (
            before_end_states,
            end_states,
            is_known,
            necessary_states,
            successes_of,
            visited_by_all,
        )

        cfg = self.config
        sim = cfg.similarity
        stored = list(self.positive)
        embed = self.representation.embed
        # Every end group, those that are states of S_I too: the before-end rule reads them all.
        groups = end_states(stored, embed, sim) if cfg.end_states or cfg.necessary_states else []
        si = self._si_emb
        ends = [e for e in groups if not is_known(e.embedding, si, sim)] if cfg.end_states else []
        lasts, necessary, ending_in = self._symbol_rules()
        commons = [
            visited_by_all(successes_of(stored, k), embed, sim) if cfg.necessary_states else None
            for k in range(len(self.task_fsms))
        ]

        def possible_ends(end: Any, k: int) -> frozenset[str]:
            # Not visited by every success: not a symbol that every word holds, where each
            # symbol holds at one observation (the before-end rule's assumption; the end
            # state's own may_be keeps every last symbol, which holds without it).
            c = commons[k]
            inside = c is not None and c.holds(end.embedding, sim)
            return lasts[k] if inside else lasts[k] - necessary[k]

        for e in ends:
            e.may_be = frozenset.intersection(*(lasts[k] for k in e.tasks))
        out = list(ends)
        if not cfg.necessary_states:
            return out

        def known() -> np.ndarray:
            return np.concatenate([self._si_emb, *(p.embedding[None] for p in out)])

        for k in range(len(self.task_fsms)):
            for p in necessary_states(
                stored, k, len(necessary[k]), embed, sim, known(), common=commons[k]
            ):
                p.may_be = necessary[k]
                out.append(p)
            for e in groups:
                if k not in e.tasks:
                    continue
                words = {x: ending_in[k][x] for x in possible_ends(e, k)}
                if not words:
                    continue
                bound = min(len(w) for w in words.values())
                for p in before_end_states(stored, k, e, bound, embed, sim, known()):
                    p.may_be = frozenset().union(*words.values())
                    out.append(p)
        return out

    def embed(self, obs: np.ndarray) -> np.ndarray:
        """``f_theta(obs)``: unit vectors [N, d] (for the labeling function and evaluators)."""
        return self.representation.embed(np.asarray(obs, dtype=np.uint8))

    def metrics(self) -> dict[str, Any]:
        """The numbers the metrics hook receives (JSON-able)."""
        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "rounds": self.rounds,
            "success_rate": self.success_rate,
            "important_states": len(self.S_I),
            "working_node": self.working_node,
            "frontier": [len(f) for f in self.frontier],
            "done": self.done,
            "wall_seconds": self._wall,
            **self._losses,
        }

    # -- the loop ------------------------------------------------------------------------------

    def run(
        self,
        max_env_steps: int,
        on_metrics: MetricsHook | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> dict[str, Any]:
        """Run until ``env_steps >= max_env_steps`` (a total, not an increment), every task is
        fully rebuilt, or ``should_stop()`` is true (checked every vector step). Returns
        ``metrics()``. ``on_metrics`` is called every ``config.metrics_every`` env steps."""
        start = time.perf_counter()
        if self._runs is None:
            self._reset_all()
        try:
            while self.env_steps < max_env_steps:
                if self.done and not self._restart_if_unmatched():
                    break
                if self._runs is None:  # the trees were grown again
                    self._reset_all()
                if should_stop is not None and should_stop():
                    break
                for k in range(len(self.tasks)):
                    self._step_task(k)
                if self._since_round >= self._period:
                    self._since_round = 0
                    self._train_round()
                if self.config.keep_proven_every and self.env_steps >= self._next_keep:
                    self._next_keep = _next_cadence(self.env_steps, self.config.keep_proven_every)
                    self._keep_proven()
                if (
                    self.config.agreement_states
                    and self.config.agreement_every
                    and self.env_steps >= self._next_agree
                ):
                    self._next_agree = _next_cadence(self.env_steps, self.config.agreement_every)
                    self._agree()
                if on_metrics is not None and self._since_metrics >= self.config.metrics_every:
                    self._since_metrics = 0
                    self._wall += time.perf_counter() - start
                    start = time.perf_counter()
                    on_metrics(self.metrics())
            if self.done and not self._ff_finished and self.S_I:
                # Train the FF heads of the states found last before zero-shot use.
                self._ff_finished = True
                trajs = self._all_trajectories()
                for _ in range(self.config.ff_final_updates):
                    self._ff_step(trajs)
        finally:
            self._wall += time.perf_counter() - start
        return self.metrics()

    def _restart_if_unmatched(self) -> bool:
        """``restart_unmatched``: when the closed trees fit no labeling exactly, grow new ones.

        Uses the task FSMs and the learner's own trees only (``ground.matching.match``, no
        erasure): nothing the evaluator knows. True when the trees were replaced.
        """
        if self.restarts >= self.config.restart_unmatched:
            return False
        from gstlo_cli.ground.matching import match

        rebuilt = [(r.graph, r.frontier) for r in self.rebuilt]
        if match(rebuilt, self.task_fsms, exact_children=True, erase=False).fits:
            return False
        self.restarts += 1
        for k, old in enumerate(self.rebuilt):
            self._event(k, "restarted", attempt=self.restarts, tree=old.to_json())
            self.rebuilt[k] = old.grown_again()
            self._carried[k] = {}
            if self.explorers:
                self.explorers[k].reset()
            self._new_working_node(k)
        self._ff_finished = False
        self.restart_episodes()
        return True

    def restart_episodes(self) -> None:
        """Abandon the episodes in progress and reset every environment (see module docstring)."""
        self._runs = None
        for p in self.explorers:
            p.clear()
        # Caches hold values computed in other batches: a resumed run starts without them.
        self.representation.clear_cache()
        self.ff.clear_cache()

    def _reset_all(self) -> None:
        cfg = self.config
        self._runs = []
        for k, env in enumerate(self.envs):
            seed = int(self.seed * 1_000_003 + self._next_episode_id * 7 + k) % (2**31 - 1)
            obs, infos = env.reset(seed=seed)
            run = _TaskRun(env.num_envs, self.obs_shape, cfg.max_episode_steps, self.max_depth)
            run.obs[:] = obs
            ids = self._new_ids(env.num_envs)
            self._start_episodes(k, run, np.ones(env.num_envs, dtype=bool), ids, obs)
            if self.explorers:
                run.hidden = self.explorers[k].initial_state(env.num_envs)
            self._runs.append(run)
            if self.observer is not None:
                self.observer.on_reset(k, ids.copy(), infos)

    def _new_ids(self, n: int) -> np.ndarray:
        ids = np.arange(self._next_episode_id, self._next_episode_id + n, dtype=np.int64)
        self._next_episode_id += n
        return ids

    def _start_episodes(
        self, k: int, run: _TaskRun, mask: np.ndarray, ids: np.ndarray, obs: np.ndarray
    ) -> None:
        fsm = self.rebuilt[k]
        node = fsm.working_node if fsm.working_node is not None else "v0"
        path = fsm.path_states(node) if node != "v0" else []
        run.episode_ids[mask] = ids
        run.t[mask] = 0
        run.ep_obs[mask, 0] = obs[mask]
        run.changed[mask] = 0.0
        if self._visits and self.config.ppo.novelty_episodic:
            if run.ep_keys is None:
                run.ep_keys = np.zeros((run.n, run.ep_act.shape[1] + 1), dtype=np.int64)
            run.ep_keys[mask, 0] = obs_keys(obs[mask])
        run.path[mask] = 0
        if path:
            run.path[np.ix_(mask, np.arange(len(path)))] = np.asarray(path)
        run.path_len[mask] = len(path)
        run.stage[mask] = 0
        run.stage_steps[mask] = 0
        run.stage_idx[mask] = -1
        run.failed[mask] = False
        run.touched[mask] = False
        run.cond_index[mask] = 0 if not path else -1
        run.node[mask] = node

    def _guided(self, run: _TaskRun) -> np.ndarray:
        return (run.stage < run.path_len) & ~run.failed

    def _step_task(self, k: int) -> None:
        cfg = self.config
        run = self._runs[k]
        env = self.envs[k]
        n = run.n
        guides = cfg.guidance in ("ff", "options")
        guided = self._guided(run) if guides else np.zeros(n, dtype=bool)
        actions = np.zeros(n, dtype=np.int64)
        avoid = bool(guided.any() and self.S_I and cfg.guidance == "ff")
        avoid = avoid and cfg.ff.avoid_completing
        if guided.any():
            gi = np.flatnonzero(guided)
            heads = run.path[gi, run.stage[gi]]
            keys = obs_keys(run.obs[gi]) if avoid else None
            actions[guided] = self.ff.act(
                run.obs[guided],
                heads,
                epsilon=cfg.ff.epsilon_guide,
                rng=self.rng,
                cached=True,
                **({"forbid": self._forbidden(k, run, gi, keys)} if avoid else {}),
            )
        explore = ~guided
        ppo = self.explorers[k] if self.explorers else None
        if ppo is not None:
            ppo_actions, run.hidden, extras = ppo.act(run.obs, run.hidden, run.t == 0)
            actions[explore] = ppo_actions[explore]
        else:
            random_actions = self.rng.integers(0, self.n_actions, size=n)
            actions[explore] = random_actions[explore]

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
        row_keys = None
        if avoid:
            row_keys = np.zeros(n, dtype=np.int64)
            row_keys[gi] = keys
        self._advance_stages(run, reached, guided if guides else None, row_keys)
        self._touch_known_children(k, run, reached)
        if ppo is not None:
            # At a reopened node only the successes that avoided its known children count.
            rewarded = success & ~run.touched
            reward = np.where(rewarded, cfg.success_reward, 0.0)
            if self._visits:
                reward = reward + self._novelty(k, reached, run)
            if cfg.ppo.change_bonus > 0:
                reward = reward + self._change_reward(run, reached)
            ppo.record(
                run.obs,
                actions,
                reward.astype(np.float32),
                ended,
                explore,
                extras,
            )

        new_ids = np.full(n, -1, dtype=np.int64)
        if ended.any():
            new_ids[ended] = self._new_ids(int(ended.sum()))
        if self.observer is not None:
            self.observer.on_step(k, run.episode_ids.copy(), run.t.copy(), ended, new_ids, infos)
        for i in np.flatnonzero(ended):
            self._finish(k, run, int(i), bool(success[i]))
        if ended.any():
            self._start_episodes(k, run, ended, new_ids[ended], next_obs)
        run.obs[:] = next_obs
        self.env_steps += n
        self._since_metrics += n
        if ppo is not None and ppo.ready():
            demos = self._sil_demos(k) if cfg.ppo.sil_coef > 0 else None
            self._losses.update(ppo.update(demos))

    def _sil_demos(self, k: int) -> list:
        """Task ``k``'s successes in ``B_P`` for ``pi_exp``'s self-imitation (``ppo.sil_coef``):
        those that were rewarded (at a reopened node, the ``novel`` ones), each trained from the
        step after its last guided stage (its path's last arrival, or the start at ``v0``).
        With ``ppo.sil_by_ending``, the successes of the ending reserve join them (each episode
        once) and each is weighted by one over the number of them that end alike
        (``ending_key``), so every way of ending is drawn equally often."""
        from gstlo_cli.learn.exploration import Demo

        reopened = self.rebuilt[k].reopened
        by_ending = self.config.ppo.sil_by_ending
        pool = self.positive
        if by_ending:  # B_P and the reserve, each episode once
            pool = {t.episode_id: t for t in (*self.positive, *self.reserve)}.values()
        kept = [
            t
            for t in pool
            if t.task == k and len(t.actions) >= 1 and not (t.node in reopened and not t.novel)
        ]
        keys = [ending_key(t) for t in kept] if by_ending else [None] * len(kept)
        sizes = Counter(keys)
        out = []
        for traj, key in zip(kept, keys, strict=True):
            stages = traj.stage_indices
            first = max(0, int(traj.cond_index), int(stages.max()) if stages.size else 0)
            weight = 1.0 / sizes[key] if by_ending else 1.0
            out.append(Demo(traj.obs, traj.actions, first, self.config.success_reward, weight))
        return out

    def _change_reward(self, run: _TaskRun, reached: np.ndarray) -> np.ndarray:
        """float [n]: ``ppo.change_bonus`` times each row's step of ``C`` (``_changed``) from
        ``run.obs`` to ``reached``, 0 where the step exceeds ``ppo.change_step_limit``; sets
        ``run.changed`` to ``C`` of ``reached``."""
        changed = self._changed(run, reached)
        step = changed - run.changed
        step[np.abs(step) > self.config.ppo.change_step_limit] = 0.0  # the view's, not the map's
        run.changed = changed
        return self.config.ppo.change_bonus * step

    def _changed(self, run: _TaskRun, reached: np.ndarray) -> np.ndarray:
        """float [n]: the percentage of the pixels of each row's ``reached`` observation that
        differ from its episode's first (``run.ep_obs[:, 0]``) by more than
        ``ppo.change_tolerance`` in some channel (``ppo.change_bonus``)."""
        first = run.ep_obs[:, 0]
        if reached.ndim == 3:  # [n, H, W] without channels
            reached, first = reached[..., None], first[..., None]
        diff = np.abs(reached.astype(np.int16) - first.astype(np.int16))
        moved = (diff > self.config.ppo.change_tolerance).any(axis=-1)
        return moved.reshape(run.n, -1).mean(axis=1) * 100.0

    def _novelty(self, k: int, reached: np.ndarray, run: _TaskRun | None = None) -> np.ndarray:
        """float [n]: ``ppo.novelty_bonus / sqrt(N)`` for each row's reached observation, its
        visit count ``N`` in task ``k`` taken after counting this step's visits; with
        ``ppo.novelty_alpha`` and ``run`` (whose ``obs`` are where this step began), less
        ``alpha`` times the same of ``run.obs`` before the count, at least 0 (NovelD). With
        ``ppo.novelty_episodic`` and ``run`` (whose ``t`` indexes this step's observation), 0 for
        the rows that saw the observation before in their episode."""
        visits = self._visits[k]
        keys = obs_keys(reached)
        slots = keys & (len(visits) - 1)
        beta, alpha = self.config.ppo.novelty_bonus, self.config.ppo.novelty_alpha
        if alpha > 0 and run is not None:  # NovelD: N(o) of where the step began, read first
            began = visits[obs_keys(run.obs) & (len(visits) - 1)]
            less = alpha * beta / np.sqrt(np.maximum(began, 1))
        else:
            less = 0.0
        np.add.at(visits, slots, 1)
        bonus = np.maximum(beta / np.sqrt(visits[slots].astype(np.float64)) - less, 0.0)
        if run is not None and run.ep_keys is not None:
            t = run.t
            before = np.arange(int(t.max()))[None, :] < t[:, None]
            seen = ((run.ep_keys[:, : before.shape[1]] == keys[:, None]) & before).any(axis=1)
            run.ep_keys[np.arange(run.n), t] = keys
            bonus[seen] = 0.0
        return bonus

    def _forbidden(self, k: int, run: _TaskRun, rows: np.ndarray, keys: np.ndarray) -> np.ndarray:
        """bool [len(rows), n_actions]: the actions seen to step onto a state that completes
        task ``k`` (a node of its tree joined to ``vT``) and is neither the row's current target
        nor passed on its path (``ff.avoid_completing``)."""
        out = np.zeros((len(rows), self.n_actions), dtype=bool)
        graph = self.rebuilt[k].graph
        completing = 0
        for u in graph.predecessors(VT):
            if "state" in graph.nodes[u]:
                completing |= 1 << int(graph.nodes[u]["state"])
        if not completing or not self._landings:
            return out
        for r, (i, key) in enumerate(zip(rows, keys, strict=True)):
            allowed = 0
            for j in run.path[i, : run.stage[i] + 1]:
                allowed |= 1 << int(j)
            bad = completing & ~allowed
            if bad:
                for a in range(self.n_actions):
                    out[r, a] = bool(self._landings.get((int(key), a), 0) & bad)
        return out

    def _record_landings(self, keys: np.ndarray, actions: np.ndarray, z: np.ndarray) -> None:
        """Remember which important states the guided rows stepped onto (``z``: the embeddings
        of the states they reached), by observation key and action (at most ``MAX_LANDINGS``
        pairs)."""
        hits = z @ self._si_emb.T >= self.config.similarity  # [R, |S_I|]
        for r in np.flatnonzero(hits.any(axis=1)):
            pair = (int(keys[r]), int(actions[r]))
            if pair not in self._landings and len(self._landings) >= MAX_LANDINGS:
                continue
            bits = 0
            for j in np.flatnonzero(hits[r]):
                bits |= 1 << int(j)
            self._landings[pair] = self._landings.get(pair, 0) | bits

    def _advance_stages(
        self,
        run: _TaskRun,
        reached: np.ndarray,
        guided: np.ndarray | None,
        keys: np.ndarray | None = None,
    ) -> None:
        """Detect arrival at the current stage's important state (cosine similarity >= kappa).

        ``keys``: the observation keys of the rows before this step (``obs_keys``); given, the
        guided rows' landings are remembered from the same embeddings (``ff.avoid_completing``).
        """
        cfg = self.config
        active = self._guided(run)  # the rows whose keys _step_task took
        if not active.any() or not len(self.S_I):
            return
        idx = np.flatnonzero(active)
        z = self.representation.embed_cached(reached[idx])
        if keys is not None:
            self._record_landings(keys[idx], run.ep_act[idx, run.t[idx] - 1], z)
        target = self._si_emb[run.path[idx, run.stage[idx]]]
        hit = np.einsum("nd,nd->n", z, target) >= cfg.similarity
        arrived = idx[hit]
        run.stage_idx[arrived, run.stage[arrived]] = run.t[arrived]
        run.stage[arrived] += 1
        run.stage_steps[idx[~hit]] += 1
        run.stage_steps[arrived] = 0
        done_path = arrived[run.stage[arrived] >= run.path_len[arrived]]
        run.cond_index[done_path] = run.t[done_path]
        if guided is not None:
            late = idx[~hit][run.stage_steps[idx[~hit]] > cfg.stage_step_limit]
            run.failed[late] = True

    def _touch_known_children(self, k: int, run: _TaskRun, reached: np.ndarray) -> None:
        """At a reopened working node: mark the conditioned episodes whose state is one of the
        node's children known at reopening (``run.touched``; cosine >= ``similarity``)."""
        fsm = self.rebuilt[k]
        node = fsm.working_node
        if node is None or node not in fsm.reopened or not fsm.reopened[node]:
            return
        idx = np.flatnonzero((run.node == node) & (run.cond_index >= 0) & ~run.touched)
        if not idx.size:
            return
        z = self.representation.embed_cached(reached[idx])
        known = self._si_emb[fsm.reopened[node]]
        run.touched[idx[(z @ known.T >= self.config.similarity).any(axis=1)]] = True

    def _finish(self, k: int, run: _TaskRun, i: int, success: bool) -> None:
        t = int(run.t[i])
        cond = int(run.cond_index[i])
        plen = int(run.path_len[i])
        fsm = self.rebuilt[k]
        reopened = str(run.node[i]) in fsm.reopened
        traj = Trajectory(
            obs=run.ep_obs[i, : t + 1].copy(),
            actions=run.ep_act[i, :t].copy(),
            success=success,
            task=k,
            node=str(run.node[i]),
            cond_index=cond,
            episode_id=int(run.episode_ids[i]),
            stage_indices=run.stage_idx[i, :plen].copy(),
            novel=reopened and cond >= 0 and not bool(run.touched[i]),
        )
        (self.positive if success else self.negative).add(traj)
        if success and self.config.agreement_states and self.config.agreement_by_ending:
            self.reserve.add(traj)
        self.episodes += 1
        self._since_round += 1
        self._recent[k].append(success)
        if traj.node == fsm.working_node and traj.conditioned:
            fsm.record_trajectories(1)
            stats = self._node_stats[k]
            stats["positives"] += int(success and (traj.novel or not reopened))
            if plen > 0:
                stats["arrivals"] += 1
                # Success right at the node's state: at arrival, or at a state that arrival
                # detection cannot tell from it (arrival may fire one cell early).
                stats["leaf_hits"] += int(success and (cond == t or self._is_node_state(traj)))

    def _is_node_state(self, traj: Trajectory) -> bool:
        """The trajectory's last state is similar to the last important state of its path."""
        last = int(self.rebuilt[traj.task].graph.nodes[traj.node]["state"])
        z = self.representation.embed_cached(traj.obs[-1:])[0]
        return float(z @ self._si_emb[last]) >= self.config.similarity

    # -- training period (Algorithm 1, lines 13-35) -------------------------------------------

    def _all_trajectories(self) -> list[Trajectory]:
        return list(self.positive) + list(self.negative)

    def _train_round(self) -> None:
        cfg = self.config
        self.rounds += 1
        trajs = self._all_trajectories()
        if not trajs:
            return
        if self.representation.trainable:
            steps = cfg.representation.steps_per_round
            if self.representation.n_updates == 0:
                steps += cfg.representation.warmup_steps
            for _ in range(steps):
                obs, _, nxt = sample_transitions(trajs, cfg.representation.batch_size, self.rng)
                self._losses.update(self.representation.update(obs, nxt))
            self._refresh_si()
        for k in range(len(self.tasks)):
            if self.rebuilt[k].working_node is not None:
                self._discover(k)
        if self.S_I:
            for _ in range(cfg.ff.updates_per_round):
                self._ff_step(trajs)

    def _refresh_si(self) -> None:
        if self.S_I:
            self._si_emb = self.representation.embed(np.stack([s.obs for s in self.S_I]))

    def _discover(self, k: int) -> None:
        cfg = self.config
        icfg = cfg.importance
        fsm = self.rebuilt[k]
        node = fsm.working_node
        pos_all = self.positive.select(task=k, node=node, conditioned=True)
        known = fsm.reopened.get(node)
        if known is not None:
            # A reopened node looks for the branches its known children do not explain.
            pos_all = [t for t in pos_all if t.novel]
        borrowed = (
            self._borrowed(k, node, self.positive) if known is None and cfg.borrow_positives else []
        )
        pos_all = pos_all + borrowed
        stats = self._node_stats[k]
        positives = stats["positives"] + len(borrowed)  # the node's own and borrowed successes
        depth = fsm.depth(node) if node != "v0" else 0
        start = self._si_emb[int(fsm.graph.nodes[node]["state"])] if node != "v0" else None
        # Leaf test: episodes succeed right at the node's own important state.
        if (
            node != "v0"
            and known is None
            and stats["arrivals"] >= cfg.leaf_min_arrivals
            and stats["leaf_hits"] >= cfg.leaf_fraction * stats["arrivals"]
            and depth in self.word_lengths[k]
        ):
            self._event(k, "leaf", node=node, arrivals=stats["arrivals"])
            fsm.close_as_leaf(self.rng)
            self._new_working_node(k)
            return
        neg_all: list[Trajectory] = []
        if len(pos_all) >= icfg.min_positive:
            neg_all = self.negative.select(task=k, node=node, conditioned=True)
            if cfg.borrow_negatives and len(neg_all) < icfg.min_positive:
                neg_all = neg_all + self._borrowed(k, node, self.negative)
        if neg_all:
            pos = choose(pos_all, icfg.max_trajectories, self.rng)
            neg = choose(neg_all, icfg.max_trajectories, self.rng)
            table, table_src, ids = self._table(pos + neg)
            segs = [pre_fr(table[i], start, cfg.similarity, cfg.pre_fr) for i in ids]
            by = icfg.discount_by
            pos_segs = [
                (ids[j][s], segment_exponents(s, by)) for j in range(len(pos)) for s in segs[j]
            ]
            neg_segs = [
                (ids[j][s], segment_exponents(s, by))
                for j in range(len(pos), len(ids))
                for s in segs[j]
            ]
            imp = self.importance[k]
            self._losses.update(imp.train(table, pos_segs, neg_segs, self.rng))
            in_pos = (
                np.unique(np.concatenate([p[0] for p in pos_segs]))
                if pos_segs
                else np.zeros(0, np.int64)
            )
            values = imp.values(table)
            # Peaks of L_omega along the positives only (peak_fraction; 0 keeps every state).
            in_pos = in_pos[peaks(values, ids[: len(pos)], icfg.peak_fraction)[in_pos]]
            if icfg.min_lift > 0:
                gain = lift(len(table), ids[: len(pos)], ids[len(pos) :])
                in_pos = in_pos[gain[in_pos] >= icfg.min_lift]
            old = (fsm.path_states(node) if node != "v0" else []) + list(known or [])
            exclude = self._si_emb[old] if old else None
            chosen = in_pos[
                select_candidates(
                    table[in_pos], values[in_pos], icfg.kappa, cfg.similarity, exclude=exclude
                )
            ]
            pending = self._pending[k]
            # The pending candidates' embeddings, once per period (not once per new candidate:
            # a MiniHack period found hundreds, each re-embedding every 160 x 160 image held).
            held = [
                self.representation.embed(np.stack([p.obs for p in pending]))
                if pending and len(chosen)
                else np.zeros((0, table.shape[1]), dtype=np.float32)
            ]
            found = [self._add_pending(k, node, table, table_src, int(r), held) for r in chosen]
            if fsm.record_discovery(found):
                self._event(k, "discovered", node=node, candidates=found)
        if fsm.working_node is None:
            return
        # Expansion (lines 30-35).
        cand = fsm.discovered.get(node, [])
        can_choose = bool(cand) and depth < self.max_depth
        by_choice = cfg.fully_discovered == "next_states"
        decision = None
        if by_choice and can_choose and positives >= cfg.min_positive_per_node:
            decision = self._decide(k, node, cand, pos_all, depth, start, known)
            chosen = [cand[j] for j in decision.next]
            if fsm.record_decision(chosen):
                self._event(k, "next_states", node=node, candidates=chosen)
        full = fsm.since_change >= fsm.K if by_choice else fsm.stale
        if full and positives >= cfg.min_positive_per_node and can_choose:
            if decision is None:
                decision = self._decide(k, node, cand, pos_all, depth, start, known)
            pending = self._pending[k]
            children = [self._commit(k, pending[cand[j]]) for j in decision.next]
            children = fsm.new_child_states(node, [c for c in children if c is not None])
            if children:
                fsm.discovered[node] = list(children)
                names = fsm.expand(children, self.rng)
                self._event(
                    k,
                    "expanded",
                    node=node,
                    children=names,
                    states=children,
                    coverage=decision.coverage,
                    completing=decision.completing,
                )
                self._new_working_node(k)
                return
        if by_choice:
            # No next state chosen among the candidates for max_stale_trajectories trajectories.
            evidence = node != "v0" and decision is not None and not decision.next
            quiet = fsm.since_change
        else:
            evidence = (
                node != "v0" and fsm.stale and positives >= cfg.min_positive_per_node and bool(cand)
            )
            quiet = fsm.since_discovery
        # A reopened node whose runs almost never avoid its known children (every word after
        # it may need one of them later) is given up on as soon as a stale node would be.
        unrewarding = (
            known is not None
            and fsm.conditioned_count >= cfg.max_stale_trajectories
            and stats["positives"] < cfg.importance.min_positive
        )
        if (
            fsm.conditioned_count >= cfg.max_node_trajectories
            or (evidence and quiet >= cfg.max_stale_trajectories)
            or unrewarding
        ):
            self._event(
                k,
                "dead_end",
                node=node,
                positives=positives,
                candidates=len(cand),
                stale=fsm.stale,
            )
            fsm.close_dead_end(self.rng)
            self._new_working_node(k)
        elif (
            cfg.node_turn_steps
            and self.env_steps - stats.get("turn_start", 0) >= cfg.node_turn_steps
            and len(fsm.frontier) > 1
        ):
            # node_turn_steps: the node has held the budget long enough; another one works
            self._event(
                k,
                "deferred",
                node=node,
                positives=positives,
                candidates=len(cand),
                conditioned=fsm.conditioned_count,
            )
            self._carried[k][node] = dict(stats)
            fsm.defer(self.rng)
            self._new_working_node(k)

    def _decide(
        self,
        k: int,
        node: str,
        cand: list[int],
        pos_all: list[Trajectory],
        depth: int,
        start: np.ndarray | None,
        known: list[int] | None,
    ) -> NextDecision:
        """``importance.next_states`` over the working node's candidates ``cand`` (numbers of
        its pending candidates) and its positives ``pos_all``; ``decision.next`` indexes
        ``cand``."""
        icfg = self.config.importance
        pending = self._pending[k]
        cand_emb = self.representation.embed(np.stack([pending[j].obs for j in cand]))
        cuts = [
            self.representation.embed_unique(t.obs[t.cond_index :])
            for t in choose(pos_all, 4 * icfg.max_trajectories, self.rng)
        ]
        longer = [w - depth - 1 for w in self.word_lengths[k] if w > depth + 1]
        return next_states(
            cand_emb,
            cuts,
            self.config.similarity,
            icfg,
            completing_allowed=(depth + 1) in self.word_lengths[k],
            continuing_allowed=bool(longer),
            cover_size=self.branching[k].get(depth, 1),
            start=start,
            rest=min(longer, default=1),
            branchings=[n for n, _ in self.shapes[k].get(depth, [])],
            known=len(known or []),
        )

    def _borrowed(self, k: int, node: str, buffer: TrajectoryBuffer) -> list[Trajectory]:
        """Trajectories of task ``k`` stored in ``buffer`` (``B_P`` or ``B_N``) but not collected
        for ``node`` that pass its path's important states in order, as trajectories cut where
        they reach the node's state (``LearnerConfig.borrow_negatives`` and
        ``borrow_positives``); the latest ``4 x importance.max_trajectories`` such trajectories
        are looked at. At ``v0`` (no path) every such trajectory qualifies."""
        fsm = self.rebuilt[k]
        limit = 4 * self.config.importance.max_trajectories
        others = [t for t in buffer.select(task=k) if not (t.node == node and t.conditioned)][
            -limit:
        ]
        if not others:
            return []
        path = fsm.path_states(node) if node != "v0" else []
        if not path:
            return [dataclasses.replace(t, cond_index=0) for t in others]
        lengths = np.array([len(t.obs) for t in others])
        z = self.representation.embed_unique(np.concatenate([t.obs for t in others]))
        hits = z @ self._si_emb[path].T >= self.config.similarity  # [sum T, len(path)]
        out = []
        start = 0
        for t, n in zip(others, lengths, strict=True):
            h = hits[start : start + n]
            start += n
            at = -1
            for j in range(len(path)):
                later = np.flatnonzero(h[at + 1 :, j])
                if not later.size:
                    at = None
                    break
                at = at + 1 + int(later[0])
            if at is not None:
                out.append(dataclasses.replace(t, cond_index=at))
        return out

    def _new_working_node(self, k: int) -> None:
        fsm = self.rebuilt[k]
        if fsm.working_node is None and self.config.reopen_incomplete:
            nodes = fsm.incomplete_nodes(self.shapes[k])
            if nodes:
                fsm.reopen(nodes, self.rng)
                self._event(k, "reopened", nodes=nodes)
                if self.config.reopen_reset_policy and self.explorers:
                    self.explorers[k].reset()
        node = self.rebuilt[k].working_node
        fresh = {"arrivals": 0, "leaf_hits": 0, "positives": 0}
        self._node_stats[k] = self._carried[k].pop(node, fresh) if node is not None else fresh
        if self.config.node_turn_steps:
            self._node_stats[k]["turn_start"] = self.env_steps
        self._pending[k] = []
        if self.config.importance.reset_per_node:
            self.importance[k].reset()
        if self.rebuilt[k].working_node is not None:
            self._event(k, "working_node", node=self.rebuilt[k].working_node)

    def _event(self, k: int, kind: str, **data: Any) -> None:
        self.log.append(
            {"event": kind, "task": k, "env_steps": self.env_steps, "episodes": self.episodes}
            | {key: _jsonable(v) for key, v in data.items()}
        )

    def _table(
        self, trajs: list[Trajectory]
    ) -> tuple[np.ndarray, list[tuple[int, int]], list[np.ndarray]]:
        """Distinct states of the cut trajectories (from ``cond_index`` on): embeddings [U, d],
        the source ``(trajectory number, index in its obs)`` of each, and per trajectory its
        row ids (in time order)."""
        cuts = [t.obs[t.cond_index :] for t in trajs]
        lengths = np.array([len(c) for c in cuts])
        allobs = np.concatenate(cuts)
        first, inverse = unique_rows(allobs)
        table = self.representation.embed(allobs[first])
        offsets = np.concatenate([[0], np.cumsum(lengths)])
        owner = np.searchsorted(offsets, first, side="right") - 1
        src = [(int(o), int(f - offsets[o])) for o, f in zip(owner, first, strict=True)]
        ids = [inverse[offsets[j] : offsets[j + 1]] for j in range(len(cuts))]
        self._table_trajs = trajs
        return table, src, ids

    def _add_pending(
        self,
        k: int,
        node: str,
        table: np.ndarray,
        src: list[tuple[int, int]],
        row: int,
        held: list[np.ndarray],
    ) -> int:
        """Index of a candidate among the working node's pending candidates (added if new).

        ``held[0]``: the embeddings of the pending candidates (rows in their order); a new
        candidate's row of ``table`` is appended to it.

        Decision: candidates join ``S_I`` only when the node is expanded and they are chosen
        as its next states (``_commit``), so spurious early candidates never take an FF head.
        """
        pending = self._pending[k]
        z = table[row]
        if pending:
            sims = held[0] @ z
            best = int(np.argmax(sims))
            if sims[best] >= self.config.similarity:
                return best
        held[0] = np.concatenate([held[0], z[None].astype(np.float32)])
        j, local = src[row]
        traj = self._table_trajs[j]
        t = traj.cond_index + local
        pending.append(
            ImportantState(
                index=-1,
                obs=traj.obs[t].copy(),
                episode_id=traj.episode_id,
                t=int(t),
                task=k,
                node=node,
                env_steps=self.env_steps,
            )
        )
        return len(pending) - 1

    def _commit(self, k: int, cand: ImportantState) -> int | None:
        """``S_I`` index of a chosen next state: an existing similar one, or a new entry."""
        z = self.representation.embed(cand.obs[None])[0]
        if len(self._si_emb):
            sims = self._si_emb @ z
            best = int(np.argmax(sims))
            if sims[best] >= self.config.similarity:
                return best
        if len(self.S_I) >= self.n_heads:
            self._event(k, "S_I_full", node=cand.node)
            return None
        entry = dataclasses.replace(cand, index=len(self.S_I), env_steps=self.env_steps)
        self.S_I.append(entry)
        self._si_emb = np.concatenate([self._si_emb, z[None].astype(np.float32)])
        if self.observer is not None:
            self.observer.on_important_state(entry.index, entry.episode_id, entry.t, k)
        return entry.index

    def _ff_step(self, trajs: list[Trajectory]) -> None:
        cfg = self.config
        obs, act, nxt = sample_transitions(trajs, cfg.ff.batch_size, self.rng)
        both = self.representation.embed_cached(np.concatenate([obs, nxt]))
        sims = both @ self._si_emb.T >= cfg.similarity
        bits = np.zeros((len(both), self.n_heads), dtype=bool)
        bits[:, : sims.shape[1]] = sims
        n = len(obs)
        out = self.ff.update(
            obs,
            act,
            nxt,
            bits[:n],
            np.zeros(n, dtype=bool),
            len(self.S_I),
            next_reached=bits[n:],
        )
        self._losses.update(out)

    # -- checkpoints -----------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything of the learner but the episodes in progress; tensors and JSON-able values
        only, loadable with ``torch.load(..., weights_only=True)``."""
        meta = {
            "config": self.config.to_dict(),
            "tasks": list(self.tasks),
            "seed": self.seed,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "rounds": self.rounds,
            "next_episode_id": self._next_episode_id,
            "since_round": self._since_round,
            "since_metrics": self._since_metrics,
            "recent": [list(map(bool, d)) for d in self._recent],
            "node_stats": [dict(s) for s in self._node_stats],
            "carried": [{n: dict(s) for n, s in c.items()} for c in self._carried],
            "pending": [
                [{k: v for k, v in dataclasses.asdict(c).items() if k != "obs"} for c in p]
                for p in self._pending
            ],
            "losses": dict(self._losses),
            "rebuilt": [r.to_json() for r in self.rebuilt],
            "important_states": [
                {k: v for k, v in dataclasses.asdict(s).items() if k != "obs"} for s in self.S_I
            ],
            "rng": self.rng.bit_generator.state,
            "ff_finished": self._ff_finished,
            "kept_proven": _states_meta(self.kept),
            "next_keep": self._next_keep,
            "agreed": _states_meta(self.agreed),
            "agreed_at": self._agreed_at,
            "next_agree": self._next_agree,
            "agree_heads": [[symbol, len(obs)] for symbol, obs in self._agree_heads.items()],
            "restarts": self.restarts,
            "wall_seconds": self._wall,
            "log": list(self.log),
        }
        return {
            "meta": meta,
            "si_obs": self._obs_tensor([s.obs for s in self.S_I]),
            "kept_obs": self._obs_tensor([p.obs for p in self.kept]),
            "agreed_obs": self._obs_tensor([p.obs for p in self.agreed]),
            "agree_heads_obs": self._obs_tensor(
                [o for obs in self._agree_heads.values() for o in obs]
            ),
            "pending_obs": [self._obs_tensor([c.obs for c in p]) for p in self._pending],
            "representation": self.representation.state_dict(),
            "ff": self.ff.state_dict(),
            "importance": [imp.state_dict() for imp in self.importance],
            "explorers": [p.state_dict(include_rollout=False) for p in self.explorers],
            # one row (key, action, S_I index) per landing: a bit set may outgrow int64
            "landings": torch.tensor(
                [
                    [key, a, j]
                    for (key, a), bits in self._landings.items()
                    for j in range(bits.bit_length())
                    if bits >> j & 1
                ],
                dtype=torch.int64,
            ).reshape(-1, 3),
            "positive": tensor_tree(self.positive.state_dict()),
            "negative": tensor_tree(self.negative.state_dict()),
            "reserve": tensor_tree(self.reserve.state_dict()),
            # the visited slots and their counts, per task (ppo.novelty_bonus)
            "visits": [
                torch.from_numpy(np.stack([np.flatnonzero(v), v[v > 0]]).astype(np.int64))
                for v in self._visits
            ],
            "torch_rng": torch.get_rng_state(),
        }

    def _obs_tensor(self, obs: list[np.ndarray]) -> torch.Tensor:
        """uint8 [N, H, W, C]: observations stacked for a checkpoint (N may be 0)."""
        if not obs:
            return torch.zeros((0, *self.obs_shape), dtype=torch.uint8)
        return torch.from_numpy(np.stack(obs))

    def _states_from(self, meta: list[dict[str, Any]], obs: torch.Tensor | None) -> list[Any]:
        """Proven or agreement states from ``_states_meta`` and ``_obs_tensor`` (embeddings are
        made again when they are read, with the ``f_theta`` of then)."""
        from gstlo_cli.learn.proven import ProvenState

        return [
            ProvenState(
                kind=d["kind"],
                obs=obs.numpy()[i].copy(),
                embedding=np.zeros(self.representation.dim, dtype=np.float32),
                episode_id=int(d["episode_id"]),
                t=int(d["t"]),
                tasks=tuple(d["tasks"]),
                successes=int(d["successes"]),
                may_be=frozenset(d["may_be"]),
            )
            for i, d in enumerate(meta)
        ]

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict``; the next ``run`` starts fresh episodes (module docstring)."""
        meta = state["meta"]
        if list(meta["tasks"]) != list(self.tasks):
            raise ValueError(
                f"Grounder.load_state_dict: checkpoint tasks {meta['tasks']} differ from "
                f"{self.tasks}"
            )
        self.env_steps = int(meta["env_steps"])
        self.episodes = int(meta["episodes"])
        self.rounds = int(meta["rounds"])
        self._next_episode_id = int(meta["next_episode_id"])
        self._since_round = int(meta["since_round"])
        self._since_metrics = int(meta["since_metrics"])
        self._recent = [deque(d, maxlen=100) for d in meta["recent"]]
        self._node_stats = [dict(s) for s in meta["node_stats"]]
        # checkpoints written before node_turn_steps have no carried stats
        self._carried = [
            {n: dict(s) for n, s in c.items()} for c in meta.get("carried", [{}] * len(self.tasks))
        ]
        self._pending = [
            [ImportantState(obs=o.numpy()[i].copy(), **d) for i, d in enumerate(p)]
            for p, o in zip(meta["pending"], state["pending_obs"], strict=True)
        ]
        self._losses = dict(meta["losses"])
        self.rebuilt = [RebuiltFSM.from_json(r) for r in meta["rebuilt"]]
        si_obs = state["si_obs"].numpy()
        self.S_I = [
            ImportantState(obs=si_obs[i].copy(), **d)
            for i, d in enumerate(meta["important_states"])
        ]
        self.rng.bit_generator.state = meta["rng"]
        self._ff_finished = bool(meta.get("ff_finished", False))
        # checkpoints written before 2026-12-18 keep no proven states
        self.kept = self._states_from(meta.get("kept_proven", []), state.get("kept_obs"))
        self._next_keep = int(
            meta.get("next_keep", _next_cadence(self.env_steps, self.config.keep_proven_every))
        )
        # checkpoints written before 2026-12-22 hold no agreement search
        self.agreed = self._states_from(meta.get("agreed", []), state.get("agreed_obs"))
        self._agreed_at = int(meta.get("agreed_at", -1))
        # checkpoints written before the warm start hold no map
        heads_obs = state.get("agree_heads_obs")
        counts = [(symbol, int(n)) for symbol, n in meta.get("agree_heads", [])]
        bounds = np.cumsum([0, *(n for _, n in counts)])
        self._agree_heads = {
            symbol: heads_obs.numpy()[bounds[i] : bounds[i + 1]].copy()
            for i, (symbol, _) in enumerate(counts)
        }
        self._next_agree = int(
            meta.get("next_agree", _next_cadence(self.env_steps, self.config.agreement_every))
        )
        self.restarts = int(meta.get("restarts", 0))
        self._wall = float(meta["wall_seconds"])
        self.log = list(meta["log"])
        self.representation.load_state_dict(state["representation"])
        self.ff.load_state_dict(state["ff"])
        for imp, s in zip(self.importance, state["importance"], strict=True):
            imp.load_state_dict(s)
        for p, s in zip(self.explorers, state["explorers"], strict=True):
            p.load_state_dict(s)
        self._landings = {}
        for key, a, j in state["landings"].tolist() if "landings" in state else []:
            pair = (int(key), int(a))
            self._landings[pair] = self._landings.get(pair, 0) | 1 << int(j)
        self.positive.load_state_dict(array_tree(state["positive"]))
        self.negative.load_state_dict(array_tree(state["negative"]))
        # checkpoints written before 2026-12-23 keep no reserve
        if "reserve" in state:
            self.reserve.load_state_dict(array_tree(state["reserve"]))
        # checkpoints written before 2026-12-24 (fourteenth session) hold no visit counts
        saved = state.get("visits", [])
        for k, v in enumerate(self._visits):
            v[:] = 0
            if k < len(saved) and saved[k].numel():
                slots, counts = saved[k].numpy()
                v[slots] = counts
        torch.set_rng_state(state["torch_rng"])
        self._si_emb = np.zeros((0, self.representation.dim), dtype=np.float32)
        self._refresh_si()
        self._runs = None


# -- helpers --------------------------------------------------------------------------------

MAX_LANDINGS = 1_000_000
"""Most (observation, action) pairs ``Grounder`` remembers for ``ff.avoid_completing``."""


def obs_keys(obs: np.ndarray) -> np.ndarray:
    """int64 [B]: an 8-byte BLAKE2b digest of each observation, the same in every process
    (Python's ``hash`` of bytes is salted per process, and checkpoints keep these keys)."""
    return np.array(
        [
            int.from_bytes(
                hashlib.blake2b(o.tobytes(), digest_size=8).digest(), "little", signed=True
            )
            for o in np.asarray(obs)
        ],
        dtype=np.int64,
    )


def branching_by_depth(words: Any) -> dict[int, int]:
    """Depth -> the most distinct next symbols any prefix of that length has among ``words``
    (the task language): ``next_states`` tries covers that large at a node of that depth (and
    never smaller than ``importance.MIN_COVER_SIZE``)."""
    return _most_next_by_depth(prefix_shape(words))


def _most_next_by_depth(shape: dict[int, list[tuple[int, bool]]]) -> dict[int, int]:
    """``branching_by_depth`` of a language given by its ``prefix_shape``."""
    out: dict[int, int] = {}
    for depth, prefixes in shape.items():
        most = max(n for n, _ in prefixes)
        if most:
            out[depth] = most
    return out


def success_bits(rewards: Any, infos: dict, ended: np.ndarray) -> np.ndarray:
    """The success bit of each env's step: reward > 0, ``info["success"]``, or (gymnasium's
    SyncVectorEnv, where the step info of an ended episode moves) ``final_info["success"]``."""
    bits = np.asarray(rewards, dtype=np.float64) > 0
    if "success" in infos:
        s = np.asarray(infos["success"], dtype=bool)
        mask = np.asarray(infos.get("_success", np.ones_like(s)), dtype=bool)
        bits |= s & mask
    fi = infos.get("final_info")
    if isinstance(fi, dict) and "success" in fi:
        s = np.asarray(fi["success"], dtype=bool)
        mask = np.asarray(fi.get("_success", np.ones_like(s)), dtype=bool)
        bits |= s & mask & ended
    return bits


def final_obs(infos: dict, ended: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """The last observation of each ended episode (``info["final_obs"]``), [n_ended, H, W, C]."""
    if "final_obs" not in infos:
        raise ValueError(
            "Grounder: the vector environment must use autoreset mode SAME_STEP and report the "
            "ending observation in info['final_obs']"
        )
    fo = infos["final_obs"]
    idx = np.flatnonzero(ended)
    if isinstance(fo, np.ndarray) and fo.dtype != object:
        return fo[idx]
    return np.stack([np.asarray(fo[i], dtype=np.uint8) for i in idx])


def tensor_tree(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, dict):
        return {k: tensor_tree(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [tensor_tree(v) for v in obj]
    return obj


def array_tree(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.numpy()
    if isinstance(obj, dict):
        return {k: array_tree(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [array_tree(v) for v in obj]
    return obj


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    return v


def _states_meta(states: list[Any]) -> list[dict[str, Any]]:
    """The JSON-able part of proven or agreement states, for a checkpoint."""
    return [
        {
            "kind": p.kind,
            "episode_id": p.episode_id,
            "t": p.t,
            "tasks": list(p.tasks),
            "successes": p.successes,
            "may_be": sorted(p.may_be),
        }
        for p in states
    ]


def _next_cadence(steps: int, every: int) -> int:
    """The first multiple of ``every`` after ``steps`` (0 when ``every`` is 0: off)."""
    return (steps // every + 1) * every if every else 0
