"""Letter World and Room: registration, check_env, determinism, maps, dynamics, labels, options."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from collections import deque

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from gstlo_cli import envs
from gstlo_cli.envs import render
from gstlo_cli.envs.errors import EnvOptionError
from gstlo_cli.envs.letter import LetterEnv, letter_map
from gstlo_cli.envs.render import FLOOR, KEY, LETTER, LOCK, WALL
from gstlo_cli.envs.room import RoomEnv, room_map

HAS_MINIHACK = importlib.util.find_spec("gstlo_cli.envs.minihack") is not None
MOVES = [(-1, 0), (0, 1), (1, 0), (0, -1)]


# -- registration and gymnasium's checker -------------------------------------------------
@pytest.mark.parametrize("env_id", sorted(envs.GYM_IDS.values()))
def test_check_env_on_every_registered_id(env_id, tmp_path, monkeypatch):
    if env_id == envs.GYM_IDS["minihack"]:
        if not HAS_MINIHACK:
            pytest.skip("src/gstlo_cli/envs/minihack.py does not exist yet")
        monkeypatch.chdir(tmp_path)  # NLE writes files into the working directory
    env = gym.make(env_id)
    check_env(env.unwrapped)
    env.close()


@pytest.mark.parametrize("name", ["letter", "room"])
@pytest.mark.parametrize(
    "options", [{"obs": "pixels"}, {"obs": "pixels", "cell_px": 4, "noise": 3.0}, {"noise": 1.5}]
)
def test_check_env_other_modes(name, options):
    check_env(gym.make(envs.GYM_IDS[name], **options).unwrapped)


def test_registered_ids_are_the_named_envs():
    assert set(envs.GYM_IDS) == set(envs.ENV_NAMES)
    assert isinstance(gym.make("gstlo/Letter-v0").unwrapped, LetterEnv)
    assert isinstance(gym.make("gstlo/Room-v0", layout_seed=2).unwrapped, RoomEnv)
    wrapped = gym.make("gstlo/Letter-v0", task="a;b", size=7)
    assert wrapped.unwrapped.map.size == 7
    _, info = wrapped.reset(seed=0)
    assert info["success"] is False


def test_importing_envs_does_not_import_torch_or_minihack():
    code = (
        "import sys; from gstlo_cli import envs; "
        "e = envs.make('letter', task='a;b'); e.reset(seed=0); e.step(0); "
        "v = envs.make_vector('room', 4, task='a'); v.reset(seed=0); v.step([0, 1, 2, 3]); "
        "bad = [m for m in ('torch', 'minihack', 'nle') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# -- determinism --------------------------------------------------------------------------
def _rollout(env, seed, actions, episodes=3):
    out = []
    obs, info = env.reset(seed=seed)
    out.append((obs, info["agent_pos"]))
    for _ in range(episodes):
        for a in actions:
            obs, reward, terminated, truncated, info = env.step(int(a))
            out.append((obs, info["agent_pos"], reward))
            if terminated or truncated:
                break
        obs, info = env.reset()
        out.append((obs, info["agent_pos"]))
    return out


@pytest.mark.parametrize("name", ["letter", "room"])
@pytest.mark.parametrize("options", [{}, {"obs": "pixels", "noise": 4.0}])
def test_same_seeds_same_observations_bit_for_bit(name, options):
    actions = np.random.default_rng(1).integers(0, 4, 60)
    a = _rollout(envs.make(name, max_steps=30, **options), 7, actions)
    b = _rollout(envs.make(name, max_steps=30, **options), 7, actions)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x[0], y[0]) and x[0].dtype == np.uint8
        assert x[1:] == y[1:]
    c = _rollout(envs.make(name, max_steps=30, **options), 8, actions)
    assert any(not np.array_equal(x[0], y[0]) for x, y in zip(a, c, strict=False))


@pytest.mark.parametrize("name", ["letter", "room"])
def test_start_varies_between_episodes_and_never_on_a_symbol(name):
    env = envs.make(name, layout_seed=4)
    starts = set()
    env.reset(seed=0)
    for _ in range(200):
        _, info = env.reset()
        r, c = info["agent_pos"]
        assert info["labels"] == frozenset()
        assert env.map.kind[r, c] == FLOOR
        starts.add((r, c))
    assert len(starts) > 20
    if name == "room":
        rooms = {int(env.map.region[p]) for p in starts}
        assert rooms == {0, 1, 2, 3}


def test_noise_changes_pixels_but_not_the_state():
    clean = envs.make("letter", layout_seed=1)
    noisy = envs.make("letter", layout_seed=1, noise=5.0)
    o1, i1 = clean.reset(seed=3)
    o2, i2 = noisy.reset(seed=3)
    assert i1 == i2
    diff = o2.astype(int) - o1.astype(int)
    assert diff.std() > 1 and np.abs(diff).mean() < 10


# -- maps ---------------------------------------------------------------------------------
def _reach_avoiding(kind_letter: np.ndarray, target: int, size: int) -> set[int]:
    """Cells from which ``target`` can be entered without stepping on another letter."""
    seen = {target}
    queue = deque([target])
    while queue:
        r, c = divmod(queue.popleft(), size)
        for dr, dc in MOVES:
            nxt = ((r + dr) % size) * size + (c + dc) % size
            if nxt not in seen and not kind_letter[nxt]:
                seen.add(nxt)
                queue.append(nxt)
    return seen


@pytest.mark.parametrize("size,count", [(7, 7), (9, 7), (11, 7), (5, 10)])
def test_letter_maps_valid_over_many_layout_seeds(size, count):
    symbols = tuple(render.LETTERS[:count])
    layouts = set()
    for seed in range(150):
        m = letter_map(size, symbols, seed)
        is_letter = (m.kind == LETTER).ravel()
        assert is_letter.sum() == count and (m.kind != WALL).all()
        assert sorted(m.item[m.kind == LETTER]) == list(range(count))
        free = set(np.flatnonzero(~is_letter).tolist())
        assert set(m.start_groups[0].tolist()) == free
        for cell in np.flatnonzero(is_letter):
            assert free <= _reach_avoiding(is_letter, int(cell), size)
        layouts.add(tuple(np.flatnonzero(is_letter)))
    assert len(layouts) > 140
    again = letter_map(size, symbols, 3)
    first = letter_map(size, symbols, 3)
    assert np.array_equal(again.kind, first.kind) and np.array_equal(again.item, first.item)
    assert np.array_equal(again.letter_rgb, first.letter_rgb)


def _room_reachable(m, start: tuple[int, int]) -> set[tuple[int, int, int]]:
    """Oracle: (row, col, keys mask) reachable from ``start`` with the room rules, by hand."""
    first = (start[0], start[1], 0)
    seen = {first}
    queue = deque([first])
    n = m.size
    while queue:
        r, c, keys = queue.popleft()
        for dr, dc in MOVES:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < n and 0 <= nc < n) or m.kind[nr, nc] == WALL:
                continue
            if m.kind[nr, nc] == LOCK and not keys >> m.item[nr, nc] & 1:
                continue
            nk = keys | (1 << m.item[nr, nc]) if m.kind[nr, nc] == KEY else keys
            if (nr, nc, nk) not in seen:
                seen.add((nr, nc, nk))
                queue.append((nr, nc, nk))
    return seen


def test_room_maps_valid_and_solvable_over_many_layout_seeds():
    symbols = tuple("abcde")
    n, mid = 11, 5
    lock_places = set()
    for seed in range(200):
        m = room_map(n, symbols, seed)
        kind = m.kind
        assert (kind[0] == WALL).all() and (kind[-1] == WALL).all()
        assert (kind[:, 0] == WALL).all() and (kind[:, -1] == WALL).all()
        # the middle row and column are walls but for one doorway per segment
        segments = [
            kind[1:mid, mid],
            kind[mid + 1 : -1, mid],
            kind[mid, 1:mid],
            kind[mid, mid + 1 : -1],
        ]
        for seg in segments:
            assert (seg != WALL).sum() == 1 and set(seg[seg != WALL]) <= {FLOOR, LOCK}
        assert kind[mid, mid] == WALL
        assert sorted(m.item[kind == LOCK]) == [0, 1] and sorted(m.item[kind == KEY]) == [0, 1]
        assert (kind == LETTER).sum() == 5
        rooms = m.region[(kind == LETTER) | (kind == KEY)]
        assert (rooms >= 0).all() and (rooms < 4).all()
        lock_places.add(tuple(sorted(zip(*np.nonzero(kind == LOCK), strict=True))))
        letters = [tuple(p) for p in np.argwhere(kind == LETTER)]
        keys = {int(m.item[tuple(p)]): tuple(p) for p in np.argwhere(kind == KEY)}
        for group in m.start_groups:
            start = divmod(int(group[len(group) // 2]), n)
            reached = {(r, c) for r, c, _ in _room_reachable(m, start)}
            assert set(letters) <= reached
            for k, place in keys.items():
                # the key is reachable without passing its own lock
                own_lock = tuple(np.argwhere((kind == LOCK) & (m.item == k))[0])
                blocked = {(r, c) for r, c, held in _room_reachable(m, start) if not held >> k & 1}
                assert place in reached and own_lock not in blocked
    assert len(lock_places) > 50


def test_room_region_names_and_describe():
    env = RoomEnv(layout_seed=3)
    env.reset(seed=0)
    letter = tuple(np.argwhere(env.map.kind == LETTER)[0])
    text = env.describe(letter)
    assert text.startswith(f"cell ({letter[0]}, {letter[1]}), ")
    assert "room" in text and f"on letter {env.symbols[env.map.item[letter]]}" in text
    lock = tuple(np.argwhere(env.map.kind == LOCK)[0])
    assert "corridor" in env.describe(lock) and "lock" in env.describe(lock)
    with pytest.raises(ValueError, match="outside"):
        env.describe((11, 0))


# -- dynamics, labels, observations -------------------------------------------------------
def _expected_move(m, pos, keys, action):
    n = m.size
    r, c = pos[0] + MOVES[action][0], pos[1] + MOVES[action][1]
    if m.torus:
        r, c = r % n, c % n
    elif not (0 <= r < n and 0 <= c < n):
        return pos, keys
    if m.kind[r, c] == WALL or (m.kind[r, c] == LOCK and m.item[r, c] not in keys):
        return pos, keys
    if m.kind[r, c] == KEY:
        keys = keys | {int(m.item[r, c])}
    return (r, c), keys


def _expected_obs(env, pos, keys):
    """Oracle for grid mode: the map colours (rolled for the torus), agent cell brightened."""
    m = env.map
    held = np.array([k in keys for k in range(m.n_keys)], dtype=bool)
    colours = render.cell_colours(m.kind, m.item, m.letter_rgb, held)
    colours[pos] = render.brighten(colours[pos])
    if m.torus:
        centre = m.size // 2
        colours = np.roll(colours, (centre - pos[0], centre - pos[1]), axis=(0, 1))
    return colours


@pytest.mark.parametrize("name,layout", [("letter", 0), ("letter", 5), ("room", 1), ("room", 9)])
def test_moves_labels_and_grid_observations_follow_the_rules(name, layout):
    env = envs.make(name, layout_seed=layout, max_steps=10_000)
    m = env.map
    rng = np.random.default_rng(layout)
    obs, info = env.reset(seed=layout)
    pos, keys = info["agent_pos"], set()
    on_letter = 0
    for _ in range(1500):
        action = int(rng.integers(4))
        obs, reward, terminated, truncated, info = env.step(action)
        pos, keys = _expected_move(m, pos, keys, action)
        assert info["agent_pos"] == pos
        assert info["keys_held"] == tuple(render.KEY_NAMES[k] for k in sorted(keys))
        expected = {m.symbols[m.item[pos]]} if m.kind[pos] == LETTER else set()
        assert info["labels"] == frozenset(expected)
        on_letter += bool(expected)
        assert np.array_equal(obs, _expected_obs(env, pos, keys))
        assert reward == 0.0 and not terminated and not truncated
    assert on_letter > 10
    if name == "room":
        assert keys, "a 1500-step random walk picks up a key"


def test_time_limit_truncates():
    env = envs.make("letter", max_steps=5)
    env.reset(seed=0)
    flags = [env.step(0)[3] for _ in range(5)]
    assert flags == [False] * 4 + [True]
    assert LetterEnv().max_steps == 100 and LetterEnv(size=7).max_steps == 60
    assert RoomEnv().max_steps == 400 and RoomEnv(size=7).max_steps == 162


def _identity(m, r, c, held):
    kind, item = int(m.kind[r, c]), int(m.item[r, c])
    if kind == FLOOR:
        return ("floor",)
    if kind == KEY:
        return ("floor",) if held[item] else ("key", item)
    if kind == LOCK:
        return ("lock", item, bool(held[item]))
    return (kind, item)


@pytest.mark.parametrize("name", ["letter", "room"])
def test_colours_of_cells_and_agent_overlays_are_distinct(name):
    env = envs.make(name, layout_seed=2, letters=7)
    m = env.map
    colour_to_what, what_to_colour = {}, {}
    for mask in range(2**m.n_keys):
        held = np.array([mask >> k & 1 for k in range(m.n_keys)], dtype=bool)
        colours = render.cell_colours(m.kind, m.item, m.letter_rgb, held)
        for r in range(m.size):
            for c in range(m.size):
                what = _identity(m, r, c, held)
                for tag, rgb in (
                    ("cell", colours[r, c]),
                    ("agent", render.brighten(colours[r, c])),
                ):
                    rgb = tuple(int(x) for x in rgb)
                    assert colour_to_what.setdefault(rgb, (tag, what)) == (tag, what)
                    assert what_to_colour.setdefault((tag, what), rgb) == rgb


def test_pixel_glyphs_of_all_letters_differ():
    masks = {ch: render.glyph_mask(ch, 8).tobytes() for ch in render.LETTERS}
    assert len(set(masks.values())) == 26
    assert render.glyph_mask("a", 16).sum() == 4 * render.glyph_mask("a", 8).sum()


def test_pixels_mode_blocks_show_glyphs():
    env = LetterEnv(obs="pixels", cell_px=8, layout_seed=0)
    obs, info = env.reset(seed=0)
    assert obs.shape == (72, 72, 3)
    centre = 4
    r, c = info["agent_pos"]
    letter = tuple(np.argwhere(env.map.kind == LETTER)[0])
    vr, vc = (letter[0] - r + centre) % 9, (letter[1] - c + centre) % 9
    block = obs[vr * 8 : vr * 8 + 8, vc * 8 : vc * 8 + 8]
    glyph = render.glyph_mask(env.symbols[env.map.item[letter]], 8)
    colour = env.map.letter_rgb[env.map.item[letter]]
    assert (block[glyph] == colour).all() and (block[~glyph] == 0).all()


def test_obs_table_equals_direct_rendering():
    for env in (LetterEnv(obs="pixels"), RoomEnv(obs="pixels", cell_px=5), RoomEnv()):
        t = env.tables
        assert t.obs_table is not None
        states = np.arange(t.n_states)
        assert np.array_equal(t.obs_table, t.render_states(states))


# -- evaluator helpers --------------------------------------------------------------------
def _torus_distance(a, b, n):
    dr, dc = abs(a[0] - b[0]) % n, abs(a[1] - b[1]) % n
    return min(dr, n - dr) + min(dc, n - dc)


def test_letter_shortest_completion_is_a_sum_of_torus_distances():
    env = LetterEnv(layout_seed=6)
    where = {
        env.symbols[env.map.item[tuple(p)]]: tuple(p) for p in np.argwhere(env.map.kind == LETTER)
    }
    rng = np.random.default_rng(0)
    for _ in range(40):
        word = list(rng.choice(list(env.symbols), size=int(rng.integers(1, 5)), replace=False))
        start = tuple(int(x) for x in divmod(int(rng.choice(env.map.start_groups[0])), 9))
        expected, at = 0, start
        for s in word:
            expected += _torus_distance(at, where[s], 9)
            at = where[s]
        assert env.shortest_completion(word, start=start) == expected
    a, b = env.symbols[:2]
    assert env.shortest_completion([a, a], start=start) is None
    assert env.shortest_completion([a, b], start=where[a]) is None  # s_1 holds a
    assert (
        env.shortest_completion([b, a], start=where[a])
        == _torus_distance(where[a], where[b], 9) * 2
    )
    env.reset(seed=0)
    assert env.shortest_completion([]) == 0
    with pytest.raises(ValueError, match="not on this map"):
        env.shortest_completion(["z"])


def _room_oracle_completion(m, start, word):
    """Breadth-first over (row, col, keys, progress) with the room rules, by hand."""
    index = {s: i for i, s in enumerate(m.symbols)}
    target = [index[s] for s in word]
    first = (start[0], start[1], 0, 0)
    dist = {first: 0}
    queue = deque([first])
    while queue:
        r, c, keys, k = queue.popleft()
        for action in range(4):
            held = {i for i in range(2) if keys >> i & 1}
            (nr, nc), nheld = _expected_move(m, (r, c), held, action)
            nk = sum(1 << i for i in nheld)
            stage = k + (m.kind[nr, nc] == LETTER and m.item[nr, nc] == target[k])
            if stage == len(target):
                return dist[(r, c, keys, k)] + 1
            state = (nr, nc, nk, stage)
            if state not in dist:
                dist[state] = dist[(r, c, keys, k)] + 1
                queue.append(state)
    return None


def test_room_shortest_completion_matches_a_search_by_hand():
    rng = np.random.default_rng(1)
    for layout in range(6):
        env = RoomEnv(layout_seed=layout)
        for _ in range(3):
            word = list(rng.choice(list(env.symbols), size=3, replace=False))
            group = env.map.start_groups[int(rng.integers(4))]
            start = divmod(int(rng.choice(group)), 11)
            assert env.shortest_completion(word, start=start) == _room_oracle_completion(
                env.map, start, word
            )


def test_shortest_completion_from_the_current_state_counts_keys_held():
    env = RoomEnv(layout_seed=0)
    env.reset(seed=0)
    word = list(env.symbols[:2])
    now = env.shortest_completion(word)
    assert now == env.shortest_completion(word, start=env.core.positions()[0])
    with pytest.raises(RuntimeError):
        RoomEnv().shortest_completion(word)


@pytest.mark.parametrize("name", ["letter", "room"])
def test_enumerate_states_covers_what_episodes_see(name):
    env = envs.make(name, layout_seed=3, max_steps=10_000)
    obs, labels, positions = env.enumerate_states()
    assert obs.shape[1:] == env.observation_space.shape and len(labels) == len(positions) == len(
        obs
    )
    if name == "letter":
        assert len(obs) == 81
    assert len({o.tobytes() for o in obs}) == len(obs)
    for (r, c), lab in zip(positions, labels, strict=True):
        expected = {env.symbols[env.map.item[r, c]]} if env.map.kind[r, c] == LETTER else set()
        assert lab == frozenset(expected)
    table = {o.tobytes() for o in obs}
    o, _ = env.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(300):
        assert o.tobytes() in table
        o, *_ = env.step(int(rng.integers(4)))


def test_render_map_and_map_text():
    env = RoomEnv(layout_seed=3)
    picture = env.render_map()
    assert picture.shape == (11 * 32, 11 * 32, 3) and picture.dtype == np.uint8
    text = env.map_text()
    rows = text.splitlines()
    assert len(rows) == 11 and all(len(row) == 22 for row in rows)
    for s in env.symbols:
        assert f" {s}" in text
    assert "G|" in text and "Y|" in text and "gk" in text and "yk" in text and "@" not in text
    env.reset(seed=0)
    assert "@" in env.map_text()
    rgb = envs.make("letter", render_mode="rgb_array")
    rgb.reset(seed=0)
    assert rgb.render().shape == (9 * 32, 9 * 32, 3)


# -- options ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "name,options,option",
    [
        ("letter", {"size": 2}, "size"),
        ("letter", {"size": -3}, "size"),
        ("letter", {"letters": 81}, "letters"),
        ("letter", {"size": 3, "letters": 8}, "letters"),
        ("letter", {"letters": 27}, "letters"),
        ("letter", {"symbols": "aab"}, "symbols"),
        ("letter", {"symbols": "ab1"}, "symbols"),
        ("letter", {"symbols": "abc", "letters": 4}, "letters"),
        ("letter", {"obs": "rgb"}, "obs"),
        ("letter", {"obs": "pixels", "cell_px": 0}, "cell_px"),
        ("letter", {"cell_px": 8}, "cell_px"),
        ("letter", {"noise": -1.0}, "noise"),
        ("letter", {"noise": float("nan")}, "noise"),
        ("letter", {"layout_seed": -1}, "layout_seed"),
        ("letter", {"max_steps": 0}, "max_steps"),
        ("letter", {"size": 9.5}, "size"),
        ("letter", {"colour": "red"}, "colour"),
        ("room", {"size": 10}, "size"),
        ("room", {"size": 5}, "size"),
        ("room", {"letters": 60}, "letters"),
        ("room", {"crop": 3}, "crop"),
        ("room", {"render_mode": "human"}, "render_mode"),
    ],
)
def test_impossible_options_name_the_option(name, options, option):
    with pytest.raises(EnvOptionError) as error:
        envs.make(name, **options)
    assert error.value.option == option
    assert option in str(error.value)


def test_unknown_env_and_bad_num_envs():
    with pytest.raises(EnvOptionError) as error:
        envs.make("atari")
    assert error.value.option == "env" and "letter" in str(error.value)
    with pytest.raises(EnvOptionError) as error:
        envs.make_vector("letter", 0)
    assert error.value.option == "num_envs"


@pytest.mark.parametrize("size", [3, 7, 11])
def test_other_sizes_work(size):
    env = LetterEnv(size=size, letters=3 if size == 3 else 7)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (size, size, 3)
    room = RoomEnv(size=7, letters=3, obs="pixels", cell_px=3)
    assert room.reset(seed=0)[0].shape == (21, 21, 3)
