"""``gstlo fsm``: a formula's FSM for people (text), for Graphviz (--dot), or as JSON (--json)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gstlo_cli.cli.app import app
from gstlo_cli.cli.common import EXIT_FAILED, console, fail, print_json, warn

#: Print the language in the human view when it has at most this many words.
LANGUAGE_SHOWN = 24


def _tasks(formula: str | None, file: Path | None):
    from gstlo_cli.tl import FormulaSyntaxError, parse
    from gstlo_cli.tl.tasks import Task, TaskFileError, load_tasks

    if (formula is None) == (file is None):
        fail("give either a FORMULA or --file TASKS (one of them)")
    try:
        if file is not None:
            return load_tasks(file)
        return [Task(parse(formula), formula.strip())]
    except (FormulaSyntaxError, TaskFileError) as exc:
        fail(str(exc))


def _show(task, fsm, report) -> None:
    from rich.table import Table

    from gstlo_cli.tl import language

    console.print(f"[bold]{task.formula}[/bold]  ({fsm.number_of_nodes() - 2} subgoal nodes)")
    table = Table(show_header=True, header_style="bold", box=None, pad_edge=False)
    table.add_column("node")
    table.add_column("symbol")
    table.add_column("next")
    for node, data in fsm.nodes(data=True):
        symbol = data.get("symbol", "(initial)" if node == fsm.graph["initial"] else "(accepting)")
        table.add_row(node, symbol, ", ".join(fsm.successors(node)) or "-")
    console.print(table)
    try:
        words = language(fsm, satisfiable_only=True, limit=LANGUAGE_SHOWN)
    except ValueError:
        console.print(f"language: more than {LANGUAGE_SHOWN} sequences")
    else:
        console.print(f"language ({len(words)} sequence{'s' if len(words) != 1 else ''}):")
        for word in sorted(words):
            console.print("  " + " ; ".join(word))
    for reason in report.reasons():
        warn(f"{task.formula}: {reason}")


@app.command("fsm")
def fsm_command(
    formula: Annotated[str | None, typer.Argument(help="A formula, e.g. 'a;(b&c)'.")] = None,
    file: Annotated[
        Path | None, typer.Option("--file", "-f", help="A task file: one formula per line.")
    ] = None,
    dot: Annotated[bool, typer.Option("--dot", help="Print Graphviz DOT.")] = False,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print networkx node-link JSON only.")
    ] = False,
) -> None:
    """Compile formulas into FSMs and print them. Exit 1 if a task can never be satisfied."""
    from gstlo_cli.tl import FormulaTooLargeError, compile_fsm, satisfiability
    from gstlo_cli.tl.formats import to_dot, to_json_data

    if dot and as_json:
        fail("--dot and --json exclude each other")
    tasks = _tasks(formula, file)
    results = []
    for task in tasks:
        try:
            fsm = compile_fsm(task.formula)
        except FormulaTooLargeError as exc:
            fail(f"{task.where()}: {exc}")
        results.append((task, fsm, satisfiability(fsm)))

    if as_json:
        data = [
            {
                "formula": str(task.formula),
                "satisfiable": report.satisfiable,
                "problems": report.reasons(),
                "fsm": to_json_data(fsm),
            }
            for task, fsm, report in results
        ]
        print_json(data[0] if formula is not None else data)
    elif dot:
        for i, (task, fsm, report) in enumerate(results):
            console.print(to_dot(fsm, name=f"task{i}"), end="", markup=False)
            for reason in report.reasons():
                warn(f"{task.formula}: {reason}")
    else:
        for i, (task, fsm, report) in enumerate(results):
            if i:
                console.print()
            _show(task, fsm, report)
    if not all(report.satisfiable for _, _, report in results):
        raise typer.Exit(EXIT_FAILED)
