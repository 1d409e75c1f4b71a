"""Proven states (``learn.proven``) and their naming by agreement (``ground.matching.extend``).

Hand-made trajectories for the parts; a tiny real Letter World run for the whole: every proven
state is a letter by the evaluator's truth, and proven states change nothing the learner does.
"""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from gstlo_cli.cli.app import app
from gstlo_cli.evaluate.rundir import read_jsonl
from gstlo_cli.ground.matching import extend, last_symbols, match, necessary_symbols
from gstlo_cli.learn.buffers import Trajectory
from gstlo_cli.learn.proven import before_end_states, end_states, necessary_states
from gstlo_cli.learn.representation import Representation, RepresentationConfig
from gstlo_cli.tl import compile_fsm
from test_matching import tree

SHAPE = (3, 3, 3)
REP = Representation(SHAPE, RepresentationConfig(kind="pixels"))


def image(cell: int, value: int = 200) -> np.ndarray:
    img = np.full(SHAPE, 20, dtype=np.uint8)
    img.reshape(-1, 3)[cell] = value
    return img


def traj(last: np.ndarray, success: bool, episode: int, task: int = 0, via=(0, 4)) -> Trajectory:
    obs = np.stack([*(image(c) for c in via), last])
    return Trajectory(
        obs=obs,
        actions=np.zeros(2, dtype=np.int64),
        success=success,
        task=task,
        node="v0",
        cond_index=0,
        episode_id=episode,
    )


def test_end_states_are_where_successes_end_grouped_and_counted():
    a, b, c = image(2), image(6), image(8)
    trajs = [
        traj(a, True, 0),
        traj(b, True, 1, task=1),
        traj(a, True, 2),
        traj(c, False, 3),  # a failure ends anywhere: not an end state
        traj(a, True, 5, task=1),
    ]
    ends = end_states(trajs, REP.embed, 0.9)
    assert [e.successes for e in ends] == [3, 1]
    assert np.array_equal(ends[0].obs, a) and np.array_equal(ends[1].obs, b)
    assert {e.kind for e in ends} == {"end"}
    assert ends[0].tasks == (0, 1) and ends[1].tasks == (1,)
    assert (ends[0].episode_id, ends[0].t) == (5, 2)  # the latest success ending there
    np.testing.assert_allclose(ends[0].embedding, REP.embed(a[None])[0], atol=1e-6)
    # an end state similar to a state of S_I is that state
    assert [e.successes for e in end_states(trajs, REP.embed, 0.9, REP.embed(a[None]))] == [1]
    # a slightly different image of the same state joins its group
    near = a.copy()
    near[0, 0, 0] += 3
    merged = end_states([*trajs, traj(near, True, 7)], REP.embed, 0.9)
    assert [e.successes for e in merged] == [4, 1]
    assert end_states([traj(c, False, 0)], REP.embed, 0.9) == []


def test_last_and_necessary_symbols_of_a_task():
    assert last_symbols(compile_fsm("d&(b;c&f;a)&(e|g)")) == {"d", "a", "e", "g"}
    assert last_symbols(compile_fsm("a;b")) == {"b"}
    assert necessary_symbols(compile_fsm("d&(b;c&f;a)&(e|g)")) == {"a", "b", "c", "d", "f"}
    assert necessary_symbols(compile_fsm("(f|a|d)&(b|g|c;e)")) == {"e"}  # (b|g|c);e
    assert necessary_symbols(compile_fsm("a|b;c")) == {"c"}
    assert necessary_symbols(compile_fsm("a|(b;c)")) == set()
    assert necessary_symbols(compile_fsm("c&((e;d)|(a;g))&(b;f)")) == {"b", "c", "f"}


def test_necessary_symbols_of_the_words_that_end_in_a_symbol():
    fsm = compile_fsm("c&((e;d)|(a;g))&(b;f)")
    assert necessary_symbols(fsm, ending="d") == {"b", "c", "d", "e", "f"}
    assert necessary_symbols(fsm, ending="g") == {"a", "b", "c", "f", "g"}
    assert necessary_symbols(fsm, ending="f") == {"b", "c", "f"}
    assert necessary_symbols(fsm, ending="e") == set()  # no word ends in e
    assert necessary_symbols(compile_fsm("a;b|c"), ending="b") == {"a", "b"}


