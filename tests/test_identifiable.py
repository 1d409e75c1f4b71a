"""Which symbols the success bits can single out on a grid map (``evaluate.identifiable``), on
the real Room map of the protocol (11 x 11, 5 letters, layout 0)."""

from __future__ import annotations

import numpy as np
import pytest

from gstlo_cli.envs import make
from gstlo_cli.evaluate.identifiable import ceiling, replacements
from gstlo_cli.tl import compile_fsm


@pytest.fixture(scope="module")
def tables():
    env = make("room", size=11, letters=5)
    yield env.unwrapped.tables
    env.close()


def test_a_symbol_the_task_does_not_need_can_move_anywhere(tables):
    found = replacements(tables, compile_fsm("a|(a&b)"))  # the language of `a`
    m = tables.map
    free = int(np.isin(m.kind, [0, 3, 4]).sum())  # floor, keys and locks
    assert found["a"] == [] and len(found["b"]) == free
    assert ceiling(tables, compile_fsm("a|(a&b)")) == 0.5


def test_every_symbol_of_the_protocol_room_tasks_can_be_singled_out(tables):
    for task in ["(c|a|d)&(b;e)", "b&a|(d;e;c)", "a|e;c|d|b"]:
        assert ceiling(tables, compile_fsm(task)) == 1.0, task


def test_from_the_top_rooms_d_of_bade_could_be_any_cell_every_way_into_es_room_passes(tables):
    """Walks that start in the top-left room, off the doorway's side, reach ``e`` (6, 9) only
    through the green key (3, 3), the doorway (3, 4)-(3, 6), ``d`` (4, 8), the green lock
    (5, 8) and the cell below it (6, 8): from them ``d`` could be any of those cells, as the
    agreement search found on Room runs (docs/benchmarks.md)."""
    n = tables.map.size
    rows, cols = np.divmod(np.concatenate(tables.map.start_groups), n)
    top_left = np.concatenate(tables.map.start_groups)[(rows <= 4) & (cols <= 3)]
    assert len(top_left) > 5
    found = replacements(tables, compile_fsm("b&a|(d;e;c)"), starts=top_left)
    assert found["d"] == [(3, 3), (3, 4), (3, 5), (3, 6), (5, 8), (6, 8)]
    assert found["e"] == [] and found["c"] == []
