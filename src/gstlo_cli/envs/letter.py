"""Letter World (paper Appendix B, after LTL2Action's Letter World).

An ``n x n`` grid (default 9 with 7 letters, the paper's main setting; 7 and 11 in its
ablations) on a torus, no walls. Registered as ``gstlo/Letter-v0``.

- Actions: ``Discrete(4)``: 0 up, 1 right, 2 down, 3 left (moves wrap around the torus).
- Observation: ``uint8`` image of the whole grid seen egocentrically: rolled so the agent's cell
  is the centre cell ``(n // 2, n // 2)``. ``obs="grid"``: ``n x n x 3``, one pixel per cell,
  the letters' colours fixed per map by the layout seed; ``obs="pixels"``: ``cell_px`` pixels
  per cell (default 8) with a drawn glyph per letter. The agent's cell is drawn brightened.
  ``noise``: standard deviation of Gaussian pixel noise (default 0).
- Labels: ``frozenset({x})`` while the agent stands on letter ``x``, else empty.
- Reward 0, never terminated (tasks come from ``TaskWrapper``); truncated after ``max_steps``.
- Start: a uniformly random non-letter cell each episode (the agent never starts on a letter, so
  a first subgoal can always be completed, paper III-B).
- Maps are valid only if every letter can be reached from every start cell without stepping on
  another letter (a BFS over the non-letter cells); invalid layouts are redrawn from the layout
  seed's generator, deterministically.

Decision: the default time limit is ``round(100 * n**2 / 81)`` steps: 100 for the 9 x 9 map, where
the longest shortest path between two cells on the torus is 8 steps, so a sequence of all 7
letters needs at most 56 steps and a random explorer still visits most of the map; the limit
scales with the number of cells (60 for 7 x 7, 149 for 11 x 11). LTL2Action's Letter World
allows 500 steps on 7 x 7. Measured on the 9 x 9 map with 7 letters (layout seed 0, 2026-12-16,
1,024 episodes of uniform random actions per cell): ``d&(b;c&f;a)&(e|g)`` succeeds in 0.3 % of
the episodes at 100 steps, 6.7 % at 200, 64 % at 500; ``c&((e;d)|(a;g))&(b;f)`` in 1.8 %, 18 %
and 85 %. Yet the GSTLO learner did worse at 200 on the first of them (seeds 0 and 1: 0.14 and
0.29 at 1 M steps, against 0.71 and 0.14 at 100): its 599 conditioned successes at the node of
``b`` were long walks that pass every letter, as the failures do, and eq. 5 found no next
state there in 855 k steps. So the limit stays 100; ``max_steps`` changes it.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from gstlo_cli.envs import render
from gstlo_cli.envs.errors import EnvOptionError
from gstlo_cli.envs.grid_core import GridMap
from gstlo_cli.envs.grid_env import (
    GRID_OPTIONS,
    GridEnv,
    check_int,
    check_noise,
    check_obs,
    check_symbols,
    reject_unknown,
)
from gstlo_cli.envs.render import FLOOR, LETTER

OPTIONS = GRID_OPTIONS
MAX_LAYOUT_TRIES = 1000


def default_max_steps(size: int) -> int:
    return max(1, round(100 * size * size / 81))


def letters_reachable(letter_cells: np.ndarray, size: int) -> bool:
    """Every letter can be reached from every non-letter cell without crossing another letter.

    Each connected component of non-letter cells (4-neighbours on the torus) must touch every
    letter.
    """
    is_letter = np.zeros(size * size, dtype=bool)
    is_letter[letter_cells] = True
    component = np.full(size * size, -1)
    wanted = set(int(c) for c in letter_cells)
    for seed in range(size * size):
        if is_letter[seed] or component[seed] >= 0:
            continue
        component[seed] = seed
        touched: set[int] = set()
        queue = deque([seed])
        while queue:
            cell = queue.popleft()
            r, c = divmod(cell, size)
            for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
                nxt = (nr % size) * size + nc % size
                if is_letter[nxt]:
                    touched.add(nxt)
                elif component[nxt] < 0:
                    component[nxt] = seed
                    queue.append(nxt)
        if touched != wanted:
            return False
    return True


def letter_map(size: int, symbols: tuple[str, ...], layout_seed: int) -> GridMap:
    """The Letter World map of ``layout_seed``: letter cells and colours, redrawn until valid."""
    rng = np.random.default_rng([layout_seed, 0x1E77E2])
    for _ in range(MAX_LAYOUT_TRIES):
        cells = rng.choice(size * size, size=len(symbols), replace=False)
        if letters_reachable(cells, size):
            break
    else:
        raise EnvOptionError(
            "letters",
            f"no valid {size} x {size} map with {len(symbols)} letters found in "
            f"{MAX_LAYOUT_TRIES} tries (every letter must be reachable without crossing another)",
        )
    kind = np.full((size, size), FLOOR, dtype=np.int64)
    item = np.full((size, size), -1, dtype=np.int64)
    kind.flat[cells] = LETTER
    item.flat[cells] = np.arange(len(symbols))
    colours = render.LETTER_PALETTE[rng.permutation(len(render.LETTER_PALETTE))[: len(symbols)]]
    free = np.flatnonzero(kind.ravel() == FLOOR)
    return GridMap(
        name="letter",
        kind=kind,
        item=item,
        symbols=symbols,
        letter_rgb=colours,
        n_keys=0,
        torus=True,
        start_groups=(free,),
        layout_seed=layout_seed,
    )


class LetterEnv(GridEnv):
    """Letter World; options in the module docstring (``size``, ``letters`` or ``symbols``,
    ``obs``, ``cell_px``, ``noise``, ``layout_seed``, ``max_steps``)."""

    def __init__(
        self,
        *,
        size: int = 9,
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
        size = check_int("size", size, 3)
        names = check_symbols(symbols, letters, 7, size * size - 1)
        px = check_obs(obs, cell_px)
        noise = check_noise(noise)
        layout_seed = check_int("layout_seed", layout_seed, 0)
        steps = (
            default_max_steps(size) if max_steps is None else check_int("max_steps", max_steps, 1)
        )
        self.obs_mode = obs
        super().__init__(letter_map(size, names, layout_seed), px, noise, steps, render_mode)
