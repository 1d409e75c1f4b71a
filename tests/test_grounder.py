"""The loop of Algorithm 1 on a tiny Letter-World-like vector environment written here.

The environment is a small torus grid seen egocentrically (the view rolls so the agent is at the
centre), letters at fixed cells, a task monitor from ``gstlo_cli.tl`` and the vector-env
conventions of the team contract (autoreset SAME_STEP, ``info["final_obs"]``, ``labels``,
``agent_pos``, ``success``). It stands in for ``gstlo_cli.envs`` so these tests do not depend
on another part being finished.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.vector import VectorEnv, VectorWrapper

from gstlo_cli.learn.config import LearnerConfig
from gstlo_cli.learn.grounder import Grounder, Observer, _TaskRun, obs_keys
from gstlo_cli.learn.rebuild import VT
from gstlo_cli.tl import BatchMonitor, compile_fsm

MOVES = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]])
COLORS = {"a": (255, 0, 0), "b": (0, 255, 0), "c": (0, 0, 255), "d": (255, 255, 0)}


class TinyLetterVec(VectorEnv):
    """``num_envs`` copies of a ``size`` x ``size`` torus with letters at fixed cells."""

    def __init__(
        self,
        num_envs: int,
        task: str,
        letters: dict[str, tuple[int, int]],
        size: int = 5,
        max_steps: int = 40,
    ) -> None:
        self.num_envs = num_envs
        self.size = size
        self.max_steps = max_steps
        self.symbols = tuple(sorted(letters))
        self.letter_at = np.full((size, size), -1, dtype=np.int64)
        base = np.full((size, size, 3), 40, dtype=np.uint8)
        for j, s in enumerate(self.symbols):
            r, c = letters[s]
            self.letter_at[r, c] = j
            base[r, c] = COLORS[s]
        self.base = base
        self.free = np.argwhere(self.letter_at < 0)
        self.single_observation_space = spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.single_action_space = spaces.Discrete(4)
        self.observation_space = spaces.Box(0, 255, (num_envs, size, size, 3), np.uint8)
        self.action_space = spaces.MultiDiscrete([4] * num_envs)
        self.monitor = BatchMonitor(compile_fsm(task), num_envs, symbols=self.symbols)
        self.pos = np.zeros((num_envs, 2), dtype=np.int64)
        self.t = np.zeros(num_envs, dtype=np.int64)
        self.rng = np.random.default_rng(0)

    def _obs(self) -> np.ndarray:
        c = self.size // 2
        rows = (np.arange(self.size)[None, :] - c + self.pos[:, :1]) % self.size  # [B, S]
        cols = (np.arange(self.size)[None, :] - c + self.pos[:, 1:]) % self.size
        return self.base[rows[:, :, None], cols[:, None, :]]

    def _labels(self) -> np.ndarray:
        at = self.letter_at[self.pos[:, 0], self.pos[:, 1]]
        return at[:, None] == np.arange(len(self.symbols))[None, :]

    def _restart(self, mask: np.ndarray) -> None:
        pick = self.rng.integers(0, len(self.free), size=self.num_envs)
        self.pos[mask] = self.free[pick[mask]]
        self.t[mask] = 0
        self.monitor.reset(self._labels(), mask)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._restart(np.ones(self.num_envs, dtype=bool))
        return self._obs(), {"labels": self._labels(), "agent_pos": self.pos.copy()}

    def step(self, actions):
        self.pos = (self.pos + MOVES[np.asarray(actions)]) % self.size
        self.t += 1
        labels = self._labels()
        success = self.monitor.step(labels)
        trunc = (self.t >= self.max_steps) & ~success
        ended = success | trunc
        info = {"labels": labels, "agent_pos": self.pos.copy(), "success": success}
        if ended.any():
            info["final_obs"] = self._obs()
            info["_final_obs"] = ended
            self._restart(ended)
            info["labels"] = np.where(ended[:, None], self._labels(), labels)
        reward = np.where(success, 10.0, 0.0)
        return self._obs(), reward, success, trunc, info


class ScrambleLabels(VectorWrapper):
    """Replaces ``labels`` and ``agent_pos`` by nonsense after the success bit is computed."""

    def __init__(self, env: VectorEnv) -> None:
        super().__init__(env)
        self.noise = np.random.default_rng(12345)

    def _scramble(self, info: dict) -> dict:
        info = dict(info)
        info["labels"] = self.noise.random(np.shape(info["labels"])) < 0.5
        info["agent_pos"] = self.noise.integers(-99, 99, size=np.shape(info["agent_pos"]))
        return info

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, self._scramble(info)

    def step(self, actions):
        obs, r, te, tr, info = self.env.step(actions)
        return obs, r, te, tr, self._scramble(info)


class Recorder(Observer):
    """Keeps the true position of every state the grounder reports (the evaluator's table)."""

    def __init__(self) -> None:
        self.where: dict[tuple[int, int], tuple[int, int]] = {}
        self.found: list[tuple[int, int, int]] = []

    def on_reset(self, task, episode_ids, infos):
        for e, p in zip(episode_ids, infos["agent_pos"], strict=True):
            self.where[(int(e), 0)] = (int(p[0]), int(p[1]))

    def on_step(self, task, episode_ids, steps, ended, new_episode_ids, infos):
        # The tiny env reports the position reached before any reset in agent_pos only for
        # envs that did not end; ended envs' final positions are recovered from final_obs by
        # the evaluator in real use. Here we record the non-ended ones.
        for e, t, end, p in zip(episode_ids, steps, ended, infos["agent_pos"], strict=True):
            if not end:
                self.where[(int(e), int(t))] = (int(p[0]), int(p[1]))

    def on_important_state(self, index, episode_id, t, task):
        self.found.append((index, episode_id, t))


LETTERS = {"a": (0, 0), "b": (2, 3)}


def small_config(**overrides) -> LearnerConfig:
    cfg = LearnerConfig(
        exploration="random",
        rounds_without_discovery=20,
        min_positive_per_node=8,
        metrics_every=500,
        stage_step_limit=20,
    )
    cfg.representation.warmup_steps = 60
    cfg.representation.batch_size = 64
    cfg.importance.max_trajectories = 32
    # Tiny maps: 50 steps of eq. 5 per period (the default before 2026-12-17) are plenty, and
    # the default 400 doubled the label-blindness runs (13.5 s against 6.8 s each, measured).
    # It also keeps v0 reopened for the whole run of the reopened-node test (with 400 it is
    # expanded at 1,608 steps there, and the phase that test checks ends).
    cfg.importance.steps_per_round = 50
    cfg.ff.updates_per_round = 5
    cfg.ff.batch_size = 64
    for k, v in overrides.items():
        setattr(cfg, k, v)
    return cfg


def make_grounder(task="a;b", seed=0, scramble=False, observer=None, **cfg) -> Grounder:
    env = TinyLetterVec(8, task, LETTERS)
    if scramble:
        env = ScrambleLabels(env)
    return Grounder(env, [task], small_config(**cfg), seed=seed, observer=observer)


def cell_views(env, *cells) -> np.ndarray:
    """Observations of environment 0 of ``env`` with the agent on each of ``cells`` in turn."""
    out = []
    for cell in cells:
        env.pos[0] = cell
        out.append(env._obs()[0])
    return np.stack(out)


def small_ppo(cfg: LearnerConfig) -> LearnerConfig:
    cfg.exploration = "ppo"
    cfg.ppo.steps_per_update = 256
    cfg.ppo.minibatch_size = 128
    cfg.ppo.seq_len = 16
    cfg.ppo.epochs = 1
    return cfg


@pytest.mark.parametrize("exploration", ["random", "ppo"])
def test_label_blindness_identical_learning(exploration):
    """Scrambling info["labels"] / info["agent_pos"] changes nothing the learner does."""
    torch.set_num_threads(1)
    runs = []
    for scramble in (False, True):
        history = []
        env = TinyLetterVec(8, "a;b", LETTERS)
        if scramble:
            env = ScrambleLabels(env)
        cfg = small_config()
        if exploration == "ppo":
            cfg = small_ppo(cfg)
        g = Grounder(env, ["a;b"], cfg, seed=0)
        g.run(6000, on_metrics=lambda m, h=history: h.append(m))
        runs.append((history, [s.obs.tobytes() for s in g.S_I], g.log, g.losses))
    strip = [[{k: v for k, v in m.items() if k != "wall_seconds"} for m in r[0]] for r in runs]
    assert strip[0] == strip[1]
    assert runs[0][1] == runs[1][1]
    assert runs[0][2] == runs[1][2]
    assert runs[0][3] == runs[1][3]
    assert len(strip[0]) >= 5 and "importance_loss" in runs[0][3]
    if exploration == "ppo":
        assert len(runs[0][3]) > 8  # PPO's losses are among them
    # Something must have been discovered for the comparison to mean anything.
    assert any(e["event"] == "discovered" for e in runs[0][2])


def test_grounds_a_then_b_on_tiny_world():
    torch.set_num_threads(1)
    rec = Recorder()
    g = make_grounder(observer=rec)
    g.run(60_000)
    assert g.done, g.log
    fsm = g.rebuilt_fsms[0]
    # v0 -> n(a) -> n(b) -> vT: a chain of two important states.
    path = [n for n in fsm.successors("v0")]
    assert len(path) == 1
    first = path[0]
    (second,) = [n for n in fsm.successors(first)]
    assert "vT" in fsm.successors(second)
    truth = {}
    for s in g.S_I:
        center = s.obs[2, 2]
        truth[s.index] = next((k for k, c in COLORS.items() if tuple(center) == c), None)
    assert truth[fsm.nodes[first]["state"]] == "a"
    assert truth[fsm.nodes[second]["state"]] == "b"
    assert len(rec.found) == len(g.S_I)


def checkpoint_and_resume(make, path, at: int, until: int) -> tuple[Grounder, Grounder]:
    """Run ``make()`` to ``at`` steps, checkpoint it (weights only) and run it on to ``until``;
    load a fresh ``make()`` from the checkpoint and run it to ``until``. Asserts that both logged
    and lost the same; returns (uninterrupted, resumed)."""
    torch.set_num_threads(1)
    g = make()
    g.run(at)
    g.restart_episodes()
    torch.save(g.state_dict(), path)
    g.run(until)
    h = make()
    h.load_state_dict(torch.load(path, weights_only=True))
    h.run(until)
    assert h.log == g.log
    assert h.losses == g.losses
    return g, h


def resumed_equals_uninterrupted(path, at: int, until: int, **kw) -> Grounder:
    """Run a grounder to ``at`` steps, checkpoint it (weights only) and run on to ``until``; a
    fresh grounder loaded from the checkpoint and run to ``until`` must have learned the same.
    Returns the uninterrupted one."""
    g, h = checkpoint_and_resume(lambda: make_grounder(**kw), path, at, until)
    assert h.env_steps == g.env_steps
    assert [s.obs.tobytes() for s in h.S_I] == [s.obs.tobytes() for s in g.S_I]
    assert [(p.obs.tobytes(), p.episode_id, p.may_be) for p in h.kept] == [
        (p.obs.tobytes(), p.episode_id, p.may_be) for p in g.kept
    ]
    return g


def test_checkpoint_round_trip_weights_only(tmp_path):
    resumed_equals_uninterrupted(tmp_path / "ck.pt", 3000, 5000)


def test_kept_proven_states_outlive_their_successes_and_resume_as_the_run_goes(tmp_path):
    """``keep_proven_every``: proven states are kept on the learner's own cadence, saved in
    checkpoints, and still there when every success that showed them has left ``B_P``."""
    from gstlo_cli.learn.buffers import TrajectoryBuffer

    g = resumed_equals_uninterrupted(tmp_path / "ck.pt", 1500, 3000, keep_proven_every=500)
    assert g.kept and {p.kind for p in g.kept} <= {"end", "necessary", "before_end"}
    assert all(p.may_be for p in g.kept)
    kept_events = [e for e in g.log if e["event"] == "kept_proven"]
    assert len(kept_events) == len(g.kept)
    assert make_grounder().kept == [] and make_grounder().config.keep_proven_every == 20_000
    g.positive = TrajectoryBuffer(1)  # every stored success gone
    assert g._proven_now() == []
    sim = g.config.similarity
    z = g.representation.embed(np.stack([p.obs for p in g.kept]))
    outside = {
        p.obs.tobytes()
        for p, e in zip(g.kept, z, strict=True)
        if not (len(g._si_emb) and float(np.max(g._si_emb @ e)) >= sim)
    }
    left = {p.obs.tobytes() for p in g.proven_states()}
    assert left and left <= outside  # what S_I does not hold yet is still there
    # kept states count only while their rule is on (a config changed before a resume)
    g.config = dataclasses.replace(g.config, end_states=False)
    assert not [p for p in g.proven_states() if p.kind == "end"]
    off = make_grounder(keep_proven_every=0)
    off.run(1500)
    assert off.kept == [] and not [e for e in off.log if e["event"] == "kept_proven"]


def test_bad_input_messages():
    env = TinyLetterVec(2, "a;b", LETTERS)
    with pytest.raises(ValueError, match="one vector environment per task"):
        Grounder(env, ["a;b", "b;a"], small_config())


def test_config_round_trip_and_errors(tmp_path):
    from gstlo_cli.learn.config import ConfigError

    cfg = small_ppo(small_config())
    cfg.representation.dim = None
    assert LearnerConfig.from_toml(cfg.to_toml()) == cfg
    assert LearnerConfig.from_json(cfg.to_json()) == cfg
    path = tmp_path / "c.toml"
    path.write_text("train_every = 3\n[importance]\nl1_penalty = 0.0\n")
    loaded = LearnerConfig.load(path)
    assert loaded.train_every == 3 and loaded.importance.l1_penalty == 0.0
    with pytest.raises(ConfigError, match="importance.kappa"):
        LearnerConfig.from_dict({"importance": {"kappa": 2.0}})
    with pytest.raises(ConfigError, match="'importance.kapa'.*unknown key"):
        LearnerConfig.from_dict({"importance": {"kapa": 0.5}})
    with pytest.raises(ConfigError, match="'exploration'"):
        LearnerConfig.from_dict({"exploration": "greedy"})
    with pytest.raises(ConfigError, match="'fully_discovered'.*'candidates', 'next_states'"):
        LearnerConfig.from_dict({"fully_discovered": "choice"})
    with pytest.raises(ConfigError, match="'node_turn_steps'.*>= 0"):
        LearnerConfig.from_dict({"node_turn_steps": -1})
    with pytest.raises(ConfigError, match="'train_every'.*integer"):
        LearnerConfig.from_dict({"train_every": "5"})
    with pytest.raises(ConfigError, match="'ppo.novelty_bonus'.*>= 0"):
        LearnerConfig.from_dict({"ppo": {"novelty_bonus": -0.1}})
    assert LearnerConfig.from_dict({"ppo": {"novelty_bonus": 0.05}}).ppo.novelty_bonus == 0.05
    with pytest.raises(ConfigError, match="'ppo.sil_coef'.*>= 0"):
        LearnerConfig.from_dict({"ppo": {"sil_coef": -1.0}})
    with pytest.raises(ConfigError, match="'ppo.sil_episodes'.*>= 1"):
        LearnerConfig.from_dict({"ppo": {"sil_coef": 0.5, "sil_episodes": 0}})
    assert LearnerConfig.from_dict({"ppo": {"sil_coef": 0.5}}).ppo.sil_coef == 0.5


def test_buffers_are_bounded_by_memory_as_well_as_states(tmp_path):
    """``buffer_capacity_mib`` caps B_P and B_N by the bytes of their observations, and the
    limit survives a checkpoint; None and bad values are read from a config file."""
    g = make_grounder(buffer_capacity_mib=None)
    assert g.positive.capacity_states == g.config.buffer_capacity_states
    mib = 0.01
    g = make_grounder(buffer_capacity_mib=mib)
    per_obs = int(np.prod(g.obs_shape))
    expected = int(mib * 2**20) // per_obs
    assert expected < g.config.buffer_capacity_states
    assert g.positive.capacity_states == g.negative.capacity_states == expected
    g.run(600)
    held = g.negative.n_states
    assert len(g.negative) >= 1 and (held <= expected or len(g.negative) == 1)
    h = make_grounder(buffer_capacity_mib=mib)
    h.load_state_dict(g.state_dict())
    assert h.negative.capacity_states == expected
    path = tmp_path / "c.toml"
    path.write_text('buffer_capacity_mib = "none"\n')
    assert LearnerConfig.load(path).buffer_capacity_mib is None
    path.write_text("buffer_capacity_mib = 512\n")
    assert LearnerConfig.load(path).buffer_capacity_mib == 512
    from gstlo_cli.learn.config import ConfigError

    with pytest.raises(ConfigError, match="buffer_capacity_mib"):
        LearnerConfig.from_dict({"buffer_capacity_mib": 0.0})


def test_guidance_avoids_the_states_that_complete_the_task():
    """``ff.avoid_completing``: an action seen to step onto a state of a node joined to vT is
    forbidden while guiding to another state, but not when that state is the target or was
    passed on the path; the remembered landings survive a checkpoint."""
    g = make_grounder()
    fsm = g.rebuilt[0]
    n_a, n_b = fsm.expand([0, 1], g.rng)
    fsm.graph.add_edge(n_b, VT)  # state 1 completes the task
    run = _TaskRun(3, g.obs_shape, 8, 2)
    run.path[0, :1] = [0]  # guiding to state 0
    run.path[1, :1] = [1]  # guiding to state 1 itself
    run.path[2, :2] = [1, 0]  # state 1 passed, now guiding to 0
    run.stage[2] = 1
    obs = np.stack([np.full(g.obs_shape, v, dtype=np.uint8) for v in (0, 1, 2)])
    keys = obs_keys(obs)
    assert len(set(keys.tolist())) == 3
    np.testing.assert_array_equal(obs_keys(obs.copy()), keys)  # by content, every time
    g._landings = {(int(k), 2): 1 << 1 for k in keys} | {(int(keys[0]), 3): 1 << 0}
    g._landings[(7, 1)] = 1 << 70 | 1 << 2  # a bit set larger than int64 survives the checkpoint
    out = g._forbidden(0, run, np.arange(3), keys)
    want = np.zeros((3, g.n_actions), dtype=bool)
    want[0, 2] = True  # onto the completing state 1 while heading for 0; 3 lands on 0 (fine)
    np.testing.assert_array_equal(out, want)
    fsm.graph.remove_edge(n_b, VT)
    assert not g._forbidden(0, run, np.arange(3), keys).any()  # nothing completes the task
    h = make_grounder()
    h.load_state_dict(g.state_dict())
    assert h._landings == g._landings


def test_borrowed_negatives_pass_the_path_in_order():
    """Failures stored for other nodes that pass the working node's path in order are cut
    where they reach its state; the node's own conditioned failures are not borrowed again."""
    from gstlo_cli.learn.buffers import Trajectory
    from gstlo_cli.learn.grounder import ImportantState
    from gstlo_cli.learn.representation import RepresentationConfig

    torch.set_num_threads(1)
    g = make_grounder(representation=RepresentationConfig(kind="pixels"), similarity=0.9999)
    env = g.envs[0]

    view = functools.partial(cell_views, env)

    P, Q, x, y, z = (1, 1), (3, 3), (0, 2), (4, 4), (2, 1)
    for i, obs in enumerate(view(P, Q)):
        g.S_I.append(ImportantState(i, obs, 0, 0, 0, "v0", 0))
    g._refresh_si()
    rng = np.random.default_rng(0)
    fsm = g.rebuilt[0]
    fsm.expand([0], rng)  # v0 -> n1 (P), working n1
    fsm.expand([1], rng)  # n1 -> n2 (Q), working n2
    assert fsm.working_node == "n2"

    def traj(cells, node="v0", cond=0):
        obs = view(*cells)
        return Trajectory(obs, np.zeros(len(cells) - 1, np.int64), False, 0, node, cond, 0)

    in_order = traj([x, P, y, Q, z])
    wrong_order = traj([x, Q, y, P, z])
    neither = traj([x, y, z])
    own = traj([P, Q, x], node="n2", cond=1)
    failed_guidance = traj([y, P, Q, x], node="n2", cond=-1)  # guidance failed, passed anyway
    for t in (in_order, wrong_order, neither, own, failed_guidance):
        g.negative.add(t)
    got = g._borrowed(0, "n2", g.negative)
    assert [(t.obs.tobytes(), t.cond_index) for t in got] == [
        (in_order.obs.tobytes(), 3),
        (failed_guidance.obs.tobytes(), 2),
    ]
    # at v0 every failure not collected for v0 itself qualifies, cut at its start
    at_v0 = g._borrowed(0, "v0", g.negative)
    assert [t.cond_index for t in at_v0] == [0, 0]
    assert {t.node for t in at_v0} == {"n2"}


def test_borrowed_positives_train_l_omega_at_the_working_node():
    """``borrow_positives``: successes stored for other nodes that pass the working node's path
    in order are cut at its state, and L_omega trains on them while the node has no success of
    its own; not when the option is off, nor at a reopened node."""
    from gstlo_cli.learn.buffers import Trajectory
    from gstlo_cli.learn.grounder import ImportantState
    from gstlo_cli.learn.representation import RepresentationConfig

    torch.set_num_threads(1)
    for borrow, reopened in ((True, False), (False, False), (True, True)):
        g = make_grounder(
            representation=RepresentationConfig(kind="pixels"),
            similarity=0.9999,
            borrow_positives=borrow,
        )
        env = g.envs[0]

        view = functools.partial(cell_views, env)

        P, x, y, z = (1, 1), (0, 2), (4, 4), (2, 1)
        g.S_I.append(ImportantState(0, view(P)[0], 0, 0, 0, "v0", 0))
        g._refresh_si()
        fsm = g.rebuilt[0]
        (n1,) = fsm.expand([0], np.random.default_rng(0))  # v0 -> n1 (P), working n1
        if reopened:
            fsm.reopened[n1] = []
        for i in range(6):  # successes found at v0: x, P, then on to y and z
            obs = view(x, P, y, z)
            g.positive.add(Trajectory(obs, np.zeros(3, np.int64), True, 0, "v0", 0, i))
            g.negative.add(Trajectory(view(P, y, x), np.zeros(2, np.int64), False, 0, n1, 0, 9))
        got = g._borrowed(0, n1, g.positive)
        assert [t.cond_index for t in got] == [1] * 6
        g._discover(0)
        trained = "importance_contrast" in g._losses
        assert trained == (borrow and not reopened)


def test_a_reopened_node_rewards_and_keeps_only_successes_that_avoid_its_children():
    """(a;b)|c with a tree that holds only v0 -> c -> vT: v0 is reopened (the task has two next
    symbols there), pi_exp is re-initialised, and from then on a success that steps on c is
    neither rewarded nor a positive of v0; one through a;b is both."""
    from gstlo_cli.learn.grounder import ImportantState
    from gstlo_cli.learn.representation import RepresentationConfig

    torch.set_num_threads(1)
    letters = {"a": (0, 0), "b": (2, 3), "c": (4, 1)}
    task = "(a;b)|c"
    env = TinyLetterVec(8, task, letters)
    cfg = small_ppo(small_config(representation=RepresentationConfig(kind="pixels")))
    cfg.similarity = 0.9999
    g = Grounder(env, [task], cfg, seed=0)
    env.pos[0] = letters["c"]
    g.S_I.append(ImportantState(0, env._obs()[0], 0, 0, 0, "v0", 0))
    g._refresh_si()
    fsm = g.rebuilt[0]
    rng = np.random.default_rng(0)
    fsm.expand([0], rng)
    fsm.close_as_leaf(rng)
    assert fsm.done
    before = [p.detach().clone() for p in g.explorers[0].policy.parameters()]
    g._new_working_node(0)
    assert fsm.working_node == "v0" and fsm.reopened == {"v0": [0]}
    assert g.log[-2]["event"] == "reopened" and g.log[-2]["nodes"] == ["v0"]
    ppo = g.explorers[0]
    assert ppo.n_resets == 1
    assert any(not torch.equal(a, b) for a, b in zip(before, ppo.policy.parameters(), strict=True))
    rewards = []
    record = ppo.record

    def spy(obs, act, rew, *rest):
        rewards.append(rew.copy())
        return record(obs, act, rew, *rest)

    ppo.record = spy
    g.run(3000)
    c_obs = g.S_I[0].obs
    stored = [t for t in list(g.positive) + list(g.negative) if t.node == "v0"]
    on_c = [t for t in stored if t.success and (t.obs == c_obs).all(axis=(1, 2, 3)).any()]
    via_ab = [t for t in stored if t.success and all(t is not u for u in on_c)]
    assert on_c and via_ab
    assert not any(t.novel for t in on_c) and all(t.novel for t in via_ab)
    # rewards: as many rewarded steps as successes that avoided c (episodes still running
    # at the end are not stored yet, so at most one per environment more)
    n_rewarded = int(sum((r > 0).sum() for r in rewards))
    assert len(via_ab) <= n_rewarded <= len(via_ab) + env.num_envs
    assert g._node_stats[0]["positives"] <= len(via_ab)


def test_a_reopened_node_whose_successes_all_need_a_known_child_is_given_up_on_soon():
    """(a;b)|(b;a) with the tree v0 -> a -> b -> vT: v0 is reopened (two next symbols), but
    every success passes a, so none avoids the known child; v0 is closed again after
    max_stale_trajectories conditioned trajectories, keeps its child, and is no dead end."""
    from gstlo_cli.learn.grounder import ImportantState
    from gstlo_cli.learn.representation import RepresentationConfig

    torch.set_num_threads(1)
    task = "(a;b)|(b;a)"
    env = TinyLetterVec(8, task, LETTERS)
    cfg = small_config(representation=RepresentationConfig(kind="pixels"))
    cfg.similarity = 0.9999
    cfg.max_stale_trajectories = 40
    cfg.restart_unmatched = 0  # the closed tree holds a;b only: it would be grown again
    g = Grounder(env, [task], cfg, seed=0)
    for i, cell in enumerate((LETTERS["a"], LETTERS["b"])):
        env.pos[0] = cell
        g.S_I.append(ImportantState(i, env._obs()[0], 0, 0, 0, "v0", 0))
    g._refresh_si()
    fsm = g.rebuilt[0]
    rng = np.random.default_rng(0)
    fsm.expand([0], rng)
    fsm.expand([1], rng)
    fsm.close_as_leaf(rng)
    g._new_working_node(0)
    assert fsm.reopened == {"v0": [0]} and fsm.working_node == "v0"
    g.run(20_000)
    closed = [e for e in g.log if e["event"] == "dead_end" and e["node"] == "v0"]
    assert closed and closed[0]["positives"] == 0
    assert fsm.done and fsm.dead_ends == [] and len(fsm.children("v0")) == 1
    assert g.env_steps < 20_000


def _close_as(g: Grounder, chain: list[int], leaf: bool) -> None:
    """Grow task 0's tree into the chain v0 -> chain[0] -> ... and close it (hand-made)."""
    fsm = g.rebuilt[0]
    for s in chain:
        fsm.expand([s], g.rng)
    if leaf:
        fsm.close_as_leaf(g.rng)
    else:
        fsm.close_dead_end(g.rng)
    assert fsm.done


def test_a_closed_tree_that_fits_no_labeling_is_grown_again():
    g = make_grounder("a;b")
    # a;b closed as v0 -> s0 -> s1 -> vT fits; as v0 -> s0 (a dead end) it holds no word.
    _close_as(g, [0, 1], leaf=True)
    assert not g._restart_if_unmatched() and g.restarts == 0
    g = make_grounder("a;b")
    _close_as(g, [0], leaf=False)
    old_names = set(g.rebuilt[0].graph.nodes)
    assert g._restart_if_unmatched()
    assert g.restarts == 1 and not g.done and g.rebuilt[0].working_node == "v0"
    (event,) = [e for e in g.log if e["event"] == "restarted"]
    assert event["attempt"] == 1 and event["tree"]["dead_ends"] == ["n1"]
    # the next nodes get new names: runs stored for the old ones are not taken for them
    g.rebuilt[0].expand([0], g.rng)
    assert not (set(g.rebuilt[0].graph.nodes) - {"v0", "vT"}) & old_names
    # at most restart_unmatched times, and 0 turns it off
    g = make_grounder("a;b", restart_unmatched=0)
    _close_as(g, [0], leaf=False)
    assert not g._restart_if_unmatched()
    state = make_grounder("a;b").state_dict()
    assert state["meta"]["restarts"] == 0
    # run() goes on with the new tree instead of stopping at the closed one
    torch.set_num_threads(1)
    g = make_grounder("a;b")
    _close_as(g, [0], leaf=False)
    g.run(1500)
    assert g.restarts == 1 and g.env_steps >= 1500


def test_pending_candidates_are_embedded_once_and_stay_aligned():
    """``_add_pending`` checks a new candidate against the pending ones with the embeddings it
    is handed (computed once per period) and appends the new one's row: a state seen again
    gets its old index, and the embeddings stay those of the pending candidates, in order."""
    from gstlo_cli.learn.buffers import Trajectory
    from gstlo_cli.learn.representation import RepresentationConfig

    torch.set_num_threads(1)
    g = make_grounder(representation=RepresentationConfig(kind="pixels"), similarity=0.9999)
    env = g.envs[0]

    view = functools.partial(cell_views, env)

    trajs = [Trajectory(view((0, 1), (1, 1), (2, 2)), np.zeros(2, np.int64), True, 0, "v0", 0, 0)]
    table, src, ids = g._table(trajs)
    rows = list(ids[0])  # the three cells, in time order
    held = [np.zeros((0, table.shape[1]), dtype=np.float32)]
    found = [g._add_pending(0, "v0", table, src, int(r), held) for r in rows + rows[:2]]
    assert found == [0, 1, 2, 0, 1]
    pending = g._pending[0]
    assert len(pending) == 3 and held[0].shape[0] == 3
    again = g.representation.embed(np.stack([p.obs for p in pending]))
    assert np.allclose(held[0], again, atol=1e-5)


@pytest.mark.parametrize("rule", ["candidates", "next_states"])
def test_fully_discovered_by_next_states_ignores_candidates_that_change_nothing(rule):
    """v0 of a;b: every stored success passes a on its way to b. A new candidate (a cell no
    run passes) comes with every K-th of a trajectory. With ``fully_discovered =
    "candidates"`` each one holds v0 open; with "next_states" v0 is expanded into a once the
    choice {a} has stood for K trajectories. Below v0, a choice that names no state for
    max_stale_trajectories trajectories gives the node up although candidates keep coming."""
    from gstlo_cli.learn.buffers import Trajectory
    from gstlo_cli.learn.grounder import ImportantState
    from gstlo_cli.learn.representation import RepresentationConfig

    torch.set_num_threads(1)
    g = make_grounder(
        representation=RepresentationConfig(kind="pixels"),
        similarity=0.9999,
        fully_discovered=rule,
        rounds_without_discovery=3,
        min_positive_per_node=1,
        max_stale_trajectories=4,
    )
    env = g.envs[0]
    fsm = g.rebuilt[0]
    route = [(1, 1), (0, 1), (0, 0), (1, 0), (2, 0), (2, 1), (2, 2), (2, 3)]  # a, then b
    off_route = [(4, 4), (3, 4), (4, 3), (4, 2), (3, 3), (4, 1), (1, 4), (0, 4), (3, 0), (1, 2)]
    views = cell_views(env, *route)
    for i in range(6):
        g.positive.add(Trajectory(views, np.zeros(len(route) - 1, np.int64), True, 0, "v0", 0, i))
    g._node_stats[0]["positives"] = 6
    trickle = iter(off_route)

    def new_candidate(node: str, cell=None) -> None:
        """A pending candidate appears at ``node`` as a period of eq. 5 would add it."""
        obs = cell_views(env, cell or next(trickle))[0]
        g._pending[0].append(ImportantState(-1, obs, 0, 0, 0, node, g.env_steps))
        assert fsm.record_discovery([len(g._pending[0]) - 1])

    new_candidate("v0", route[2])  # a
    new_candidate("v0")
    g._discover(0)  # no failures stored: eq. 5 is not trained, the choice is made
    for _ in range(3):
        assert fsm.working_node == "v0" and not g.S_I
        fsm.record_trajectories(1)
        new_candidate("v0")
        g._discover(0)
    if rule == "candidates":
        assert fsm.working_node == "v0" and not g.S_I and not fsm.stale
        return
    ((child, state),) = [(n, fsm.graph.nodes[n]["state"]) for n in fsm.children("v0")]
    assert g.S_I[state].obs.tobytes() == views[2].tobytes()
    assert [e["candidates"] for e in g.log if e["event"] == "next_states"] == [[0]]
    # Below v0: runs that end where they reach a, candidates no run passes.
    assert fsm.working_node == child
    for i in range(6):
        g.positive.add(Trajectory(views, np.zeros(len(route) - 1, np.int64), True, 0, child, 2, i))
    g._node_stats[0]["positives"] = 6
    new_candidate(child)
    for n in range(4):
        g._discover(0)
        assert fsm.working_node == child, n
        fsm.record_trajectories(1)
        new_candidate(child)
    g._discover(0)
    assert fsm.dead_ends == [child] and fsm.done


def test_a_node_that_held_its_turn_is_deferred_and_keeps_its_counts():
    """``node_turn_steps``: a working node that has held the budget for that many environment
    steps goes back into the frontier unclosed and another node works; when it is drawn again
    its counts of positives, arrivals and conditioned trajectories come back with it. A node
    alone in the frontier keeps working."""
    from gstlo_cli.learn.grounder import ImportantState
    from gstlo_cli.learn.representation import RepresentationConfig

    torch.set_num_threads(1)
    kw = dict(
        representation=RepresentationConfig(kind="pixels"), similarity=0.9999, node_turn_steps=100
    )
    g = make_grounder(**kw)
    env = g.envs[0]
    for i, cell in enumerate([(0, 0), (2, 2)]):
        g.S_I.append(ImportantState(i, cell_views(env, cell)[0], 0, 0, 0, "v0", 0))
    g._refresh_si()
    fsm = g.rebuilt[0]
    fsm.expand([0, 1], g.rng)
    g._new_working_node(0)
    first = fsm.working_node
    g._node_stats[0].update(positives=3, arrivals=7)
    fsm.record_trajectories(9)
    g.env_steps = 99
    g._discover(0)
    assert fsm.working_node == first  # its turn is not over
    g.env_steps = 100
    g._discover(0)
    (event,) = [e for e in g.log if e["event"] == "deferred"]
    assert event["node"] == first and event["positives"] == 3 and event["conditioned"] == 9
    assert fsm.working_node not in (first, None) and first in fsm.frontier
    assert g._node_stats[0] == {"arrivals": 0, "leaf_hits": 0, "positives": 0, "turn_start": 100}
    # the checkpoint holds what the deferred node carries
    h = make_grounder(**kw)
    h.load_state_dict(g.state_dict())
    assert h._carried == g._carried and h.rebuilt[0].deferred == {first: 9}
    fsm.close_dead_end(g.rng)
    g._new_working_node(0)
    assert fsm.working_node == first and fsm.conditioned_count == 9
    assert g._node_stats[0]["positives"] == 3 and g._node_stats[0]["arrivals"] == 7
    g.env_steps = 500
    g._discover(0)  # alone in the frontier now
    assert fsm.working_node == first
    assert len([e for e in g.log if e["event"] == "deferred"]) == 1
    # off by default: no turn is counted
    assert LearnerConfig().node_turn_steps == 0


def test_a_checkpoint_taken_between_turns_resumes_as_the_run_goes_on(tmp_path):
    """With ``node_turn_steps`` on, a checkpoint written after a node was deferred holds the
    turn's state (its start, the carried counts, the deferred conditioned count): the resumed
    run defers, draws and restores exactly as the uninterrupted one."""
    # a&b on the tiny world: v0 expands into a and b at 5,160 steps, and each child then holds
    # its turn until it is deferred (measured with this config: deferrals at 6,504 and 7,968).
    g = resumed_equals_uninterrupted(
        tmp_path / "ck.pt", 7000, 10_000, task="a&b", node_turn_steps=300
    )
    before = [e["event"] for e in g.log if e["env_steps"] <= 7000]
    assert before.count("deferred") == 1
    # after the checkpoint the node deferred before it came back, and was deferred again
    turns = [e for e in g.log if e["event"] in ("working_node", "deferred")]
    first = turns[0]["node"]
    assert [(e["event"], e["node"]) for e in turns[:2]] == [
        ("working_node", first),
        ("deferred", first),
    ]
    assert turns[2]["event"] == "working_node" and turns[2]["node"] != first
    later = [(e["event"], e["node"]) for e in turns if e["env_steps"] > 7000]
    assert ("working_node", first) in later
    assert "deferred" in [kind for kind, _ in later]


def _novelty_grounder(bonus: float, episodic: bool = False) -> Grounder:
    cfg = small_ppo(small_config())
    cfg.ppo.novelty_bonus = bonus
    cfg.ppo.novelty_table_bits = 12
    cfg.ppo.novelty_episodic = episodic
    return Grounder(TinyLetterVec(8, "a;b", LETTERS), ["a;b"], cfg, seed=0)


def test_novelty_bonus_is_beta_over_the_root_of_each_observations_visits():
    """``ppo.novelty_bonus``: ``beta / sqrt(N)``, ``N`` the visits of the exact observation in
    the task so far, this step's included (two rows on one view count twice)."""
    g = _novelty_grounder(0.5)
    views = cell_views(g.envs[0], (1, 1), (1, 1), (3, 3))
    np.testing.assert_allclose(g._novelty(0, views), [0.5 / 2**0.5, 0.5 / 2**0.5, 0.5])
    np.testing.assert_allclose(g._novelty(0, views[2:]), [0.5 / 2**0.5])
    assert int(g._visits[0].sum()) == 4
    assert _novelty_grounder(0.0)._visits == []  # off: nothing counted, nothing kept


def test_novelty_bonus_changes_pi_exps_learning_and_resumes_exactly(tmp_path):
    """Every reached observation is counted once per step, the counts travel in checkpoints,
    and the resumed run learns what the uninterrupted one learns; the bonus reaches PPO."""
    g, h = checkpoint_and_resume(lambda: _novelty_grounder(0.5), tmp_path / "ck.pt", 1500, 3000)
    assert int(g._visits[0].sum()) == g.env_steps
    np.testing.assert_array_equal(h._visits[0], g._visits[0])
    plain = _novelty_grounder(0.0)
    plain.run(3000)
    assert plain.env_steps == g.env_steps
    assert plain.losses["ppo_value_loss"] != g.losses["ppo_value_loss"]


def test_episodic_novelty_pays_only_an_observations_first_visit_in_its_episode(tmp_path):
    """``ppo.novelty_episodic``: a view seen before in the row's episode earns 0 (its count
    still grows), a new episode pays again; a resumed run equals the uninterrupted one."""
    torch.set_num_threads(1)
    g = _novelty_grounder(0.5, episodic=True)
    g._reset_all()
    run = g._runs[0]
    start = run.obs[0].copy()
    other = cell_views(g.envs[0], (1, 1), (3, 3))
    both = np.stack([start, other[1]] + [start] * (run.n - 2))
    run.t[:] = 1
    first = g._novelty(0, both, run)
    assert first[0] == 0.0  # row 0 is back at its start view
    assert first[1] > 0.0  # row 1 sees a view new to its episode
    run.t[:] = 2
    again = g._novelty(0, both, run)
    assert again[1] == 0.0 and again[0] == 0.0
    assert int(g._visits[0][obs_keys(other[1:2]) & 4095][0]) == 2  # counted both times
    g, _ = checkpoint_and_resume(
        lambda: _novelty_grounder(0.5, episodic=True), tmp_path / "ck.pt", 1500, 3000
    )
    every = _novelty_grounder(0.5)
    every.run(3000)
    assert every.env_steps == g.env_steps
    assert every.losses["ppo_value_loss"] != g.losses["ppo_value_loss"]  # it reaches PPO


def test_noveld_pays_the_novelty_of_the_view_reached_less_alpha_times_that_of_the_view_left():
    """``ppo.novelty_alpha``: ``beta max(N(o')^-1/2 - alpha N(o)^-1/2, 0)``, ``N(o)`` of the
    view each row stepped from, read before the step's visits are counted (1 if never)."""
    g = _novelty_grounder(0.5)
    g.config.ppo.novelty_alpha = 0.5
    g._reset_all()
    run = g._runs[0]
    start = run.obs[0].copy()
    run.obs[:] = start  # every row steps from the start view, counted 0 times (read as 1)
    views = cell_views(g.envs[0], (1, 1), (3, 3))
    reached = np.stack([views[1]] + [start] * (run.n - 1))
    got = g._novelty(0, reached, run)
    # row 0 reaches a view counted once now; the others the start view, counted n - 1 times
    np.testing.assert_allclose(got[0], 0.5 - 0.25)
    np.testing.assert_allclose(got[1:], max(0.5 / (run.n - 1) ** 0.5 - 0.25, 0.0))
    # stepping from a view seen n - 1 times into one seen twice pays more than the reverse
    run.obs[:] = start
    again = g._novelty(0, reached, run)
    np.testing.assert_allclose(again[0], 0.5 / 2**0.5 - 0.25 / (run.n - 1) ** 0.5)
    run.obs[:] = views[1]
    back = g._novelty(0, np.stack([start] * run.n), run)
    np.testing.assert_allclose(back, max(0.5 / (3 * run.n - 2) ** 0.5 - 0.25 / 2**0.5, 0.0))
    from gstlo_cli.learn.config import ConfigError

    with pytest.raises(ConfigError, match="'ppo.novelty_alpha'"):
        LearnerConfig.from_dict({"ppo": {"novelty_alpha": 1.5}})


def _change_grounder(coef: float) -> Grounder:
    cfg = small_ppo(small_config())
    cfg.ppo.change_bonus = coef
    return Grounder(TinyLetterVec(8, "a;b", LETTERS), ["a;b"], cfg, seed=0)


def test_change_bonus_pays_the_growth_of_the_pixels_that_differ_from_the_episodes_start(tmp_path):
    """``ppo.change_bonus``: ``C``, the percent of pixels that differ from the episode's first
    observation by more than the tolerance, is 0 at the start, counts whole pixels, and the
    bonus reaching PPO changes its learning; a resumed run equals the uninterrupted one."""
    torch.set_num_threads(1)
    g = _change_grounder(2.0)
    g._reset_all()
    run = g._runs[0]
    start = run.ep_obs[:, 0].copy()
    np.testing.assert_array_equal(g._changed(run, start), np.zeros(run.n))
    pixels = int(np.prod(start.shape[1:-1]))
    reached = start.copy()
    reached[0, 0, 0, 0] = (int(start[0, 0, 0, 0]) + 128) % 256  # one pixel, one channel
    reached[1, 0, 0, :] = np.clip(start[1, 0, 0, :].astype(int) + 10, 0, 255)  # within tolerance
    reached[2, :2, 0, 2] = (start[2, :2, 0, 2].astype(int) + 128) % 256  # two pixels
    got = g._changed(run, reached)
    np.testing.assert_allclose(got[:3], [100 / pixels, 0.0, 200 / pixels])
    np.testing.assert_array_equal(got[3:], 0.0)
    g.config.ppo.change_tolerance = 5
    assert g._changed(run, reached)[1] == 100 / pixels
    g.config.ppo.change_tolerance = 24
    # the reward is coef x the step of C; a step of most of the image at once pays nothing
    run.changed[:] = 0.0
    assert pixels == 25  # one pixel is 4 points of C, under the limit of 5; two are over it
    np.testing.assert_allclose(g._change_reward(run, reached)[:3], [2.0 * 4, 0.0, 0.0])
    run.changed[:] = 0.0
    g.config.ppo.change_step_limit = 10.0
    np.testing.assert_allclose(g._change_reward(run, reached)[:3], [2.0 * 4, 0.0, 2.0 * 8])
    dark = (start.astype(int) + 128).astype(np.uint8)  # every pixel: C = 100
    np.testing.assert_array_equal(g._change_reward(run, dark), np.zeros(run.n))
    np.testing.assert_array_equal(run.changed, np.full(run.n, 100.0))  # C follows the image
    np.testing.assert_array_equal(g._change_reward(run, start), np.zeros(run.n))  # and back
    np.testing.assert_array_equal(run.changed, np.zeros(run.n))
    g, _ = checkpoint_and_resume(lambda: _change_grounder(2.0), tmp_path / "ck.pt", 1500, 3000)
    plain = _change_grounder(0.0)
    plain.run(3000)
    assert plain.env_steps == g.env_steps
    assert plain.losses["ppo_value_loss"] != g.losses["ppo_value_loss"]  # it reaches PPO
    assert np.all(plain._runs[0].changed == 0.0) and np.any(g._runs[0].changed > 0.0)
    from gstlo_cli.learn.config import ConfigError

    with pytest.raises(ConfigError, match="'ppo.change_bonus'.*>= 0"):
        LearnerConfig.from_dict({"ppo": {"change_bonus": -1}})
    with pytest.raises(ConfigError, match="'ppo.change_step_limit'"):
        LearnerConfig.from_dict({"ppo": {"change_step_limit": 0}})
    with pytest.raises(ConfigError, match="'ppo.change_tolerance'"):
        LearnerConfig.from_dict({"ppo": {"change_tolerance": 300}})


def _sil_grounder(coef: float) -> Grounder:
    cfg = small_ppo(small_config())
    cfg.ppo.sil_coef = coef
    cfg.ppo.sil_updates = 2
    return Grounder(TinyLetterVec(8, "a;b", LETTERS), ["a;b"], cfg, seed=0)


def test_self_imitation_learns_from_the_tasks_stored_successes_and_resumes_exactly(tmp_path):
    """``ppo.sil_coef``: PPO's updates also imitate the successes in ``B_P`` (their steps from
    the last guided stage on), so learning differs from the plain run's; the demos come from
    what the checkpoint holds, so the resumed run learns what the uninterrupted one learns."""
    g, _ = checkpoint_and_resume(lambda: _sil_grounder(1.0), tmp_path / "ck.pt", 1500, 3000)
    demos = g._sil_demos(0)
    assert demos and len(demos) == sum(t.task == 0 for t in g.positive)
    for d in demos:
        assert 0 <= d.first < len(d.actions) + 1 and d.reward == g.config.success_reward
    assert g.losses["ppo_sil_adv"] >= 0
    plain = _sil_grounder(0.0)
    plain.run(3000)
    assert "ppo_sil_adv" not in plain.losses
    assert plain.losses["ppo_value_loss"] != g.losses["ppo_value_loss"]


def test_self_imitation_by_ending_draws_every_ending_of_b_p_and_the_reserve_equally(tmp_path):
    """``ppo.sil_by_ending``: the demos are the task's successes in ``B_P`` and the ending
    reserve, each episode once, weighted so that each ending (``ending_key``) weighs 1 in all;
    the run resumes exactly and learns otherwise than uniform self-imitation."""
    from gstlo_cli.learn.buffers import ending_key

    def make() -> Grounder:
        g = _sil_grounder(1.0)
        g.config.ppo.sil_by_ending = True
        return g

    g, _ = checkpoint_and_resume(make, tmp_path / "ck.pt", 1500, 3000)
    demos = g._sil_demos(0)
    stored = {t.episode_id: t for t in [*g.positive, *g.reserve] if t.task == 0}
    assert len(demos) == len(stored) and len(g.reserve) > 0
    totals: dict = {}
    for d in demos:
        match = [t for t in stored.values() if t.obs is d.obs]
        assert len(match) == 1
        key = ending_key(match[0])
        totals[key] = totals.get(key, 0.0) + d.weight
    np.testing.assert_allclose(list(totals.values()), 1.0)
    assert len(totals) < len(demos)  # some endings repeat, so the draw is not uniform
    uniform = _sil_grounder(1.0)
    uniform.run(3000)
    assert uniform.losses["ppo_value_loss"] != g.losses["ppo_value_loss"]
