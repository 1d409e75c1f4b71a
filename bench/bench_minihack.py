"""Steps per second of the MiniHack env (issue 3, "Speed"), side by side in one process.

Measured on the same level (``level_des`` of the layout seed), with uniformly random actions of
the same 6-action set, one process, one thread:

- ``ours``: ``MiniHackEnv`` (160 x 160 x 3 observation by glyph-indexed tiles; prompts answered
  inside the step; resets included when an episode ends).
- ``minihack_pixel``: MiniHack's own env with ``observation_keys=("pixel",)`` (its GlyphMapper
  renders the full 21 x 79 map with a Python loop per step); MiniHack's ``step`` answers no
  prompt itself, so a kick's direction prompt is answered by the next random action.
- ``minihack_glyphs``: the same MiniHack env with ``observation_keys=("glyphs",)``: MiniHack's
  and NLE's Python step without any rendering.
- ``nle_bare``: NLE's ``nethack.step`` with random move keys, no Python env at all: the floor
  under every Python-level env on this machine.

Run: ``.venv/bin/python bench/bench_minihack.py`` (``--help`` for sizes). Prints JSON only.
NLE writes into the working directory, so the benchmark runs in a temporary one.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _machine import machine_info  # noqa: E402


def bench_ours(layout_seed: int, steps: int, seed: int) -> dict:
    import numpy as np

    from gstlo_cli.envs.minihack import MiniHackEnv

    env = MiniHackEnv(layout_seed=layout_seed)
    actions = np.random.default_rng(seed).integers(0, 6, size=steps)
    env.reset(seed=seed)
    resets = 0
    start = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(int(a))
        if term or trunc:
            env.reset()
            resets += 1
    elapsed = time.perf_counter() - start
    env.close()
    return {"steps": steps, "seconds": elapsed, "steps_per_s": steps / elapsed, "resets": resets}


def _minihack(layout_seed: int, keys: tuple[str, ...]):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from minihack.base import MiniHack

    from gstlo_cli.envs.minihack import CHARACTER, _nle_actions
    from gstlo_cli.envs.minihack_layout import layout_positions, level_des

    return MiniHack(
        des_file=level_des(layout_positions(layout_seed)),
        observation_keys=keys,
        actions=_nle_actions(),
        autopickup=False,
        pet=False,
        character=CHARACTER,
        max_episode_steps=200,
        fix_moon_phase=True,
    )


def bench_minihack(layout_seed: int, steps: int, seed: int, keys: tuple[str, ...]) -> dict:
    import numpy as np

    env = _minihack(layout_seed, keys)
    actions = np.random.default_rng(seed).integers(0, 6, size=steps)
    env.seed(seed, seed, reseed=False)
    env.reset()
    resets = 0
    start = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(int(a))
        if term or trunc:
            env.reset()
            resets += 1
    elapsed = time.perf_counter() - start
    env.close()
    return {"steps": steps, "seconds": elapsed, "steps_per_s": steps / elapsed, "resets": resets}


def bench_nle_bare(layout_seed: int, steps: int, seed: int) -> dict:
    import numpy as np

    env = _minihack(layout_seed, ("glyphs",))
    moves = [int(k) for k in env.actions[:4]]
    keys = np.random.default_rng(seed).integers(0, 4, size=steps)
    env.seed(seed, seed, reseed=False)
    env.reset()
    nh = env.nethack
    start = time.perf_counter()
    for k in keys:
        nh.step(moves[k])
    elapsed = time.perf_counter() - start
    env.close()
    return {"steps": steps, "seconds": elapsed, "steps_per_s": steps / elapsed}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000, help="steps for ours and NLE")
    parser.add_argument("--pixel-steps", type=int, default=300, help="steps for MiniHack pixel")
    parser.add_argument("--layout-seed", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench_minihack_") as tmp:
        os.chdir(tmp)
        ours = bench_ours(args.layout_seed, args.steps, args.seed)
        pixel = bench_minihack(args.layout_seed, args.pixel_steps, args.seed, ("pixel",))
        glyphs = bench_minihack(args.layout_seed, args.steps, args.seed, ("glyphs",))
        bare = bench_nle_bare(args.layout_seed, args.steps, args.seed)
        left = os.listdir(tmp)

    ratio = ours["steps_per_s"] / pixel["steps_per_s"]
    result = {
        "benchmark": "minihack",
        "machine": machine_info(),
        "layout_seed": args.layout_seed,
        "ours": ours,
        "minihack_pixel": pixel,
        "minihack_glyphs": glyphs,
        "nle_bare": bare,
        "ratio_ours_vs_minihack_pixel": ratio,
        "targets": {
            "ratio_at_least_20": ratio >= 20,
            "ours_at_least_3000_steps_per_s": ours["steps_per_s"] >= 3000,
            "nle_bare_at_least_3000_steps_per_s": bare["steps_per_s"] >= 3000,
        },
        "files_left_in_cwd": left,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
