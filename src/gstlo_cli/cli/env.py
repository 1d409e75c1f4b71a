"""``gstlo env``: look at the environments' maps (``show``) and list them (``list``).

``gstlo env show --env room --layout-seed 3 --out map.png`` writes a picture of the map with
the symbols, keys and locks drawn; without ``--out`` the map is printed as text. Impossible
options exit with code 2 and say which option and why.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from gstlo_cli.cli.app import app
from gstlo_cli.cli.common import console, fail, print_json

env_app = typer.Typer(
    help="Look at the environments (Letter World, Room, MiniHack).",
    no_args_is_help=True,
    rich_markup_mode=None,
)
app.add_typer(env_app, name="env")


def _options(**given: Any) -> dict[str, Any]:
    return {k: v for k, v in given.items() if v is not None}


@env_app.command("show")
def show(
    env: Annotated[str, typer.Option("--env", help="letter, room or minihack.")] = "letter",
    layout_seed: Annotated[
        int, typer.Option("--layout-seed", help="The map's layout seed (fixes the map).")
    ] = 0,
    size: Annotated[
        int | None, typer.Option("--size", help="Grid side (letter: >= 3; room: odd >= 7).")
    ] = None,
    letters: Annotated[
        int | None, typer.Option("--letters", help="Number of letters (a, b, c, ...).")
    ] = None,
    symbols: Annotated[
        str | None, typer.Option("--symbols", help="The letters to place, e.g. 'abcxyz'.")
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Write a PNG picture here instead of text.")
    ] = None,
    cell_px: Annotated[
        int, typer.Option("--cell-px", help="Pixels per cell of the picture (letter, room).")
    ] = 32,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the map as JSON (text rows, symbols).")
    ] = False,
) -> None:
    """Show the map of an environment: a picture (--out) or text."""
    from gstlo_cli.envs import ENV_NAMES, GYM_IDS, EnvOptionError, make

    name = env.lower()
    if name not in ENV_NAMES:
        fail(f"option '--env': unknown environment {env!r}; choose one of {', '.join(ENV_NAMES)}")
    options = _options(layout_seed=layout_seed, size=size, letters=letters, symbols=symbols)
    try:
        environment = make(name, **options)
    except EnvOptionError as error:
        fail(f"option '--{error.option.replace('_', '-')}': {error.reason}")
    base = environment.unwrapped
    if out is not None:
        if cell_px < 1:
            fail(f"option '--cell-px': must be at least 1, got {cell_px}")
        if not out.parent.exists():
            fail(f"option '--out': folder {str(out.parent)!r} does not exist")
        if out.suffix.lower() != ".png":
            fail(
                f"option '--out': the picture is written as PNG; use a .png name, not {out.name!r}"
            )
        from PIL import Image

        picture = base.render_map(cell_px) if name != "minihack" else base.render_map()
        try:
            Image.fromarray(picture).save(out, format="PNG")
        except OSError as error:
            fail(f"option '--out': cannot write {str(out)!r}: {error}")
        console.print(f"wrote {out} ({picture.shape[1]} x {picture.shape[0]} pixels)", markup=False)
        environment.close()
        return
    text = base.map_text()
    symbols_text = ", ".join(base.symbols)
    if as_json:
        print_json(
            {
                "env": name,
                "id": GYM_IDS[name],
                "layout_seed": layout_seed,
                "symbols": list(base.symbols),
                "map": text.splitlines(),
            }
        )
    else:
        console.print(text, markup=False, highlight=False, soft_wrap=True)
        console.print(f"symbols: {symbols_text}", markup=False, soft_wrap=True)
        if name != "minihack":
            from gstlo_cli.envs.render import TEXT_LEGEND

            console.print(TEXT_LEGEND, markup=False, soft_wrap=True)
    environment.close()


@env_app.command("list")
def list_envs() -> None:
    """List the environments, their gymnasium ids and default symbols."""
    from gstlo_cli.envs import ENV_NAMES, GYM_IDS

    for name in ENV_NAMES:
        console.print(f"{name:9s} {GYM_IDS[name]}", markup=False)
