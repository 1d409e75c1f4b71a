"""Speed of the GSTLO learner, learning included (issue 4: >= 2,000 steps/s on Letter World).

Runs ``Grounder`` (through the evaluator's ``Session``, as ``gstlo ground`` does, so the
evaluator's observer is paid for too) for a fixed environment-step budget and prints JSON:
steps per second over the whole run (environment stepping, acting and every kind of learning),
a split of the wall time (environment steps, acting of pi_exp and of the FF heads, arrival
detection, PPO updates, training periods and their parts, the rest), whether and when every
task's FSM was fully rebuilt, the grounding accuracy at the end, and machine facts.

Settings: ``small`` is the built-in default of ``gstlo ground`` (Letter World 7 x 7, 3 letters,
tasks ``a;(b|c)`` and ``b;c``); ``large`` is the paper's main map (9 x 9, 7 letters) with the
7-subgoal task ``a;b;c;d;e;f;g``; ``minihack`` is the MiniHack map of the protocol (10 x 10, 6
objects) with its task ``rock|pancake&meat&(apple|orange|stone)``, 20 k steps, at each
``--cell-px`` in turn (pixels per map cell: 16 is the paper's 160 x 160 image, 8 and 4 its
tiles shrunk), in one process so that the ratios are measured side by side. Torch runs on one
thread (``--threads``), as ``gstlo ground`` does by default.

    .venv/bin/python bench/bench_learner.py                      # small and large
    .venv/bin/python bench/bench_learner.py --setting small --steps 300000
    .venv/bin/python bench/bench_learner.py --setting minihack --cell-px 16,8,4

To compare two versions of the learner on a noisy machine, run this script with
``PYTHONPATH=<other checkout>/src`` alternately with the current one; ``gstlo_cli`` in the JSON
says which one was measured. Not a test.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _machine import machine_info  # noqa: E402

SETTINGS: dict[str, dict[str, Any]] = {
    "small": {
        "env_options": {"size": 7, "letters": 3},
        "tasks": ["a;(b|c)", "b;c"],
        "steps": 300_000,
    },
    "large": {
        "env_options": {"size": 9, "letters": 7},
        "tasks": ["a;b;c;d;e;f;g"],
        "steps": 100_000,
    },
    "minihack": {
        "env": "minihack",
        "env_options": {},
        "tasks": ["rock|pancake&meat&(apple|orange|stone)"],
        "steps": 20_000,
    },
}


class Timers:
    """Wall time per named part; nested parts are recorded separately (and subtracted)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)

    def wrap(self, obj: Any, method: str, name: str) -> None:
        inner = getattr(obj, method)

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - t0
                self.calls[name] += 1

        setattr(obj, method, timed)


