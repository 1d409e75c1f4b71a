"""The single-environment face of the batched grid core, shared by Letter World and Room.

A ``GridEnv`` is a ``BatchedGridCore`` with ``B = 1``, so the single and the vector environments
agree by construction. It adds the gymnasium API and the evaluator helpers of the team contract
(``render_map``, ``map_text``, ``describe``, ``shortest_completion``, ``enumerate_states``),
which read the true map and are never used by the learner.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from gstlo_cli.envs import render
from gstlo_cli.envs.errors import EnvOptionError
from gstlo_cli.envs.grid_core import (
    BatchedGridCore,
    GridMap,
    GridTables,
    draw_key,
    next_episode_keys,
)
from gstlo_cli.envs.render import KEY, KEY_NAMES, LETTER, LOCK

OBS_MODES = ("grid", "pixels")
DEFAULT_CELL_PX = 8


#: The keyword options of Letter World and Room.
GRID_OPTIONS = (
    "size",
    "letters",
    "symbols",
    "obs",
    "cell_px",
    "noise",
    "layout_seed",
    "max_steps",
    "render_mode",
)


def reject_unknown(unknown: dict[str, Any], known: Sequence[str]) -> None:
    if unknown:
        name = sorted(unknown)[0]
        raise EnvOptionError(name, f"unknown option; known options: {', '.join(known)}")


def check_int(option: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise EnvOptionError(option, f"must be an integer, got {value!r}")
    if value < minimum:
        raise EnvOptionError(option, f"must be at least {minimum}, got {value}")
    return int(value)


def check_noise(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.number):
        raise EnvOptionError("noise", f"must be a number, got {value!r}")
    if not math.isfinite(value) or value < 0:
        raise EnvOptionError("noise", f"must be a finite number >= 0, got {value}")
    return float(value)


def check_obs(obs: Any, cell_px: Any) -> int:
    """Pixels per cell of the observation: 1 for ``grid``, ``cell_px`` (default 8) for pixels."""
    if obs not in OBS_MODES:
        raise EnvOptionError("obs", f"must be one of {', '.join(OBS_MODES)}, got {obs!r}")
    if obs == "grid":
        if cell_px is not None:
            raise EnvOptionError("cell_px", "only applies to obs='pixels'")
        return 1
    return DEFAULT_CELL_PX if cell_px is None else check_int("cell_px", cell_px, 1)


def check_symbols(symbols: Any, letters: Any, default_count: int, capacity: int) -> tuple[str, ...]:
    """The map's symbols: ``symbols`` (distinct lower-case letters) or the first ``letters`` of
    a..z (default ``default_count``); at most 26 and at most ``capacity``."""
    if symbols is not None:
        if isinstance(symbols, str):
            symbols = tuple(symbols)
        symbols = tuple(symbols)
        bad = [s for s in symbols if not (isinstance(s, str) and s in render.LETTERS)]
        if bad or not symbols:
            raise EnvOptionError("symbols", f"must be distinct single letters a-z, got {symbols!r}")
        if len(set(symbols)) != len(symbols):
            raise EnvOptionError("symbols", f"letters repeat in {''.join(symbols)!r}")
        if letters is not None and check_int("letters", letters, 1) != len(symbols):
            raise EnvOptionError(
                "letters", f"{letters} disagrees with the {len(symbols)} symbols given"
            )
    else:
        count = default_count if letters is None else check_int("letters", letters, 1)
        if count > 26:
            raise EnvOptionError("letters", f"at most 26 letters (a-z), got {count}")
        symbols = tuple(render.LETTERS[:count])
    if len(symbols) > capacity:
        raise EnvOptionError(
            "letters", f"{len(symbols)} letters do not fit: at most {capacity} on this map"
        )
    return tuple(sorted(symbols))


class GridEnv(gym.Env):
    """Base class of ``LetterEnv`` and ``RoomEnv`` (see their docstrings for the spaces).

    Reward 0 on every step and ``terminated`` never set: the task (reward R_F, ending at
    completion) comes from ``TaskWrapper``. ``truncated`` is set at ``max_steps``.
    Info: ``labels`` (frozenset of the symbols true in the state), ``agent_pos`` (row, col),
    ``keys_held`` (tuple of key colours carried), ``step``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        grid_map: GridMap,
        cell_px: int,
        noise: float,
        max_steps: int,
        render_mode: str | None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise EnvOptionError("render_mode", f"must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.map = grid_map
        self.cell_px = cell_px
        self.noise = noise
        self.max_steps = max_steps
        self.tables = GridTables(grid_map, cell_px)
        self.core = BatchedGridCore(self.tables, 1, max_steps, noise)
        self.observation_space = gym.spaces.Box(0, 255, self.tables.obs_shape, dtype=np.uint8)
        self.action_space = gym.spaces.Discrete(4)
        self._key: np.uint64 | None = None

    @property
    def symbols(self) -> tuple[str, ...]:
        return self.map.symbols

    @property
    def layout_seed(self) -> int:
        return self.map.layout_seed

    # -- gymnasium API ---------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None or self._key is None:
            self._key = draw_key(self.np_random)
        else:
            self._key = next_episode_keys(np.array([self._key]))[0]
        self.core.reset(np.ones(1, dtype=bool), np.array([self._key]))
        return self.core.observe()[0], self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._key is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        self.core.step(np.array([int(action)]))
        truncated = bool(self.core.truncated()[0])
        return self.core.observe()[0], 0.0, False, truncated, self._info()

    def render(self) -> np.ndarray | None:
        return self.render_map() if self.render_mode == "rgb_array" else None

    def _info(self) -> dict[str, Any]:
        state = int(self.core.state[0])
        return {
            "labels": self._labels_of(state),
            "agent_pos": tuple(int(x) for x in self.tables.positions[state]),
            "keys_held": self._keys_of(state),
            "step": int(self.core.t[0]),
        }

    def _labels_of(self, state: int) -> frozenset[str]:
        letter = self.tables.letter_of_state[state]
        return frozenset() if letter < 0 else frozenset({self.map.symbols[letter]})

    def _keys_of(self, state: int) -> tuple[str, ...]:
        return tuple(KEY_NAMES[k] for k in np.flatnonzero(self.tables.keys_held[state]))

    def _current_state(self) -> int | None:
        return None if self._key is None else int(self.core.state[0])

    # -- evaluator helpers (read the true map; never used by the learner) ------------------
    def render_map(self, cell_px: int = 32) -> np.ndarray:
        """A picture of the map for people (absolute, not egocentric), agent ring if reset."""
        state = self._current_state()
        keys = self.tables.keys_held[state or 0]
        agent = None if state is None else tuple(self.tables.positions[state])
        m = self.map
        return render.people_picture(m.kind, m.item, m.symbols, m.letter_rgb, keys, agent, cell_px)

    def map_text(self) -> str:
        """The map as text, two characters per cell (legend in ``render.TEXT_LEGEND``)."""
        state = self._current_state()
        keys = self.tables.keys_held[state or 0]
        cells = render.text_cells(self.map.kind, self.map.item, self.map.symbols, keys)
        if state is not None:
            r, c = self.tables.positions[state]
            cells[r, c] = "@" + cells[r, c][1] if cells[r, c][1] != "." else " @"
        return "\n".join("".join(row) for row in cells)

    def describe(self, agent_pos: Sequence[int]) -> str:
        """Where a state is, for a person: ``"cell (3, 4), on letter c"``."""
        r, c = (int(x) for x in agent_pos[:2])
        n = self.map.size
        if not (0 <= r < n and 0 <= c < n):
            raise ValueError(f"agent_pos {(r, c)} is outside the {n} x {n} map")
        parts = [f"cell ({r}, {c})"]
        if self.map.region is not None and self.map.region[r, c] >= 0:
            parts.append(self.map.region_names[self.map.region[r, c]])
        kind, item = self.map.kind[r, c], self.map.item[r, c]
        if kind == LETTER:
            parts.append(f"on letter {self.map.symbols[item]}")
        elif kind == KEY:
            parts.append(f"on the {KEY_NAMES[item]} key")
        elif kind == LOCK:
            parts.append(f"in the {KEY_NAMES[item]} lock")
        return ", ".join(parts)

    def shortest_completion(
        self, word: Sequence[str], start: Sequence[int] | None = None
    ) -> int | None:
        """Fewest steps to complete the symbols ``word`` in order on the true map.

        ``start``: an agent cell (row, col) with no keys held; ``None``: the current state
        (keys held included). A symbol completes on the step the agent enters its cell; a word
        whose first symbol holds in the start state, or with a symbol twice in a row, is never
        completed (``None``), as in the paper's semantics (III-B). Room: a search over
        (position, keys held).
        """
        unknown = [s for s in word if s not in self.map.symbols]
        if unknown:
            raise ValueError(f"symbols {unknown} are not on this map {self.map.symbols}")
        index = {s: i for i, s in enumerate(self.map.symbols)}
        if start is None:
            state = self._current_state()
            if state is None:
                raise RuntimeError("no current state: call reset() or pass start")
        else:
            state = self.tables.state_of(start)
        return self.tables.shortest_completion([index[s] for s in word], state)

    def enumerate_states(self) -> tuple[np.ndarray, list[frozenset[str]], np.ndarray]:
        """One noise-free observation per agent state reachable from the start cells.

        Returns ``(obs [N, H, W, 3], labels, positions [N, 2])``. Room: a state is (cell, keys
        held), so a cell may appear once per reachable key set.
        """
        starts = np.concatenate(self.map.start_groups)
        states = np.flatnonzero(self.tables.reachable(starts))
        obs = self.tables.observe(states)
        labels = [self._labels_of(int(s)) for s in states]
        return obs, labels, self.tables.positions[states].copy()
