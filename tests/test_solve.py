"""Zero-shot solving (`gstlo solve`, issue 4 and 6): path choice, refusals, damaged runs, and a
real solve of unseen tasks on a tiny Letter World.

The real solve does not run `gstlo ground` (on this machine a grounding of even a 5 x 5 map
takes minutes): the test builds the run's artefacts itself from a real short run on the real
map. The important states are the observations of the agent standing on each letter, picked
by the evaluator (the test stands in for the grounder's discovery and matching, which
test_grounder.py covers); the labeling function uses the learner's "pixels" representation
(no training); the FF heads are the real ``FirstOccupancy`` trained by TD (eq. 7, 8) on random
walks of the real environment, with the reached-bits given by that labeling function. The
solver then sees only what it sees on a real run.
"""

from __future__ import annotations

import dataclasses
import json

import networkx as nx
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from gstlo_cli.cli.app import app
from gstlo_cli.evaluate.solve import choose_path, load_solver, node_values
from gstlo_cli.tl import compile_fsm

runner = CliRunner()


# -- path choice ----------------------------------------------------------------------------


def _values(first: dict[str, float], between: dict[tuple[str, str], float]):
    return (lambda s: first[s]), (lambda a, b: between.get((a, b), 0.01))


def test_path_choice_prefers_the_branch_with_higher_ff_values() -> None:
    fsm = compile_fsm("(a;b)|(c;d)")
    # a is near, but b is far from a; c is farther, d right next to c: c;d is better.
    first, between = _values(
        {"a": 0.9, "b": 0.2, "c": 0.5, "d": 0.2}, {("a", "b"): 0.1, ("c", "d"): 0.9}
    )
    plan = choose_path(fsm, first, between)
    assert plan.word == ("c", "d")
    assert plan.value == pytest.approx(0.5 * 0.9)
    # Swap the distances: now a;b wins.
    first, between = _values(
        {"a": 0.9, "b": 0.2, "c": 0.5, "d": 0.2}, {("a", "b"): 0.9, ("c", "d"): 0.1}
    )
    assert choose_path(fsm, first, between).word == ("a", "b")


def test_path_choice_orders_an_and_by_the_values() -> None:
    fsm = compile_fsm("a&b&c")
    first = {"a": 0.3, "b": 0.9, "c": 0.5}
    between = {
        ("b", "c"): 0.8,
        ("c", "a"): 0.7,
        ("b", "a"): 0.2,
        ("a", "c"): 0.2,
        ("c", "b"): 0.3,
        ("a", "b"): 0.3,
    }
    plan = choose_path(fsm, lambda s: first[s], lambda x, y: between[(x, y)])
    assert plan.word == ("b", "c", "a")
    assert plan.value == pytest.approx(0.9 * 0.8 * 0.7)
    # The dynamic programme agrees with brute force over every word of the language.
    from gstlo_cli.tl import language

    def value(w):
        return first[w[0]] * np.prod([between[(x, y)] for x, y in zip(w, w[1:], strict=False)])

    best = max(language(fsm), key=value)
    assert plan.word == best


def test_path_choice_from_the_current_progress() -> None:
    fsm = compile_fsm("a;(b|c);d")
    value, best_next = node_values(fsm, lambda x, y: {"b": 0.2, "c": 0.6}.get(y, 0.5))
    # After a, the candidates are its successors; c;d is worth 0.6 * 0.5 from a's state.
    a_node = next(n for n in fsm.successors("v0"))
    cands = sorted(fsm.successors(a_node))
    plan = choose_path(fsm, lambda s: {"b": 0.9, "c": 0.4}[s], lambda x, y: 0.5, cands)
    assert plan.word == ("b", "d")  # from here, b is much nearer: 0.9*0.5 > 0.4*0.5
    assert value[a_node] == pytest.approx(0.6 * 0.5)
    assert nx.is_directed_acyclic_graph(fsm) and fsm.nodes[best_next[a_node]]["symbol"] == "c"


# -- a tiny grounded Letter World -----------------------------------------------------------

ENV_OPTIONS = {"size": 5, "symbols": "abc", "layout_seed": 3}


