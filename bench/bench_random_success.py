"""How often uniform random actions complete the grounding protocol's tasks (issue 4).

The learner hears about a task only through the success bit, and before ``pi_exp`` has learned
anything it acts about at random, so a task that random actions never complete gives eq. 5
nothing to work with. This prints, for the random tasks of a setting of
``bench/bench_grounding.py`` (the same ``panel_tasks`` as the experiment, so the same tasks),
the episodes run with uniform random actions, the successes, the rate and, where none
succeeded, the rule-of-three 95 % upper bound ``3 / episodes``; JSON, with the machine.

    .venv/bin/python bench/bench_random_success.py --setting minihack --episodes 800
    .venv/bin/python bench/bench_random_success.py --setting room --tasks 6
    .venv/bin/python bench/bench_random_success.py --setting minihack --max-steps 800 --episodes 200

A time limit changes both the rate per episode and the episodes a budget of environment steps
holds, so compare limits by ``successes_per_million_steps`` (and give each limit the same steps:
``--episodes`` in inverse proportion to ``--max-steps``).

Not a test. The learner is not involved; this uses the environments' own success bit
(``Grounder``'s ``success_bits``) and nothing else.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine_info  # noqa: E402

SETTINGS = {
    "quick": ("letter", {"size": 7, "letters": 3}),
    "letter": ("letter", {"size": 9, "letters": 7}),
    "room": ("room", {"size": 11, "letters": 5}),
    "minihack": ("minihack", {}),
}


def random_success(env_name: str, options: dict, task: str, episodes: int, seed: int) -> dict:
    from gstlo_cli.envs import make_vector
    from gstlo_cli.learn.grounder import success_bits

    n = 16
    env = make_vector(env_name, n, task, **options)
    try:
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        n_actions = int(env.single_action_space.n)
        done = successes = steps = 0
        lengths = np.zeros(n, dtype=np.int64)
        ended_lengths = []
        start = time.perf_counter()
        while done < episodes:
            _, rewards, term, trunc, infos = env.step(rng.integers(0, n_actions, n))
            ended = np.asarray(term, dtype=bool) | np.asarray(trunc, dtype=bool)
            bits = success_bits(rewards, infos, ended)
            lengths += 1
            steps += n
            done += int(ended.sum())
            successes += int((bits & ended).sum())
            ended_lengths += lengths[ended].tolist()
            lengths[ended] = 0
        wall = time.perf_counter() - start
    finally:
        env.close()
    out = {
        "task": task,
        "episodes": done,
        "successes": successes,
        "rate": successes / done,
        "mean_episode_length": float(np.mean(ended_lengths)),
        "env_steps": steps,
        "successes_per_million_steps": successes / steps * 1e6,
        "wall_seconds": round(wall, 1),
    }
    if successes == 0:
        out["rate_upper_95"] = 3.0 / done
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--setting", choices=sorted(SETTINGS), default="minihack")
    parser.add_argument("--tasks", type=int, default=6, help="the first N tasks of the protocol")
    parser.add_argument("--episodes", type=int, default=800, help="episodes per task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--max-steps",
        type=int,
        default=None,
        help="the environment's time limit (its max_steps option); default: the environment's",
    )
    parser.add_argument(
        "--layout-seed",
        type=int,
        default=None,
        help="another map of the setting's environment (its layout_seed option; default 0)",
    )
    args = parser.parse_args()
    if args.tasks < 1 or args.episodes < 1:
        sys.stderr.write("bench_random_success: --tasks and --episodes must be >= 1\n")
        raise SystemExit(2)
    from gstlo_cli.envs.errors import EnvOptionError
    from gstlo_cli.evaluate import experiment as ex

    env_name, options = SETTINGS[args.setting]
    # the tasks are drawn from the map's symbols alone, so the time limit and the layout leave
    # them as they are
    run_options = dict(options)
    if args.max_steps is not None:
        run_options["max_steps"] = args.max_steps
    if args.layout_seed is not None:
        run_options["layout_seed"] = args.layout_seed
    panel = ex.Panel(args.setting, env_name, options)
    exp = ex.Experiment(panels=[panel], methods=["gstlo"], tasks=args.tasks, seeds=1, steps=1)
    tasks = ex.panel_tasks(exp, panel)
    try:  # the environment checks its options (the time limit, the layout) when first made
        rows = [random_success(env_name, run_options, t, args.episodes, args.seed) for t in tasks]
    except EnvOptionError as exc:
        sys.stderr.write(f"bench_random_success: {exc}\n")
        raise SystemExit(2) from None
    report = {
        "benchmark": "random_success",
        "setting": args.setting,
        "env": env_name,
        "env_options": run_options,
        "seed": args.seed,
        "tasks": rows,
        "tasks_never_completed": sum(r["successes"] == 0 for r in rows),
        "machine": machine_info(),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
