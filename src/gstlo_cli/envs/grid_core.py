"""The batched numpy core shared by Letter World and Room (paper Appendix B).

A grid world with at most two keys has few states: (keys held, agent cell), at most
``4 * n * n``. The core therefore precomputes, once per map, a table of every state's successor
under the four moves (walls, locks and key pick-ups included), its labels, its agent position and
its observation. Stepping ``B`` environments is then array indexing: ``state = next[state,
action]``, ``obs = obs_table[state]`` -- no Python loop over environments or pixels. The tables
are built by vectorised index arithmetic (the egocentric torus view of Letter World is a modular
gather of the map image); when an observation table would exceed ``OBS_TABLE_LIMIT`` bytes the
same gather runs per step instead.

Randomness: each environment carries a 64-bit *episode key*. The start of an episode and its
observation noise are hashes of that key (splitmix64), and the next episode's key is a hash of
the previous one. A seeded reset draws the key from the env's ``np_random`` (seeded by
``reset(seed=...)``), so a vector of ``B`` cores seeded ``s, s+1, ...`` follows exactly the same
episodes as single environments seeded ``s, s+1, ...``, bit for bit, with noise too.

Actions: 0 up, 1 right, 2 down, 3 left. Moving into a wall, a closed lock or off the map leaves
the agent in place (off the map only happens without the torus).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gstlo_cli.envs import render
from gstlo_cli.envs.render import KEY, LETTER, LOCK, WALL

ACTION_NAMES = ("up", "right", "down", "left")
MOVES = np.array([[-1, 0], [0, 1], [1, 0], [0, -1]], dtype=np.int64)
OBS_TABLE_LIMIT = 64 * 2**20

_U64 = np.uint64
_GOLDEN = _U64(0x9E3779B97F4A7C15)
_SALT_START = _U64(0x5A17_0000_0000_0001)
_SALT_NEXT = _U64(0x5A17_0000_0000_0002)
_SALT_NOISE = _U64(0x5A17_0000_0000_0003)


def mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser on a uint64 array (a good 64-bit hash, vectorised)."""
    with np.errstate(over="ignore"):
        z = np.asarray(x, dtype=_U64) + _GOLDEN
        z = (z ^ (z >> _U64(30))) * _U64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> _U64(27))) * _U64(0x94D049BB133111EB)
        return z ^ (z >> _U64(31))


def draw_key(rng: np.random.Generator) -> np.uint64:
    """A fresh episode key from a seeded generator (used on ``reset(seed=...)``)."""
    return _U64(rng.integers(0, 2**63, dtype=np.int64))


def next_episode_keys(keys: np.ndarray) -> np.ndarray:
    """The key of the episode after the one keyed ``keys`` (used on ``reset()`` / autoreset)."""
    return mix64(np.asarray(keys, dtype=_U64) ^ _SALT_NEXT)


def gaussian_noise(keys: np.ndarray, t: np.ndarray, size: int) -> np.ndarray:
    """Standard normal noise ``[B, size]`` (float32), a pure function of (episode key, step)."""
    with np.errstate(over="ignore"):
        step_keys = mix64(np.asarray(keys, _U64) ^ mix64(np.asarray(t, _U64) + _SALT_NOISE))
        h = mix64(step_keys[:, None] ^ (np.arange(size, dtype=_U64) * _GOLDEN)[None, :])
    u1 = ((h >> _U64(40)).astype(np.float32) + 1.0) * np.float32(2.0**-24)
    u2 = (h & _U64(0xFFFFFF)).astype(np.float32) * np.float32(2.0**-24)
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(np.float32(2 * np.pi) * u2)


@dataclass(frozen=True, eq=False)
class GridMap:
    """A fixed map: what each cell is, the symbols, colours and where episodes may start.

    ``kind`` holds ``render.FLOOR/WALL/LETTER/KEY/LOCK``; ``item`` the letter index (into
    ``symbols``) or key index (0 green, 1 yellow) of a cell, -1 elsewhere. ``start_groups`` are
    flat cell indices; an episode picks a group uniformly, then a cell of it uniformly (Room: a
    random room, then a random free cell of it). ``region`` / ``region_names`` name the part of
    the map a cell belongs to (for ``describe``).
    """

    name: str
    kind: np.ndarray
    item: np.ndarray
    symbols: tuple[str, ...]
    letter_rgb: np.ndarray
    n_keys: int
    torus: bool
    start_groups: tuple[np.ndarray, ...]
    layout_seed: int
    region: np.ndarray | None = None
    region_names: tuple[str, ...] = ()

    @property
    def size(self) -> int:
        return int(self.kind.shape[0])


