"""``gstlo tasks``: random satisfiable tasks for experiments."""

from __future__ import annotations

from typing import Annotated

import typer

from gstlo_cli.cli.app import app
from gstlo_cli.cli.common import console, fail, print_json

tasks_app = typer.Typer(help="Task files and random tasks.", no_args_is_help=True)
app.add_typer(tasks_app, name="tasks")


@tasks_app.command("sample")
def sample_command(
    symbols: Annotated[str, typer.Option(help="Symbols to draw from, joined by commas.")],
    n: Annotated[int, typer.Option("--n", help="How many tasks.")] = 6,
    subgoals: Annotated[int, typer.Option(help="Symbol occurrences per task.")] = 4,
    seed: Annotated[int, typer.Option(help="Random seed (same seed, same tasks).")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON list only.")] = False,
) -> None:
    """Print N random satisfiable formulas (sequence/or/and mixes), one per line."""
    from gstlo_cli.cli.check import _SYMBOL
    from gstlo_cli.tl.sampler import sample_tasks

    pool = [s.strip() for s in symbols.split(",") if s.strip()]
    bad = [s for s in pool if not _SYMBOL.match(s)]
    if not pool or bad:
        fail(
            f"--symbols: {', '.join(map(repr, bad)) or 'nothing given'} is not a symbol list "
            "such as 'a,b,c'"
        )
    if n < 1:
        fail("--n must be at least 1")
    if subgoals < 1:
        fail("--subgoals must be at least 1")
    try:
        tasks = sample_tasks(pool, n, subgoals, seed)
    except ValueError as exc:
        fail(str(exc))
    if as_json:
        print_json([str(t) for t in tasks])
    else:
        for t in tasks:
            console.print(str(t), markup=False)
