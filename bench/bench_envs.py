"""Steps per second of Letter World and Room (issue 3, "Speed"), side by side in one process.

- ``letter_grid_vector``: ``make_vector("letter", B)`` (9 x 9, 7 letters, ``obs="grid"``),
  uniformly random actions, SAME_STEP autoreset included; steps/s counts environment steps
  (``B`` per call). Also with a task (``BatchMonitor`` on every step).
- ``minigrid_empty_8x8_rgb``: Farama Minigrid's ``MiniGrid-Empty-8x8-v0`` with
  ``RGBImgObsWrapper`` and ``ImgObsWrapper`` (64 x 64 x 3 images), one env, uniformly random
  actions of its action space, reset when an episode ends.
- For reference: Room grid and pixels, Letter pixels (vector, same B) and the single Letter env.

The rounds alternate (ours, Minigrid, ours, ...) so that both see the same machine load; the
medians over rounds are compared. ``ratio`` = Letter grid vector steps/s / Minigrid steps/s
(target: at least 100).

Run: ``.venv/bin/python bench/bench_envs.py`` (``--help`` for options). Prints JSON only.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _machine import machine_info  # noqa: E402


def timed(run: Callable[[], int], seconds: float) -> float:
    """Steps per second of ``run`` (which returns how many env steps it made), for ``seconds``."""
    run()  # warm up
    steps, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        steps += run()
    return steps / elapsed


def vector_runner(name: str, num_envs: int, task: str | None = None, **options) -> Callable:
    from gstlo_cli.envs import make_vector

    env = make_vector(name, num_envs, task, **options)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 4, size=(64, num_envs))

    def run() -> int:
        for row in actions:
            env.step(row)
        return len(actions) * num_envs

    return run


def single_runner(name: str, **options) -> Callable:
    from gstlo_cli.envs import make

    env = make(name, **options)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 4, size=256).tolist()

    def run() -> int:
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        return len(actions)

    return run


def minigrid_runner() -> Callable:
    import gymnasium as gym
    import minigrid  # noqa: F401  (registers the MiniGrid ids)
    from minigrid.wrappers import ImgObsWrapper, RGBImgObsWrapper

    env = ImgObsWrapper(RGBImgObsWrapper(gym.make("MiniGrid-Empty-8x8-v0")))
    env.reset(seed=0)
    n_actions = int(env.action_space.n)
    actions = np.random.default_rng(0).integers(0, n_actions, size=256).tolist()
    obs_shape = env.observation_space.shape

    def run() -> int:
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        return len(actions)

    run.obs_shape = obs_shape  # type: ignore[attr-defined]
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--num-envs", type=int, default=256, help="B of the vector envs")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds")
    parser.add_argument("--seconds", type=float, default=1.0, help="seconds per measurement")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    b = args.num_envs

    runners = {
        "letter_grid_vector": vector_runner("letter", b),
        "minigrid_empty_8x8_rgb": minigrid_runner(),
        "letter_grid_vector_task": vector_runner("letter", b, "a;(b|c);d"),
        "letter_pixels_vector": vector_runner("letter", b, obs="pixels"),
        "room_grid_vector": vector_runner("room", b),
        "room_pixels_vector": vector_runner("room", b, obs="pixels"),
        "letter_grid_single": single_runner("letter"),
    }
    samples: dict[str, list[float]] = {k: [] for k in runners}
    for _ in range(args.rounds):
        for key, run in runners.items():
            samples[key].append(timed(run, args.seconds))
    medians = {k: statistics.median(v) for k, v in samples.items()}
    ours, peer = medians["letter_grid_vector"], medians["minigrid_empty_8x8_rgb"]
    per_round = [
        o / m
        for o, m in zip(
            samples["letter_grid_vector"], samples["minigrid_empty_8x8_rgb"], strict=True
        )
    ]
    result = {
        "benchmark": "envs: Letter World grid (batched) vs Minigrid Empty-8x8 RGB",
        "command": "python bench/bench_envs.py " + " ".join(sys.argv[1:]),
        "machine": machine_info(),
        "settings": {
            "num_envs": b,
            "rounds": args.rounds,
            "seconds_per_measurement": args.seconds,
            "letter": "9 x 9, 7 letters, obs grid 9x9x3, max_steps 100",
            "minigrid_obs_shape": list(runners["minigrid_empty_8x8_rgb"].obs_shape),
        },
        "steps_per_second_median": {k: round(v, 1) for k, v in medians.items()},
        "steps_per_second_rounds": {k: [round(x, 1) for x in v] for k, v in samples.items()},
        "ratio_letter_grid_vector_over_minigrid": round(ours / peer, 1),
        "ratio_per_round": [round(x, 1) for x in per_round],
        "target_ratio": 100,
        "meets_target": ours / peer >= 100,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
