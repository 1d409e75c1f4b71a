"""MiniHack environment of the paper (Section V-B, Appendix B; DESIGN.md section 4).

A real NetHack level, built with MiniHack's ``LevelGenerator`` and run by NLE: a lit 10 x 10
floor with six objects at cells fixed by ``layout_seed`` (see ``minihack_layout``): apple,
orange, meat (a meatball) and pancake, to eat; stone (a flint "gray stone") and rock, to kick.

Action space ``Discrete(6)``: 0 north, 1 east, 2 south, 3 west, 4 kick, 5 eat. MiniHack is given
the restricted NLE action tuple (``NLE_ACTIONS``); the prompts NetHack asks inside an action are
answered inside the same ``step``:

- kick asks "In what direction?": answered with the direction of the hero's last move action
  (north before the first move of an episode). A move into the map edge does not move the hero
  but turns it. This keeps the paper's 6 actions; which way the hero faces is visible to no one
  in the observation, so it is part of the history the recurrent policy must keep.
- eat asks "There is an apple here; eat it? [ynq]": answered 'y'. With no food underfoot NetHack
  asks which inventory item to eat; that is declined (ESC), so only floor food is ever eaten.
- every ``--More--`` is dismissed and any other prompt declined (ESC), as NLE does itself.

Labels (``info["labels"]``, for the task monitor and evaluators only) hold in the state right
after the step that ate or kicked the object, and are read from NetHack's own state:

- eaten: the eat prompt on NetHack's message line named the food (e.g. "There is a meatball
  here"), it was answered 'y', and NetHack's turn counter (blstats time) advanced, i.e. the hero
  ate. A meal NetHack interrupts (rotten food can knock the hero out) still counts: the hero ate
  of it; what is left stays on the floor as "partly eaten" food and can be eaten again.
- kicked: NetHack asked for the kick direction, the cell in that direction showed the stone's
  (rock's) glyph on NetHack's map just before the kick, and the turn counter advanced (a kick
  refused because the hero's leg is wounded takes no time and asks no direction). NetHack prints
  no message when a kicked stone flies, so the map is the source here.

Real NetHack rules stay in force: kicking the map edge or empty floor can hurt the hero or wound
a leg (then it cannot kick for some turns), a kicked stone flies to the map edge, and the hero can
die; death ends the episode (``terminated``, ``info["died"]``). The character is a lawful human
Valkyrie (most hit points and constitution of the starting roles), no pet, no random monsters,
autopickup off, the moon phase fixed from the seed (``fix_moon_phase``) so runs never depend on
the date.

Observation: ``uint8 [160, 160, 3]``, the 10 x 10 map cut from NLE's glyph array and drawn with
MiniHack's own 16 x 16 tiles by one array gather (``minihack_render``); equal, pixel for pixel,
to the same region of MiniHack's ``pixel`` observation. ``cell_px`` (a divisor of 16, default
16, the paper's) draws each tile shrunk by area averaging instead, so ``cell_px = 8`` gives
``[80, 80, 3]`` images (Nature-CNN input near its own 84 x 84) that every network and buffer
handles in a quarter of the pixels; the labels and the evaluator do not depend on it. Below 4
pixels a cell the image is 20 x 20 or smaller, and the networks' ``arch = "auto"`` takes the
small stride-1 CNN and the 64-wide layers of letter/room (``networks.SMALL_CNN_MAX_SIDE``).
Optional Gaussian noise (``noise``, the standard deviation in intensity units of 0..255) is
added and clipped.

The arrival staircase (decision, 2026-12-24): NetHack leaves an up staircase on the cell where
the hero arrived, a cell it draws per episode, so with it drawn every image of an episode tells
where that episode started, and each state of the map comes in as many images as there are
start cells. The paper says nothing of stairs, and the evaluator's ``enumerate_states`` never drew
one. In the MiniHack runs of 2026-12-24 (``cell_px = 8``) the 317 end states proven by
``pancake|stone&meat&orange|(rock;apple)`` were nearly all the hero on the pancake's cell, each
another image, and every training period at ``v0`` found 45 to 203 new candidates until ``v0``
was given up as a dead end. So by default (``stairs = False``) the staircase is drawn as the
floor it stands on; ``stairs = True`` draws NetHack's map as it is (the observations before
2026-12-24). Only the picture changes: NetHack, the labels and the evaluator are the same.

Episodes: ``reset(seed=...)`` seeds NetHack's core and display RNGs (no reseeding) from
``np_random``, so the same seeds give the same observations bit for bit. The hero arrives on a
cell NetHack draws (different per episode), never on an object: starts on an object are redrawn.
The episode is truncated after ``max_steps`` steps (default 200: MiniHack's default episode
length; the paper does not give one).

NLE files: NetHack runs in NLE's own temporary directory (removed on ``close``); no ttyrecs,
no save dirs, nothing in the working directory.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import gymnasium as gym
import numpy as np

from gstlo_cli.envs.errors import EnvOptionError
from gstlo_cli.envs.minihack_layout import (
    DIRECTIONS,
    EAT,
    INITIAL_FACING,
    KICK,
    MAP_SIZE,
    OBJECT_BY_SYMBOL,
    OBJECTS,
    SYMBOLS,
    describe,
    kicked_landing,
    layout_positions,
    level_des,
    map_text,
    shortest_plan,
)
from gstlo_cli.envs.minihack_render import CELL_PX_CHOICES, TILE, render_glyphs

ACTION_NAMES = ("north", "east", "south", "west", "kick", "eat")
CHARACTER = "val-hum-law-fem"

# NetHack 3.6 display.h/defsym.h: cmap indices of solid stone, the lit room floor and the up
# staircase.
S_ROOM = 19
S_STONE = 0
S_UPSTAIR = 23

_ESC = 27
_SPACE = ord(" ")
_YES = ord("y")
_MAX_PROMPTS = 64
_MAX_START_DRAWS = 100


def _nle_actions() -> tuple[int, ...]:
    from nle.nethack import actions as A

    return (
        A.CompassDirection.N,
        A.CompassDirection.E,
        A.CompassDirection.S,
        A.CompassDirection.W,
        A.Command.KICK,
        A.Command.EAT,
    )


def _object_glyphs() -> dict[str, int]:
    """NLE glyph id of each symbol's object (``GLYPH_OBJ_OFF + otyp``)."""
    from nle import nethack

    by_name = {}
    for otyp in range(nethack.NUM_OBJECTS):
        name = nethack.objdescr.from_idx(otyp).oc_name
        if name is not None and name not in by_name:
            by_name[name] = otyp
    return {o.symbol: nethack.GLYPH_OBJ_OFF + by_name[o.nethack_name] for o in OBJECTS}


