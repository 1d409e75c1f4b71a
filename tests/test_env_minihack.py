"""The MiniHack env (Section V-B, Appendix B): real NLE, run in a temporary working directory."""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("nle")
pytest.importorskip("minihack")

from gstlo_cli.envs.errors import EnvOptionError  # noqa: E402
from gstlo_cli.envs.minihack import MiniHackEnv  # noqa: E402
from gstlo_cli.envs.minihack_layout import (  # noqa: E402
    DIRECTIONS,
    OBJECT_BY_SYMBOL,
    SYMBOLS,
    kicked_landing,
    layout_positions,
    level_des,
    shortest_plan,
)
from gstlo_cli.envs.minihack_render import render_glyphs  # noqa: E402

FOODS = ("apple", "meat", "orange", "pancake")
KICKABLES = ("rock", "stone")


@pytest.fixture(autouse=True)
def _in_tmp_cwd(tmp_path, monkeypatch):
    """NLE must write nothing into the working directory."""
    monkeypatch.chdir(tmp_path)
    yield
    assert os.listdir(tmp_path) == [], f"files left in cwd: {os.listdir(tmp_path)}"


@pytest.fixture
def env():
    e = MiniHackEnv(layout_seed=0)
    yield e
    e.close()


def run_plan(env, plan):
    """Execute actions; return the list of label sets seen after each step."""
    seen = []
    for a in plan:
        _, _, term, trunc, info = env.step(a)
        assert not term and not trunc, info
        seen.append(info["labels"])
    return seen


def test_check_env():
    from gymnasium.utils.env_checker import check_env

    e = MiniHackEnv(layout_seed=3)
    check_env(e, skip_render_check=True)
    e.close()


def test_spaces_symbols_and_layout(env):
    assert env.symbols == SYMBOLS == ("apple", "meat", "orange", "pancake", "rock", "stone")
    assert env.action_space.n == 6
    assert env.observation_space.shape == (160, 160, 3)
    assert env.observation_space.dtype == np.uint8
    pos = env.object_positions
    assert len(set(pos.values())) == 6
    assert layout_positions(0) == pos and layout_positions(1) != pos
    # NetHack shows each object where the layout says (its glyph on NetHack's own map).
    obs, info = env.reset(seed=0)
    glyphs = env._map_glyphs()
    for sym, (r, c) in pos.items():
        if (r, c) != info["agent_pos"]:
            assert glyphs[r, c] == env._glyph_of[sym], sym
    assert "quantity:1" in level_des(pos)


def test_reset_determinism_and_varying_starts():
    a, b = MiniHackEnv(layout_seed=1), MiniHackEnv(layout_seed=1)
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 6, size=60)
    obs_a, info_a = a.reset(seed=42)
    obs_b, info_b = b.reset(seed=42)
    assert np.array_equal(obs_a, obs_b) and info_a == info_b
    for act in actions:
        ra, rb = a.step(int(act)), b.step(int(act))
        assert np.array_equal(ra[0], rb[0])
        assert ra[1:4] == rb[1:4] and ra[4] == rb[4]
    occupied = set(a.object_positions.values())
    starts = set()
    for _ in range(25):
        _, info = a.reset()
        assert info["agent_pos"] not in occupied
        assert info["labels"] == frozenset()
        starts.add(info["agent_pos"])
    assert len(starts) >= 5
    a.close()
    b.close()


def _reset_far_from(env, cells, seed):
    """Reset until the start is not on a cell of ``cells`` (plans then reach them by moving)."""
    for s in range(seed, seed + 50):
        _, info = env.reset(seed=s)
        if info["agent_pos"] not in cells:
            return info
    raise AssertionError("no suitable start")


@pytest.mark.parametrize("sym", FOODS)
def test_eat_label_appears_exactly_when_eaten(env, sym):
    info = _reset_far_from(env, set(), seed=3)
    plan = env.shortest_plan([sym])
    assert plan is not None and plan[-1] == 5
    labels = run_plan(env, plan)
    assert all(not lab for lab in labels[:-1])
    assert labels[-1] == frozenset({sym})
    assert env.agent_pos == env.object_positions[sym]
    # The food is gone: eating again on the same cell eats nothing (inventory prompt declined).
    _, _, _, _, info = env.step(5)
    assert info["labels"] == frozenset()
    assert "eat" in info["message"]
    # Standing on an object does not label it, nor does kicking at food.
    _, _, _, _, info = env.step(0)
    assert info["labels"] == frozenset()


