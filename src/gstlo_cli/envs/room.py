"""Room (paper Appendix B): four rooms, corridors, two locks and their keys, letters.

An ``n x n`` grid (default 11, the paper's; any odd ``n >= 7``) walled round, split by a wall
row and column through the middle into four rooms. Registered as ``gstlo/Room-v0``.

- Corridors: each of the 4 inner wall segments has one doorway at a random place (layout seed).
- Locks: two doorways, chosen at random, hold a green and a yellow lock. A lock is a wall until
  the agent carries the key of its colour; stepping on a key picks it up (keys are never dropped).
- Keys lie on random room cells; letters (default 5) on other random room cells. Keys and locks
  are not symbols.
- Start: a uniformly random room, then a uniformly random free cell of it (not a letter, key).
- Every map is checked by a breadth-first search over (position, keys held): from every room,
  every letter and both keys must be reachable; otherwise the layout is redrawn from the layout
  seed's generator, deterministically. (A key reachable at all is reachable without its lock.)
- Actions: ``Discrete(4)``: 0 up, 1 right, 2 down, 3 left; walls and closed locks block.
- Observation: the whole map (not egocentric: the paper shows the four rooms as the view), agent
  drawn brightened at its cell; ``grid`` (n x n x 3) or ``pixels`` (``cell_px`` per cell, glyphs
  for letters, keys and keyholes); keys vanish when picked up and locks turn dark when open, so
  the image shows which keys are held. ``noise`` as in Letter World.
- Labels: ``frozenset({x})`` while the agent stands on letter ``x``.
- Reward 0, never terminated; truncated after ``max_steps``.

Decision: the default time limit is ``round(400 * n**2 / 121)`` steps (400 for 11 x 11; the paper
gives none). It was 200 until 2026-12-21. On the 11 x 11 map of layout seed 0 the fewest steps
that complete the benchmark's six tasks from a start cell average 9.5 to 31.8 (at most 43), yet
uniform random actions complete the two hardest, ``(a&d;c)&(b;e)`` and ``e&(a;d&c;b)``, in
0.075 % and 0.33 % of 200-step episodes: 3.8 and 16 successes per million steps, against 39 and
121 at 400 and 188 and 321 at 800 (4,000 x 200 / limit episodes each). Eq. 5 needs successes,
and at 200 steps these two tasks found no important state in 2 M steps. The GSTLO learner on
the six tasks with seed 0, 2 M steps: 0.73 at 400 against 0.63 at 200 (3 tasks higher, 3 equal,
none lower; docs/benchmarks.md, "Room's time limit"), and the two hardest tasks found important
states of their own. ``max_steps`` changes it; a run saves the limit it starts with in its
``run.json``. Letter World keeps its own limit, where longer episodes were measured to hurt
(``envs.letter``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gstlo_cli.envs import render
from gstlo_cli.envs.errors import EnvOptionError
from gstlo_cli.envs.grid_core import GridMap, GridTables
from gstlo_cli.envs.grid_env import (
    GRID_OPTIONS,
    GridEnv,
    check_int,
    check_noise,
    check_obs,
    check_symbols,
    reject_unknown,
)
from gstlo_cli.envs.render import FLOOR, KEY, LETTER, LOCK, WALL

OPTIONS = GRID_OPTIONS
ROOM_NAMES = ("top-left room", "top-right room", "bottom-left room", "bottom-right room")
CORRIDOR_NAMES = ("top corridor", "bottom corridor", "left corridor", "right corridor")
MAX_LAYOUT_TRIES = 1000


def default_max_steps(size: int) -> int:
    return max(1, round(400 * size * size / 121))


def default_max_steps_before_2026_12_21(size: int) -> int:
    """The default time limit until 2026-12-21, with which runs whose ``run.json`` holds no
    ``max_steps`` were made (``evaluate.grounding.GroundJob.from_json``)."""
    return max(1, round(200 * size * size / 121))


def _rooms(size: int) -> np.ndarray:
    """Region index per cell: 0..3 the rooms, 4..7 the doorway candidates, -1 walls."""
    mid = size // 2
    region = np.full((size, size), -1, dtype=np.int64)
    low, high = slice(1, mid), slice(mid + 1, size - 1)
    region[low, low], region[low, high] = 0, 1
    region[high, low], region[high, high] = 2, 3
    return region


def room_map(size: int, symbols: tuple[str, ...], layout_seed: int) -> GridMap:
    """The Room map of ``layout_seed``, redrawn until solvable from every room."""
    rng = np.random.default_rng([layout_seed, 0x200A])
    mid = size // 2
    inner = np.arange(1, mid)
    outer = np.arange(mid + 1, size - 1)
    base_region = _rooms(size)
    room_cells = [np.flatnonzero(base_region.ravel() == k) for k in range(4)]
    all_room_cells = np.concatenate(room_cells)
    for _ in range(MAX_LAYOUT_TRIES):
        kind = np.where(base_region >= 0, FLOOR, WALL)
        item = np.full((size, size), -1, dtype=np.int64)
        region = base_region.copy()
        doors = [
            (int(rng.choice(inner)), mid),  # top: between the top-left and top-right rooms
            (int(rng.choice(outer)), mid),  # bottom
            (mid, int(rng.choice(inner))),  # left: between the top-left and bottom-left rooms
            (mid, int(rng.choice(outer))),  # right
        ]
        for k, door in enumerate(doors):
            kind[door] = FLOOR
            region[door] = 4 + k
        for key, corridor in enumerate(rng.choice(4, size=2, replace=False)):
            kind[doors[corridor]] = LOCK
            item[doors[corridor]] = key
        cells = rng.choice(all_room_cells, size=2 + len(symbols), replace=False)
        kind.flat[cells[:2]] = KEY
        item.flat[cells[:2]] = (0, 1)
        kind.flat[cells[2:]] = LETTER
        item.flat[cells[2:]] = np.arange(len(symbols))
        starts = tuple(c[kind.ravel()[c] == FLOOR] for c in room_cells)
        if any(len(s) == 0 for s in starts):
            continue
        colours = render.LETTER_PALETTE[rng.permutation(len(render.LETTER_PALETTE))[: len(symbols)]]
        grid_map = GridMap(
            name="room",
            kind=kind,
            item=item,
            symbols=symbols,
            letter_rgb=colours,
            n_keys=2,
            torus=False,
            start_groups=starts,
            layout_seed=layout_seed,
            region=region,
            region_names=ROOM_NAMES + CORRIDOR_NAMES,
        )
        if solvable(grid_map):
            return grid_map
    raise EnvOptionError(
        "letters", f"no solvable {size} x {size} room map found in {MAX_LAYOUT_TRIES} tries"
    )


def solvable(grid_map: GridMap, tables: GridTables | None = None) -> bool:
    """From every room, every letter and both keys can be reached (search over cell x keys).

    One start cell per room suffices: a room's cells are joined without doors, and holding more
    keys never blocks a move.
    """
    tables = tables or GridTables(grid_map, 1)
    n2 = grid_map.size**2
    kind = grid_map.kind.ravel()
    targets = np.flatnonzero((kind == LETTER) | (kind == KEY))
    for group in grid_map.start_groups:
        seen = tables.reachable(group[:1]).reshape(-1, n2).any(axis=0)
        if not seen[targets].all():
            return False
    return True


class RoomEnv(GridEnv):
    """Room; options in the module docstring (``size``, ``letters`` or ``symbols``, ``obs``,
    ``cell_px``, ``noise``, ``layout_seed``, ``max_steps``)."""

    def __init__(
        self,
        *,
        size: int = 11,
        letters: int | None = None,
        symbols: str | None = None,
        obs: str = "grid",
        cell_px: int | None = None,
        noise: float = 0.0,
        layout_seed: int = 0,
        max_steps: int | None = None,
        render_mode: str | None = None,
        **unknown: Any,
    ) -> None:
        reject_unknown(unknown, OPTIONS)
        size = check_int("size", size, 7)
        if size % 2 == 0:
            raise EnvOptionError(
                "size", f"must be odd (a wall row and column in the middle), got {size}"
            )
        room_cells = 4 * (size // 2 - 1) ** 2
        # two keys and at least one free start cell per room
        names = check_symbols(symbols, letters, 5, room_cells - 2 - 4)
        px = check_obs(obs, cell_px)
        noise = check_noise(noise)
        layout_seed = check_int("layout_seed", layout_seed, 0)
        steps = (
            default_max_steps(size) if max_steps is None else check_int("max_steps", max_steps, 1)
        )
        self.obs_mode = obs
        super().__init__(room_map(size, names, layout_seed), px, noise, steps, render_mode)