@dataclass(eq=False)
class GridTables:
    """Every state's successor, labels, position and observation for one map and obs mode.

    State index ``s = keys_mask * n * n + row * n + col`` with ``keys_mask`` the bit set of keys
    held.
    """

    map: GridMap
    cell_px: int
    n_states: int = field(init=False)
    next_state: np.ndarray = field(init=False)
    labels: np.ndarray = field(init=False)
    letter_of_state: np.ndarray = field(init=False)
    positions: np.ndarray = field(init=False)
    keys_held: np.ndarray = field(init=False)
    backgrounds: np.ndarray = field(init=False)
    obs_table: np.ndarray | None = field(init=False)

    def __post_init__(self) -> None:
        m = self.map
        n = m.size
        n2 = n * n
        n_masks = 2**m.n_keys
        self.n_states = n_masks * n2
        states = np.arange(self.n_states)
        mask, cell = np.divmod(states, n2)
        row, col = np.divmod(cell, n)
        self.positions = np.stack([row, col], axis=1)
        self.keys_held = ((mask[:, None] >> np.arange(m.n_keys)) & 1).astype(bool)
        self.letter_of_state = np.where(m.kind.ravel()[cell] == LETTER, m.item.ravel()[cell], -1)
        self.labels = self.letter_of_state[:, None] == np.arange(len(m.symbols))[None, :]

        self.next_state = np.empty((self.n_states, 4), dtype=np.int64)
        for a, (dr, dc) in enumerate(MOVES):
            nr, nc = row + dr, col + dc
            if m.torus:
                nr, nc = nr % n, nc % n
                inside = np.ones(self.n_states, dtype=bool)
            else:
                inside = (nr >= 0) & (nr < n) & (nc >= 0) & (nc < n)
                nr, nc = np.where(inside, nr, row), np.where(inside, nc, col)
            kind, item = m.kind[nr, nc], m.item[nr, nc]
            has_key = (mask >> np.maximum(item, 0)) & 1 == 1
            blocked = ~inside | (kind == WALL) | ((kind == LOCK) & ~has_key)
            nr, nc = np.where(blocked, row, nr), np.where(blocked, col, nc)
            kind, item = m.kind[nr, nc], m.item[nr, nc]
            new_mask = np.where(kind == KEY, mask | (1 << np.maximum(item, 0)), mask)
            self.next_state[:, a] = new_mask * n2 + nr * n + nc

        self.backgrounds = np.stack(
            [
                render.cell_images(m.kind, m.item, m.symbols, m.letter_rgb, keys, self.cell_px)
                for keys in self.keys_held[::n2]
            ]
        )
        table_bytes = self.n_states * self.backgrounds[0].nbytes
        self.obs_table = self.render_states(states) if table_bytes <= OBS_TABLE_LIMIT else None

        counts = np.array([len(g) for g in m.start_groups])
        self._start_counts = counts.astype(np.uint64)
        self._start_cells = np.zeros((len(counts), counts.max()), dtype=np.int64)
        for g, cells in enumerate(m.start_groups):
            self._start_cells[g, : len(cells)] = cells

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        return self.backgrounds.shape[1:]

    def render_states(self, states: np.ndarray) -> np.ndarray:
        """Observations ``[N, H, W, 3]`` of ``states`` by gathering from the map images.

        Letter World (torus): the image is rolled so the agent's cell is the centre cell
        ``(n // 2, n // 2)``; Room: the map as is. The agent's cell is drawn brightened.
        """
        m, p = self.map, self.cell_px
        n = m.size
        states = np.asarray(states, dtype=np.int64)
        mask, cell = np.divmod(states, n * n)
        row, col = np.divmod(cell, n)
        h = n * p
        pix = np.arange(p)
        src_r = row[:, None] * p + pix  # agent block in map pixels [N, p]
        src_c = col[:, None] * p + pix
        kk = mask[:, None, None]
        patch = render.brighten(self.backgrounds[kk, src_r[:, :, None], src_c[:, None, :]])
        if m.torus:
            centre = n // 2
            view_r = ((row - centre)[:, None] * p + np.arange(h)) % h
            view_c = ((col - centre)[:, None] * p + np.arange(h)) % h
            obs = self.backgrounds[kk, view_r[:, :, None], view_c[:, None, :]]
            dst_r = np.broadcast_to(centre * p + pix, src_r.shape)
            dst_c = dst_r
        else:
            obs = self.backgrounds[mask]
            dst_r, dst_c = src_r, src_c
        obs[np.arange(len(states))[:, None, None], dst_r[:, :, None], dst_c[:, None, :]] = patch
        return obs

    def observe(self, states: np.ndarray) -> np.ndarray:
        """Noise-free observations of ``states`` (a new array)."""
        if self.obs_table is not None:
            return self.obs_table[states]
        return self.render_states(states)

    def start_states(self, keys: np.ndarray) -> np.ndarray:
        """The first state of the episodes keyed ``keys``: a group, then a cell of it."""
        u = mix64(np.asarray(keys, dtype=_U64) ^ _SALT_START)
        group = ((u >> _U64(32)) % _U64(len(self._start_counts))).astype(np.int64)
        index = ((u & _U64(0xFFFFFFFF)) % self._start_counts[group]).astype(np.int64)
        return self._start_cells[group, index]  # no keys held: mask 0

    def state_of(self, position: tuple[int, int], keys: tuple[bool, ...] = ()) -> int:
        n = self.map.size
        r, c = (int(x) for x in position)
        if not (0 <= r < n and 0 <= c < n):
            raise ValueError(f"position {(r, c)} is outside the {n} x {n} map")
        mask = sum(1 << k for k, held in enumerate(keys) if held)
        return mask * n * n + r * n + c

    def reachable(self, starts: np.ndarray) -> np.ndarray:
        """Bool ``[n_states]``: states reachable from any of ``starts`` (breadth-first)."""
        seen = np.zeros(self.n_states, dtype=bool)
        frontier = np.unique(np.asarray(starts, dtype=np.int64))
        seen[frontier] = True
        while frontier.size:
            nxt = np.unique(self.next_state[frontier].ravel())
            frontier = nxt[~seen[nxt]]
            seen[frontier] = True
        return seen

    def shortest_completion(self, word: list[int], start: int) -> int | None:
        """Fewest steps from state ``start`` that complete the letters ``word`` in order.

        Task semantics (paper III-B): symbol ``g`` completes on the first state after the
        previous subgoal's completing state that holds ``g``, and never if the episode's first
        state already holds the first symbol. Breadth-first search over (progress, state).
        """
        length = len(word)
        if length == 0:
            return 0
        if self.letter_of_state[start] == word[0]:
            return None
        if any(a == b for a, b in zip(word, word[1:], strict=False)):
            return None  # `a;a`: the boundary state would have to hold a and not hold it
        target = np.array([*word, -2], dtype=np.int64)
        seen = np.zeros((length + 1) * self.n_states, dtype=bool)
        stage = np.array([0])
        state = np.array([start])
        seen[start] = True
        for steps in range(1, (length + 1) * self.n_states + 1):
            nxt = self.next_state[state].ravel()
            nstage = np.repeat(stage, 4)
            nstage = nstage + (self.letter_of_state[nxt] == target[nstage])
            if (nstage == length).any():
                return steps
            code = np.unique(nstage * self.n_states + nxt)
            code = code[~seen[code]]
            if code.size == 0:
                return None
            seen[code] = True
            stage, state = np.divmod(code, self.n_states)
        return None


