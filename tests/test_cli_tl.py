"""``gstlo fsm``, ``gstlo check`` and ``gstlo tasks sample`` as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys

import networkx as nx
from typer.testing import CliRunner

from gstlo_cli import __version__
from gstlo_cli.cli.app import app

runner = CliRunner()


def run(*args):
    return runner.invoke(app, list(args))


def test_version_and_help():
    assert run("--version").output.strip() == f"gstlo {__version__}"
    result = run("--help")
    assert result.exit_code == 0 and "fsm" in result.output and "check" in result.output


def test_fsm_text_dot_json():
    result = run("fsm", "a;(b&c)")
    assert result.exit_code == 0
    assert "a ; b ; c" in result.output and "a ; c ; b" in result.output
    dot = run("fsm", "--dot", "a|b")
    assert dot.exit_code == 0 and dot.output.startswith("digraph") and '"v0" -> "v1"' in dot.output
    data = json.loads(run("fsm", "--json", "l;(w|g)").output)
    graph = nx.node_link_graph(data["fsm"], edges="edges")
    assert graph.graph["initial"] == "v0" and graph.graph["accepting"] == "vT"
    assert data["satisfiable"] is True


def test_fsm_file(tmp_path):
    tasks = tmp_path / "t.txt"
    tasks.write_text("a;b\n# c\nb|c\n")
    data = json.loads(run("fsm", "--json", "--file", str(tasks)).output)
    assert [d["formula"] for d in data] == ["a;b", "b|c"]
    tasks.write_text("a;b\n(a\n")
    result = run("fsm", "--file", str(tasks))
    assert result.exit_code == 2 and f"{tasks}:2:3" in result.output


def test_fsm_warns_on_unsatisfiable_and_exits_1():
    result = run("fsm", "a;a")
    assert result.exit_code == 1 and "can never be satisfied" in result.output


def test_fsm_bad_input_exits_2_with_a_caret():
    for bad in ["", "a;", "(a|b", "a;;b", "A;b", "a b", "a;(b|)"]:
        result = run("fsm", bad)
        assert result.exit_code == 2, bad
        assert "^" in result.output and "Traceback" not in result.output
    assert run("fsm").exit_code == 2


def test_check():
    ok = run("check", "l;(w|g)", "-", "l", "-", "g")
    assert ok.exit_code == 0 and ok.output.strip() == "completed at step 4"
    no = run("check", "a;b", "-", "a")
    assert no.exit_code == 1 and no.output.strip() == "not completed"
    data = json.loads(run("check", "--json", "a;b", "-", "a,b", "a", "b").output)
    assert data == {"formula": "a;b", "steps": 4, "completed": True, "step": 4}
    assert run("check", "a;b", "-", "A").exit_code == 2
    assert run("check", "a;b").exit_code == 2


def test_tasks_sample():
    result = run("tasks", "sample", "--symbols", "a,b,c,d", "--n", "6", "--subgoals", "4")
    lines = result.output.strip().splitlines()
    assert result.exit_code == 0 and len(lines) == 6
    again = run("tasks", "sample", "--symbols", "a,b,c,d", "--n", "6", "--subgoals", "4")
    assert again.output == result.output
    assert run("tasks", "sample", "--symbols", "A,b").exit_code == 2


def test_light_commands_import_neither_torch_nor_minihack():
    code = (
        "import sys\n"
        "from gstlo_cli.cli.app import app\n"
        "for args in (['--help'], ['fsm', 'a;b'], ['check', 'a;b', '-', 'a', 'b']):\n"
        "    try:\n"
        "        app(args)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "print(sorted(m for m in ('torch', 'minihack', 'nle') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_python_m_runs_the_same_app():
    out = subprocess.run(
        [sys.executable, "-m", "gstlo_cli", "check", "a|b", "-", "b"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0 and out.stdout.strip() == "completed at step 2"
