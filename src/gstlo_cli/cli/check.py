"""``gstlo check``: does a trace of label sets complete a task, and at which step?"""

from __future__ import annotations

import re
from typing import Annotated

import typer

from gstlo_cli.cli.app import app
from gstlo_cli.cli.common import EXIT_FAILED, console, fail, print_json

_SYMBOL = re.compile(r"[a-z][a-z0-9_]*\Z")


def parse_step(text: str, position: int) -> frozenset[str]:
    """``-`` is the empty label set; otherwise symbols joined by commas (``a,b``)."""
    if text.strip() == "-":
        return frozenset()
    symbols = [s.strip() for s in text.split(",")]
    for s in symbols:
        if not _SYMBOL.match(s):
            fail(
                f"step {position} ({text!r}): {s!r} is not a symbol; a step is '-' (no symbol) "
                "or symbols joined by commas, e.g. 'a,b'"
            )
    return frozenset(symbols)


@app.command("check")
def check_command(
    formula: Annotated[str, typer.Argument(help="The task formula, e.g. 'l;(w|g)'.")],
    steps: Annotated[
        list[str] | None,
        typer.Argument(help="Label sets of s_1, s_2, ...: '-' for none, or 'a,b'."),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON only.")] = False,
) -> None:
    """Exit 0 and print 'completed at step N' if the trace completes the task, else exit 1."""
    from gstlo_cli.tl import FormulaSyntaxError, first_completion, parse

    try:
        task = parse(formula)
    except FormulaSyntaxError as exc:
        fail(str(exc))
    trace = [parse_step(s, i) for i, s in enumerate(steps or [], start=1)]
    if not trace:
        fail("give at least one STEP (the label set of the first state)")
    step = first_completion(task, trace)
    if as_json:
        print_json(
            {"formula": str(task), "steps": len(trace), "completed": step is not None, "step": step}
        )
    else:
        console.print(f"completed at step {step}" if step is not None else "not completed")
    if step is None:
        raise typer.Exit(EXIT_FAILED)
