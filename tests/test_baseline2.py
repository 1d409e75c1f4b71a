"""Baseline-2 (Umili et al., paper Section V-A): the fuzzy automaton against the crisp monitor,
and the learner on a tiny Letter World."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gstlo_cli.learn.baseline2 import Baseline2, Baseline2Config, FuzzyAutomaton
from gstlo_cli.learn.exploration import PPOConfig
from gstlo_cli.tl import And, BatchMonitor, Or, Symbol, Then, compile_fsm, fsm_size

SYMBOLS = ("a", "b", "c", "d")


def formulas(max_leaves: int = 6):
    leaves = st.sampled_from(SYMBOLS).map(Symbol)

    def extend(children):
        parts = st.lists(children, min_size=2, max_size=3).map(tuple)
        return st.one_of(parts.map(Then), parts.map(Or), parts.map(And))

    return st.recursive(leaves, extend, max_leaves=max_leaves).filter(lambda f: fsm_size(f) <= 300)


# A batch of traces of label sets over SYMBOLS (several symbols per state allowed), as 0/1.
traces = st.integers(1, 9).flatmap(
    lambda t: st.lists(
        st.lists(st.lists(st.booleans(), min_size=4, max_size=4), min_size=t, max_size=t),
        min_size=1,
        max_size=5,
    )
)


@settings(max_examples=150, deadline=None)
@given(formulas(), traces, st.permutations(SYMBOLS + ("e",)))
def test_fuzzy_automaton_equals_the_crisp_monitor_on_0_1_probabilities(formula, batch, order):
    labels = np.array(batch, dtype=bool)  # [B, T, 4] over SYMBOLS
    b, t_len, _ = labels.shape
    fsm = compile_fsm(formula)
    # Columns in a shuffled order with an unused symbol, as an environment's columns may be.
    cols = [SYMBOLS.index(s) if s in SYMBOLS else None for s in order]
    probs = np.stack(
        [labels[..., c] if c is not None else np.ones((b, t_len), bool) for c in cols], -1
    )
    monitor = BatchMonitor(fsm, b, symbols=order)
    monitor.reset(probs[:, 0])
    crisp = [monitor.completed.copy()]
    for t in range(1, t_len):
        monitor.step(probs[:, t])
        crisp.append(monitor.completed.copy())
    fuzzy = FuzzyAutomaton(fsm, order).completion(torch.as_tensor(probs, dtype=torch.float32))
    np.testing.assert_allclose(fuzzy.numpy(), np.stack(crisp, 1).astype(np.float32), atol=1e-4)


@settings(max_examples=60, deadline=None)
@given(formulas(), traces, st.data())
def test_padding_past_a_trace_changes_nothing(formula, batch, data):
    labels = torch.as_tensor(np.array(batch, dtype=np.float32))
    fa = FuzzyAutomaton(compile_fsm(formula), SYMBOLS)
    lengths = np.array([data.draw(st.integers(1, labels.shape[1])) for _ in range(labels.shape[0])])
    padded = labels.clone()
    for i, n in enumerate(lengths):
        padded[i, n:] = torch.rand(labels.shape[1] - n, 4)
    got = fa.completion(padded, lengths)[:, -1]
    want = torch.stack([fa.completion(labels[i : i + 1, :n])[0, -1] for i, n in enumerate(lengths)])
    torch.testing.assert_close(got, want)


def test_gradients_flow_to_the_symbol_probabilities():
    fa = FuzzyAutomaton(compile_fsm("a;b"), ("a", "b"))
    p = torch.full((1, 4, 2), 0.5, requires_grad=True)
    fa.completion(p)[0, -1].backward()
    assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0


def _tiny(task: str = "a;b", **over):
    from gstlo_cli.envs import make_vector

    env = make_vector("letter", 4, task, size=5, letters=2)
    cfg = Baseline2Config(
        embed_dim=32,
        batch_trajectories=16,
        updates_per_retrain=30,
        metrics_every=400,
        ppo=PPOConfig(steps_per_update=256, minibatch_size=64, embed_dim=32, hidden_size=8),
        **over,
    )
    return env, cfg


def test_baseline2_learns_on_a_tiny_letter_world():
    torch.set_num_threads(1)
    env, cfg = _tiny()
    learner = Baseline2([env], ["a;b"], cfg, seed=0)
    seen = []
    learner.run(2400, on_metrics=seen.append)
    assert learner.env_steps >= 2400 and learner.retrainings >= 2
    assert [m["env_steps"] for m in seen] == sorted(m["env_steps"] for m in seen) and seen
    assert {"env_steps", "episodes", "success_rate", "b2_loss"} <= set(seen[-1])
    trajectories = list(learner.buffer)
    assert any(tr.success for tr in trajectories) and not all(tr.success for tr in trajectories)
    untrained = Baseline2([env], ["a;b"], cfg, seed=0)
    before, after = untrained.loss_on(trajectories), learner.loss_on(trajectories)
    assert after < 0.8 * before, (before, after)
    labels = learner.predict(env.single_env.enumerate_states()[0])
    assert set(labels) <= {"a", "b", None}


def test_baseline2_grounds_the_symbol_of_a_one_symbol_task():
    from gstlo_cli.envs import make_vector
    from gstlo_cli.evaluate.baselines import judge_labeling

    torch.set_num_threads(1)
    env = make_vector("letter", 8, "a", size=5, letters=2)
    cfg = Baseline2Config(exploration="random", embed_dim=32)
    learner = Baseline2([env], ["a"], cfg, seed=0)
    learner.run(3000)
    obs, truth, _ = env.single_env.enumerate_states()
    judged = judge_labeling(learner.symbols, learner.predict(obs), truth)
    assert judged["naming_accuracy"] == 1.0, judged["table"]


def test_checkpoint_is_tensor_only_and_restores_the_learner():
    env, cfg = _tiny(exploration="random")
    learner = Baseline2([env], ["a;b"], cfg, seed=1)
    learner.run(800)
    buf = io.BytesIO()
    torch.save(learner.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    other = Baseline2([env], ["a;b"], cfg, seed=1)
    other.load_state_dict(state)
    assert other.env_steps == learner.env_steps and other.episodes == learner.episodes
    obs = env.single_env.enumerate_states()[0]
    np.testing.assert_array_equal(other.probabilities(obs), learner.probabilities(obs))
    with pytest.raises(ValueError, match="tasks"):
        Baseline2([env], ["b;a"], cfg, seed=1).load_state_dict(state)


def test_the_learner_never_reads_labels():
    class Hidden(dict):
        def __getitem__(self, key):
            if key in ("labels", "agent_pos"):
                raise AssertionError(f"learner read info[{key!r}]")
            return super().__getitem__(key)

        def get(self, key, default=None):
            if key in ("labels", "agent_pos"):
                raise AssertionError(f"learner read info[{key!r}]")
            return super().get(key, default)

    env, cfg = _tiny(exploration="random")

    class Wrapped:
        def __init__(self, inner):
            self.inner = inner
            self.num_envs = inner.num_envs
            self.single_observation_space = inner.single_observation_space
            self.single_action_space = inner.single_action_space

        def reset(self, **kw):
            obs, info = self.inner.reset(**kw)
            return obs, Hidden(info)

        def step(self, a):
            *out, info = self.inner.step(a)
            fi = info.get("final_info")
            info = Hidden(info)
            if fi is not None:
                info["final_info"] = Hidden(fi)
            return (*out, info)

    learner = Baseline2([Wrapped(env)], ["a;b"], cfg, seed=2)
    learner.run(400)
    assert learner.episodes > 0
