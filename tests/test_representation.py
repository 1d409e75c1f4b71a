"""f_theta's InfoNCE positives: the "static_swap" views (learn/representation.py)."""

from __future__ import annotations

import numpy as np
import pytest

from gstlo_cli.learn.config import ConfigError, LearnerConfig
from gstlo_cli.learn.representation import Representation, RepresentationConfig


def _anchors() -> tuple[np.ndarray, np.ndarray]:
    """Four 5 x 5 images, each a flat colour of its own (10, 20, 30, 40) with an agent pixel
    (255) that moves one cell in the step, except row 3, whose step changes nothing."""
    anchors = np.zeros((4, 5, 5, 3), np.uint8)
    for i in range(4):
        anchors[i] = 10 * (i + 1)
    successors = anchors.copy()
    for i in range(3):
        anchors[i, 2, i] = 255
        successors[i, 2, i + 1] = 255
    anchors[3, 4, 4] = successors[3, 4, 4] = 255
    return anchors, successors


def test_static_swap_views_keep_what_the_step_moves_and_take_the_rest_from_one_donor():
    rep = Representation(
        (5, 5, 3),
        RepresentationConfig(positive_pairs="static_swap", augment_noise=0.0),
        seed=0,
    )
    anchors, successors = _anchors()
    swapped = 0
    for _ in range(10):
        for view in rep._static_swap_views(anchors, successors):
            v = np.rint(view.numpy() * 255).astype(np.int64)
            for i in range(3):
                moving = (anchors[i] != successors[i]).any(-1)
                # What the step moved is the anchor's own, in every view.
                assert (v[i][moving] == anchors[i][moving]).all()
                # Everything else comes from one donor where the donor's step left it alone too
                # (row 3's pixels are never static, since its step changed nothing).
                own = 10 * (i + 1)
                others = {int(c) for c in np.unique(v[i][~moving][:, 0])} - {own}
                assert len(others) <= 1
                if others:
                    colour = others.pop()
                    assert colour in (10, 20, 30)
                    j = colour // 10 - 1
                    moved_there = (anchors[j] != successors[j]).any(-1)
                    assert (v[i][~moving & ~moved_there] == colour).all()
                    assert (v[i][~moving & moved_there] == own).all()
                    swapped += 1
            # A step that changed nothing gives no static pixels: the row is left alone.
            assert (v[3] == anchors[3]).all()
    assert swapped > 0


def test_static_swap_needs_successors_and_valid_settings():
    rep = Representation((5, 5, 3), RepresentationConfig(positive_pairs="static_swap"), seed=0)
    anchors, successors = _anchors()
    with pytest.raises(ValueError, match="static_swap positives need"):
        rep.update(anchors)
    out = rep.update(anchors, successors)
    assert np.isfinite(out["repr_loss"])
    for key, value in (("swap_fraction", 1.5), ("static_tolerance", 300)):
        with pytest.raises(ConfigError, match=f"representation.{key}"):
            LearnerConfig.from_dict({"representation": {key: value}})
    cfg = LearnerConfig.from_dict({"representation": {"positive_pairs": "static_swap"}})
    assert LearnerConfig.from_toml(cfg.to_toml()).representation.positive_pairs == "static_swap"


def _room_walks(seed: int) -> tuple[np.ndarray, np.random.Generator, object]:
    from gstlo_cli.envs.room import RoomEnv

    env = RoomEnv(size=7, letters=3, layout_seed=seed)
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(120):
        o, _ = env.reset(seed=int(rng.integers(1 << 30)))
        frames = [o]
        for _ in range(80):
            o, *_ = env.step(int(rng.integers(4)))
            frames.append(o)
        episodes.append(np.stack(frames))
    return np.stack(episodes), rng, env


