"""``gstlo ground`` as a user runs it: bad input, a tiny real run, its run directory, resume."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from gstlo_cli.cli.app import app
from gstlo_cli.evaluate.rundir import read_jsonl

runner = CliRunner()

TINY = ["--size", "5", "--letters", "2", "--envs", "4", "--max-steps", "30"]


@pytest.fixture
def fast_config(tmp_path):
    path = tmp_path / "fast.toml"
    # Tiny settings of the real learner, so that a run of a few thousand steps takes seconds.
    path.write_text(
        'exploration = "random"\nmetrics_every = 500\n'
        "[representation]\nwarmup_steps = 10\nbatch_size = 32\n"
        "[importance]\nsteps_per_round = 5\nmax_trajectories = 16\n"
        "[ff]\nupdates_per_round = 2\nbatch_size = 64\n"
    )
    return path


def ground(*args):
    return runner.invoke(app, ["ground", *args])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--env", "nowhere"], "nowhere"),
        (["--task", "a;;b"], "unexpected ';'"),
        (["--task", "a;z", *TINY], "z"),
        (["--task", "a;b", "--size", "-3"], "size"),
        (["--task", "missing.txt"], "no such task file"),
        (["--task", "a;b", "--steps", "0"], "--steps"),
        (["--task", "a;b", "--cell-px", "4"], "cell_px"),
    ],
)
def test_bad_input_exits_2_with_a_message(tmp_path, args, message):
    result = ground(*args, "--out", str(tmp_path / "run"))
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output


def test_bad_config_and_resume_targets_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("train_every = -1\n")
    result = ground("--task", "a;b", *TINY, "--config", str(bad), "--out", str(tmp_path / "r"))
    assert result.exit_code == 2 and "train_every" in result.output
    result = ground("--resume", str(tmp_path / "nothing"))
    assert result.exit_code == 2 and "no such run directory" in result.output
    # A resumed run keeps its own settings: what would silently be ignored is refused.
    result = ground("--resume", str(tmp_path / "nothing"), "--config", str(bad), "--size", "5")
    assert result.exit_code == 2 and "--config, --size cannot be given" in result.output


def test_a_config_file_goes_over_the_methods_own_defaults(tmp_path):
    from gstlo_cli.evaluate.methods import config_from_file

    part = tmp_path / "part.toml"
    part.write_text("borrow_positives = true\n")
    b1 = config_from_file("baseline1", part)
    assert b1.borrow_positives and not b1.pre_fr  # still eq. 5 without pre_FR
    assert config_from_file("gstlo-random-explore", part).exploration == "random"
    assert config_from_file("gstlo-options", part).guidance == "options"
    against = tmp_path / "against.toml"
    against.write_text('exploration = "ppo"\n')
    result = ground(
        "--task", "a;b", *TINY, "--method", "gstlo-random-explore", "--config", str(against),
        "--out", str(tmp_path / "r"),
    )  # fmt: skip
    assert result.exit_code == 2 and "exploration" in result.output, result.output
    assert "gstlo-random-explore" in result.output and not (tmp_path / "r").exists()


def test_tiny_run_writes_its_run_directory(tmp_path, fast_config, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "run"
    result = ground(
        "--task", "a;b", *TINY, "--steps", "2000", "--config", str(fast_config),
        "--out", str(out), "--json",
    )  # fmt: skip
    assert result.exit_code in (0, 1), result.output
    summary = json.loads(result.stdout)
    for key in ("accuracy", "naming_accuracy", "env_steps", "wall_seconds", "labeling", "run_dir"):
        assert key in summary
    assert summary["env_steps"] >= 2000 or summary["unambiguous"]
    assert summary["naming_ceiling"] == 1.0  # a;b: nothing to confuse (matching.naming_ceiling)
    # important states read as no symbol by the matching (0 when a one-to-one map fits)
    assert isinstance(summary["matching_erased"], int) and summary["matching_erased"] >= 0
    assert (result.exit_code == 0) == bool(summary["unambiguous"])
    for name in (
        "run.json", "config.toml", "metrics.jsonl", "checkpoint.pt", "rebuilt_fsm.json",
        "rebuilt_fsm.dot", "labeling.pt", "labeling.json", "summary.json", "accuracy.png",
    ):  # fmt: skip
        assert (out / name).is_file(), name
    records = read_jsonl(out / "metrics.jsonl")
    assert records and all("env_steps" in r and "accuracy" in r for r in records)
    # Letter World's images have one label set each: judging a state by its image (the
    # evaluator's accuracy) and by the step it was taken from alone agree
    assert all(r["accuracy_at_step"] == r["accuracy"] for r in records)
    assert summary["accuracy_at_step"] == summary["accuracy"]
    # the evaluator's count of the symbols that held in an episode (TruthRecorder)
    seen = [r for r in records if r["symbols_per_episode"] is not None]
    assert seen and all(0 <= r["symbols_per_episode"] <= r["symbols"] for r in seen)
    from gstlo_cli.ground.labeling import LabelingFunction

    LabelingFunction.load(out / "labeling.pt")
    # the same directory is not overwritten
    again = ground("--task", "a;b", *TINY, "--steps", "100", "--out", str(out))
    assert again.exit_code == 2 and "--resume" in again.output


def test_resume_ends_where_the_uninterrupted_run_ends(tmp_path, fast_config):
    common = ["--task", "a;b", *TINY, "--config", str(fast_config), "--checkpoint-every", "800"]
    whole = ground(*common, "--steps", "2400", "--out", str(tmp_path / "whole"), "--json")
    assert whole.exit_code in (0, 1), whole.output
    part = ground(*common, "--steps", "1600", "--out", str(tmp_path / "part"), "--json")
    assert part.exit_code in (0, 1), part.output
    resumed = ground("--resume", str(tmp_path / "part"), "--steps", "2400", "--json")
    assert resumed.exit_code == whole.exit_code, resumed.output
    a, b = json.loads(whole.stdout), json.loads(resumed.stdout)
    for key in ("env_steps", "episodes", "accuracy", "naming_accuracy", "important_states",
                "matching_erased"):  # fmt: skip
        assert a[key] == b[key], key
    strip = ("wall_seconds",)
    ma = [
        {k: v for k, v in r.items() if k not in strip}
        for r in read_jsonl(tmp_path / "whole" / "metrics.jsonl")
    ]
    mb = [
        {k: v for k, v in r.items() if k not in strip}
        for r in read_jsonl(tmp_path / "part" / "metrics.jsonl")
    ]
    assert ma[-1] == mb[-1]


def test_resuming_a_checkpoint_with_another_head_count_says_how(tmp_path, fast_config):
    # A run made with 3 FF heads; its config then asks for the default (4 for 2 letters), as
    # a run of an older gstlo does: the resume is refused with the setting that fixes it.
    cfg = tmp_path / "heads.toml"
    cfg.write_text(
        fast_config.read_text().replace("metrics_every", "max_important_states = 3\nmetrics_every")
    )
    run = tmp_path / "run"
    first = ground(
        "--task", "a;b", *TINY, "--config", str(cfg), "--steps", "800", "--out", str(run)
    )
    assert first.exit_code in (0, 1), first.output
    saved = (run / "config.toml").read_text()
    assert "max_important_states = 3" in saved
    (run / "config.toml").write_text(
        saved.replace("max_important_states = 3", 'max_important_states = "none"')
    )
    refused = ground("--resume", str(run), "--steps", "1600")
    assert refused.exit_code == 2, refused.output
    assert "max_important_states = 3" in refused.output and "Traceback" not in refused.output
    (run / "config.toml").write_text(saved)
    again = ground("--resume", str(run), "--steps", "1600")
    assert again.exit_code in (0, 1), again.output


def test_minihack_run_with_coarser_observations(tmp_path, fast_config, monkeypatch):
    """``--cell-px`` reaches the env and the run directory; a resume keeps it and refuses a
    new one. Real NLE, in a temporary working directory."""
    pytest.importorskip("nle")
    pytest.importorskip("minihack")
    monkeypatch.chdir(tmp_path)
    run = tmp_path / "mh"
    args = ["--env", "minihack", "--task", "apple|rock", "--envs", "2", "--max-steps", "20"]
    result = ground(
        *args, "--cell-px", "4", "--steps", "300", "--config", str(fast_config),
        "--out", str(run), "--json",
    )  # fmt: skip
    assert result.exit_code in (0, 1), result.output
    summary = json.loads(result.output)
    assert summary["env_steps"] >= 300 and summary["run_dir"] == str(run)
    started = json.loads((run / "run.json").read_text())
    assert started["env_options"]["cell_px"] == 4
    assert started["env_options"]["stairs"] is False  # saved as decided
    again = ground("--resume", str(run), "--cell-px", "8")
    assert again.exit_code == 2 and "--cell-px" in again.output
    more = ground("--resume", str(run), "--steps", "600", "--json")
    assert more.exit_code in (0, 1), more.output
    assert json.loads(more.output)["env_steps"] >= 600