def test_before_end_states_are_what_the_successes_ending_there_visit():
    a, b, c = image(2), image(6), image(8)
    wins = [
        traj(a, True, 0, via=(0, 4)),
        traj(a, True, 1, via=(1, 4)),
        traj(b, True, 2, via=(3, 5)),  # ends elsewhere: takes no part
        traj(c, False, 3, via=(0, 4)),
    ]
    end = end_states(wins, REP.embed, 0.9)[0]
    assert np.array_equal(end.obs, a)
    found = before_end_states(wins, 0, end, 2, REP.embed, 0.9, REP.embed(a[None]))
    assert [(p.kind, int(np.argmax(p.obs.reshape(-1, 3)[:, 0])), p.successes) for p in found] == [
        ("before_end", 4, 2)
    ]
    assert np.array_equal(wins[1].obs[found[0].t], found[0].obs)
    # the end state itself counts towards the bound: two groups, a bound of 1 proves nothing
    assert before_end_states(wins, 0, end, 1, REP.embed, 0.9) == []
    assert before_end_states(wins, 1, end, 2, REP.embed, 0.9) == []  # no success of task 1


def test_necessary_states_are_what_every_success_visits_when_few_enough():
    a, b = image(2), image(6)
    wins = [
        traj(b, True, 0, via=(0, 4)),
        traj(b, True, 1, via=(8, 4)),
        traj(b, True, 2, via=(1, 4)),
        traj(a, False, 3, via=(5, 7)),  # a failure takes no part
        traj(b, True, 4, task=1, via=(3, 5)),  # nor does another task's success
    ]
    # task 0: its successes all visit image(4) and end at b
    found = necessary_states(wins, 0, 2, REP.embed, 0.9)
    assert sorted([int(np.argmax(p.obs.reshape(-1, 3)[:, 0])) for p in found]) == [
        4,
        6,
    ]  # the bright cell of each image
    assert all(p.kind == "necessary" and p.tasks == (0,) and p.successes == 3 for p in found)
    assert all(np.array_equal(wins[2].obs[p.t], p.obs) for p in found)  # the latest success
    assert wins[2].episode_id == found[0].episode_id
    # more common observations than necessary symbols: nothing is proven
    assert necessary_states(wins, 0, 1, REP.embed, 0.9) == []
    assert necessary_states(wins, 0, 0, REP.embed, 0.9) == []
    # a known state is left out after the count
    known = REP.embed(b[None])
    assert [p.t for p in necessary_states(wins, 0, 2, REP.embed, 0.9, known)] == [1]
    # every success starting from one view visits it: then the rule proves nothing
    fixed = [traj(b, True, j, via=(0, 4)) for j in range(3)]
    assert necessary_states(fixed, 0, 3, REP.embed, 0.9) == []


def test_an_end_state_is_named_by_agreement_with_the_runs():
    fsm = compile_fsm("a;b")
    m = match([tree([("v0", "n1s0")], [], frontier={"n1s0"})], [fsm])
    assert m.labelings == [{0: "a"}]
    runs = [
        ([[], [0], [], [1]], True),
        ([[], [0], [1]], True),
        ([[], [1], [0], []], False),  # b before a: no completion
        ([[], [0], []], False),
    ]
    out = extend(m, {1: last_symbols(fsm)}, [fsm], [runs])
    assert out.labelings == [{0: "a", 1: "b"}] and out.scores == [1.0]
    assert out.named() == {"a": 0, "b": 1}
    assert m.labelings == [{0: "a"}]  # the trees' matching is left as it was
    # over budget: nothing is named, and the matching says it was cut short
    cut = extend(m, {1: {"b"}}, [fsm], [runs], budget=1)
    assert cut.truncated and cut.labelings == [{0: "a"}]


def test_end_states_the_runs_cannot_tell_apart_stay_candidates():
    fsm = compile_fsm("a|b")
    m = match([tree([], [], frontier={"v0"})], [fsm])
    runs = [([[], [0]], True), ([[], [1]], True), ([[], []], False)]
    out = extend(m, {0: {"a", "b"}, 1: {"a", "b"}}, [fsm], [runs])
    assert sorted(map(sorted, (lab.items() for lab in out.labelings))) == [
        [(0, "a"), (1, "b")],
        [(0, "b"), (1, "a")],
    ]
    assert out.named() == {} and out.candidates() == {"a": [0, 1], "b": [0, 1]}