def _make_run(root, tasks=("a;b",), updates=900, seed=0):
    """A run directory with real FF heads and a real labeling (module docstring)."""
    from gstlo_cli.envs import make, make_vector
    from gstlo_cli.evaluate.grounding import RUN_FORMAT, GroundJob
    from gstlo_cli.evaluate.rundir import atomic_torch_save, atomic_write_json, atomic_write_text
    from gstlo_cli.ground.labeling import LabelingFunction
    from gstlo_cli.learn.config import LearnerConfig
    from gstlo_cli.learn.first_occupancy import FirstOccupancy
    from gstlo_cli.learn.representation import Representation, RepresentationConfig

    config = LearnerConfig()
    config.similarity = 0.99
    config.representation = RepresentationConfig(kind="pixels")
    config.ff = dataclasses.replace(config.ff, embed_dim=64, lr=2e-3, target_update_every=20)
    env = make("letter", **ENV_OPTIONS)
    obs_all, labels, _ = env.unwrapped.enumerate_states()
    symbols = ("a", "b", "c")
    # The evaluator picks S_I: the observation of standing on each letter (index = order).
    si_obs = np.stack([obs_all[labels.index(frozenset({s}))] for s in symbols])
    rep = Representation(tuple(si_obs.shape[1:]), config.representation)
    fn = LabelingFunction(
        rep,
        rep.embed(si_obs),
        dict(enumerate(symbols)),
        config.similarity,
        {s: [i] for i, s in enumerate(symbols)},
    )
    # Random walks on the real map: transitions for TD.
    venv = make_vector("letter", 32, **ENV_OPTIONS)
    rng = np.random.default_rng(seed)
    obs, _ = venv.reset(seed=seed)
    s_, a_, s1_ = [], [], []
    for _ in range(60):
        act = rng.integers(0, 4, size=32)
        nxt, _, term, trunc, info = venv.step(act)
        ended = np.asarray(term) | np.asarray(trunc)
        reached = np.array(nxt, copy=True)
        reached[ended] = info["final_obs"][ended]
        s_.append(obs)
        a_.append(act)
        s1_.append(reached)
        obs = nxt
    venv.close()
    s_, a_, s1_ = np.concatenate(s_), np.concatenate(a_), np.concatenate(s1_)
    heads = len(symbols) + 2
    ff_cfg = dataclasses.replace(config.ff, max_heads=heads)
    ff = FirstOccupancy(tuple(si_obs.shape[1:]), 4, ff_cfg, seed=seed)
    idx = fn.states(s1_)
    bits = np.zeros((len(s1_), heads), dtype=bool)
    bits[np.flatnonzero(idx >= 0), idx[idx >= 0]] = True
    done = np.zeros(len(s_), dtype=bool)
    for _ in range(updates):
        i = rng.integers(len(s_), size=128)
        ff.update(s_[i], a_[i], s1_[i], None, done[i], len(symbols), next_reached=bits[i])
    job = GroundJob(env="letter", env_options=ENV_OPTIONS, tasks=list(tasks), seed=seed)
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_json(root / "run.json", job.to_json())
    atomic_write_text(root / "config.toml", config.to_toml())
    atomic_torch_save(
        root / "checkpoint.pt",
        {
            "format": RUN_FORMAT,
            "grounder": {"ff": ff.state_dict(), "si_obs": torch.from_numpy(si_obs)},
            "recorder": {},
        },
    )
    fn.save(root / "labeling.pt")
    return root


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    torch.set_num_threads(1)
    return _make_run(tmp_path_factory.mktemp("solve") / "run")


# Measured while writing this test: 1.00 success on every unseen task, length ratio 1.0-1.3.
# The thresholds leave room for the epsilon-random actions and other seeds.
SUCCESS_THRESHOLD = 0.9
RATIO_THRESHOLD = 1.5


def test_zero_shot_solves_unseen_tasks_on_a_tiny_letter_world(tiny_run) -> None:
    result = runner.invoke(
        app,
        ["solve", str(tiny_run), "--unseen", "3", "--subgoals", "3", "--episodes", "16", "--json"],
    )
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["mode"] == "unseen" and len(data["tasks"]) == 3
    assert data["grounded"] == {"a": 0, "b": 1, "c": 2}
    for report in data["tasks"]:
        assert report["task"] != "a;b" and not report["seen_in_training"]
        assert report["episodes"] == 16
        assert report["path"], report  # a path was chosen and reported
        assert sum(report["paths"].values()) == 16
        assert report["success_rate"] >= SUCCESS_THRESHOLD, report
        assert report["length_ratio"] <= RATIO_THRESHOLD, report
        assert report["mean_shortest"] > 0
    assert data["overall"]["success_rate"] >= SUCCESS_THRESHOLD


