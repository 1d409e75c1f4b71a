"""``gstlo experiment``: aggregation of hand-made metric files, the grid's skip/resume/failure
handling, the CLI, and (slow) the process pool and the Ray path."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from gstlo_cli.cli.app import app
from gstlo_cli.evaluate import experiment as ex

TINY = ex.Panel("tiny", "letter", {"size": 5, "letters": 2})
TINY_GSTLO = {
    "representation.embed_dim": 32,
    "representation.warmup_steps": 10,
    "importance.steps_per_round": 5,
    "ff.embed_dim": 32,
    "ff.updates_per_round": 2,
    "ppo.embed_dim": 32,
    "ppo.hidden_size": 8,
    "ppo.steps_per_update": 128,
    "ppo.minibatch_size": 64,
}


def _write(path: Path, records: list[dict]) -> None:
    path.mkdir(parents=True, exist_ok=True)
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))


def _exp(**over) -> ex.Experiment:
    base = dict(panels=[TINY], methods=["gstlo"], tasks=1, seeds=2, steps=400, num_envs=4)
    base.update(checkpoint_every=200, subgoals=2, points=5, overrides={"gstlo": TINY_GSTLO})
    base.update(over)
    return ex.Experiment(**base)


def test_aggregation_of_hand_made_metric_files(tmp_path):
    exp = _exp(methods=["gstlo", "naive-ppo"], steps=100, budgets=[50, 100])
    g = tmp_path / "tiny" / "gstlo"
    # Two runs: a straight line to 1.0 at step 100, and one that stops early at 0.5.
    _write(
        g / "task0-seed0",
        [
            {"env_steps": s, "accuracy": s / 100, "naming_accuracy": 0.0, "success_rate": 0.5}
            for s in (50, 100)
        ],
    )
    _write(
        g / "task0-seed1",
        [{"env_steps": 50, "accuracy": 0.5, "naming_accuracy": 1.0, "success_rate": 0.0}],
    )
    _write(
        tmp_path / "tiny" / "naive-ppo" / "task0-seed0",
        [{"env_steps": 100, "accuracy": None, "naming_accuracy": None, "success_rate": 0.2}],
    )
    report = ex.write_report(exp, tmp_path)
    agg = report["aggregate"]
    assert agg["grid"] == [0, 25, 50, 75, 100]
    acc = agg["panels"]["tiny"]["gstlo"]["accuracy"]
    # run 0: 0, .25, .5, .75, 1; run 1: 0, .25, .5, .5, .5 (held after its last record)
    np.testing.assert_allclose(acc["mean"], [0, 0.25, 0.5, 0.625, 0.75])
    np.testing.assert_allclose(acc["std"], [0, 0, 0, 0.125, 0.25])
    np.testing.assert_allclose(acc["max"], [0, 0.25, 0.5, 0.75, 1.0])
    naive = agg["panels"]["tiny"]["naive-ppo"]
    assert naive["accuracy"] is None and naive["success_rate"]["n"] == 1
    np.testing.assert_allclose(naive["success_rate"]["mean"], [0, 0.05, 0.1, 0.15, 0.2])
    rows = (tmp_path / "results.csv").read_text().splitlines()
    assert rows[0].startswith("panel,method,metric,env_steps,mean,std")
    assert "tiny,gstlo,accuracy,75,0.6250,0.1250,0.5000,0.7500,2" in rows
    table = (tmp_path / "results.md").read_text()
    assert "| tiny | gstlo | 2 | 0.50 ± 0.00 | 0.75 ± 0.25 |" in table
    assert "| tiny | naive-ppo | 1 | - | - |" in table
    for metric in ("accuracy", "naming_accuracy", "success_rate"):
        assert (tmp_path / f"{metric}.png").read_bytes()[:4] == b"\x89PNG"
    # no run here reports accuracy_rebuilt (end states, 2026-12-18): no figure of it
    assert "accuracy_rebuilt" in ex.METRICS and not (tmp_path / "accuracy_rebuilt.png").exists()
    summary = json.loads((tmp_path / "results.json").read_text())
    assert summary["table"]["tiny"]["gstlo"]["accuracy"]["100"]["mean"] == pytest.approx(0.75)
    # no run.json here: no naming ceiling; with the runs' tasks, the mean of theirs
    assert summary["table"]["tiny"]["gstlo"]["naming_ceiling"] is None
    for run, task in (("task0-seed0", "l;(w|g)"), ("task0-seed1", "a;b")):
        (g / run / "run.json").write_text(json.dumps({"tasks": [task]}))
    summary = ex.write_report(exp, tmp_path)["summary"]
    assert summary["table"]["tiny"]["gstlo"]["naming_ceiling"] == pytest.approx((2 / 3 + 1) / 2)
    assert summary["table"]["tiny"]["naive-ppo"]["naming_ceiling"] is None


def test_a_config_file_reaches_every_gstlo_variant_over_its_own_defaults(tmp_path):
    from gstlo_cli.learn.config import ConfigError

    path = tmp_path / "bp.toml"
    path.write_text("borrow_positives = true\n\n[importance]\nhidden_sizes = [32, 32]\n")
    exp = _exp(methods=["gstlo", "baseline1", "naive-ppo"])
    exp.overrides = ex.config_overrides(exp.methods, path, exp.overrides)
    configs = {c.method: ex.cell_config(c) for c in ex.plan(exp, tmp_path)}
    gstlo, b1, naive = configs["gstlo"], configs["baseline1"], configs["naive-ppo"]
    assert gstlo.borrow_positives and gstlo.pre_fr
    assert b1.borrow_positives and not b1.pre_fr  # baseline1 stays eq. 5 without pre_FR
    # ... and the paper's baseline: without proven states, which GSTLO has by default
    assert not (b1.end_states or b1.necessary_states) and gstlo.end_states
    assert gstlo.importance.hidden_sizes == (32, 32)  # a list in TOML, a tuple in the config
    assert gstlo.representation.embed_dim == 32  # the experiment's own overrides are kept
    assert not hasattr(naive, "borrow_positives")
    # A file against a method's defining setting is refused before any run starts.
    path.write_text("pre_fr = true\n")
    with pytest.raises(ConfigError, match="pre_fr.*baseline1"):
        ex.config_overrides(["gstlo", "baseline1"], path)
    with pytest.raises(ValueError, match="none of naive-ppo"):
        ex.config_overrides(["naive-ppo"], path)
    path.write_text("no_such_key = 1\n")
    with pytest.raises(ConfigError, match="no_such_key"):
        ex.config_overrides(["gstlo"], path)


def test_the_cli_takes_a_config_and_refuses_another_one_in_the_same_folder(tmp_path):
    out = tmp_path / "grid"
    one, two = tmp_path / "one.toml", tmp_path / "two.toml"
    one.write_text("borrow_positives = true\n")
    two.write_text("borrow_positives = false\n")
    args = ["experiment", "--env", "letter", "--size", "5", "--letters", "2"]
    args += ["--methods", "gstlo", "--tasks", "1", "--seeds", "1", "--steps", "400"]
    args += ["--subgoals", "2", "--out", str(out)]
    # The experiment that a first call with one.toml records (built as the CLI builds it,
    # without running it here).
    from gstlo_cli.cli.experiment import _build

    exp = _build("letter", "gstlo", 1, 1, 400, 2, 5, 2, None, 0, None, False)
    exp.overrides = ex.config_overrides(exp.methods, one, exp.overrides)
    ex.save_experiment(exp, out, [])
    same = CliRunner().invoke(app, [*args, "--config", str(one), "--aggregate-only", "--json"])
    assert same.exit_code == 0, same.output  # the same options: this is that experiment
    other = CliRunner().invoke(app, [*args, "--config", str(two), "--json"])
    assert other.exit_code == 2 and "another experiment" in other.output, other.output
    missing = CliRunner().invoke(app, [*args, "--config", str(tmp_path / "nope.toml")])
    assert missing.exit_code == 2 and "nope.toml" in missing.output


def test_the_cli_sets_a_panels_layout_seed_and_refuses_it_with_a_preset(tmp_path):
    from gstlo_cli.cli.experiment import _build

    exp = _build("room", "gstlo", 1, 1, 400, None, 7, 2, None, 0, None, False, 3)
    (panel,) = exp.panels
    assert panel.env_options == {"size": 7, "letters": 2, "layout_seed": 3}
    assert panel.name == "room-size7-letters2-layout_seed3"
    (cell,) = ex.plan(exp, tmp_path)
    assert cell.env_options["layout_seed"] == 3
    # another map of the same symbols: the same random tasks
    default = _build("room", "gstlo", 1, 1, 400, None, 7, 2, None, 0, None, False)
    assert ex.panel_tasks(exp, panel) == ex.panel_tasks(default, default.panels[0])
    for preset, quick in (("accuracy", False), (None, True)):
        with pytest.raises(ValueError, match="--layout-seed"):
            _build("room", "gstlo", 1, 1, 400, None, None, None, None, 0, preset, quick, 3)
    bad = ["experiment", "--env", "room", "--size", "7", "--letters", "2", "--layout-seed", "-1"]
    result = CliRunner().invoke(app, [*bad, "--out", str(tmp_path / "g"), "--json"])
    assert result.exit_code == 2 and "layout_seed" in result.output, result.output


def test_paired_comparison_of_hand_made_summaries(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    values = {0: (1.0, 0.5), 1: (0.75, 0.75), 2: (0.5, 0.25), 3: (1.0, 0.5)}
    for seed, (va, vb) in values.items():
        for root, v in ((a, va), (b, vb)):
            run = root / "letter-9x9" / "gstlo" / f"task0-seed{seed}"
            run.mkdir(parents=True)
            (run / "summary.json").write_text(json.dumps({"accuracy": v}))
    lone = a / "letter-9x9" / "gstlo" / "task1-seed0"  # finished in A only
    lone.mkdir(parents=True)
    (lone / "summary.json").write_text(json.dumps({"accuracy": 0.0}))
    out = ex.paired_comparison(a, b, "accuracy", resamples=2000)
    p = out["panels"]["letter-9x9"]
    assert p["pairs"] == 4 and p["unpaired"] == ["letter-9x9/gstlo/task1-seed0"]
    assert p["a_mean"] == pytest.approx(0.8125) and p["b_mean"] == pytest.approx(0.5)
    assert p["mean_difference"] == pytest.approx(0.3125)
    assert (p["higher"], p["equal"], p["lower"]) == (3, 1, 0)
    assert p["sign_test_p"] == pytest.approx(0.25)  # 2 * (1/2)**3
    lo, hi = p["bootstrap_95ci"]
    assert 0.0 <= lo <= 0.3125 <= hi <= 0.5  # within the smallest and largest difference
    assert ex.sign_test(0, 0) == 1.0 and ex.sign_test(5, 5) == 1.0
    assert ex.sign_test(1, 9) == pytest.approx(2 * 11 / 1024)


def test_the_costly_method_runs_first_then_seed_major(tmp_path):
    exp = _exp(methods=["gstlo", "baseline2", "baseline1"], tasks=2, seeds=2)
    order = [(c.method, c.seed, c.task_index) for c in ex.plan(exp, tmp_path)]
    assert order[:4] == [("baseline2", s, i) for s in (0, 1) for i in (0, 1)]
    assert order[4:] == [(m, s, i) for s in (0, 1) for i in (0, 1) for m in ("gstlo", "baseline1")]


def test_a_grid_grows_by_tasks_and_seeds_only(tmp_path):
    small = _exp(tasks=2, seeds=1)
    big = _exp(tasks=4, seeds=3)
    # The small grid's cells are cells of the big one: the same tasks first, the same roots.
    assert ex.panel_tasks(big, TINY)[:2] == ex.panel_tasks(small, TINY)
    small_cells = {(c.root, c.task) for c in ex.plan(small, tmp_path)}
    assert small_cells < {(c.root, c.task) for c in ex.plan(big, tmp_path)}
    assert ex.grows(small, small) and ex.grows(small, big)
    assert ex.grows(small, _exp(tasks=2, seeds=5))
    assert not ex.grows(big, small)  # fewer seeds: the folder holds cells outside the grid
    assert not ex.grows(small, _exp(tasks=4, seeds=3, steps=800))
    assert not ex.grows(small, _exp(tasks=4, seeds=3, overrides={}))


def test_a_rerun_skips_finished_runs_and_resumes_cut_off_ones(tmp_path):
    from gstlo_cli.evaluate.grounding import GroundJob, start_run
    from gstlo_cli.evaluate.rundir import read_jsonl

    exp = _exp()
    cells = ex.plan(exp, tmp_path)
    assert [c.seed for c in cells] == [0, 1] and cells[0].task == cells[1].task
    first = ex.run_grid(cells[:1])
    assert first[0]["status"] == "finished" and first[0]["env_steps"] == 400
    # Cut the second run off after its first checkpoint, as a killed experiment leaves it.
    c = cells[1]
    job = GroundJob(
        env=c.env,
        env_options=c.env_options,
        tasks=[c.task],
        seed=c.seed,
        steps=c.steps,
        num_envs=c.num_envs,
        checkpoint_every=c.checkpoint_every,
        method=c.method,
    )
    session = start_run(job, ex.cell_config(c), Path(c.root))
    session.grounder.run(200)
    session.grounder.restart_episodes()
    session.save_checkpoint()
    session.close()
    assert ex.cell_state(c) == "partial"
    seen = []
    results = ex.run_grid(cells, on_result=lambda r, counts: seen.append(counts))
    assert [r["status"] for r in results] == ["skipped", "resumed"]
    assert results[1]["env_steps"] == 400
    assert seen[-1] == {"done": 2, "running": 0, "failed": 0, "total": 2}
    steps = [r["env_steps"] for r in read_jsonl(Path(c.root) / "metrics.jsonl")]
    assert steps == sorted(steps) and steps[-1] == 400
    assert all(ex.cell_state(x) == "done" for x in cells)


def test_a_failed_run_is_reported_and_the_others_go_on(tmp_path):
    exp = _exp(
        methods=["gstlo", "baseline2"],
        seeds=1,
        steps=200,
        overrides={
            "gstlo": {"no_such_field": 1},
            "baseline2": {"embed_dim": 16, "ppo.embed_dim": 16, "ppo.steps_per_update": 64},
        },
    )
    results = ex.run_grid(ex.plan(exp, tmp_path))
    by = {r["cell"]: r for r in results}
    bad = by["tiny/gstlo/task0-seed0"]
    assert bad["status"] == "failed" and "no_such_field" in bad["error"]
    good = by["tiny/baseline2/task0-seed0"]
    assert good["status"] == "finished" and good["accuracy"] is not None


def test_cli_runs_a_tiny_grid_and_refuses_another_experiment_in_the_same_folder(tmp_path):
    args = [
        "experiment",
        "--env",
        "letter",
        "--size",
        "5",
        "--letters",
        "2",
        "--methods",
        "naive-ppo",
        "--tasks",
        "1",
        "--seeds",
        "1",
        "--steps",
        "128",
        "--envs",
        "4",
        "--subgoals",
        "2",
        "--out",
        str(tmp_path),
        "--json",
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["runs"][0]["status"] == "finished"
    assert (tmp_path / "success_rate.png").exists()
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0 and json.loads(again.stdout)["runs"][0]["status"] == "skipped"
    other = CliRunner().invoke(app, [a if a != "128" else "256" for a in args])
    assert other.exit_code == 2 and "another experiment" in other.output
    # More seeds with the same other options grow the experiment: only the new cell runs.
    seeds = args.index("--seeds") + 1
    more = CliRunner().invoke(app, [*args[:seeds], "2", *args[seeds + 1 :]])
    assert more.exit_code == 0, more.output
    status = {r["cell"]: r["status"] for r in json.loads(more.stdout)["runs"]}
    assert status == {
        "letter-size5-letters2/naive-ppo/task0-seed0": "skipped",
        "letter-size5-letters2/naive-ppo/task0-seed1": "finished",
    }, status
    assert ex.load_experiment(tmp_path).seeds == 2
    # Fewer than that is refused now: the report would count the cells outside the grid.
    fewer = CliRunner().invoke(app, args)
    assert fewer.exit_code == 2 and "another experiment" in fewer.output
    bad = CliRunner().invoke(app, ["experiment", "--out", str(tmp_path / "x"), "--methods", "nope"])
    assert bad.exit_code == 2 and "unknown method" in bad.output


@pytest.mark.slow
def test_process_pool_and_ray_run_the_same_grid(tmp_path):
    pytest.importorskip("ray")
    exp = _exp(
        methods=["baseline2"],
        seeds=2,
        steps=200,
        overrides={"baseline2": {"embed_dim": 16, "ppo.embed_dim": 16, "ppo.steps_per_update": 64}},
    )
    pool = ex.run_grid(ex.plan(exp, tmp_path / "pool"), workers=2)
    assert sorted(r["status"] for r in pool) == ["finished", "finished"]
    ray_results = ex.run_grid(ex.plan(exp, tmp_path / "ray"), workers=2, ray_address="local")
    assert sorted(r["status"] for r in ray_results) == ["finished", "finished"]
    for a, b in zip(
        sorted(pool, key=lambda r: r["cell"]),
        sorted(ray_results, key=lambda r: r["cell"]),
        strict=True,
    ):
        assert a["env_steps"] == b["env_steps"] == 200
        assert a["success_rate"] == b["success_rate"]  # same seeds, same episodes


def _stat(pid: int) -> tuple[str, int]:
    """(state letter, parent pid) of a process from /proc; ("Z", 0) once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return "Z", 0
    return fields[0], int(fields[1])


