"""Does another explorer find a first success of the protocol's tasks? (issue 4)

Until ``pi_exp`` has one success, eq. 5, the FSM and the FF heads have nothing to start from
(``bench_random_success.py``). This runs the exploration phase of Go-Explore (Ecoffet et al.,
2021) on one task: an archive of cells, each the image averaged to ``--cells`` x ``--cells``
grey values quantised to ``--levels`` levels, with the shortest action sequence that reached
it; each episode picks a cell, returns to it by replaying its actions from a reset with one
fixed seed (so the environment repeats itself exactly, which the script checks), then explores
with random actions for ``--explore`` steps, repeating the last action with probability
``--repeat``. A cell is picked with weight ``exp(alpha * changed) / sqrt(1 + picks + seen/10)``,
``changed`` being the number of its grey values that differ from the first image's; a cell with
more than ``--change-cap`` of them weighs 1e-3 (in MiniHack, blindness draws the whole map dark;
see docs/benchmarks.md).

With ``--paths N`` a cell keeps, besides its shortest path, a uniform sample of N - 1 others,
and a return takes one of them at random; with ``--order`` a cell is also told apart by the
order in which its values came to differ from the first image's (``Keyer``), since the image
cannot show in which order food was eaten.

Returning by replay is something the learner cannot do (its episodes start where the
environment puts them, and it has no archive), so this is a reference explorer from images and
the success bit with a capability the learner lacks; it is not a method of gstlo, nor a bound:
on MiniHack's task 0, `pi_exp` with self-imitation had its first success by 160 k steps with
seed 0 and by 520 k with seed 1, and this at 522 k (docs/benchmarks.md). Every step counts,
the replayed ones too. The cells, the picks and the exploration read the image and the success
bit only; the ``objects_touched`` histogram (how many of the map's symbols the stored path of
each cell touched) reads ``info["labels"]`` for the report and nothing else.

    .venv/bin/python bench/bench_go_explore.py --task "(pancake;meat)&orange;stone&apple&rock"
    .venv/bin/python bench/bench_go_explore.py --env letter --size 7 --letters 3 --task "a;b" \
        --cells 7 --steps 20000

Prints JSON with the machine. Not a test.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine_info  # noqa: E402


@dataclass
class Cell:
    """A cell of the archive: the paths that reached it (the shortest first), how much of the
    first image it changed, and (for the report only) what the shortest path touched."""

    paths: list[tuple[int, ...]]
    changed: int
    touched: frozenset
    picks: int = 0
    seen: int = 1

    def offer(self, path: tuple[int, ...], touched: frozenset, keep: int, rng) -> None:
        """Keep the shortest path first; with ``keep`` > 1 the other slots are a uniform
        sample (reservoir) of the other paths seen, so returns do not all take one route."""
        self.seen += 1
        if len(path) < len(self.paths[0]):
            path, self.paths[0] = self.paths[0], path
            self.touched = touched
        if keep <= 1:
            return
        if len(self.paths) < keep:
            self.paths.append(path)
        elif rng.random() < (keep - 1) / (self.seen - 1):
            self.paths[1 + int(rng.integers(keep - 1))] = path


def cell_key(obs: np.ndarray, cells: int, levels: int) -> np.ndarray:
    """The image averaged to ``cells`` x ``cells`` grey values, quantised to ``levels``."""
    h, w = obs.shape[:2]
    grey = obs.reshape(cells, h // cells, cells, w // cells, -1).mean(axis=(1, 3, 4))
    return (grey * levels / 256).astype(np.uint8).ravel()


class Keyer:
    """The archive key of each step of a path: the cell image, and with ``order`` also the
    order in which its grey values came to differ from the first image's (each value that
    differs now, ranked by the step its current run of differing began). The image cannot show
    in which order food was eaten; with ``order`` two paths that ate it in different orders
    reach different cells."""

    def __init__(self, first: np.ndarray, order: bool) -> None:
        self.first, self.order = first, order
        self.since = np.full(first.shape, -1, dtype=np.int64)
        self.t = 0

    def __call__(self, k: np.ndarray) -> tuple[bytes, int]:
        self.t += 1
        diff = k != self.first
        changed = int(diff.sum())
        if not self.order:
            return k.tobytes(), changed
        self.since[~diff] = -1
        self.since[diff & (self.since < 0)] = self.t
        idx = np.flatnonzero(diff)
        ranked = idx[np.argsort(self.since[idx], kind="stable")].astype(np.uint16)
        return k.tobytes() + b"|" + ranked.tobytes(), changed


def go_explore(
    env,
    steps: int,
    *,
    cells: int,
    levels: int,
    explore: int,
    repeat: float,
    alpha: float,
    change_cap: int,
    seed: int,
    reset_seed: int,
    stop_at_first: bool,
    paths: int = 1,
    order: bool = False,
) -> dict:
    rng = np.random.default_rng(seed)
    n_actions = int(env.action_space.n)
    obs, _ = env.reset(seed=reset_seed)
    first_key = cell_key(obs, cells, levels)
    start_key = Keyer(first_key, order)(first_key)[0]
    archive: dict[bytes, Cell] = {start_key: Cell([()], 0, frozenset())}
    used = episodes = successes = mismatches = 0
    first_success = None
    start = time.perf_counter()
    while used < steps and not (stop_at_first and successes):
        entries = list(archive.items())
        weights = np.array(
            [
                (np.exp(alpha * c.changed) if c.changed <= change_cap else 1e-3)
                / np.sqrt(1 + c.picks + 0.1 * c.seen)
                for _, c in entries
            ]
        )
        key, cell = entries[rng.choice(len(entries), p=weights / weights.sum())]
        cell.picks += 1
        route = cell.paths[int(rng.integers(len(cell.paths)))]
        obs, _ = env.reset(seed=reset_seed)
        episodes += 1
        touched: set = set()
        ended = False
        keyer = Keyer(first_key, order)
        kb = keyer(cell_key(obs, cells, levels))[0]
        for a in route:
            obs, _, term, trunc, info = env.step(a)
            used += 1
            touched |= set(info["labels"])  # the report's histogram only
            kb = keyer(cell_key(obs, cells, levels))[0]
            ended = term or trunc
            if ended:
                break
        if ended or kb != key:
            mismatches += 1
            continue
        actions = list(route)
        a = int(rng.integers(n_actions))
        for _ in range(explore):
            if rng.random() >= repeat:
                a = int(rng.integers(n_actions))
            obs, reward, term, trunc, info = env.step(a)
            used += 1
            actions.append(a)
            touched |= set(info["labels"])  # the report's histogram only
            if reward > 0:
                successes += 1
                first_success = first_success or used
                break
            if term or trunc:
                break
            kb, changed = keyer(cell_key(obs, cells, levels))
            old = archive.get(kb)
            if old is None:
                archive[kb] = Cell([tuple(actions)], changed, frozenset(touched))
            else:
                old.offer(tuple(actions), frozenset(touched), paths, rng)
    hist = Counter(len(c.touched) for c in archive.values())
    return {
        "env_steps": used,
        "episodes": episodes,
        "cells": len(archive),
        "successes": successes,
        "first_success_step": first_success,
        "replay_mismatches": mismatches,
        "objects_touched": {str(n): hist[n] for n in sorted(hist)},
        "longest_shortest_path": max(len(c.paths[0]) for c in archive.values()),
        "wall_seconds": round(time.perf_counter() - start, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="minihack", choices=("letter", "room", "minihack"))
    parser.add_argument("--task", default="(pancake;meat)&orange;stone&apple&rock")
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--cells", type=int, default=10, help="side of the cell image")
    parser.add_argument("--levels", type=int, default=8, help="grey levels of the cell image")
    parser.add_argument("--explore", type=int, default=20, help="random steps after a return")
    parser.add_argument("--repeat", type=float, default=0.0, help="P(repeat the last action)")
    parser.add_argument("--alpha", type=float, default=0.5, help="weight of changed values")
    parser.add_argument("--change-cap", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0, help="the picks' and actions' RNG")
    parser.add_argument("--reset-seed", type=int, default=1234, help="the one reset seed")
    parser.add_argument("--paths", type=int, default=1, help="paths kept per cell (returns)")
    parser.add_argument("--order", action="store_true", help="cells keep the order of changes")
    parser.add_argument("--stop-at-first", action="store_true")
    parser.add_argument("--cell-px", type=int, default=8, help="minihack: pixels per cell")
    parser.add_argument("--max-steps", type=int, default=None, help="the env's time limit")
    parser.add_argument("--size", type=int, default=None, help="letter/room: map side")
    parser.add_argument("--letters", type=int, default=None, help="letter/room: letters")
    args = parser.parse_args()
    if min(args.steps, args.cells, args.levels, args.explore, args.paths) < 1:
        sys.stderr.write("bench_go_explore: --steps, --cells, --levels, --explore, --paths: >= 1\n")
        raise SystemExit(2)
    if not 0.0 <= args.repeat <= 1.0:
        sys.stderr.write(f"bench_go_explore: --repeat must be in [0, 1], got {args.repeat}\n")
        raise SystemExit(2)
    from gstlo_cli.envs import make
    from gstlo_cli.envs.errors import EnvOptionError

    options: dict = {}
    if args.env == "minihack":
        options["cell_px"] = args.cell_px
    for name in ("size", "letters", "max_steps"):
        if getattr(args, name) is not None:
            options[name] = getattr(args, name)
    try:
        env = make(args.env, args.task, **options)
    except (EnvOptionError, ValueError) as exc:
        sys.stderr.write(f"bench_go_explore: {exc}\n")
        raise SystemExit(2) from None
    side = env.observation_space.shape[0]
    if side % args.cells:
        sys.stderr.write(
            f"bench_go_explore: --cells {args.cells} must divide the image side {side}\n"
        )
        raise SystemExit(2)
    try:
        result = go_explore(
            env,
            args.steps,
            cells=args.cells,
            levels=args.levels,
            explore=args.explore,
            repeat=args.repeat,
            alpha=args.alpha,
            change_cap=args.change_cap,
            seed=args.seed,
            reset_seed=args.reset_seed,
            stop_at_first=args.stop_at_first,
            paths=args.paths,
            order=args.order,
        )
    finally:
        env.close()
    in_options = ("env", "task", "cell_px", "size", "letters", "max_steps")  # in env_options
    settings = {k: v for k, v in vars(args).items() if k not in in_options}
    report = {
        "benchmark": "go_explore",
        "env": args.env,
        "env_options": options,
        "task": args.task,
        "settings": settings,
        **result,
        "machine": machine_info(),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