def test_training_tasks_and_a_given_task_and_the_table(tiny_run) -> None:
    result = runner.invoke(app, ["solve", str(tiny_run), "--episodes", "8", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["mode"] == "training" and [r["task"] for r in data["tasks"]] == ["a;b"]
    result = runner.invoke(app, ["solve", str(tiny_run), "--task", "c|b", "--episodes", "8"])
    assert result.exit_code == 0, result.output
    assert "c|b" in result.stdout and "path taken" in result.stdout


def test_the_path_taken_follows_the_ff_values(tiny_run) -> None:
    """On this map c lies next to a and b far from both, so for `(a;b)|(a;c)` the FF values
    must pick a;c (a random choice would take a;b in half the episodes)."""
    solver = load_solver(tiny_run)
    ev = solver._evaluator()
    assert "".join(ev.map_text().split()) == ".........c....a..b.......", ev.map_text()
    report = solver.solve("(a;b)|(a;c)")
    assert report.paths == {"a;c": report.episodes}
    assert report.path == ["a", "c"]
    assert report.mean_shortest_of_path == report.mean_shortest
    assert report.success_rate >= SUCCESS_THRESHOLD
    # The other branch is longer on the true map from these starts.
    worse = solver.solve("a;b").mean_shortest
    assert worse > report.mean_shortest + 1


def test_ungrounded_and_foreign_symbols_are_refused(tiny_run, tmp_path) -> None:
    result = runner.invoke(app, ["solve", str(tiny_run), "--task", "a;z"])
    assert result.exit_code == 2
    assert "z" in result.stderr and "does not have" in result.stderr
    # A run whose labeling names only a and b: c is not grounded -> exit 1, naming c.
    import shutil

    from gstlo_cli.ground.labeling import LabelingFunction

    partial = tmp_path / "partial"
    shutil.copytree(tiny_run, partial)
    fn = LabelingFunction.load(partial / "labeling.pt")
    fn.symbols = {0: "a", 1: "b"}
    fn.candidates = {"a": [0], "b": [1], "c": []}
    fn.save(partial / "labeling.pt")
    result = runner.invoke(app, ["solve", str(partial), "--task", "a;c", "--json"])
    assert result.exit_code == 1
    assert "not grounded" in result.stderr and "c (no important state is named c)" in (
        result.stderr
    )
    assert result.stdout == ""
    # Ambiguous: b has two candidates -> refused unless --allow-ambiguous.
    fn.symbols = {0: "a", 1: "b", 2: "c"}
    fn.candidates = {"a": [0], "b": [1, 2], "c": [1, 2]}
    fn.save(partial / "labeling.pt")
    result = runner.invoke(app, ["solve", str(partial), "--task", "a;b"])
    assert result.exit_code == 1 and "ambiguous" in result.stderr
    result = runner.invoke(
        app,
        ["solve", str(partial), "--task", "a;b", "--allow-ambiguous", "--episodes", "4", "--json"],
    )
    assert result.exit_code == 0, result.output
    # Unseen tasks are drawn over the grounded (unambiguous) symbols only.
    result = runner.invoke(
        app, ["solve", str(partial), "--unseen", "1", "--subgoals", "2", "--json"]
    )
    assert result.exit_code == 2 and "found only 0" in result.stderr


def test_damaged_or_foreign_runs_exit_2(tiny_run, tmp_path) -> None:
    import shutil

    assert runner.invoke(app, ["solve", str(tmp_path / "nothing")]).exit_code == 2
    cases = {
        "checkpoint.pt": b"not a checkpoint",
        "labeling.pt": b"\x00garbage",
        "run.json": b"{not json",
        "config.toml": b"ff = [[[",
    }
    for name, content in cases.items():
        bad = tmp_path / name.replace(".", "_")
        shutil.copytree(tiny_run, bad)
        (bad / name).write_bytes(content)
        result = runner.invoke(app, ["solve", str(bad)])
        assert result.exit_code == 2, (name, result.output)
        assert name in result.stderr, (name, result.stderr)
        assert "Traceback" not in result.output
    foreign = tmp_path / "foreign"
    shutil.copytree(tiny_run, foreign)
    (foreign / "run.json").write_text(json.dumps({"format": "something/9"}))
    result = runner.invoke(app, ["solve", str(foreign)])
    assert result.exit_code == 2 and "not a gstlo run" in result.stderr
    missing = tmp_path / "missing"
    shutil.copytree(tiny_run, missing)
    (missing / "labeling.pt").unlink()
    result = runner.invoke(app, ["solve", str(missing)])
    assert result.exit_code == 2 and "labeling" in result.stderr


def test_bad_options_exit_2(tiny_run) -> None:
    for args in (
        ["--episodes", "0"],
        ["--unseen", "0"],
        ["--task", "a;", "--episodes", "2"],
        ["--task", "a", "--unseen", "2"],
        ["--replan", "never"],
        ["--subgoals", "2"],
    ):
        result = runner.invoke(app, ["solve", str(tiny_run), *args])
        assert result.exit_code == 2, (args, result.output)


def test_a_symbol_named_by_a_proven_state_alone_is_refused_with_why(tiny_run, tmp_path) -> None:
    """Proven states (``learn.proven``) join the labeling after ``S_I`` without FF heads."""
    import shutil

    from gstlo_cli.ground.labeling import LabelingFunction

    run = tmp_path / "ends"
    shutil.copytree(tiny_run, run)
    fn = LabelingFunction.load(run / "labeling.pt")
    # S_I holds a and b; c is a proven state after them (index 2), with no FF head
    fn = LabelingFunction(
        fn.representation,
        fn.state_embeddings,
        {0: "a", 1: "b", 2: "c"},
        fn.kappa,
        {"a": [0], "b": [1], "c": [2]},
        headed=2,
    )
    fn.save(run / "labeling.pt")
    assert LabelingFunction.load(run / "labeling.pt").headed == 2
    result = runner.invoke(app, ["solve", str(run), "--task", "a;c", "--json"])
    assert result.exit_code == 1
    assert "c (named by proven state 2, which no FF head leads to)" in result.stderr
    result = runner.invoke(app, ["solve", str(run), "--task", "a;b", "--episodes", "4", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["grounded"] == {"a": 0, "b": 1}