runner = CliRunner()
TINY = ["--size", "5", "--letters", "2", "--envs", "4", "--max-steps", "30"]
FAST = (
    'exploration = "random"\nmetrics_every = 500\n'
    "[representation]\nwarmup_steps = 10\nbatch_size = 32\n"
    "[importance]\nsteps_per_round = 5\nmax_trajectories = 16\n"
    "[ff]\nupdates_per_round = 2\nbatch_size = 64\n"
)
# Metrics that end states change (the rest is the learner's and must not change).
JUDGED = {
    "accuracy",
    "accuracy_at_step",
    "naming_accuracy",
    "proven_states",
    "labelings_fitting",
    "named",
} | {
    "wall_seconds",
    "agreement_states",
}


def test_a_real_run_s_proven_states_are_letters_and_change_no_learning(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    summaries, metrics = {}, {}
    for flag in ("true", "false"):
        config = tmp_path / f"{flag}.toml"
        config.write_text(
            f"end_states = {flag}\nnecessary_states = {flag}\nagreement_states = {flag}\n" + FAST
        )
        out = tmp_path / flag
        result = runner.invoke(
            app,
            ["ground", "--task", "a|b", *TINY, "--steps", "1500", "--config", str(config),
             "--out", str(out), "--json", "--seed", "3"],
        )  # fmt: skip
        assert result.exit_code in (0, 1), result.output
        summaries[flag] = json.loads(result.stdout)
        metrics[flag] = read_jsonl(out / "metrics.jsonl")
    on, off = summaries["true"], summaries["false"]
    ends = [r for r in on["important_state_table"] if r["kind"] != "S_I"]
    assert not [r for r in off["important_state_table"] if r["kind"] != "S_I"]
    # the learner found none of these itself (it was this short), so they are new, and each
    # is a letter by the evaluator's truth
    assert ends, on["important_state_table"]
    assert all(r["symbols_true"] and r["successes"] >= 1 for r in ends)
    # by its rule, each may be what it truly is (a|b: any end state is a or b)
    assert all(set(r["symbols_true"]) <= set(r["may_be"]) <= {"a", "b"} for r in ends)
    assert on["accuracy"] >= off["accuracy"]
    assert [{k: v for k, v in r.items() if k not in JUDGED} for r in metrics["true"]] == [
        {k: v for k, v in r.items() if k not in JUDGED} for r in metrics["false"]
    ]
    assert on["important_states"] == off["important_states"]
    # the printed result marks proven states with their rule and says how many there are
    printed = runner.invoke(
        app,
        ["ground", "--task", "a|b", *TINY, "--steps", "1500", "--config",
         str(tmp_path / "true.toml"), "--out", str(tmp_path / "printed"), "--seed", "3"],
    )  # fmt: skip
    assert printed.exit_code in (0, 1), printed.output
    assert f"with {on['proven_states']} proven states" in printed.stdout
    assert f"{ends[0]['index']} ({ends[0]['kind']})" in printed.stdout
    # a|b: no run can tell a from b, and the printed naming says so (matching.naming_ceiling)
    assert on["naming_ceiling"] == 0.5 and on["naming_accuracy"] <= 0.5
    assert "(at most 0.50 for these tasks)" in " ".join(printed.stdout.split())


def test_kept_proven_states_keep_their_truth_across_a_resume(tmp_path, monkeypatch):
    """The evaluator holds the episodes of kept proven states through checkpoints, so a
    resumed run reports what the uninterrupted one reports."""
    monkeypatch.chdir(tmp_path)
    config = tmp_path / "keep.toml"
    # a small B_P, so that successes that showed a kept state leave it before the end
    config.write_text("keep_proven_every = 400\nbuffer_capacity_states = 600\n" + FAST)
    common = ["--task", "a|b", *TINY, "--config", str(config), "--checkpoint-every", "800",
              "--seed", "3", "--json"]  # fmt: skip
    whole = runner.invoke(app, ["ground", *common, "--steps", "2400", "--out", "whole"])
    part = runner.invoke(app, ["ground", *common, "--steps", "1600", "--out", "part"])
    assert whole.exit_code in (0, 1) and part.exit_code in (0, 1), whole.output + part.output
    resumed = runner.invoke(app, ["ground", "--resume", "part", "--steps", "2400", "--json"])
    assert resumed.exit_code == whole.exit_code, resumed.output
    a, b = json.loads(whole.stdout), json.loads(resumed.stdout)
    for key in ("accuracy", "accuracy_rebuilt", "proven_states", "naming_accuracy"):
        assert a[key] == b[key], key
    assert a["important_state_table"] == b["important_state_table"]
    assert a["proven_states"] and all(
        r["symbols_true"] for r in a["important_state_table"] if r["kind"] != "S_I"
    )


def test_the_evaluator_keeps_the_truth_of_kept_states_whose_successes_are_gone(tmp_path):
    from gstlo_cli.evaluate.grounding import GroundJob, _make_session, run_session, start_run
    from gstlo_cli.learn.buffers import TrajectoryBuffer
    from gstlo_cli.learn.config import LearnerConfig

    config = LearnerConfig.from_toml("keep_proven_every = 400\n" + FAST)
    job = GroundJob(
        env="letter",
        env_options={"size": 5, "letters": 2, "max_steps": 30},
        tasks=["a|b"],
        seed=3,
        steps=1600,
        num_envs=4,
        checkpoint_every=800,
    )
    session = start_run(job, config, tmp_path / "run")
    run_session(session)
    g = session.grounder
    assert g.kept
    g.positive = TrajectoryBuffer(1)  # every success that showed them gone from B_P
    session.save_checkpoint()  # the evaluator forgets those episodes, but not the kept states'
    again = _make_session(job, config, tmp_path / "run")
    again.load_checkpoint()
    rows = [r for r in again.evaluate(full=True)["important_state_table"] if r["kind"] != "S_I"]
    assert rows and all(r["symbols_true"] for r in rows)
    session.close()
    again.close()


def test_settings_left_to_the_environment_are_decided_and_saved(tmp_path):
    """``necessary_states``, ``ppo.norm_adv``, ``similarity`` and
    ``representation.positive_pairs`` left to the environment (``for_env``): the two rules on in
    Letter World only (keys held make one Room cell several views), raw advantages and merged
    copies in Room only; written into the run's config as decided."""
    import tomllib

    from gstlo_cli.evaluate.grounding import GroundJob, start_run
    from gstlo_cli.learn.config import LearnerConfig

    assert LearnerConfig().necessary_states is None
    for env, options, want in (
        ("letter", {"size": 5, "letters": 2}, True),
        ("room", {"size": 7, "letters": 3}, False),
    ):
        job = GroundJob(env=env, env_options=options, tasks=["a;b"], num_envs=2, steps=10)
        session = start_run(job, LearnerConfig(), tmp_path / env)
        try:
            saved = tomllib.loads((tmp_path / env / "config.toml").read_text())
            assert saved["necessary_states"] is want and session.config.necessary_states is want
            assert session.grounder.config.end_states  # end states are exact everywhere
            assert saved["ppo"]["norm_adv"] is (env != "room")
            # copies merged in Room only (learn.config.COPY_ENVS), the learner built with them
            assert saved["similarity"] == (0.75 if env == "room" else 0.9)
            pairs = "static_swap" if env == "room" else "augment"
            assert saved["representation"]["positive_pairs"] == pairs
            assert session.grounder.config.similarity == saved["similarity"]
            assert session.grounder.representation.config.positive_pairs == pairs
        finally:
            session.close()
    # set by hand, it stays as set
    assert LearnerConfig(necessary_states=True).for_env("room").necessary_states is True
    # and pi_exp learns from raw advantages in Room only (learn.config.RAW_ADVANTAGE_ENVS)
    from gstlo_cli.learn.exploration import PPOConfig

    assert [LearnerConfig().for_env(e).ppo.norm_adv for e in ("letter", "room", "minihack")] == [
        True,
        False,
        True,
    ]
    assert LearnerConfig(ppo=PPOConfig(norm_adv=True)).for_env("room").ppo.norm_adv is True
    # similarity and the InfoNCE pairs: set by hand they stay; left open without an
    # environment (a Grounder built on any vector environment) they take the general values
    from gstlo_cli.learn.representation import RepresentationConfig

    assert LearnerConfig(similarity=0.9).for_env("room").similarity == 0.9
    aug = LearnerConfig(representation=RepresentationConfig(positive_pairs="augment"))
    assert aug.for_env("room").representation.positive_pairs == "augment"
    general = LearnerConfig().resolved()
    assert (general.similarity, general.representation.positive_pairs) == (0.9, "augment")
    assert LearnerConfig().for_env("minihack").similarity == 0.9