@pytest.mark.parametrize("sym", KICKABLES)
def test_kick_label_appears_exactly_when_kicked(env, sym):
    _reset_far_from(env, set(), seed=5)
    plan = env.shortest_plan([sym])
    assert plan is not None and plan[-1] == 4
    labels = run_plan(env, plan)
    assert all(not lab for lab in labels[:-1])
    assert labels[-1] == frozenset({sym}), labels
    # The stone flew to the map edge, as the planner assumes; NetHack's map shows it there.
    r, c = env.object_positions[sym]
    landing = kicked_landing((r, c), env.facing)
    glyphs = env._map_glyphs()
    if landing != (r, c):
        assert glyphs[landing] == env._glyph_of[sym]
        # Kicking again at the now empty cell labels nothing.
        _, _, _, _, info = env.step(4)
        assert info["labels"] == frozenset()


def test_move_away_from_object_then_kick_without_facing_gives_no_label(env):
    _reset_far_from(env, set(), seed=7)
    target = env.object_positions["stone"]
    plan = env.shortest_plan(["stone"])
    run_plan(env, plan[:-1])  # now facing the stone
    # Turn to face elsewhere by stepping away, then kick: not the stone.
    back = (env.facing + 2) % 4
    _, _, _, _, info = env.step(back)
    _, _, _, _, info = env.step(4)
    assert "stone" not in info["labels"]
    assert env._map_glyphs()[target] == env._glyph_of["stone"]


def test_word_completes_in_shortest_plan_steps(env):
    word = ["apple", "stone", "pancake", "rock"]
    _, info = env.reset(seed=11)
    start = info["agent_pos"]
    plan = env.shortest_plan(word)
    assert env.shortest_completion(word, start=start) == len(plan)
    labels = run_plan(env, plan)
    got = [next(iter(lab)) for lab in labels if lab]
    assert got == word
    assert labels[-1] == frozenset({"rock"})


def test_shortest_completion_accounting():
    pos = {"apple": (0, 0), "meat": (9, 9), "orange": (5, 5), "pancake": (0, 9)}
    pos |= {"rock": (2, 2), "stone": (0, 5)}
    assert shortest_plan(pos, ["apple"], (0, 3)) == [3, 3, 3, 5]
    # Kick the rock at (2, 2) from (2, 1) facing east: reach (2, 1) by an east move.
    assert shortest_plan(pos, ["rock"], (2, 0)) == [1, 4]
    # The stone on the top edge kicked north does not move; facing north at (1, 5) from start.
    assert shortest_plan(pos, ["stone"], (1, 5)) == [4]
    # Food eaten twice is impossible; a stone kicked twice is chased to its landing cell.
    assert shortest_plan(pos, ["apple", "apple"], (0, 3)) is None
    twice = shortest_plan(pos, ["rock", "rock"], (2, 0))
    # Kicked east first it lands at (2, 9) (10 steps in all); kicked west from (2, 3) it lands
    # at (2, 0), two cells from the hero: E E E E W kick W W kick.
    assert twice == [1, 1, 1, 1, 3, 4, 3, 3, 4]
    with pytest.raises(ValueError, match="unknown symbol"):
        shortest_plan(pos, ["banana"], (0, 0))


def test_render_equals_minihack_pixel_observation():
    """Our glyph-indexed render equals MiniHack's own ``pixel`` key on the map region."""
    from minihack.base import MiniHack

    e = MiniHackEnv(layout_seed=2, stairs=True)
    mh = MiniHack(
        des_file=level_des(e.object_positions),
        observation_keys=("pixel", "glyphs", "blstats"),
        actions=e.nle_actions,
        autopickup=False,
        pet=False,
        character="val-hum-law-fem",
        fix_moon_phase=True,
    )
    try:
        mh.seed(5, 6, reseed=False)
        obs, _ = mh.reset()
        e.reset(seed=0)
        r0, c0 = e._origin
        region = np.s_[r0 * 16 : (r0 + 10) * 16, c0 * 16 : (c0 + 10) * 16]
        for a in (1, 1, 2, 2, 3, 0, 4):
            crop = obs["glyphs"][r0 : r0 + 10, c0 : c0 + 10]
            assert np.array_equal(render_glyphs(crop), obs["pixel"][region])
            obs, *_ = mh.step(a)
        # And the env's own observation is that render of NetHack's glyphs.
        mine, *_ = e.step(1)
        assert np.array_equal(mine, mh._glyph_mapper.to_rgb(e._map_glyphs()))
    finally:
        mh.close()
        e.close()


