"""The hand-made corridor world of the agreement tests (``test_agreement``, ``test_reserve``):
8 cells seen as an image with the agent's cell lit, letters on some cells, and random walks
whose success bits come from the real task monitor."""

from __future__ import annotations

import numpy as np

from gstlo_cli.learn.buffers import Trajectory
from gstlo_cli.learn.representation import Representation, RepresentationConfig
from gstlo_cli.tl import compile_fsm
from gstlo_cli.tl.monitor import Monitor

CELLS = 8
SHAPE = (1, CELLS, 3)
REP = Representation(SHAPE, RepresentationConfig(kind="pixels"))


def image(cell: int) -> np.ndarray:
    img = np.full(SHAPE, 20, dtype=np.uint8)
    img[0, cell] = 220
    return img


def path(cells: list[int], episode: int, success: bool = True, task: int = 0) -> Trajectory:
    """The trajectory that visits ``cells`` (its images; the actions are not read)."""
    return Trajectory(
        obs=np.stack([image(c) for c in cells]),
        actions=np.zeros(len(cells) - 1, dtype=np.int64),
        success=success,
        task=task,
        node="v0",
        cond_index=0,
        episode_id=episode,
    )


def walk_cells(
    formula: str, letters: dict[int, str], n: int, seed: int, steps: int
) -> list[tuple[list[int], bool]]:
    """``n`` random walks on the corridor as (cells, success), each from a cell that is no
    letter and ending where the task completes or at ``steps``; the success bit by the task's
    own monitor over the true labels."""
    rng = np.random.default_rng(seed)
    monitor = Monitor(compile_fsm(formula))
    out = []
    for _ in range(n):
        cell = int(rng.choice([c for c in range(CELLS) if c not in letters]))
        cells = [cell]
        monitor.reset([letters[cell]] if cell in letters else [])
        success = False
        for _ in range(steps - 1):
            cell = int(np.clip(cell + rng.choice([-1, 1]), 0, CELLS - 1))
            cells.append(cell)
            if monitor.step([letters[cell]] if cell in letters else []):
                success = True
                break
        out.append((cells, success))
    return out
