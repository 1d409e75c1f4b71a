"""Zero-shot solving of unseen tasks (issue 6 target; paper Section V-B, Fig. 9).

Target: Letter World 9 x 9 with 7 letters, after grounding: zero-shot success >= 0.9 on 10
unseen tasks, mean episode length <= 1.5 x the shortest possible (evaluator's true map).

Run on an existing grounded run:
    python bench/bench_solve.py --run RUN_DIR [--unseen 10] [--subgoals 3] [--episodes 32]
Or ground one first with `gstlo ground` (the paper's map by default; every step counted):
    python bench/bench_solve.py --make RUN_DIR --steps 1000000 [--size 9 --letters 7]
        [--tasks FILE_OR_FORMULA | --train-tasks 6 --train-subgoals 4] [--config cfg.toml]

Prints JSON only: the grounding summary (when it made the run), the per-task and overall
zero-shot results of `gstlo solve --unseen`, whether the target is met, and machine info.
`--threads` sets torch's CPU threads of the solve (default 1, said in the JSON).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _machine import machine_info  # noqa: E402

TARGET_SUCCESS = 0.9
TARGET_RATIO = 1.5


def _gstlo() -> list[str]:
    return [sys.executable, "-m", "gstlo_cli"]


def make_run(args: argparse.Namespace) -> dict:
    """`gstlo ground` into ``args.make``; returns its JSON summary and wall time."""
    cmd = [
        *_gstlo(),
        "ground",
        "--env",
        "letter",
        "--out",
        str(args.make),
        "--steps",
        str(args.steps),
        "--seed",
        str(args.seed),
        "--size",
        str(args.size),
        "--letters",
        str(args.letters),
        "--json",
    ]
    if args.layout_seed is not None:
        cmd += ["--layout-seed", str(args.layout_seed)]
    if args.config:
        cmd += ["--config", str(args.config)]
    task_arg = args.tasks
    if task_arg is None:
        from gstlo_cli.envs import make
        from gstlo_cli.tl.sampler import sample_tasks

        options = {"size": args.size, "letters": args.letters}
        if args.layout_seed is not None:
            options["layout_seed"] = args.layout_seed
        symbols = make("letter", **options).unwrapped.symbols
        tasks = sample_tasks(symbols, args.train_tasks, args.train_subgoals, args.seed)
        path = Path(tempfile.mkdtemp(prefix="bench_solve_")) / "tasks.txt"
        path.write_text("".join(f"{t}\n" for t in tasks), encoding="utf-8")
        task_arg = str(path)
    cmd += ["--task", task_arg]
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode not in (0, 1):
        sys.stderr.write(proc.stderr)
        raise SystemExit(f"gstlo ground failed (exit {proc.returncode})")
    summary = json.loads(proc.stdout)
    return {"command": cmd, "exit_code": proc.returncode, "wall_seconds": wall, **summary}


def solve(args: argparse.Namespace, run: Path) -> dict:
    cmd = [
        *_gstlo(),
        "solve",
        str(run),
        "--unseen",
        str(args.unseen),
        "--episodes",
        str(args.episodes),
        "--seed",
        str(args.seed),
        "--threads",
        str(args.threads),
        "--json",
    ]
    if args.subgoals is not None:
        cmd += ["--subgoals", str(args.subgoals)]
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        return {"command": cmd, "exit_code": proc.returncode, "error": proc.stderr.strip()}
    return {"command": cmd, "exit_code": 0, "wall_seconds": wall, **json.loads(proc.stdout)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--run", type=Path, help="an existing grounded run directory")
    where.add_argument("--make", type=Path, help="ground a new run into this directory first")
    parser.add_argument("--steps", type=int, default=1_000_000, help="grounding budget")
    parser.add_argument("--size", type=int, default=9)
    parser.add_argument("--letters", type=int, default=7)
    parser.add_argument("--layout-seed", type=int, default=None)
    parser.add_argument("--tasks", default=None, help="training tasks (file or formula)")
    parser.add_argument("--train-tasks", type=int, default=6)
    parser.add_argument("--train-subgoals", type=int, default=4)
    parser.add_argument("--config", type=Path, default=None, help="learner config TOML")
    parser.add_argument("--unseen", type=int, default=10)
    parser.add_argument("--subgoals", type=int, default=None)
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()

    out: dict = {
        "benchmark": "bench_solve",
        "target": {
            "success_rate": f">= {TARGET_SUCCESS}",
            "length_ratio": f"<= {TARGET_RATIO}",
            "setting": "Letter World 9 x 9, 7 letters, 10 unseen tasks",
        },
    }
    run = args.run
    if args.make is not None:
        out["grounding"] = make_run(args)
        run = args.make
    result = solve(args, run)
    out["solve"] = result
    overall = result.get("overall") or {}
    env_options = result.get("env_options", {})
    success, ratio = overall.get("success_rate"), overall.get("length_ratio")
    out["result"] = {
        "run_dir": str(run),
        "env_options": env_options,
        "grounded": result.get("grounded"),
        "success_rate": success,
        "mean_length": overall.get("mean_length"),
        "mean_shortest": overall.get("mean_shortest"),
        "length_ratio": ratio,
        "meets_target": bool(
            success is not None
            and ratio is not None
            and success >= TARGET_SUCCESS
            and ratio <= TARGET_RATIO
        ),
        "paper_setting": env_options.get("size") == 9 and len(result.get("grounded") or {}) == 7,
    }
    import numpy
    import torch

    out["machine"] = {
        **machine_info(),
        "numpy": numpy.__version__,
        "torch": torch.__version__,
        "torch_threads_solve": args.threads,
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
