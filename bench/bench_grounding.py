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
same tasks and seeds as the full one) and says so in the JSON; a later call with more tasks or
seeds and the same `--out` runs only the cells it adds. The protocol's maps are those of layout
seed 0; `--layout-seed N` runs the same tasks and seeds on another map of the environment
(the JSON's `protocol` then says "another map", and `layout_seed` which; `--layout-seed 0` is
the protocol's own map and reuses its cells). `--cell-px N` gives the environment coarser
observations (MiniHack: N pixels per map cell instead of the paper's 16; the JSON's `cell_px`
says which), in cells of their own.

Two learner settings side by side: `--config A.toml` sets the learner's hyperparameters (the
keys to change, as `gstlo ground --config` takes them), and `--against B.toml` (or `default`)
runs the same grid with B at the same time (the workers split between the two grids, so both
see the same load), then prints both arms and their cell-by-cell comparison
(`evaluate.experiment.paired_comparison`: mean difference A - B, cells higher / equal / lower,
a bootstrap interval and the sign test):

    python bench/bench_grounding.py --setting letter --tasks 6 --seeds 3 \
        --config bp.toml --against default --out results/bp-vs-default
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
    parser.add_argument("--config", type=Path, default=None, help="learner config (TOML)")
    parser.add_argument(
        "--layout-seed",
        type=int,
        default=None,
        help="another map of the setting's environment (its layout_seed option; default 0)",
    )
    parser.add_argument(
        "--cell-px",
        type=int,
        default=None,
        help="pixels per map cell of the observation (the env's cell_px option; minihack: "
        "16, the paper's and the default, or 8, 4, 2, 1)",
    )
    parser.add_argument(
        "--against",
        default=None,
        help="a second learner config (TOML, or 'default') run side by side and compared",
    )
    args = parser.parse_args()
    extra, budget, target = SETTINGS[args.setting]
    extra = list(extra)
    full = list(extra)
    for flag, value in (("--tasks", args.tasks), ("--seeds", args.seeds)):
        if value is not None:
            extra[extra.index(flag) + 1] = str(value)
    # layout seed 0 is the protocol's own map: its cells are the protocol's (the same folder)
    other_map = bool(args.layout_seed)
    if other_map:
        extra += ["--layout-seed", str(args.layout_seed)]
    whole_grid = extra == full
    if args.cell_px is not None:
        extra += ["--cell-px", str(args.cell_px)]
    budget = args.steps or budget
    out = args.out or Path("results") / f"bench-grounding-{args.setting}"
    arms = {"a": args.config}
    if args.against is not None:
        arms["b"] = None if args.against == "default" else Path(args.against)
    from gstlo_cli.evaluate.experiment import config_overrides

    for config in arms.values():  # a bad file fails here, before either grid starts
        if config is None:
            continue
        try:
            config_overrides(["gstlo"], config)
        except ValueError as exc:
            sys.stderr.write(f"bench_grounding: {config}: {exc}\n")
            raise SystemExit(2) from None
    roots = {"a": out} if len(arms) == 1 else {arm: out / arm for arm in arms}
    workers = args.workers if len(arms) == 1 else max(1, args.workers // len(arms))
    commands, procs = {}, {}
    start = time.perf_counter()
    for arm, config in arms.items():
        cmd = [sys.executable, "-m", "gstlo_cli", "experiment", *extra, "--methods", "gstlo"]
        cmd += ["--steps", str(budget), "--out", str(roots[arm]), "--json"]
        cmd += ["--ray", args.ray] if args.ray else ["--workers", str(workers)]
        cmd += ["--config", str(config)] if config is not None else []
        commands[arm] = cmd
        procs[arm] = subprocess.Popen(
            cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
        )
    errors = {arm: proc.communicate()[1] for arm, proc in procs.items()}
    wall = time.perf_counter() - start
    for arm, proc in procs.items():
        if proc.returncode not in (0, 1):
            sys.stderr.write(errors[arm])
            raise SystemExit(proc.returncode)
    reports = {
        arm: {
            "config": str(arms[arm]) if arms[arm] is not None else "default",
            "command": " ".join(commands[arm][1:]),
            "panels": panels_at_budget(roots[arm]),
        }
        for arm in arms
    }
    report = {
        "benchmark": "grounding",
        "setting": args.setting,
        "protocol": "another map" if other_map else ("full" if whole_grid else "part of the grid"),
        "layout_seed": args.layout_seed or 0,
        # the observation's pixels per map cell when not the environment's own (None)
        "cell_px": args.cell_px,
        "wall_seconds": wall,
        "target_accuracy": target,
    }
    if len(arms) == 1:
        report |= {
            "command": reports["a"]["command"],
            "config": reports["a"]["config"],
            "panels": reports["a"]["panels"],
            "meets_target": all(
                p["accuracy_mean_at_budget"] >= target for p in reports["a"]["panels"].values()
            ),
        }
    else:
        from gstlo_cli.evaluate.experiment import paired_comparison

        report |= {
            "arms": reports,
            "paired": {
                metric: paired_comparison(roots["a"], roots["b"], metric)["panels"]
                for metric in ("accuracy", "naming_accuracy")
            },
        }
    report["machine"] = machine_info()
    print(json.dumps(report, indent=2))


def panels_at_budget(out: Path) -> dict:
    """Per panel of the experiment under ``out``: runs and the mean metrics at its budget."""
    results = json.loads((out / "results.json").read_text())
    panels = {}
    for panel, methods in results["table"].items():
        stats = methods["gstlo"]
        last = str(max(int(b) for b in stats["accuracy"]))
        panels[panel] = {
            "runs": stats["runs"],
            "accuracy_mean_at_budget": stats["accuracy"][last]["mean"],
            "accuracy_std_at_budget": stats["accuracy"][last]["std"],
            # without end states (LearnerConfig.end_states): the rebuilt FSMs' states only
            "accuracy_rebuilt_mean_at_budget": (stats.get("accuracy_rebuilt") or {})
            .get(last, {})
            .get("mean"),
            # each state judged by the step it was taken from alone, not by its image too
            # (TruthRecorder.labels_by_image; lower in MiniHack only)
            "accuracy_at_step_mean_at_budget": (stats.get("accuracy_at_step") or {})
            .get(last, {})
            .get("mean"),
            "naming_accuracy_mean_at_budget": stats["naming_accuracy"][last]["mean"],
            # the naming accuracy perfect runs of these tasks would score (matching.naming_ceiling)
            "naming_ceiling_mean": stats.get("naming_ceiling"),
            "success_rate_mean_at_budget": stats["success_rate"][last]["mean"],
            "budget": int(last),
        }
    return panels


if __name__ == "__main__":
    main()