def run_setting(
    name: str, steps: int, seed: int, envs: int, env_options: dict[str, Any] | None = None
) -> dict[str, Any]:
    from gstlo_cli.evaluate.grounding import GroundJob, Session
    from gstlo_cli.learn.config import LearnerConfig

    spec = SETTINGS[name]
    options = dict(spec["env_options"]) | dict(env_options or {})
    env_name = spec.get("env", "letter")
    job = GroundJob(
        env=env_name,
        env_options=options,
        tasks=list(spec["tasks"]),
        seed=seed,
        steps=steps,
        num_envs=envs,
        checkpoint_every=10**9,
    )
    with tempfile.TemporaryDirectory(prefix="gstlo_bench_") as tmp:
        session = Session(job, LearnerConfig(), Path(tmp) / "run")
        g = session.grounder
        timers = Timers()
        for env in g.envs:
            timers.wrap(env, "step", "env_step")
        for ppo in g.explorers:
            timers.wrap(ppo, "act", "act_pi_exp")
            timers.wrap(ppo, "update", "ppo_update")
        timers.wrap(g.ff, "act", "act_ff")
        timers.wrap(g, "_advance_stages", "arrival_detection")
        timers.wrap(g, "_train_round", "training_periods")
        timers.wrap(g.representation, "update", "round.representation")
        for imp in g.importance:
            timers.wrap(imp, "train", "round.importance")
        timers.wrap(g, "_ff_step", "round.first_occupancy")

        completed_at: list[int | None] = [None]

        def on_metrics(m: dict[str, Any]) -> None:
            if m["done"] and completed_at[0] is None:
                completed_at[0] = int(m["env_steps"])

        g.config.metrics_every = 1024
        t0 = time.perf_counter()
        g.run(steps, on_metrics=on_metrics)
        wall = time.perf_counter() - t0
        if g.done and completed_at[0] is None:
            completed_at[0] = int(g.env_steps)
        ev = session.evaluate()
        session.close()

    s = dict(timers.seconds)
    parts = {
        "env_step": s.get("env_step", 0.0),
        "act_pi_exp": s.get("act_pi_exp", 0.0),
        "act_ff": s.get("act_ff", 0.0),
        "arrival_detection": s.get("arrival_detection", 0.0),
        "ppo_update": s.get("ppo_update", 0.0),
        "training_periods": s.get("training_periods", 0.0),
    }
    parts["other"] = wall - sum(parts.values())
    round_parts = {k.split(".", 1)[1]: v for k, v in s.items() if k.startswith("round.")}
    round_parts["other"] = parts["training_periods"] - sum(round_parts.values())
    return {
        "setting": name,
        "env": env_name,
        "env_options": options,
        "observation_shape": list(g.obs_shape),
        "tasks": spec["tasks"],
        "envs_per_task": envs,
        "seed": seed,
        "budget_steps": steps,
        "env_steps": int(g.env_steps),
        "wall_seconds": round(wall, 2),
        "steps_per_second": round(g.env_steps / wall, 1),
        "seconds": {k: round(v, 2) for k, v in parts.items()},
        "share": {k: round(v / wall, 3) for k, v in parts.items()},
        "training_period_seconds": {k: round(v, 2) for k, v in round_parts.items()},
        "calls": {
            "ppo_updates": timers.calls.get("ppo_update", 0),
            "training_periods": timers.calls.get("training_periods", 0),
            "ff_updates": timers.calls.get("round.first_occupancy", 0),
        },
        "seconds_per_ppo_update": round(
            parts["ppo_update"] / max(timers.calls.get("ppo_update", 0), 1), 3
        ),
        "grounding_completed": bool(g.done),
        "completed_at_env_steps": completed_at[0],
        "accuracy": ev.get("accuracy"),
        "naming_accuracy": ev.get("naming_accuracy"),
        "important_states": len(g.S_I),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--setting", choices=["small", "large", "both", "minihack"], default="both")
    parser.add_argument(
        "--cell-px",
        default="16,8",
        help="minihack: pixels per map cell, comma-separated, each run in turn (default 16,8)",
    )
    parser.add_argument("--steps", type=int, default=None, help="budget (default per setting)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--envs", type=int, default=16, help="parallel episodes per task")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args()

    import torch

    import gstlo_cli

    torch.set_num_threads(args.threads)
    names = ["small", "large"] if args.setting == "both" else [args.setting]
    runs: list[tuple[str, dict[str, Any]]] = []
    for n in names:
        if n == "minihack":
            try:
                sizes = [int(x) for x in args.cell_px.split(",") if x.strip()]
            except ValueError:
                parser.error(f"--cell-px: comma-separated integers, got {args.cell_px!r}")
            runs += [(n, {"cell_px": px}) for px in sizes]
        else:
            runs.append((n, {}))
    results = [
        run_setting(n, args.steps or SETTINGS[n]["steps"], args.seed, args.envs, options)
        for n, options in runs
    ]
    print(
        json.dumps(
            {
                "benchmark": "learner",
                "target_steps_per_second": 2000,
                "torch_threads": torch.get_num_threads(),
                "gstlo_cli": str(Path(gstlo_cli.__file__).resolve().parent),
                "results": results,
                "machine": machine_info(),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
