"""``gstlo solve``: solve tasks zero-shot with a grounded run (paper IV-A, App. A, V-B, Fig. 9).

``gstlo solve RUN`` solves the run's training tasks, ``--task F`` (a task file or a formula)
other tasks over its grounded symbols, ``--unseen N`` N random satisfiable tasks over the
grounded symbols that are not training tasks. The agent follows the FF heads along the path of
each task's FSM that the FF values rate best (``gstlo_cli.evaluate.solve``); the evaluator
reports success rate, mean episode length, and the shortest possible length on the true map.

Exit 0 when it ran (whatever the success rates), 1 when a task is refused because it uses a
symbol the run has not grounded, 2 for bad input (a missing, damaged or foreign run, a bad
formula or file, a symbol the map does not have).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from gstlo_cli.cli.app import app
from gstlo_cli.cli.common import EXIT_FAILED, console, err_console, fail, print_json


@app.command("solve")
def solve_command(
    run: Annotated[Path, typer.Argument(help="A run directory written by `gstlo ground`.")],
    task: Annotated[
        str | None,
        typer.Option(help="A task file or a formula (default: the run's training tasks)."),
    ] = None,
    unseen: Annotated[
        int | None,
        typer.Option(help="Solve this many random unseen tasks over the grounded symbols."),
    ] = None,
    subgoals: Annotated[
        int | None,
        typer.Option(
            help="Symbol occurrences per unseen task (default: 3, at most the "
            "number of grounded symbols)."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the unseen tasks and the episodes.")] = 0,
    episodes: Annotated[int, typer.Option(help="Episodes per task (run in parallel).")] = 20,
    replan: Annotated[
        str, typer.Option(help="When to re-choose the path: subgoal (default) or step.")
    ] = "subgoal",
    epsilon: Annotated[
        float | None,
        typer.Option(help="Random-action probability (default: the run's ff.epsilon_guide)."),
    ] = None,
    max_steps: Annotated[
        int | None, typer.Option(help="Episode time limit (default: the run's).")
    ] = None,
    allow_ambiguous: Annotated[
        bool,
        typer.Option("--allow-ambiguous", help="Use the best guess for symbols named ambiguously."),
    ] = False,
    threads: Annotated[
        int, typer.Option(help="torch CPU threads (small batched forwards: 1 is fastest).")
    ] = 1,
    as_json: Annotated[bool, typer.Option("--json", help="Print only JSON.")] = False,
) -> None:
    """Solve tasks zero-shot with a run's FF heads and learned labeling."""
    from gstlo_cli.evaluate.solve import (
        SolveError,
        SolveSettings,
        UngroundedError,
        load_solver,
        report_json,
        solve_tasks,
    )
    from gstlo_cli.tl import FormulaSyntaxError
    from gstlo_cli.tl.tasks import TaskFileError, read_task_argument

    if task is not None and unseen is not None:
        fail("--task and --unseen exclude each other")
    if episodes < 1:
        fail("--episodes must be at least 1")
    if unseen is not None and unseen < 1:
        fail("--unseen must be at least 1")
    if subgoals is not None and subgoals < 1:
        fail("--subgoals must be at least 1")
    if subgoals is not None and unseen is None:
        fail("--subgoals needs --unseen")
    if replan not in ("subgoal", "step"):
        fail(f"--replan must be 'subgoal' or 'step', not {replan!r}")
    if epsilon is not None and not 0.0 <= epsilon <= 1.0:
        fail("--epsilon must lie in [0, 1]")
    if max_steps is not None and max_steps < 1:
        fail("--max-steps must be at least 1")
    if threads < 1:
        fail("--threads must be at least 1")

    import torch

    torch.set_num_threads(threads)
    settings = SolveSettings(
        episodes=episodes, seed=seed, epsilon=epsilon, replan=replan, max_steps=max_steps
    )
    extra: dict[str, Any] = {}
    try:
        solver = load_solver(run, allow_ambiguous=allow_ambiguous)
        if unseen is not None:
            n_sub = subgoals if subgoals is not None else min(3, max(1, len(solver.grounded)))
            tasks: list[Any] = solver.unseen_tasks(unseen, n_sub, seed)
            mode = "unseen"
            extra = {"unseen": unseen, "subgoals": n_sub}
        elif task is not None:
            tasks = [t.formula for t in read_task_argument(task)]
            mode = "given"
        else:
            tasks = list(solver.training_tasks)
            mode = "training"
        for t in tasks:
            solver.check_task(t)
    except UngroundedError as exc:
        fail(str(exc), EXIT_FAILED)
    except (SolveError, FormulaSyntaxError, TaskFileError) as exc:
        fail(str(exc))
    except FileNotFoundError as exc:
        fail(f"{exc.filename}: no such file")

    if not as_json:
        err_console.print(
            f"solving {len(tasks)} task(s), {episodes} episodes each, grounded symbols "
            f"{', '.join(f'{s}=state {i}' for s, i in solver.grounded.items())}",
            markup=False,
        )
    reports = solve_tasks(solver, tasks, settings)
    data = report_json(solver, reports, mode, settings, extra)
    if as_json:
        print_json(data)
    else:
        _print_table(data)


def _fmt(value: Any, digits: int = 1) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _print_table(data: dict[str, Any]) -> None:
    from rich.table import Table

    title = {
        "training": "training tasks",
        "given": "given tasks",
        "unseen": f"{data.get('unseen')} unseen tasks ({data.get('subgoals')} subgoals)",
    }[data["mode"]]
    table = Table(title=f"zero-shot solving: {title}  (run {data['run_dir']})")
    for col, just in (
        ("task", "left"),
        ("success", "right"),
        ("mean length", "right"),
        ("length (successes)", "right"),
        ("shortest", "right"),
        ("ratio", "right"),
        ("path taken (first choice)", "left"),
    ):
        table.add_column(col, justify=just)
    for r in data["tasks"]:
        paths = r["paths"]
        chosen = ", ".join(
            f"{w or '-'}" + (f" x{n}" if len(paths) > 1 else "") for w, n in paths.items()
        )
        table.add_row(
            r["task"]
            + (" (training)" if r.get("seen_in_training") and data["mode"] != "training" else ""),
            f"{r['success_rate']:.2f}",
            _fmt(r["mean_length"]),
            _fmt(r["mean_length_success"]),
            _fmt(r["mean_shortest"]),
            _fmt(r["length_ratio"], 2),
            chosen,
        )
    o = data["overall"]
    table.add_section()
    table.add_row(
        f"overall ({o['tasks']} tasks)",
        _fmt(o["success_rate"], 2),
        _fmt(o["mean_length"]),
        _fmt(o["mean_length_success"]),
        _fmt(o["mean_shortest"]),
        _fmt(o["length_ratio"], 2),
        "",
    )
    console.print(table)
    console.print(
        "shortest: fewest steps from each episode's start cell on the true map (evaluator); "
        "ratio: length / shortest over successful episodes",
        style="dim",
    )