def test_static_swap_puts_room_copies_of_a_cell_together_and_keeps_neighbours_apart():
    """The real Room (7 x 7): the same cell with other keys held is another image. After the
    same InfoNCE steps on the same random walks, "static_swap" makes those copies far more
    similar than "augment" does, while neighbouring cells stay below kappa (0.9)."""
    walks, rng, env = _room_walks(0)
    states, _, positions = env.enumerate_states()
    same_cell = (positions[:, None, :] == positions[None, :, :]).all(-1)
    distance = np.abs(positions[:, None, :] - positions[None, :, :]).sum(-1)
    upper = np.triu(np.ones_like(same_cell), 1)
    assert (same_cell & upper).sum() >= 10  # the map has copies to compare
    draws = [
        (rng.integers(len(walks), size=128), rng.integers(walks.shape[1] - 1, size=128))
        for _ in range(250)
    ]
    result = {}
    for pairs in ("augment", "static_swap"):
        rep = Representation(
            env.observation_space.shape, RepresentationConfig(positive_pairs=pairs), seed=0
        )
        for e, t in draws:
            rep.update(walks[e, t], walks[e, t + 1])
        z = rep.embed(states)
        cos = z @ z.T
        result[pairs] = (
            float(cos[same_cell & upper].mean()),
            float(cos[(distance == 1) & upper].max()),
        )
    copies_plain, _ = result["augment"]
    copies_swap, neighbours_swap = result["static_swap"]
    assert copies_swap > copies_plain + 0.15, result
    assert copies_swap > 0.7, result
    assert neighbours_swap < 0.9, result


def test_static_swap_is_plain_augment_on_an_egocentric_view():
    """In Letter World every step shifts the whole view, so the pixels a step leaves alone are
    uniform floor, and a swap changes nothing: the same updates give the same network."""
    import torch

    from gstlo_cli.envs.letter import LetterEnv

    env = LetterEnv(size=7, letters=3, layout_seed=0)
    rng = np.random.default_rng(0)
    o, _ = env.reset(seed=0)
    frames = [o]
    for _ in range(400):
        o, *_ = env.step(int(rng.integers(4)))
        frames.append(o)
    frames = np.stack(frames)
    batches = [rng.integers(len(frames) - 1, size=64) for _ in range(5)]
    nets = []
    for pairs in ("augment", "static_swap"):
        rep = Representation(
            env.observation_space.shape, RepresentationConfig(positive_pairs=pairs), seed=3
        )
        losses = [rep.update(frames[i], frames[i + 1])["repr_loss"] for i in batches]
        nets.append((losses, rep.net.state_dict()))
    assert nets[0][0] == nets[1][0]
    for key, value in nets[0][1].items():
        assert torch.equal(value, nets[1][1][key]), key


def test_static_swap_donors_survive_a_checkpoint():
    anchors, successors = _anchors()
    config = RepresentationConfig(positive_pairs="static_swap", augment_noise=0.0)
    rep = Representation((5, 5, 3), config, seed=0)
    rep.update(anchors, successors)
    state = rep.state_dict()
    again = Representation((5, 5, 3), config, seed=7)
    again.load_state_dict(state)
    for _ in range(3):
        for x, y in zip(
            rep._static_swap_views(anchors, successors),
            again._static_swap_views(anchors, successors),
            strict=True,
        ):
            assert np.array_equal(x.numpy(), y.numpy())


def test_static_copies_are_anchors_that_differ_only_where_no_step_moves_anything():
    background = np.full((4, 5, 5, 3), 10, np.uint8)
    anchors, successors = background.copy(), background.copy()
    for i, (cell, nxt) in enumerate((((2, 0), (2, 1)), ((2, 0), (3, 0)), ((2, 1), (2, 2)))):
        anchors[i][cell] = 255
        successors[i][nxt] = 255
    anchors[0, 0, 4] = successors[0, 0, 4] = 200  # a key that row 1 has picked up
    anchors[3, 4, 4] = successors[3, 4, 4] = 255  # a step that changed nothing
    rep = Representation((5, 5, 3), RepresentationConfig(positive_pairs="static_swap"), seed=0)
    copies = rep.static_copies(anchors, successors).numpy()
    expected = np.eye(4, dtype=bool)
    expected[0, 1] = expected[1, 0] = True  # same cell, other key: copies
    assert (copies == expected).all(), copies  # row 2 stands one cell away: not a copy
