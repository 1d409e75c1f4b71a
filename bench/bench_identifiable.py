"""Can success bits single out every symbol of the protocol's tasks on their grid map at all?

For each task of a setting (Letter World 9 x 9 or Room 11 x 11, the protocol's random tasks, as
``bench_grounding`` draws them), the cells each symbol's letter could move to with no walk's
outcome changed (``gstlo_cli.evaluate.identifiable``), and the ceiling they leave on grounding
accuracy. An evaluator's question: it reads the true map.

Run: python bench/bench_identifiable.py --setting room   (prints JSON)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _machine import machine_info  # noqa: E402

SETTINGS = {
    "letter": ("letter", {"size": 9, "letters": 7}),
    "room": ("room", {"size": 11, "letters": 5}),
}


def main() -> None:
    from gstlo_cli.envs import make
    from gstlo_cli.evaluate.experiment import Experiment, Panel, panel_tasks
    from gstlo_cli.evaluate.identifiable import replacements
    from gstlo_cli.tl import compile_fsm

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--setting", choices=sorted(SETTINGS), default="room")
    parser.add_argument("--tasks", type=int, default=6)
    args = parser.parse_args()
    env_name, options = SETTINGS[args.setting]
    panel = Panel(name=args.setting, env=env_name, env_options=options)
    tasks = panel_tasks(Experiment(panels=[panel], methods=["gstlo"], tasks=args.tasks), panel)
    env = make(env_name, **options)
    tables = env.unwrapped.tables
    rows = []
    for task in tasks:
        start = time.perf_counter()
        found = replacements(tables, compile_fsm(task))
        rows.append(
            {
                "task": task,
                "replaceable": {s: cells for s, cells in found.items() if cells},
                "ceiling": sum(not c for c in found.values()) / max(1, len(found)),
                "seconds": round(time.perf_counter() - start, 2),
            }
        )
    env.close()
    mean = sum(r["ceiling"] for r in rows) / max(1, len(rows))
    print(json.dumps({"setting": args.setting, "tasks": rows, "mean_ceiling": mean,
                      "machine": machine_info()}, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