def test_arrival_staircase_is_drawn_as_floor_unless_asked_for():
    """Where an episode started shows in no image by default: the hero at one cell with the map
    untouched is one image whatever the start; with ``stairs=True`` NetHack's staircase stays."""
    images = {}
    for stairs in (False, True):
        e = MiniHackEnv(layout_seed=0, stairs=stairs)
        seen = set()
        starts = set()
        for seed in range(6):
            _, info = e.reset(seed=seed)
            starts.add(info["agent_pos"])
            for a in [0] * 10 + [3] * 10:  # to the top-left corner (walking over objects)
                obs, _, _, _, info = e.step(a)
            assert info["agent_pos"] == (0, 0)
            seen.add(obs.tobytes())
            glyphs = e._map_glyphs()
            assert (glyphs == e._upstair_glyph).sum() == 1  # NetHack's map keeps it
        images[stairs] = len(seen)
        e.close()
    assert len(starts) > 1
    assert images[False] == 1 and images[True] == len(starts)


def test_noise_option():
    clean, noisy = MiniHackEnv(layout_seed=0), MiniHackEnv(layout_seed=0, noise=8.0)
    a, _ = clean.reset(seed=1)
    b, _ = noisy.reset(seed=1)
    diff = np.abs(a.astype(int) - b.astype(int))
    assert diff.max() > 0 and diff.mean() < 10
    clean.close()
    noisy.close()