class BatchedGridCore:
    """``B`` environments on one map: state, step counter and episode key arrays of length B."""

    def __init__(self, tables: GridTables, num_envs: int, max_steps: int, noise: float) -> None:
        self.tables = tables
        self.num_envs = num_envs
        self.max_steps = max_steps
        self.noise = float(noise)
        self.state = np.zeros(num_envs, dtype=np.int64)
        self.t = np.zeros(num_envs, dtype=np.int64)
        self.keys = np.zeros(num_envs, dtype=_U64)

    def reset(self, mask: np.ndarray, keys: np.ndarray) -> None:
        """Start new episodes keyed ``keys`` in the environments where ``mask`` holds."""
        self.keys[mask] = keys
        self.state[mask] = self.tables.start_states(self.keys[mask])
        self.t[mask] = 0

    def step(self, actions: np.ndarray) -> None:
        self.state = self.tables.next_state[self.state, actions]
        self.t += 1

    def observe(self, mask: np.ndarray | None = None) -> np.ndarray:
        """Observations of all environments, or of those where ``mask`` holds (a new array)."""
        state, keys, t = self.state, self.keys, self.t
        if mask is not None:
            state, keys, t = state[mask], keys[mask], t[mask]
        obs = self.tables.observe(state)
        if self.noise > 0 and len(obs):
            noise = gaussian_noise(keys, t, obs[0].size).reshape(obs.shape)
            obs = np.clip(np.rint(obs + self.noise * noise), 0, 255).astype(np.uint8)
        return obs

    def labels(self) -> np.ndarray:
        return self.tables.labels[self.state]

    def positions(self) -> np.ndarray:
        return self.tables.positions[self.state]

    def keys_held(self) -> np.ndarray:
        return self.tables.keys_held[self.state]

    def truncated(self) -> np.ndarray:
        return self.t >= self.max_steps
