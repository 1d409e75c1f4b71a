"""``gstlo transfer``: ground new tasks on a grounded run's map, reusing what is grounded."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from gstlo_cli.cli.app import app
from gstlo_cli.cli.common import EXIT_FAILED, EXIT_OK, console, err_console, fail, print_json


@app.command("transfer")
def transfer_command(
    run: Annotated[Path, typer.Argument(help="A grounded run directory.")],
    task: Annotated[str, typer.Option(help="New tasks: a task file or a formula.")],
    steps: Annotated[
        int, typer.Option(help="Environment-step budget of each grounding.")
    ] = 300_000,
    out: Annotated[Path | None, typer.Option(help="New run directory.")] = None,
    compare: Annotated[
        bool, typer.Option(help="Also ground the same tasks from scratch, side by side.")
    ] = True,
    threads: Annotated[int, typer.Option(help="Torch CPU threads.")] = 1,
    as_json: Annotated[bool, typer.Option("--json", help="Print only JSON.")] = False,
) -> None:
    """Discover only the symbols the run has not grounded; report steps beside from scratch."""
    import torch

    from gstlo_cli.envs.errors import EnvOptionError
    from gstlo_cli.evaluate.rundir import RunDirError
    from gstlo_cli.evaluate.transfer import TransferError, run_transfer
    from gstlo_cli.tl import FormulaSyntaxError
    from gstlo_cli.tl.tasks import TaskFileError, read_task_argument

    if steps < 1:
        fail("--steps must be at least 1")
    torch.set_num_threads(max(1, threads))
    try:
        tasks = [str(t.formula) for t in read_task_argument(task)]
        target = out if out is not None else run.with_name(run.name + "-transfer")
        progress = None if as_json else _progress
        result = run_transfer(run, tasks, steps, target, compare=compare, on_progress=progress)
    except (TransferError, RunDirError, FormulaSyntaxError, TaskFileError, EnvOptionError) as exc:
        fail(str(exc))
    if as_json:
        print_json(result)
    else:
        _print(result)
    raise typer.Exit(EXIT_OK if result["transfer"].get("unambiguous") else EXIT_FAILED)


_last: dict[str, int] = {}


def _progress(phase: str, metrics: dict[str, Any]) -> None:
    steps = int(metrics.get("env_steps", 0))
    if steps - _last.get(phase, -(10**9)) >= 20_000:
        _last[phase] = steps
        err_console.print(
            f"{phase}: {steps:,} steps, S_I {metrics.get('important_states', 0)}", markup=False
        )


def _print(result: dict[str, Any]) -> None:
    t = result["transfer"]
    console.print(f"transfer from {result['from_run']} (grounded: {', '.join(result['known'])})")
    for symbol, row in t.get("labeling", {}).items():
        state = row.get("state")
        where = row.get("where") or "-"
        mark = "reused" if result["known"].get(symbol) == state else "new"
        console.print(f"  {symbol}: state {state if state is not None else '-'} ({mark}) {where}")
    for line in result["contradictions"]:
        console.print(f"  contradiction: {line}")
    console.print(
        f"transfer: {t['env_steps']:,} env steps, accuracy {t['accuracy']:.2f}, "
        f"unambiguous {bool(t.get('unambiguous'))}"
    )
    scratch = result.get("from_scratch")
    if scratch is not None:
        console.print(
            f"from scratch: {scratch['env_steps']:,} env steps, "
            f"accuracy {scratch['accuracy']:.2f}, "
            f"unambiguous {bool(scratch.get('unambiguous'))}"
        )
        if result.get("steps_ratio") is not None:
            console.print(f"steps ratio (transfer / from scratch): {result['steps_ratio']:.2f}")
