"""Zero-shot generalisation of finished grounding runs (the paper's Fig. 9, issue 6).

For every finished run of an experiment whose method can be evaluated this way (the GSTLO
variants: they have FF heads or options to follow; Baseline-2 and the naive PPO agent do not),
``gstlo solve --unseen`` is run for each number of subgoals: ``unseen`` random satisfiable tasks
over the run's grounded symbols that differ from its training tasks, solved without learning.
Per method and number of subgoals: mean and standard deviation over runs of the zero-shot
success rate, and the mean shortest length of the tasks (the "task length" axis), written as
``generalisation.csv``, ``generalisation.md`` and ``generalisation.png`` beside the experiment.
A run with too few grounded symbols for a setting is counted as skipped, not as a failure.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gstlo_cli.evaluate.rundir import atomic_write_bytes, atomic_write_json, atomic_write_text

#: Methods with something to follow towards a subgoal (FF heads or options).
SOLVABLE_METHODS = ("gstlo", "baseline1", "gstlo-options", "gstlo-random-explore")


def run_dirs(out: Path) -> list[tuple[str, str, Path]]:
    """(panel, method, run directory) of every finished run under an experiment directory."""
    found = []
    for summary in sorted(Path(out).glob("*/*/*/summary.json")):
        root = summary.parent
        found.append((root.parent.parent.name, root.parent.name, root))
    return found


def generalisation(
    out: Path,
    subgoals: Sequence[int] = (2, 3, 4),
    unseen: int = 10,
    episodes: int = 16,
    seed: int = 0,
) -> dict[str, Any]:
    """Solve unseen tasks zero-shot with every finished run; aggregate and write the report."""
    from gstlo_cli.evaluate.solve import SolveError, SolveSettings, load_solver, overall

    rows: list[dict[str, Any]] = []
    for panel, method, root in run_dirs(out):
        if method not in SOLVABLE_METHODS:
            continue
        try:
            solver = load_solver(root)
        except SolveError as exc:
            rows.append({"panel": panel, "method": method, "run": root.name, "skipped": str(exc)})
            continue
        for k in subgoals:
            row = {"panel": panel, "method": method, "run": root.name, "subgoals": k}
            try:
                tasks = solver.unseen_tasks(unseen, k, seed)
                reports = [
                    solver.solve(t, SolveSettings(episodes=episodes, seed=seed)) for t in tasks
                ]
            except (SolveError, ValueError) as exc:
                row["skipped"] = str(exc)
            else:
                summary = overall(reports)
                row.update(
                    success_rate=summary["success_rate"],
                    mean_shortest=summary["mean_shortest"],
                    length_ratio=summary["length_ratio"],
                    tasks=summary["tasks"],
                )
            rows.append(row)
    table = _aggregate(rows)
    report = {"subgoals": list(subgoals), "unseen": unseen, "episodes": episodes, "rows": rows,
              "table": table}  # fmt: skip
    atomic_write_json(Path(out) / "generalisation.json", report)
    _write_csv(table, Path(out) / "generalisation.csv")
    atomic_write_text(Path(out) / "generalisation.md", markdown(table))
    _plot(table, Path(out) / "generalisation.png")
    return report


def _aggregate(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for row in rows:
        if "subgoals" in row:
            groups.setdefault((row["panel"], row["method"], row["subgoals"]), []).append(row)
    out = []
    for (panel, method, k), items in sorted(groups.items()):
        done = [r for r in items if r.get("success_rate") is not None]
        rates = np.array([r["success_rate"] for r in done], dtype=float)
        lengths = [r["mean_shortest"] for r in done if r.get("mean_shortest") is not None]
        out.append(
            {
                "panel": panel,
                "method": method,
                "subgoals": k,
                "runs": len(done),
                "skipped": len(items) - len(done),
                "success_mean": float(rates.mean()) if len(rates) else None,
                "success_std": float(rates.std()) if len(rates) else None,
                "mean_shortest_length": float(np.mean(lengths)) if lengths else None,
            }
        )
    return out


def _write_csv(table: list[dict[str, Any]], path: Path) -> None:
    buffer = io.StringIO()
    fields = ["panel", "method", "subgoals", "runs", "skipped", "success_mean", "success_std",
              "mean_shortest_length"]  # fmt: skip
    writer = csv.DictWriter(buffer, fieldnames=fields)
    writer.writeheader()
    writer.writerows(table)
    atomic_write_text(path, buffer.getvalue())


def markdown(table: list[dict[str, Any]]) -> str:
    lines = [
        "| panel | method | subgoals | runs (skipped) | zero-shot success | shortest length |",
        "|---|---|---|---|---|---|",
    ]
    for r in table:
        success = (
            "-"
            if r["success_mean"] is None
            else f"{r['success_mean']:.2f} ± {r['success_std']:.2f}"
        )
        length = "-" if r["mean_shortest_length"] is None else f"{r['mean_shortest_length']:.1f}"
        lines.append(
            f"| {r['panel']} | {r['method']} | {r['subgoals']} | {r['runs']} ({r['skipped']}) "
            f"| {success} | {length} |"
        )
    return "\n".join(lines) + "\n"


def _plot(table: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sorted({r["panel"] for r in table}) or ["(no runs)"]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, panel in zip(axes[0], panels, strict=True):
        for method in sorted({r["method"] for r in table if r["panel"] == panel}):
            pts = [r for r in table if r["panel"] == panel and r["method"] == method]
            pts = [r for r in pts if r["success_mean"] is not None]
            x = [r["subgoals"] for r in pts]
            y = np.array([r["success_mean"] for r in pts])
            s = np.array([r["success_std"] for r in pts])
            ax.plot(x, y, marker="o", label=method)
            ax.fill_between(x, np.clip(y - s, 0, 1), np.clip(y + s, 0, 1), alpha=0.2)
        ax.set_title(panel)
        ax.set_xlabel("subgoals per unseen task")
        ax.set_ylabel("zero-shot success")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())
