"""``gstlo env show`` / ``gstlo env list`` through typer's CliRunner."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from gstlo_cli import envs
from gstlo_cli.cli.app import app

runner = CliRunner()


def test_show_room_as_text():
    result = runner.invoke(app, ["env", "show", "--env", "room", "--layout-seed", "3"])
    assert result.exit_code == 0, result.output
    expected = envs.make("room", layout_seed=3).map_text()
    assert expected in result.stdout
    assert "symbols: a, b, c, d, e" in result.stdout and "legend" in result.stdout


def test_show_letter_options_reach_the_map():
    result = runner.invoke(
        app, ["env", "show", "--env", "letter", "--size", "7", "--symbols", "xyz"]
    )
    assert result.exit_code == 0, result.output
    rows = result.stdout.splitlines()[:7]
    assert all(len(row) == 14 for row in rows)
    grid = "".join(rows)
    assert all(f" {s}" in grid for s in "xyz") and " a" not in grid
    json_out = runner.invoke(app, ["env", "show", "--letters", "3", "--json"])
    assert json_out.exit_code == 0
    data = json.loads(json_out.stdout)
    assert data["symbols"] == ["a", "b", "c"] and len(data["map"]) == 9
    assert data["id"] == "gstlo/Letter-v0"


def test_show_writes_a_png(tmp_path):
    out = tmp_path / "map.png"
    result = runner.invoke(
        app, ["env", "show", "--env", "room", "--layout-seed", "3", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    picture = np.asarray(Image.open(out).convert("RGB"))
    assert picture.shape == (11 * 32, 11 * 32, 3)
    assert np.array_equal(picture, envs.make("room", layout_seed=3).render_map())
    assert str(out) in result.stdout


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--size", "2"], "--size"),
        (["--env", "room", "--size", "10"], "--size"),
        (["--letters", "30"], "--letters"),
        (["--symbols", "aa"], "--symbols"),
        (["--layout-seed", "-4"], "--layout-seed"),
        (["--env", "atari"], "--env"),
        (["--out", "/no/such/folder/map.png"], "--out"),
        (["--out", "map.jpg"], "--out"),
        (["--out", "map.png", "--cell-px", "0"], "--cell-px"),
    ],
)
def test_bad_options_exit_2_with_a_message_on_stderr(args, needle, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["env", "show", *args])
    assert result.exit_code == 2
    assert needle in result.stderr and "error" in result.stderr
    assert result.stdout == ""


def test_list():
    result = runner.invoke(app, ["env", "list"])
    assert result.exit_code == 0
    for name, env_id in envs.GYM_IDS.items():
        assert name in result.stdout and env_id in result.stdout


def test_env_show_does_not_import_torch_or_minihack(tmp_path):
    code = (
        "import sys\n"
        "from gstlo_cli.cli.app import app\n"
        "try:\n"
        "    app(['env', 'show', '--env', 'room', '--out', 'm.png'])\n"
        "except SystemExit as e:\n"
        "    assert e.code in (0, None), e.code\n"
        "bad = [m for m in ('torch', 'minihack', 'nle') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=tmp_path)
    assert (tmp_path / "m.png").exists()