class MiniHackEnv(gym.Env):
    """The paper's MiniHack level (module docstring). Options (keyword only):

    - ``layout_seed`` (int >= 0, default 0): fixes where the six objects lie.
    - ``max_steps`` (int >= 1, default 200): time limit, the episode is truncated after it.
    - ``noise`` (float >= 0, default 0): std of Gaussian observation noise, 0..255 units.
    - ``cell_px`` (1, 2, 4, 8 or 16, default 16): pixels per map cell of the observation.
    - ``stairs`` (bool, default False): draw the up staircase of the arrival cell (module
      docstring); False draws it as floor.
    - ``render_mode`` (None or "rgb_array").
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        *,
        layout_seed: int = 0,
        max_steps: int = 200,
        noise: float = 0.0,
        cell_px: int = TILE,
        stairs: bool = False,
        render_mode: str | None = None,
        **unknown: Any,
    ) -> None:
        known = ("layout_seed", "max_steps", "noise", "cell_px", "stairs", "render_mode")
        for name in unknown:
            raise EnvOptionError(
                name, f"unknown option for the minihack env; known: {', '.join(known)}"
            )
        if isinstance(layout_seed, bool) or not isinstance(layout_seed, (int, np.integer)):
            raise EnvOptionError("layout_seed", f"must be an integer, got {layout_seed!r}")
        if layout_seed < 0:
            raise EnvOptionError("layout_seed", f"must be >= 0, got {layout_seed}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)):
            raise EnvOptionError("max_steps", f"must be an integer, got {max_steps!r}")
        if max_steps < 1:
            raise EnvOptionError("max_steps", f"must be >= 1, got {max_steps}")
        if isinstance(noise, bool) or not isinstance(noise, (int, float, np.floating)):
            raise EnvOptionError("noise", f"must be a number, got {noise!r}")
        if not math.isfinite(noise) or noise < 0:
            raise EnvOptionError("noise", f"must be a finite number >= 0, got {noise}")
        if (
            isinstance(cell_px, bool)
            or not isinstance(cell_px, (int, np.integer))
            or int(cell_px) not in CELL_PX_CHOICES
        ):
            raise EnvOptionError(
                "cell_px",
                f"must be one of {', '.join(map(str, CELL_PX_CHOICES))} (pixels per map cell, "
                f"a divisor of MiniHack's {TILE}-pixel tiles), got {cell_px!r}",
            )
        if not isinstance(stairs, (bool, np.bool_)):
            raise EnvOptionError("stairs", f"must be true or false, got {stairs!r}")
        if render_mode not in (None, "rgb_array"):
            raise EnvOptionError("render_mode", f"must be None or 'rgb_array', got {render_mode!r}")

        self.layout_seed = int(layout_seed)
        self.max_steps = int(max_steps)
        self.noise = float(noise)
        self.cell_px = int(cell_px)
        self.stairs = bool(stairs)
        self.render_mode = render_mode
        self.symbols: tuple[str, ...] = SYMBOLS
        self.object_positions: dict[str, tuple[int, int]] = layout_positions(self.layout_seed)
        self.action_names = ACTION_NAMES
        side = MAP_SIZE * self.cell_px
        self.observation_space = gym.spaces.Box(0, 255, (side, side, 3), dtype=np.uint8)
        self.action_space = gym.spaces.Discrete(len(ACTION_NAMES))

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # minihack imports the deprecated pkg_resources
            from minihack.base import MiniHack
        from nle import nethack

        self._nethack_consts = nethack
        self.nle_actions = _nle_actions()
        self._glyph_of = _object_glyphs()
        self._symbol_of_glyph = {g: s for s, g in self._glyph_of.items()}
        self._floor_glyph = nethack.GLYPH_CMAP_OFF + S_ROOM
        self._stone_glyph = nethack.GLYPH_CMAP_OFF + S_STONE
        self._upstair_glyph = nethack.GLYPH_CMAP_OFF + S_UPSTAIR
        self._nle = MiniHack(
            des_file=level_des(self.object_positions),
            observation_keys=("glyphs", "blstats", "message"),
            actions=self.nle_actions,
            autopickup=False,
            pet=False,
            character=CHARACTER,
            max_episode_steps=2**62,
            allow_all_yn_questions=True,
            spawn_monsters=False,
            save_ttyrec_every=0,
            savedir=None,
            fix_moon_phase=True,
        )
        self._origin: tuple[int, int] | None = None
        self._in_episode = False
        self._done = True
        self._facing = INITIAL_FACING
        self._steps = 0
        self._pos = (0, 0)
        self._obs = np.zeros(self.observation_space.shape, dtype=np.uint8)

    # ----------------------------------------------------------------- NetHack plumbing
    def _bind_buffers(self) -> None:
        last = self._nle.last_observation
        self._glyphs = last[self._nle._glyph_index]
        self._blstats = last[self._nle._blstats_index]
        self._message = last[self._nle._message_index]
        self._internal = last[self._nle._internal_index]

    def _message_text(self) -> str:
        return bytes(self._message).split(b"\0", 1)[0].decode("ascii", "replace").strip()

    def _press(self, key: int, messages: list[str]) -> None:
        """Send one key; dismiss --More-- screens, keeping every message shown."""
        _, self._nle_done = self._nle.nethack.step(key)
        while True:
            text = self._message_text()
            if text and (not messages or messages[-1] != text):
                messages.append(text)
            if self._nle_done or not self._internal[3]:  # internal[3]: xwaitforspace
                return
            _, self._nle_done = self._nle.nethack.step(_SPACE)

    def _in_prompt(self) -> bool:
        return not self._nle_done and bool(self._internal[1] or self._internal[2])

    def _settle(self, messages: list[str]) -> None:
        """Decline any prompt still open (ESC), as NLE does, until NetHack waits for a command."""
        for _ in range(_MAX_PROMPTS):
            if not self._in_prompt():
                return
            self._press(_ESC, messages)
        raise RuntimeError(f"NetHack kept prompting after {_MAX_PROMPTS} ESCs: {messages[-3:]}")

    def _turn(self) -> int:
        return int(self._blstats[self._nethack_consts.NLE_BL_TIME])

    def _read_pos(self) -> tuple[int, int]:
        assert self._origin is not None
        x = int(self._blstats[self._nethack_consts.NLE_BL_X])
        y = int(self._blstats[self._nethack_consts.NLE_BL_Y])
        return (y - self._origin[0], x - self._origin[1])

    def _find_origin(self) -> tuple[int, int]:
        rows, cols = np.nonzero(self._glyphs != self._stone_glyph)
        r0, c0 = int(rows.min()), int(cols.min())
        if rows.max() - r0 + 1 != MAP_SIZE or cols.max() - c0 + 1 != MAP_SIZE:
            raise RuntimeError(
                f"expected a {MAP_SIZE} x {MAP_SIZE} map in NLE's glyphs, found rows "
                f"{r0}..{rows.max()} and cols {c0}..{cols.max()}"
            )
        return (r0, c0)

    def _map_glyphs(self) -> np.ndarray:
        assert self._origin is not None
        r0, c0 = self._origin
        return self._glyphs[r0 : r0 + MAP_SIZE, c0 : c0 + MAP_SIZE]

    def _observe(self) -> np.ndarray:
        glyphs = self._map_glyphs()
        if not self.stairs:
            glyphs = np.where(glyphs == self._upstair_glyph, self._floor_glyph, glyphs)
        self._obs = render_glyphs(glyphs, self.cell_px)
        if self.noise > 0:
            noisy = self._obs + self.np_random.normal(0.0, self.noise, self._obs.shape)
            return np.clip(noisy, 0, 255).astype(np.uint8)
        return self._obs

    # ----------------------------------------------------------------- gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        occupied = set(self.object_positions.values())
        for _ in range(_MAX_START_DRAWS):
            core, disp = (int(s) for s in self.np_random.integers(0, 2**62, size=2))
            self._nle.seed(core, disp, reseed=False)
            self._nle.reset()
            self._bind_buffers()
            self._nle_done = False
            if self._origin is None:
                self._origin = self._find_origin()
            self._pos = self._read_pos()
            if self._pos not in occupied:
                break
        else:
            raise RuntimeError(f"NetHack put the hero on an object {_MAX_START_DRAWS} times")
        self._in_episode = True
        self._done = False
        self._facing = INITIAL_FACING
        self._steps = 0
        info = {"labels": frozenset(), "agent_pos": self._pos, "message": self._message_text()}
        return self._observe(), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._in_episode:
            raise RuntimeError("step() before reset()")
        if self._done:
            raise RuntimeError("step() after the episode ended; call reset()")
        if not self.action_space.contains(action):
            raise ValueError(
                f"action must be an int in 0..{self.action_space.n - 1}, got {action!r}"
            )
        action = int(action)
        messages: list[str] = []
        turn_before = self._turn()
        pending: str | None = None
        if action < 4:
            self._facing = action
            self._press(self.nle_actions[action], messages)
        elif action == 4:  # kick
            dr, dc = DIRECTIONS[self._facing]
            x = int(self._blstats[self._nethack_consts.NLE_BL_X])
            y = int(self._blstats[self._nethack_consts.NLE_BL_Y])
            target = int(self._glyphs[y + dr, x + dc])
            self._press(self.nle_actions[4], messages)
            if self._in_prompt() and "direction" in self._message_text():
                self._press(self.nle_actions[self._facing], messages)
                pending = self._symbol_of_glyph.get(target)
                if pending is not None and OBJECT_BY_SYMBOL[pending].interaction != KICK:
                    pending = None  # kicking food moves it; it is no label
        else:  # eat
            self._press(self.nle_actions[5], messages)
            if self._in_prompt():
                prompt = self._message_text()
                if "here; eat" in prompt:
                    pending = self._food_in_prompt(prompt)
                    self._press(_YES, messages)
                else:  # "What do you want to eat?": inventory food is not part of the task
                    self._press(_ESC, messages)
        self._settle(messages)
        self._steps += 1
        died = bool(self._nle_done)
        labels = frozenset()
        if not died:
            self._pos = self._read_pos()
            if pending is not None and self._turn() > turn_before:
                labels = frozenset((pending,))
        elif pending is not None:
            labels = frozenset((pending,))  # the meal/kick happened; then the hero died
        truncated = not died and self._steps >= self.max_steps
        self._done = died or truncated
        obs = self._observe() if not died else self._obs.copy()
        info = {
            "labels": labels,
            "agent_pos": self._pos,
            "message": " ".join(messages),
            "died": died,
        }
        return obs, 0.0, died, truncated, info

    def _food_in_prompt(self, prompt: str) -> str | None:
        for obj in OBJECTS:
            if obj.interaction == EAT and obj.nethack_name in prompt:
                return obj.symbol
        return None

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            return self._obs.copy()
        return None

    def close(self) -> None:
        nle_env = getattr(self, "_nle", None)
        if nle_env is not None:
            nle_env.close()
            self._nle = None
        super().close()

    # ----------------------------------------------------------------- evaluator helpers
    @property
    def facing(self) -> int:
        """Direction of the hero's last move (0 north .. 3 west): the next kick's direction."""
        return self._facing

    @property
    def agent_pos(self) -> tuple[int, int]:
        return self._pos

    def layout_glyphs(self, agent_pos: tuple[int, int] | None = None) -> np.ndarray:
        """``[10, 10]`` NLE glyphs of the layout as the episode starts (no staircase drawn)."""
        grid = np.full((MAP_SIZE, MAP_SIZE), self._floor_glyph, dtype=np.int64)
        for sym, (r, c) in self.object_positions.items():
            grid[r, c] = self._glyph_of[sym]
        if agent_pos is not None:
            grid[agent_pos[0], agent_pos[1]] = self._hero_glyph()
        return grid

    def _hero_glyph(self) -> int:
        nethack = self._nethack_consts
        for i in range(nethack.NUMMONS):
            if nethack.permonst(i).mname == "valkyrie":
                return nethack.GLYPH_MON_OFF + i
        raise RuntimeError("NetHack has no valkyrie")

    def render_map(self, scale: int = 3) -> np.ndarray:
        """Picture for people: the map (NetHack's live map during an episode, else the layout)
        in MiniHack's tiles, enlarged ``scale`` times, each object's symbol written under it."""
        from PIL import Image, ImageDraw

        if self._in_episode and not self._done:
            glyphs = np.asarray(self._map_glyphs(), dtype=np.int64)
        else:
            glyphs = self.layout_glyphs()
        image = render_glyphs(glyphs).repeat(scale, axis=0).repeat(scale, axis=1)
        pil = Image.fromarray(image)
        draw = ImageDraw.Draw(pil)
        cell = TILE * scale
        for (r, c), glyph in np.ndenumerate(glyphs):
            sym = self._symbol_of_glyph.get(int(glyph))
            if sym is not None:
                draw.text((c * cell + 1, r * cell + cell - 11), sym, fill=(255, 255, 0))
        return np.asarray(pil, dtype=np.uint8)

    def map_text(self) -> str:
        """The layout as text ('@' the hero during an episode) and a legend."""
        return map_text(self.object_positions, self._pos if self._in_episode else None)

    def describe(self, agent_pos: tuple[int, int]) -> str:
        """Where a state is on the layout, e.g. "cell (3, 4), next to stone (east)"."""
        return describe(self.object_positions, agent_pos)

    def shortest_plan(
        self, word: tuple[str, ...] | list[str], start: tuple[int, int] | None = None
    ) -> list[int] | None:
        """A shortest action sequence completing ``word`` in order on the layout (accounting in
        ``minihack_layout.shortest_plan``). ``start=None``: from the current cell and facing,
        with the objects at their layout cells; else from ``start`` facing north, as at the
        start of an episode."""
        if start is None:
            if not self._in_episode:
                raise RuntimeError("shortest_plan(start=None) needs reset() first")
            return shortest_plan(self.object_positions, word, self._pos, self._facing)
        return shortest_plan(self.object_positions, word, start, INITIAL_FACING)

    def shortest_completion(
        self, word: tuple[str, ...] | list[str], start: tuple[int, int] | None = None
    ) -> int | None:
        """Fewest steps to complete ``word`` in order (``shortest_plan``'s length), or None."""
        plan = self.shortest_plan(word, start)
        return None if plan is None else len(plan)

    def enumerate_states(self) -> tuple[np.ndarray, list[frozenset[str]], list[tuple[int, int]]]:
        """Approximate: one observation per hero cell on the untouched layout, plus the states
        right after each kick.

        Covered: the hero on each of the 100 cells, objects at their layout cells (no up
        staircase drawn: NetHack puts it where the episode started); a cell with food is
        labelled with that food, because the state right after eating it looks the same (the
        hero hides the cell). Then, for each stone/rock and each neighbour cell from which it
        can be kicked, the state after the kick (the object at its landing cell, see
        ``kicked_landing``), labelled with it. Not covered: states after other objects were
        eaten or moved, the hero's hit points, wounded legs, and which way it faces (never
        visible). Rendered with the same tiles as the observations.
        """
        glyph_maps, labels, positions = [], [], []
        for r in range(MAP_SIZE):
            for c in range(MAP_SIZE):
                glyph_maps.append(self.layout_glyphs((r, c)))
                at = [s for s, p in self.object_positions.items() if p == (r, c)]
                food = [s for s in at if OBJECT_BY_SYMBOL[s].interaction == EAT]
                labels.append(frozenset(food))
                positions.append((r, c))
        for sym, (r, c) in self.object_positions.items():
            if OBJECT_BY_SYMBOL[sym].interaction != KICK:
                continue
            for d, (dr, dc) in enumerate(DIRECTIONS):
                hero = (r - dr, c - dc)
                if not (0 <= hero[0] < MAP_SIZE and 0 <= hero[1] < MAP_SIZE):
                    continue
                grid = self.layout_glyphs(hero)
                landing = kicked_landing((r, c), d)
                grid[r, c] = self._floor_glyph
                grid[landing] = self._glyph_of[sym]
                glyph_maps.append(grid)
                labels.append(frozenset((sym,)))
                positions.append(hero)
        obs = np.stack([render_glyphs(g, self.cell_px) for g in glyph_maps])
        return obs, labels, positions
