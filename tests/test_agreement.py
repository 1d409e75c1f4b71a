"""Agreement states (``learn.agreement``): the search's score against the monitor of
``ground.matching``, its claims on hand-made walks, and a tiny real run.

The hand-made world is a corridor of 8 cells seen as an image with the agent's cell lit;
letters stand on some cells, and the success bits come from the real task monitor.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from corridor import CELLS, REP, image, path, walk_cells
from gstlo_cli.cli.app import app
from gstlo_cli.evaluate.rundir import read_jsonl
from gstlo_cli.ground.matching import trajectory_agreement
from gstlo_cli.learn.agreement import AgreementSearch, agreement_states
from gstlo_cli.learn.buffers import Trajectory
from gstlo_cli.tl import compile_fsm


def walks(formula: str, letters: dict[int, str], n: int, seed: int, steps: int = 40):
    """Random walks on the corridor (``corridor.walk_cells``) as trajectories, and their cells."""
    out, cells_of = [], []
    for episode, (cells, success) in enumerate(walk_cells(formula, letters, n, seed, steps)):
        out.append(path(cells, episode, success))
        cells_of.append(cells)
    return out, cells_of


def cell_of(state) -> int:
    return int(np.argmax(state.obs[0, :, 0]))


@pytest.mark.parametrize("formula", ["a;b", "a&b;c", "(a|b);c", "a;b|c;d", "(a;b)&(c;d)"])
def test_the_search_scores_a_map_as_the_monitor_of_the_matching_does(formula):
    letters = {1: "a", 6: "b", 3: "c", 5: "d"}
    fsm = compile_fsm(formula)
    trajs, cells = walks(formula, letters, 120, seed=1)
    search = AgreementSearch(
        [[np.array(c) for c in cells]], [[t.success for t in trajs]], [fsm], CELLS
    )
    rng = np.random.default_rng(0)
    for _ in range(25):
        assign = [int(x) for x in rng.choice(np.arange(-1, CELLS), size=len(search.symbols))]
        used = [g for g in assign if g >= 0]
        if len(used) != len(set(used)):
            continue
        labeling = {g: search.symbols[k] for k, g in enumerate(assign) if g >= 0}
        runs = [([[c] for c in cs], t.success) for cs, t in zip(cells, trajs, strict=True)]
        assert search.score(assign) == pytest.approx(trajectory_agreement(labeling, fsm, runs))
    # and the true map explains every walk
    truth = [next(c for c, s in letters.items() if s == x) for x in search.symbols]
    assert search.score(truth) == 1.0
    assert search.scores([truth, truth])[1] == 1.0


@pytest.mark.parametrize("formula", ["a;b", "a&b;c", "(a|b);c", "a;b|c;d", "(a;b)&(c;d)"])
def test_maps_with_several_groups_a_symbol_and_steps_in_no_group_score_as_the_monitor(formula):
    """Cells 6 and 7 are in no group (the search's ``n_groups`` stands for none); a symbol
    may hold several groups (views), all read as that symbol."""
    letters = {1: "a", 4: "b", 3: "c", 5: "d"}
    fsm = compile_fsm(formula)
    trajs, cells = walks(formula, letters, 150, seed=4)
    n_groups = 6
    groups = [np.minimum(np.array(c), n_groups) for c in cells]
    search = AgreementSearch([groups], [[t.success for t in trajs]], [fsm], n_groups)
    runs = [
        ([[c] if c < n_groups else [] for c in cs], t.success)
        for cs, t in zip(cells, trajs, strict=True)
    ]
    rng = np.random.default_rng(1)
    maps = []
    for _ in range(60):  # more than one batch of the search
        owner = rng.integers(-1, len(search.symbols), size=n_groups)
        maps.append(
            [tuple(int(g) for g in np.flatnonzero(owner == k)) for k in range(len(search.symbols))]
        )
    values = search.scores(maps)
    for assign, value in zip(maps, values, strict=True):
        labeling = {g: search.symbols[k] for k, groups_k in enumerate(assign) for g in groups_k}
        assert value == pytest.approx(trajectory_agreement(labeling, fsm, runs))
        assert search.score(assign) == pytest.approx(value)
        assert search.score(assign, graded=True) >= value - 1e-12


def test_a_wrong_first_view_is_replaced_where_growing_alone_cannot():
    # a;b with two views of a (groups 0 and 1), b (2), a cell that a failure crosses before
    # b (3) and the corridor (5); a holds the wrong group 3 beside its view 1
    runs = [[5, 0, 5, 2], [5, 1, 5, 2], [5, 3, 5, 2], [5, 2, 5]]
    search = AgreementSearch(
        [[np.array(r) for r in runs]], [[True, True, False, False]], [compile_fsm("a;b")], 6
    )
    start = [(3, 1), (2,)]
    value = search.score(start)
    assert value == 0.5
    assert search._grow(start, value, 2) == (start, 0.5)
    assign, best = search._polish(start, value, 2)
    assert best == 1.0 and sorted(assign[0]) == [0, 1] and assign[1] == (2,)


def test_an_unexplained_success_earns_half_the_depth_it_reached_in_the_graded_score():
    # a;b;c: nodes a, b, c at depths 1, 2, 3 of 3; the success passes a and b, never c
    search = AgreementSearch([[np.array([5, 0, 1, 5])]], [[True]], [compile_fsm("a;b;c")], 6)
    assert search.score([0, 1, 2]) == 0.0
    assert search.score([0, 1, 2], graded=True) == pytest.approx(0.5 * 2 / 3)
    assert search.score([0, 4, 2], graded=True) == pytest.approx(0.5 * 1 / 3)


def test_the_search_polishes_the_map_it_grew():
    # a;b with views 0 and 1 of a, b (2), and a cell 3 that most successes cross before a's
    # view but one failure crosses before b: alone, 3 explains more than either view of a, so
    # the ascent puts a on 3 and growing adds view 1 (9 of 11 explained, views = 2); only
    # replacing 3 by view 0 explains them all
    runs = [[5, 0, 5, 2]] + [[5, 1, 5, 2]] * 2 + [[5, 3, 0, 5, 2]] * 4 + [[5, 3, 1, 5, 2]] * 3
    runs += [[5, 3, 5, 2]]
    wins = [True] * 10 + [False]
    search = AgreementSearch([[np.array(r) for r in runs]], [wins], [compile_fsm("a;b")], 6)
    assert search._grow([(3,), (2,)], search.score([3, 2]), 2) == ([(3, 1), (2,)], 9 / 11)
    assign, value = search.run(np.random.default_rng(0), restarts=2, views=2)
    assert value == 1.0 and sorted(assign[0]) == [0, 1] and assign[1] == (2,)


def test_the_search_claims_the_letters_of_a_sequence_from_the_success_bits():
    letters = {2: "a", 6: "b"}
    trajs, _ = walks("a;b", letters, 200, seed=2)
    assert 10 < sum(t.success for t in trajs) < 190
    result = agreement_states(trajs, [compile_fsm("a;b")], REP.embed, 0.9, np.random.default_rng(0))
    assert result.agreement == 1.0
    claimed = {s: [cell_of(result.states[i]) for i in ix] for s, ix in result.claimed.items()}
    assert claimed == {"a": [2], "b": [6]}
    assert all(p.kind == "agreement" and p.tasks == (0,) for p in result.states)
    assert [sorted(p.may_be) for p in result.states] == [["a"], ["b"]]
    # each state is an image of a stored success that holds it, for the evaluator's look-up
    for p in result.states:
        tr = next(t for t in trajs if t.episode_id == p.episode_id)
        assert tr.success and np.array_equal(tr.obs[p.t], p.obs)


def test_symbols_no_run_can_tell_apart_may_be_either():
    # a and b at the corridor's two ends: a cell between them, which every walk from one to
    # the other passes, could not be told from its neighbours, and would not be claimed
    letters = {0: "a", 7: "b", 4: "c"}
    trajs, _ = walks("a&b;c", letters, 300, seed=3, steps=60)
    result = agreement_states(
        trajs, [compile_fsm("a&b;c")], REP.embed, 0.9, np.random.default_rng(0)
    )
    cells = {cell_of(p): sorted(p.may_be) for p in result.states}
    assert cells == {0: ["a", "b"], 7: ["a", "b"], 4: ["c"]}


def test_known_states_are_not_claimed_again_and_noise_claims_nothing():
    letters = {2: "a", 6: "b"}
    trajs, _ = walks("a;b", letters, 200, seed=2)
    fsm = compile_fsm("a;b")
    known = REP.embed(image(2)[None])
    result = agreement_states(trajs, [fsm], REP.embed, 0.9, np.random.default_rng(0), known=known)
    assert [cell_of(p) for p in result.states] == [6]
    # success bits that no map explains (shuffled) claim nothing
    rng = np.random.default_rng(5)
    bits = rng.permutation([t.success for t in trajs])
    noisy = [
        Trajectory(t.obs, t.actions, bool(b), t.task, t.node, t.cond_index, t.episode_id)
        for t, b in zip(trajs, bits, strict=True)
    ]
    result = agreement_states(noisy, [fsm], REP.embed, 0.9, np.random.default_rng(0))
    assert result.agreement < 1.0 and result.states == []


def test_a_search_starts_from_the_last_map_and_keeps_its_claims():
    """The warm start: on new walks where one random start stops short, a search from the
    last search's map finds it again at once (no random start is drawn); and the random starts
    follow a wrong map to start from with their own draws, so where they find a map that
    explains everything, the warm search does too."""
    letters = {1: "a", 6: "b", 3: "c"}
    fsm = compile_fsm("a;b;c")
    trajs, _ = walks("a;b;c", letters, 300, seed=4, steps=60)
    first = agreement_states(trajs, [fsm], REP.embed, 0.9, np.random.default_rng(0), restarts=1)
    assert first.agreement == 1.0
    heads = {s: [int(np.argmax(o[0, :, 0])) for o in h] for s, h in first.heads.items()}
    assert heads == {"a": [1], "b": [6], "c": [3]}
    later, _ = walks("a;b;c", letters, 300, seed=5, steps=60)
    cold = agreement_states(later, [fsm], REP.embed, 0.9, np.random.default_rng(1), restarts=1)
    assert cold.agreement < 1.0 and cold.states == []
    rng = np.random.default_rng(1)
    drawn = rng.bit_generator.state
    warm = agreement_states(later, [fsm], REP.embed, 0.9, rng, restarts=1, previous=first.heads)
    assert warm.agreement == 1.0 and rng.bit_generator.state == drawn
    claimed = {s: [cell_of(warm.states[i]) for i in ix] for s, ix in warm.claimed.items()}
    assert claimed == {"a": [1], "b": [6], "c": [3]}
    # a wrong map (a and b swapped, c's image never seen) to start from
    wrong = {"a": first.heads["b"], "b": first.heads["a"], "c": image(7)[None] * 0}
    for seed in range(4):
        cold = agreement_states(later, [fsm], REP.embed, 0.9, np.random.default_rng(seed))
        warm = agreement_states(
            later, [fsm], REP.embed, 0.9, np.random.default_rng(seed), previous=wrong
        )
        assert cold.agreement < 1.0 or warm.agreement == 1.0


runner = CliRunner()
JUDGED = {
    "accuracy",
    "accuracy_at_step",
    "naming_accuracy",
    "proven_states",
    "agreement_states",
    "named",
} | {
    "labelings_fitting",
    "wall_seconds",
}
TINY = ["--size", "5", "--letters", "2", "--envs", "4", "--max-steps", "30"]
FAST = (
    'exploration = "random"\nmetrics_every = 500\n'
    "[representation]\nwarmup_steps = 10\nbatch_size = 32\n"
    "[importance]\nsteps_per_round = 5\nmax_trajectories = 16\n"
)


def test_a_real_run_s_agreement_states_are_letters_named_by_the_runs(tmp_path, monkeypatch):
    """A tiny Letter World run with the other extra rules off: the search's states are
    letters by the evaluator's truth, are reported, and a resumed run reports the same."""
    monkeypatch.chdir(tmp_path)
    config = tmp_path / "agree.toml"
    config.write_text("end_states = false\nnecessary_states = false\n" + FAST)
    common = ["--task", "a;b", *TINY, "--config", str(config), "--seed", "3", "--json",
              "--checkpoint-every", "1000"]  # fmt: skip
    whole = runner.invoke(app, ["ground", *common, "--steps", "2000", "--out", "whole"])
    assert whole.exit_code in (0, 1), whole.output
    summary = json.loads(whole.stdout)
    rows = [r for r in summary["important_state_table"] if r["kind"] == "agreement"]
    assert rows and summary["agreement_states"] == len(rows)
    # each is the letter it may be by the evaluator's truth, and is named so
    assert all(set(r["symbols_true"]) & set(r["may_be"]) for r in rows), rows
    assert all(r["named_as"] in r["symbols_true"] for r in rows), rows
    assert summary["accuracy"] >= summary["accuracy_rebuilt"]
    part = runner.invoke(app, ["ground", *common, "--steps", "1000", "--out", "part"])
    assert part.exit_code in (0, 1), part.output
    resumed = runner.invoke(app, ["ground", "--resume", "part", "--steps", "2000", "--json"])
    again = json.loads(resumed.stdout)
    for key in ("accuracy", "agreement_states", "important_state_table", "labeling"):
        assert again[key] == summary[key], key
    # a search in the middle of the run (agreement_every), saved in the checkpoint: the
    # resumed run reports what the uninterrupted one reports, and learns what a run without
    # the search learns
    config.write_text("agreement_every = 800\n" + config.read_text())
    whole = runner.invoke(app, ["ground", *common, "--steps", "2000", "--out", "whole2"])
    # (stopped at a checkpoint of the uninterrupted run: a resume starts fresh episodes)
    part = runner.invoke(app, ["ground", *common, "--steps", "1000", "--out", "part2"])
    assert whole.exit_code in (0, 1) and part.exit_code in (0, 1), whole.output + part.output
    state = torch.load(tmp_path / "part2" / "checkpoint.pt", weights_only=False)
    meta = state["grounder"]["meta"]
    assert meta["agreed_at"] == 800 and meta["next_agree"] == 1600
    assert len(meta["agreed"]) == len(state["grounder"]["agreed_obs"]) > 0
    # and the map the next search starts from (agreement_warm)
    assert sum(n for _, n in meta["agree_heads"]) == len(state["grounder"]["agree_heads_obs"]) > 0
    resumed = runner.invoke(app, ["ground", "--resume", "part2", "--steps", "2000", "--json"])
    a, b = json.loads(whole.stdout), json.loads(resumed.stdout)
    for key in ("accuracy", "agreement_states", "important_state_table", "labeling"):
        assert a[key] == b[key], key
    learned = [
        {k: v for k, v in r.items() if k not in JUDGED}
        for r in read_jsonl(tmp_path / "whole2" / "metrics.jsonl")
    ]
    assert learned == [
        {k: v for k, v in r.items() if k not in JUDGED}
        for r in read_jsonl(tmp_path / "whole" / "metrics.jsonl")
    ]
    # off, the run has none
    config.write_text("agreement_states = false\n" + config.read_text())
    off = runner.invoke(app, ["ground", *common, "--steps", "2000", "--out", "off"])
    assert json.loads(off.stdout)["agreement_states"] == 0
