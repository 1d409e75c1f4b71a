"""``gstlo transfer`` on a tiny Letter World: reuse what is grounded, discover only the new."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from gstlo_cli.cli.app import app

runner = CliRunner()

FAST = (
    'exploration = "random"\nmetrics_every = 500\n'
    "[representation]\nwarmup_steps = 10\nbatch_size = 32\n"
    "[importance]\nsteps_per_round = 5\nmax_trajectories = 16\n"
    "[ff]\nupdates_per_round = 2\nbatch_size = 64\n"
)


@pytest.fixture(scope="module")
def grounded(tmp_path_factory):
    root = tmp_path_factory.mktemp("transfer")
    config = root / "fast.toml"
    config.write_text(FAST)
    args = ["ground", "--size", "5", "--letters", "3", "--task", "a;b", "--envs", "4"]
    args += ["--max-steps", "30", "--config", str(config), "--steps", "30000"]
    result = runner.invoke(app, [*args, "--out", str(root / "base"), "--json"])
    summary = json.loads(result.stdout)
    # Not a skip: a learner that stops grounding this tiny a;b is a regression to see.
    assert summary["unambiguous"], "the tiny base run did not ground a and b within its budget"
    return root, summary


def test_transfer_reuses_grounded_symbols_and_needs_fewer_steps(grounded):
    root, base = grounded
    out = root / "new"
    result = runner.invoke(
        app,
        ["transfer", str(root / "base"), "--task", "a;b;c", "--steps", "30000",
         "--out", str(out), "--json"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    transfer, scratch = data["transfer"], data["from_scratch"]
    assert transfer["unambiguous"] and transfer["accuracy"] == 1.0
    for symbol in ("a", "b"):  # the old labeling is kept
        assert transfer["labeling"][symbol]["state"] == base["labeling"][symbol]["state"]
    assert transfer["labeling"]["c"]["correct"]
    assert data["contradictions"] == []
    assert transfer["env_steps"] < scratch["env_steps"]


def test_transfer_to_symbols_the_map_lacks_is_refused(grounded):
    root, _ = grounded
    result = runner.invoke(app, ["transfer", str(root / "base"), "--task", "a;z;y"])
    assert result.exit_code == 2
    assert "y, z" in result.output and "does not have" in result.output
