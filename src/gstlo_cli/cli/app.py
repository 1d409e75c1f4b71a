"""The ``gstlo`` Typer application: one small module per command, registered here.

Heavy libraries (torch, minihack) are imported inside the commands that need them, so that
``gstlo --help``, ``gstlo fsm`` and ``gstlo check`` start fast.
"""

from __future__ import annotations

from typing import Annotated

import typer

from gstlo_cli import __version__

app = typer.Typer(
    name="gstlo",
    help="Ground the subgoal symbols of temporal-logic tasks from image observations (GSTLO).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"gstlo {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print the version."),
    ] = False,
) -> None:
    """Ground the subgoal symbols of temporal-logic tasks from image observations (GSTLO)."""


# One module per command (group), in the order ``gstlo --help`` lists them. Each module adds its
# commands to ``app`` when imported, and importing it must stay cheap.
COMMAND_MODULES = ("fsm", "check", "tasks", "env", "ground", "solve", "transfer", "experiment")


def _register() -> None:
    import importlib
    import importlib.util

    for name in COMMAND_MODULES:
        module = f"gstlo_cli.cli.{name}"
        if importlib.util.find_spec(module) is not None:
            importlib.import_module(module)


_register()


def main() -> None:
    app()
