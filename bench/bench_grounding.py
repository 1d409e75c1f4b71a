"""Grounding accuracy against environment steps by the paper's protocol (issue 4 targets).

Random tasks over all symbols of the map, several seeds, the GSTLO learner, every environment
step counted; runs through `gstlo experiment` (one run directory per task x seed) and prints
JSON with the mean accuracy at the budget, the target, and the machine.

    python bench/bench_grounding.py --setting quick     # Letter 7 x 7, 3 letters, 2 x 2 runs
    python bench/bench_grounding.py --setting letter    # 9 x 9, 7 letters, 6 tasks x 5 seeds, 1 M
    python bench/bench_grounding.py --setting room      # 11 x 11, 5 letters, 6 x 5, 2 M
    python bench/bench_grounding.py --setting minihack  # 10 x 10, 6 objects, 6 x 5, 2 M

The full settings are cluster-sized (30 runs of 1-2 M steps): pass `--ray ADDRESS`, or
`--workers N` on a bigger machine; `--tasks N --seeds M` runs the first part of the grid (the
same tasks and seeds as the full one) and says so in the JSON.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _machine import machine_info  # noqa: E402

SETTINGS = {
    # name: (experiment arguments, step budget, target mean accuracy)
    "quick": (["--env", "letter", "--size", "7", "--letters", "3", "--tasks", "2", "--seeds", "2"],
              150_000, 0.95),
    "letter": (["--env", "letter", "--size", "9", "--letters", "7", "--tasks", "6", "--seeds", "5"],
               1_000_000, 0.95),
    "room": (["--env", "room", "--size", "11", "--letters", "5", "--tasks", "6", "--seeds", "5"],
             2_000_000, 0.95),
    "minihack": (["--env", "minihack", "--tasks", "6", "--seeds", "5"], 2_000_000, 0.9),
}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--setting", choices=sorted(SETTINGS), default="quick")
    parser.add_argument("--out", type=Path, default=None, help="experiment directory")
    parser.add_argument("--steps", type=int, default=None, help="override the budget")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--ray", default=None, help="Ray cluster address")
    parser.add_argument("--tasks", type=int, default=None, help="fewer tasks (part of the grid)")
    parser.add_argument("--seeds", type=int, default=None, help="fewer seeds (part of the grid)")
    args = parser.parse_args()
    extra, budget, target = SETTINGS[args.setting]
    extra = list(extra)
    full = list(extra)
    for flag, value in (("--tasks", args.tasks), ("--seeds", args.seeds)):
        if value is not None:
            extra[extra.index(flag) + 1] = str(value)
    budget = args.steps or budget
    out = args.out or Path("results") / f"bench-grounding-{args.setting}"
    cmd = [sys.executable, "-m", "gstlo_cli", "experiment", *extra, "--methods", "gstlo"]
    cmd += ["--steps", str(budget), "--out", str(out), "--json"]
    cmd += ["--ray", args.ray] if args.ray else ["--workers", str(args.workers)]
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode not in (0, 1):
        sys.stderr.write(done.stderr)
        raise SystemExit(done.returncode)
    results = json.loads((out / "results.json").read_text())
    panels = {}
    for panel, methods in results["table"].items():
        stats = methods["gstlo"]
        last = str(max(int(b) for b in stats["accuracy"]))
        panels[panel] = {
            "runs": stats["runs"],
            "accuracy_mean_at_budget": stats["accuracy"][last]["mean"],
            "accuracy_std_at_budget": stats["accuracy"][last]["std"],
            "naming_accuracy_mean_at_budget": stats["naming_accuracy"][last]["mean"],
            "success_rate_mean_at_budget": stats["success_rate"][last]["mean"],
            "budget": int(last),
        }
    report = {
        "benchmark": "grounding",
        "setting": args.setting,
        "protocol": "full" if extra == full else "part of the grid",
        "command": " ".join(cmd[1:]),
        "wall_seconds": wall,
        "panels": panels,
        "target_accuracy": target,
        "meets_target": all(p["accuracy_mean_at_budget"] >= target for p in panels.values()),
        "machine": machine_info(),
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