def shrink(image, k):
    """Area average of ``k`` x ``k`` pixel blocks, rounded (the renderer's rule)."""
    h, w, c = image.shape
    blocks = image.reshape(h // k, k, w // k, k, c).astype(np.float64)
    return np.rint(blocks.mean(axis=(1, 3))).astype(np.uint8)


@pytest.mark.parametrize("cell_px", [8, 4])
def test_cell_px_shrinks_each_tile_and_keeps_the_labels(cell_px):
    """A coarser observation is the paper's 16-pixel one averaged over blocks, step for step,
    and the episode (starts, labels, ends) is the same one."""
    full, small = MiniHackEnv(layout_seed=0), MiniHackEnv(layout_seed=0, cell_px=cell_px)
    assert small.observation_space.shape == (10 * cell_px, 10 * cell_px, 3)
    a, info_a = full.reset(seed=3)
    b, info_b = small.reset(seed=3)
    k = 16 // cell_px
    assert b.shape == (10 * cell_px, 10 * cell_px, 3) and b.dtype == np.uint8
    assert np.array_equal(shrink(a, k), b) and info_a == info_b
    # A random walk that eats: the same labels step for step, the observation shrunk.
    rng = np.random.default_rng(0)
    seen = set()
    for action in rng.integers(0, 6, size=150):
        a, _, term_a, trunc_a, info_a = full.step(int(action))
        b, _, term_b, trunc_b, info_b = small.step(int(action))
        assert np.array_equal(shrink(a, k), b)
        assert (term_a, trunc_a) == (term_b, trunc_b) and info_a == info_b
        seen |= info_a["labels"]
        if term_a or trunc_a:
            break
    assert seen  # the labels were compared where some hold, not only where none do
    # States the paper's images tell apart stay apart at this size.
    states, _, _ = small.enumerate_states()
    states_full, _, _ = full.enumerate_states()
    assert states.shape[1:] == small.observation_space.shape
    distinct = [len(np.unique(x.reshape(len(x), -1), axis=0)) for x in (states, states_full)]
    assert distinct[0] == distinct[1]
    full.close()
    small.close()


def test_time_limit_truncates():
    e = MiniHackEnv(layout_seed=0, max_steps=5)
    e.reset(seed=0)
    flags = [e.step(0)[3] for _ in range(5)]
    assert flags == [False] * 4 + [True]
    with pytest.raises(RuntimeError, match="reset"):
        e.step(0)
    e.close()


def test_evaluator_helpers(env):
    text = env.map_text()
    assert text.count("\n") == 10 and "s=stone (flint, kick)" in text
    assert "stone" in env.describe(env.object_positions["stone"])
    image = env.render_map()
    assert image.dtype == np.uint8 and image.shape == (480, 480, 3)
    obs, info = env.reset(seed=4)
    states, labels, positions = env.enumerate_states()
    assert states.shape[1:] == (160, 160, 3) and len(labels) == len(positions) == len(states)
    # At reset the hero stands on its arrival cell: the enumerated state of that cell is exact.
    assert np.array_equal(states[positions.index(info["agent_pos"])], obs)
    for sym in FOODS:
        assert labels[positions.index(env.object_positions[sym])] == frozenset({sym})
    for sym in KICKABLES:
        assert frozenset({sym}) in labels


@pytest.mark.parametrize(
    ("options", "option"),
    [
        ({"layout_seed": -1}, "layout_seed"),
        ({"layout_seed": 1.5}, "layout_seed"),
        ({"max_steps": 0}, "max_steps"),
        ({"noise": -1.0}, "noise"),
        ({"noise": float("nan")}, "noise"),
        ({"render_mode": "human"}, "render_mode"),
        ({"size": 9}, "size"),
        ({"cell_px": 3}, "cell_px"),
        ({"cell_px": 32}, "cell_px"),
        ({"cell_px": 8.0}, "cell_px"),
        ({"stairs": "yes"}, "stairs"),
    ],
)
def test_option_errors(options, option):
    with pytest.raises(EnvOptionError) as err:
        MiniHackEnv(**options)
    assert err.value.option == option


def test_directions_and_objects_are_consistent():
    assert DIRECTIONS == ((-1, 0), (0, 1), (1, 0), (0, -1))
    assert {o.interaction for o in OBJECT_BY_SYMBOL.values()} == {"eat", "kick"}


def test_task_wrapper_apple_then_stone_succeeds():
    wrappers = pytest.importorskip("gstlo_cli.envs.wrappers")
    from gstlo_cli.tl import first_completion

    task = wrappers.TaskWrapper(MiniHackEnv(layout_seed=0), "apple;stone")
    _, info = task.reset(seed=9)
    assert info["success"] is False
    plan = task.unwrapped.shortest_plan(["apple", "stone"])
    trace = [info["labels"]]
    for i, a in enumerate(plan):
        _, reward, term, trunc, info = task.step(a)
        trace.append(info["labels"])
        last = i == len(plan) - 1
        assert info["success"] is last and term is last and not trunc
        assert reward == (10.0 if last else 0.0)
    assert first_completion("apple;stone", trace) == len(trace)
    task.close()


def test_the_protocols_six_object_task_completes_along_the_evaluators_plan():
    """Task 1 of the MiniHack protocol needs all six objects, in orders the image cannot show,
    and no exploration tried has completed it (docs/benchmarks.md). It is completable: the
    evaluator's shortest plan, played in NetHack through the task wrapper, succeeds on its last
    step, well inside the 200-step limit (four meals, so satiation does not stop the hero)."""
    wrappers = pytest.importorskip("gstlo_cli.envs.wrappers")
    from gstlo_cli.tl import language

    formula = "(pancake;meat)&orange;stone&apple&rock"
    task = wrappers.TaskWrapper(MiniHackEnv(layout_seed=0), formula)
    words = language(task.fsm)
    for seed in (0, 5):
        _, info = task.reset(seed=seed)
        start = info["agent_pos"]
        plans = [
            p for w in words if (p := task.unwrapped.shortest_plan(list(w), start)) is not None
        ]
        plan = min(plans, key=len)
        assert 30 <= len(plan) <= 60
        for i, a in enumerate(plan):
            _, reward, term, trunc, info = task.step(a)
            last = i == len(plan) - 1
            assert info["success"] is last and term is last and not trunc
    task.close()
