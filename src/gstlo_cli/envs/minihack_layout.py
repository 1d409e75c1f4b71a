"""The MiniHack map of the paper (Section V-B, Appendix B) as plain data: where the six objects
lie, the des-file that builds it, and the evaluator's planner. Imports neither NLE nor MiniHack.

Map coordinates are (row, col) on the 10 x 10 map, row 0 at the top; NetHack's des-file uses
(x, y) = (col, row).

Object choices (the paper names "apple, orange, meat and pancake" to eat and "stone and gray
rock" to kick):

- ``apple``, ``orange``, ``pancake``: NetHack's items of those names.
- ``meat``: a ``meatball`` (a NetHack meat item eaten in one turn; "huge chunk of meat" takes 15
  turns and a "food ration" is not meat).
- ``stone``: a ``flint`` stone, which NetHack shows as a "gray stone" (weight 10; unlike a
  loadstone it can be kicked, unlike a luckstone it does not change the hero's luck).
- ``rock``: a ``rock`` (weight 10). A boulder was rejected: kicking one only hurts ("Ouch!"),
  walking into it pushes it, and it blocks the line of sight, so parts of the map go dark.

All objects are created uncursed (a cursed apple puts the hero to sleep) with quantity 1.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

MAP_SIZE = 10
"""Side of the square map (paper, Appendix B: "the map is a 10x10 grid")."""

EAT = "eat"
KICK = "kick"


@dataclass(frozen=True)
class MapObject:
    """One symbol of the MiniHack map and the NetHack object that stands for it."""

    symbol: str
    nethack_name: str
    des_class: str
    interaction: str
    letter: str


OBJECTS: tuple[MapObject, ...] = (
    MapObject("apple", "apple", "%", EAT, "a"),
    MapObject("meat", "meatball", "%", EAT, "m"),
    MapObject("orange", "orange", "%", EAT, "o"),
    MapObject("pancake", "pancake", "%", EAT, "p"),
    MapObject("rock", "rock", "*", KICK, "r"),
    MapObject("stone", "flint", "*", KICK, "s"),
)
OBJECT_BY_SYMBOL: dict[str, MapObject] = {o.symbol: o for o in OBJECTS}
SYMBOLS: tuple[str, ...] = tuple(sorted(OBJECT_BY_SYMBOL))

# Move directions in action order (north, east, south, west) as (d_row, d_col).
DIRECTIONS: tuple[tuple[int, int], ...] = ((-1, 0), (0, 1), (1, 0), (0, -1))
DIRECTION_NAMES = ("north", "east", "south", "west")
INITIAL_FACING = 0
"""The hero faces north at the start of an episode (the kick direction before any move)."""


def layout_positions(layout_seed: int) -> dict[str, tuple[int, int]]:
    """Cells of the six objects for a layout seed: six distinct cells drawn uniformly."""
    rng = np.random.default_rng(layout_seed)
    cells = rng.choice(MAP_SIZE * MAP_SIZE, size=len(OBJECTS), replace=False)
    return {
        obj.symbol: (int(c) // MAP_SIZE, int(c) % MAP_SIZE)
        for obj, c in zip(OBJECTS, cells, strict=True)
    }


def level_des(positions: dict[str, tuple[int, int]]) -> str:
    """The des-file of the level, written with MiniHack's ``LevelGenerator``.

    A lit 10 x 10 floor, the six objects (uncursed, quantity 1), and the arrival region (the
    whole map; NetHack picks the cell with its own RNG, the env rejects cells with an object).
    """
    from minihack import LevelGenerator

    gen = LevelGenerator(w=MAP_SIZE, h=MAP_SIZE, lit=True)
    for obj in OBJECTS:
        row, col = positions[obj.symbol]
        gen.add_object(obj.nethack_name, obj.des_class, place=(col, row), cursestate="uncursed")
        # LevelGenerator.add_object has no quantity argument; without one NetHack may make a
        # stack of two apples. The des-file grammar takes ",quantity:1" after the curse state.
        gen.footer = gen.footer.rstrip("\n") + ",quantity:1\n"
    gen.set_start_rect((0, 0), (MAP_SIZE - 1, MAP_SIZE - 1))
    return gen.get_des()


def map_text(positions: dict[str, tuple[int, int]], agent_pos: tuple[int, int] | None) -> str:
    """The map as text: '.' floor, one letter per object, '@' the agent; then a legend."""
    grid = [["."] * MAP_SIZE for _ in range(MAP_SIZE)]
    for sym, (r, c) in positions.items():
        grid[r][c] = OBJECT_BY_SYMBOL[sym].letter
    if agent_pos is not None:
        grid[agent_pos[0]][agent_pos[1]] = "@"
    legend = ", ".join(
        f"{o.letter}={o.symbol} ({o.nethack_name}, {o.interaction})" for o in OBJECTS
    )
    return "\n".join("".join(row) for row in grid) + "\n" + legend


def describe(positions: dict[str, tuple[int, int]], agent_pos: tuple[int, int]) -> str:
    """Where a state is: its cell, the object there and the objects in the 4 neighbours."""
    r, c = int(agent_pos[0]), int(agent_pos[1])
    text = f"cell ({r}, {c})"
    at = [s for s, p in positions.items() if p == (r, c)]
    if at:
        text += f", on {at[0]}"
    near = [
        f"{s} ({name})"
        for (dr, dc), name in zip(DIRECTIONS, DIRECTION_NAMES, strict=True)
        for s, p in positions.items()
        if p == (r + dr, c + dc)
    ]
    if near:
        text += ", next to " + ", ".join(near)
    return text


def kicked_landing(obj_pos: tuple[int, int], direction: int) -> tuple[int, int]:
    """Where a kicked stone/rock comes to rest on the open map: at the map edge.

    NetHack moves a kicked object up to ``range = STR/2 - weight/40`` cells from the hero
    (dokick.c); for the weight-10 stones and any Valkyrie strength this reaches the edge of a
    10-wide map, and an object with no free cell behind it does not move ("Thump!").
    """
    dr, dc = DIRECTIONS[direction]
    r, c = obj_pos
    while 0 <= r + dr < MAP_SIZE and 0 <= c + dc < MAP_SIZE:
        r, c = r + dr, c + dc
    return (r, c)


def shortest_plan(
    positions: dict[str, tuple[int, int]],
    word: Sequence[str],
    start: tuple[int, int],
    facing: int = INITIAL_FACING,
) -> list[int] | None:
    """A shortest action sequence (0-3 moves N/E/S/W, 4 kick, 5 eat) that completes ``word``
    in order from ``start`` with the hero facing ``facing``; None if none exists.

    Accounting: every action is one step. A food symbol completes with the eat action on the
    food's cell; the food is then gone, so a food symbol that repeats in ``word`` makes it
    impossible. A kick symbol completes with the kick action from a cell next to the object
    while the hero faces it; the kick direction is the direction of the hero's last move (a
    move into the map edge turns the hero without moving it). A kicked object then lies at the
    map edge in the kick direction (``kicked_landing``), which matters when the word kicks it
    again. Objects never block walking. Breadth-first search over (cell, facing, progress,
    where the stone and the rock lie).
    """
    for sym in word:
        if sym not in OBJECT_BY_SYMBOL:
            raise ValueError(f"unknown symbol {sym!r} in word; the map has {', '.join(SYMBOLS)}")
    word = tuple(word)
    if not word:
        return []
    kickables = tuple(o.symbol for o in OBJECTS if o.interaction == KICK)
    start_state = (
        (int(start[0]), int(start[1])),
        int(facing),
        0,
        tuple(positions[s] for s in kickables),
    )
    parent: dict = {start_state: None}
    queue = deque([start_state])

    def path_to(state, last_action: int) -> list[int]:
        actions = [last_action]
        while parent[state] is not None:
            state, action = parent[state]
            actions.append(action)
        return actions[::-1]

    while queue:
        state = queue.popleft()
        pos, face, k, kpos = state
        target = word[k]
        obj = OBJECT_BY_SYMBOL[target]
        done_state, action = None, None
        if obj.interaction == EAT:
            if pos == positions[target] and target not in word[:k]:
                done_state, action = (pos, face, k + 1, kpos), 5
        else:
            i = kickables.index(target)
            dr, dc = DIRECTIONS[face]
            if (pos[0] + dr, pos[1] + dc) == kpos[i]:
                new_kpos = list(kpos)
                new_kpos[i] = kicked_landing(kpos[i], face)
                done_state, action = (pos, face, k + 1, tuple(new_kpos)), 4
        if done_state is not None:
            if done_state[2] == len(word):
                return path_to(state, action)
            if done_state not in parent:
                parent[done_state] = (state, action)
                queue.append(done_state)
        for d, (dr, dc) in enumerate(DIRECTIONS):
            r, c = pos[0] + dr, pos[1] + dc
            nxt = (r, c) if 0 <= r < MAP_SIZE and 0 <= c < MAP_SIZE else pos
            succ = (nxt, d, k, kpos)
            if succ not in parent:
                parent[succ] = (state, d)
                queue.append(succ)
    return None


def shortest_completion(
    positions: dict[str, tuple[int, int]],
    word: Sequence[str],
    start: tuple[int, int],
    facing: int = INITIAL_FACING,
) -> int | None:
    """Fewest env steps from ``start`` to complete ``word`` in order (``shortest_plan``)."""
    plan = shortest_plan(positions, word, start, facing)
    return None if plan is None else len(plan)