def _children(pid: int) -> list[int]:
    """Live worker processes (multiprocessing spawn) whose parent is ``pid``."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        state, ppid = _stat(int(entry.name))
        if ppid == pid and b"spawn_main" in cmd and state != "Z":
            out.append(int(entry.name))
    return out


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc")
def test_sigterm_stops_the_worker_processes_too(tmp_path):
    """SIGTERM to ``gstlo experiment --workers 2`` stops its workers (they would otherwise run
    on, writing into the run directories) and says how to resume."""
    import signal
    import subprocess
    import sys
    import time

    args = [sys.executable, "-m", "gstlo_cli", "experiment", "--env", "letter", "--size", "5"]
    args += ["--letters", "2", "--methods", "naive-ppo", "--tasks", "1", "--seeds", "2"]
    args += ["--steps", "5000000", "--envs", "4", "--subgoals", "2", "--workers", "2"]
    proc = subprocess.Popen(
        [*args, "--out", str(tmp_path / "exp")],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while len(_children(proc.pid)) < 2:
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the workers never started"
            time.sleep(0.2)
        workers = _children(proc.pid)
        time.sleep(2)  # let them get into their runs
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "resumes" in err
    time.sleep(0.5)
    alive = [w for w in workers if _stat(w)[0] != "Z"]
    assert not alive, f"workers {alive} still run"
