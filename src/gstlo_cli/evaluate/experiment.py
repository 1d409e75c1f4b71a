"""Experiments of the paper's figures: methods x random tasks x seeds, run and aggregated.

An experiment has one or more *panels* (an environment with its options, as the sub-figures of
Figs. 7, 8, 11 and 12); each panel runs the grid methods x tasks x seeds, every cell one run
directory ``<out>/<panel>/<method>/task<i>-seed<s>`` made by ``grounding.start_run`` and
driven by ``grounding.run_session``, exactly as ``gstlo ground`` runs one job. Tasks are drawn by
``tl.sampler.sample_tasks`` over all symbols of the panel's map (``subgoals`` symbol occurrences
each, default: as many as the map has symbols; reproducible from ``task_seed``), and every method
gets the same tasks and seeds.

Cells run in a local process pool (``workers`` at a time; each worker uses one torch thread, so
``workers`` is about the number of cores used) or on a Ray cluster (``ray_address``; Ray is the
scheduler, one CPU per cell). A rerun skips cells whose ``summary.json`` exists and resumes the
ones that were cut off (``grounding.resume_run``); a failed cell is recorded with its error
and the others go on. The same grid with more tasks or seeds may run in the folder of a smaller
one (``grows``): it runs only the cells it adds.

Aggregation (``aggregate``): each run's ``metrics.jsonl`` (keys ``env_steps``, ``accuracy``,
``naming_accuracy``, ``success_rate``) is a step curve; a point ``(0, 0)`` is put in front (no
symbol is grounded and no episode succeeded before the first step) and the curve is linearly
interpolated onto a common grid of environment steps, holding its last value after the run's
last record (a GSTLO run that finished its rebuild early keeps its final scores). Per method and
grid step: mean, standard deviation (population, over tasks x seeds), min and max. The plots
shade mean +- one standard deviation (clipped to [0, 1]), as the paper's Fig. 8; the CSV also
holds min and max. Runs whose metric is None (the naive PPO agent's accuracies) are left out of
that metric.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import io
import signal
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

METRICS = ("accuracy", "accuracy_rebuilt", "naming_accuracy", "success_rate", "accuracy_at_step")
METRIC_TITLES = {
    "accuracy": "grounding accuracy",
    "accuracy_rebuilt": "grounding accuracy, rebuilt FSMs only",
    "accuracy_at_step": "grounding accuracy, each state by its own step",
    "naming_accuracy": "naming accuracy",
    "success_rate": "success rate",
}
STATUS_FILE = "experiment.json"


@dataclass
class Panel:
    """One environment of an experiment (a sub-figure)."""

    name: str
    env: str
    env_options: dict[str, Any] = field(default_factory=dict)


@dataclass
class Experiment:
    """What an experiment runs (saved as ``experiment.json`` beside its runs)."""

    panels: list[Panel]
    methods: list[str]
    tasks: int = 6
    seeds: int = 5
    steps: int = 1_000_000
    subgoals: int | None = None
    """Symbol occurrences per random task; None: the number of symbols of the map."""
    task_seed: int = 0
    num_envs: int = 16
    checkpoint_every: int = 50_000
    metrics_every: int | None = None
    """Environment steps between metric records; None: steps // 50 (at least 500)."""
    points: int = 51
    """Grid points of the aggregated curves."""
    budgets: list[int] | None = None
    """Step budgets of the Markdown table; None: a quarter, half and all of ``steps``."""
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per method, config fields to set (dotted keys for nested sections, e.g. ``ppo.lr``)."""

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Experiment:
        data = dict(data)
        data["panels"] = [Panel(**p) for p in data["panels"]]
        return cls(**data)

    def table_budgets(self) -> list[int]:
        return self.budgets or [self.steps // 4, self.steps // 2, self.steps]


@dataclass
class Cell:
    """One run of the grid."""

    panel: str
    env: str
    env_options: dict[str, Any]
    method: str
    task_index: int
    task: str
    seed: int
    root: str
    steps: int
    num_envs: int
    checkpoint_every: int
    metrics_every: int
    overrides: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return f"{self.panel}/{self.method}/task{self.task_index}-seed{self.seed}"


# -- presets -------------------------------------------------------------------------------

LETTER_9 = Panel("letter-9x9", "letter", {"size": 9, "letters": 7})
ROOM_11 = Panel("room-11x11", "room", {"size": 11, "letters": 5})
MINIHACK = Panel("minihack", "minihack", {})

PRESETS: dict[str, dict[str, Any]] = {
    "accuracy": {  # Fig. 7
        "panels": [LETTER_9, ROOM_11, MINIHACK],
        "methods": ["gstlo", "baseline1", "baseline2"],
    },
    "generalisation": {  # Fig. 9: zero-shot success of these runs on unseen tasks afterwards
        "panels": [LETTER_9, ROOM_11, MINIHACK],
        "methods": ["gstlo", "baseline1"],
    },
    "success": {  # Fig. 8
        "panels": [LETTER_9, ROOM_11, MINIHACK],
        "methods": ["gstlo", "baseline1", "baseline2", "naive-ppo"],
    },
    "ff-ablation": {  # Fig. 11 (Appendix C)
        "panels": [
            Panel("letter-7x7", "letter", {"size": 7, "letters": 7}),
            Panel("letter-11x11", "letter", {"size": 11, "letters": 7}),
            ROOM_11,
        ],
        "methods": ["gstlo", "gstlo-options"],
    },
    "explore-ablation": {  # Fig. 12 (Appendix C)
        "panels": [LETTER_9, ROOM_11],
        "methods": ["gstlo", "gstlo-random-explore"],
    },
}

#: ``--quick``: small maps, 2 tasks x 2 seeds, a small budget and small networks, so that the
#: grid of three methods finishes in about 20 minutes on a 2-core machine (measured at 100 k
#: steps: Letter 20 min 40 s, Room 19 min 26 s, before the costlier-first ordering; Letter
#: 15 min 33 s with it; README).
QUICK = {
    "panels": {
        "letter": Panel("letter-7x7-quick", "letter", {"size": 7, "letters": 3}),
        "room": Panel("room-7x7-quick", "room", {"size": 7, "letters": 3}),
        "minihack": Panel("minihack-quick", "minihack", {}),
    },
    "tasks": 2,
    "seeds": 2,
    "steps": 100_000,
    "num_envs": 8,
    "checkpoint_every": 10_000,
}


def quick_overrides(methods: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Smaller networks and PPO rollouts for ``--quick`` (every method alike)."""
    out: dict[str, dict[str, Any]] = {}
    for m in methods:
        if m == "naive-ppo":
            out[m] = {"embed_dim": 64, "steps_per_update": 512, "minibatch_size": 128}
        elif m == "baseline2":
            out[m] = {"embed_dim": 64, "ppo.embed_dim": 64, "ppo.steps_per_update": 512}
        else:
            out[m] = {
                "representation.embed_dim": 64,
                "ff.embed_dim": 64,
                "ppo.embed_dim": 64,
                "ppo.steps_per_update": 512,
            }
    return out


def config_overrides(
    methods: Sequence[str], path: Path, base: dict[str, dict[str, Any]] | None = None
) -> dict[str, dict[str, Any]]:
    """``base`` (per-method overrides) with the keys of a ``--config`` file added for every
    GSTLO variant among ``methods`` (the methods whose config is ``LearnerConfig``); the file's
    values win, except ``metrics_every``, which the experiment sets for every run. Each such
    method's config is built from the file once first (``methods.config_from_table``), so a bad
    key or value, or a file that contradicts a method's defining setting, fails before any run
    starts. ``ValueError`` when no method takes the file."""
    from gstlo_cli.evaluate.methods import config_class, config_from_table
    from gstlo_cli.learn.config import LearnerConfig, flatten_table, read_table

    out = {m: dict(v) for m, v in (base or {}).items()}
    takers = [m for m in methods if config_class(m) is LearnerConfig]
    if not takers:
        raise ValueError(
            f"--config: learner hyperparameters apply to the GSTLO variants, and none of "
            f"{', '.join(methods)} is one"
        )
    table = read_table(path)
    keys = flatten_table(table)
    for m in takers:
        config_from_table(m, table, path)
        out[m] = {**out.get(m, {}), **keys}
    return out


# -- the grid ------------------------------------------------------------------------------


def map_symbols(panel: Panel) -> tuple[str, ...]:
    from gstlo_cli.envs import make

    env = make(panel.env, **panel.env_options)
    try:
        return tuple(env.unwrapped.symbols)
    finally:
        env.close()


def panel_tasks(exp: Experiment, panel: Panel) -> list[str]:
    """The experiment's random tasks on ``panel`` (the same for every method and seed)."""
    from gstlo_cli.tl.sampler import sample_tasks

    symbols = map_symbols(panel)
    subgoals = exp.subgoals if exp.subgoals is not None else len(symbols)
    return [str(t) for t in sample_tasks(symbols, exp.tasks, subgoals, seed=exp.task_seed)]


def plan(exp: Experiment, out: Path) -> list[Cell]:
    """Every cell of the grid, in the order they are run: the costlier methods first
    (``methods.RELATIVE_COST``; longest-processing-time-first, so that the short runs fill the
    pool at the end instead of one long run finishing alone), and within equal cost seed-major,
    so early results span every method and task."""
    from gstlo_cli.evaluate.methods import RELATIVE_COST, check_method

    for m in exp.methods:
        check_method(m)
    metrics_every = exp.metrics_every or max(500, exp.steps // 50)
    cells = []
    for panel in exp.panels:
        tasks = panel_tasks(exp, panel)
        for seed in range(exp.seeds):
            for i, task in enumerate(tasks):
                for method in exp.methods:
                    cells.append(
                        Cell(
                            panel=panel.name,
                            env=panel.env,
                            env_options=dict(panel.env_options),
                            method=method,
                            task_index=i,
                            task=task,
                            seed=seed,
                            root=str(Path(out) / panel.name / method / f"task{i}-seed{seed}"),
                            steps=exp.steps,
                            num_envs=exp.num_envs,
                            checkpoint_every=exp.checkpoint_every,
                            metrics_every=metrics_every,
                            overrides=dict(exp.overrides.get(method, {})),
                        )
                    )
    cells.sort(key=lambda c: -RELATIVE_COST.get(c.method, 1.0))  # stable: seed-major kept
    return cells


def cell_config(cell: Cell) -> Any:
    """The method's default config with the experiment's overrides and metric interval.

    The overrides go through the config's own loading (``ConfigFile.from_dict``), as a
    ``--config`` file does: unknown keys and bad values raise ``ConfigError``, and lists
    become tuples where a field holds one."""
    from gstlo_cli.evaluate.methods import default_config

    cfg = default_config(cell.method)
    table = cfg.to_dict()
    for key, value in {**cell.overrides, "metrics_every": cell.metrics_every}.items():
        target = table
        *path, last = key.split(".")
        for part in path:
            if not isinstance(target.get(part), dict):
                raise ValueError(f"override {key!r}: {type(cfg).__name__} has no section {part!r}")
            target = target[part]
        target[last] = value
    return type(cfg).from_dict(table)


def cell_state(cell: Cell) -> str:
    """ "done" (summary.json), "partial" (a run directory to resume) or "new"."""
    root = Path(cell.root)
    if (root / "summary.json").exists():
        return "done"
    if (root / "run.json").exists():
        return "partial"
    return "new"


def run_cell(cell: Cell) -> dict[str, Any]:
    """Run (or resume, or skip) one cell; never raises: failures come back with their error."""
    started = time.perf_counter()
    try:
        import torch

        torch.set_num_threads(1)
        from gstlo_cli.evaluate.grounding import GroundJob, resume_run, run_session, start_run

        state = cell_state(cell)
        if state == "done":
            return {"cell": cell.label, "status": "skipped"}
        if state == "partial":
            session = resume_run(Path(cell.root))
        else:
            job = GroundJob(
                env=cell.env,
                env_options=cell.env_options,
                tasks=[cell.task],
                seed=cell.seed,
                steps=cell.steps,
                num_envs=cell.num_envs,
                checkpoint_every=cell.checkpoint_every,
                method=cell.method,
            )
            session = start_run(job, cell_config(cell), Path(cell.root))
        try:
            summary, _ = run_session(session)
        finally:
            session.close()
        return {
            "cell": cell.label,
            "status": "resumed" if state == "partial" else "finished",
            "wall_seconds": time.perf_counter() - started,
            **{k: summary.get(k) for k in ("env_steps", *METRICS)},
        }
    except Exception as exc:  # a failed run is reported and the others go on
        return {
            "cell": cell.label,
            "status": "failed",
            "error": f"{type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc(limit=8),
            "wall_seconds": time.perf_counter() - started,
        }


# -- running the grid ----------------------------------------------------------------------

ProgressHook = Callable[[dict[str, Any], dict[str, int]], None]


def run_grid(
    cells: Sequence[Cell],
    workers: int = 1,
    ray_address: str | None = None,
    on_result: ProgressHook | None = None,
) -> list[dict[str, Any]]:
    """Run every cell (at most ``workers`` at a time); ``on_result(result, counts)`` after each.

    ``counts``: ``done``, ``running``, ``failed``, ``total``. With ``ray_address`` the cells run
    as Ray tasks (``"local"`` starts a local Ray instance; anything else is passed to
    ``ray.init(address=...)``).
    """
    counts = {"done": 0, "running": 0, "failed": 0, "total": len(cells)}
    results: list[dict[str, Any]] = []

    def record(result: dict[str, Any]) -> None:
        counts["running"] -= 1
        counts["failed" if result["status"] == "failed" else "done"] += 1
        results.append(result)
        if on_result is not None:
            on_result(result, dict(counts))

    pending = list(cells)
    if ray_address is not None:
        _run_ray(pending, workers, ray_address, counts, record, on_result)
        return results
    if workers <= 1:
        for cell in pending:
            counts["running"] += 1
            if on_result is not None:
                on_result({"cell": cell.label, "status": "started"}, dict(counts))
            record(run_cell(cell))
        return results
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    with (
        _sigterm_as_interrupt(),
        ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool,
    ):
        try:
            in_flight = set()
            while pending or in_flight:
                while pending and len(in_flight) < workers:
                    cell = pending.pop(0)
                    in_flight.add(pool.submit(run_cell, cell))
                    counts["running"] += 1
                    if on_result is not None:
                        on_result({"cell": cell.label, "status": "started"}, dict(counts))
                finished, in_flight = wait(in_flight, return_when=FIRST_COMPLETED)
                for fut in finished:
                    try:
                        record(fut.result())
                    except Exception as exc:  # the worker process itself died
                        record({"cell": "?", "status": "failed", "error": f"worker died: {exc}"})
        except BaseException:
            # Interrupted (Ctrl-C, or SIGTERM, which would otherwise leave the workers running
            # on, still writing into the run directories): stop them; every cell resumes from
            # its last checkpoint on the next run of the same command.
            for proc in list(getattr(pool, "_processes", {}).values()):
                proc.terminate()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return results


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Any:
    """SIGTERM raises KeyboardInterrupt in the main thread while the block runs (elsewhere,
    where no handler can be set, nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run_ray(pending, workers, address, counts, record, on_result) -> None:
    try:
        import ray
    except ImportError:
        raise RuntimeError(
            "--ray needs the ray package (pip install 'ray>=2.9'); it is not installed"
        ) from None
    started_here = not ray.is_initialized()
    if started_here:
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address == "local":
            ray.init(num_cpus=max(1, workers), **kwargs)
        else:
            ray.init(address=address, **kwargs)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(run_cell)
        limit = max(1, workers if address == "local" else int(ray.cluster_resources()["CPU"]))
        in_flight: dict[Any, Cell] = {}
        while pending or in_flight:
            while pending and len(in_flight) < limit:
                cell = pending.pop(0)
                in_flight[remote.remote(cell)] = cell
                counts["running"] += 1
                if on_result is not None:
                    on_result({"cell": cell.label, "status": "started"}, dict(counts))
            ready, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in ready:
                cell = in_flight.pop(ref)
                try:
                    record(ray.get(ref))
                except Exception as exc:  # the Ray task or its worker died
                    record({"cell": cell.label, "status": "failed", "error": str(exc)})
    finally:
        if started_here:
            ray.shutdown()


# -- aggregation ---------------------------------------------------------------------------


def read_curve(metrics_path: Path, metric: str) -> tuple[np.ndarray, np.ndarray] | None:
    """``(steps, values)`` of one metric of one run, with ``(0, 0)`` in front; None if the run
    has no value of it (no records, or the metric is None, e.g. the naive agent's accuracy)."""
    from gstlo_cli.evaluate.rundir import read_jsonl

    points = {}
    for r in read_jsonl(metrics_path):
        if r.get(metric) is not None and "env_steps" in r:
            points[int(r["env_steps"])] = float(r[metric])  # a repeated step keeps the last
    if not points:
        return None
    steps = np.array([0, *sorted(points)], dtype=np.float64)
    values = np.array([0.0, *(points[s] for s in sorted(points))], dtype=np.float64)
    if steps[1] == 0:  # a record at step 0 replaces the prepended point
        steps, values = steps[1:], values[1:]
    return steps, values


def aggregate(exp: Experiment, out: Path) -> dict[str, Any]:
    """Mean, std, min, max of every metric per panel and method on the common step grid."""
    grid = np.linspace(0, exp.steps, exp.points)
    result: dict[str, Any] = {"grid": grid.tolist(), "panels": {}}
    for panel in exp.panels:
        per_method: dict[str, Any] = {}
        for method in exp.methods:
            runs = sorted((Path(out) / panel.name / method).glob("task*-seed*"))
            entry: dict[str, Any] = {"runs": len(runs), "naming_ceiling": naming_ceiling_of(runs)}
            for metric in METRICS:
                curves = [read_curve(r / "metrics.jsonl", metric) for r in runs]
                curves = [np.interp(grid, s, v) for s, v in (c for c in curves if c is not None)]
                if not curves:
                    entry[metric] = None
                    continue
                stack = np.stack(curves)
                entry[metric] = {
                    "n": len(curves),
                    "mean": stack.mean(0).tolist(),
                    "std": stack.std(0).tolist(),
                    "min": stack.min(0).tolist(),
                    "max": stack.max(0).tolist(),
                }
            per_method[method] = entry
        result["panels"][panel.name] = per_method
    return result


def naming_ceiling_of(runs: Sequence[Path]) -> float | None:
    """Mean naming ceiling of the runs' tasks (``matching.naming_ceiling``, from each run's
    ``run.json``): the naming accuracy that perfect runs would score. None without runs."""
    from gstlo_cli.evaluate.rundir import RunDirError, read_json

    values = []
    for run in runs:
        try:
            tasks = read_json(Path(run) / "run.json", "run spec").get("tasks") or []
        except RunDirError:  # a cell that never started writes none
            continue
        if tasks:
            values.append(_tasks_naming_ceiling(tuple(tasks)))
    return sum(values) / len(values) if values else None


@functools.lru_cache(maxsize=256)
def _tasks_naming_ceiling(tasks: tuple[str, ...]) -> float:
    """``matching.naming_ceiling`` of these tasks, once: every method and seed of a panel
    shares its tasks, and the search takes up to seconds for a long conjunction."""
    from gstlo_cli.ground.matching import naming_ceiling
    from gstlo_cli.tl.fsm import compile_fsm

    return naming_ceiling([compile_fsm(t) for t in tasks])


def value_at(agg: dict[str, Any], stats: dict[str, Any], step: float, key: str) -> float:
    return float(np.interp(step, agg["grid"], stats[key]))


def write_csv(agg: dict[str, Any], path: Path) -> None:
    from gstlo_cli.evaluate.rundir import atomic_write_text

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["panel", "method", "metric", "env_steps", "mean", "std", "min", "max", "n"])
    for panel, methods in agg["panels"].items():
        for method, entry in methods.items():
            for metric in METRICS:
                stats = entry.get(metric)
                if stats is None:
                    continue
                for i, step in enumerate(agg["grid"]):
                    w.writerow(
                        [
                            panel,
                            method,
                            metric,
                            int(step),
                            *(f"{stats[k][i]:.4f}" for k in ("mean", "std", "min", "max")),
                            stats["n"],
                        ]
                    )
    atomic_write_text(path, buf.getvalue())


def markdown_table(agg: dict[str, Any], budgets: Sequence[int]) -> str:
    """Mean +- std of every metric at fixed step budgets, one row per panel and method."""
    head = ["panel", "method", "runs"] + [
        f"{METRIC_TITLES[m]} @ {_steps(b)}" for m in METRICS for b in budgets
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for panel, methods in agg["panels"].items():
        for method, entry in methods.items():
            cells = [panel, method, str(entry["runs"])]
            for m in METRICS:
                for b in budgets:
                    stats = entry.get(m)
                    if stats is None:
                        cells.append("-")
                    else:
                        mean = value_at(agg, stats, b, "mean")
                        std = value_at(agg, stats, b, "std")
                        cells.append(f"{mean:.2f} ± {std:.2f}")
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _steps(n: float) -> str:
    n = int(n)
    if n >= 1_000_000 and n % 100_000 == 0:
        return f"{n / 1e6:g}M"
    if n >= 1000 and n % 100 == 0:
        return f"{n / 1e3:g}k"
    return str(n)


def plot(agg: dict[str, Any], metric: str, path: Path) -> None:
    """One subplot per panel, one curve per method (mean, shaded +- std), x = env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gstlo_cli.evaluate.rundir import atomic_write_bytes

    panels = list(agg["panels"])
    fig, axes = plt.subplots(
        1, len(panels), figsize=(4.2 * len(panels), 3.4), dpi=110, squeeze=False
    )
    grid = np.asarray(agg["grid"])
    for ax, panel in zip(axes[0], panels, strict=True):
        for method, entry in agg["panels"][panel].items():
            stats = entry.get(metric)
            if stats is None:
                continue
            mean, std = np.asarray(stats["mean"]), np.asarray(stats["std"])
            (line,) = ax.plot(grid, mean, label=method, linewidth=1.6)
            ax.fill_between(
                grid,
                np.clip(mean - std, 0, 1),
                np.clip(mean + std, 0, 1),
                color=line.get_color(),
                alpha=0.2,
                linewidth=0,
            )
        ax.set_title(panel, fontsize=10)
        ax.set_xlabel("environment steps")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    axes[0][0].set_ylabel(METRIC_TITLES[metric])
    axes[0][-1].legend(loc="best", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def write_report(exp: Experiment, out: Path) -> dict[str, Any]:
    """Aggregate the runs under ``out`` and write results.csv, results.md, <metric>.png and
    results.json; returns the aggregate."""
    from gstlo_cli.evaluate.rundir import atomic_write_json, atomic_write_text

    out = Path(out)
    agg = aggregate(exp, out)
    write_csv(agg, out / "results.csv")
    table = markdown_table(agg, exp.table_budgets())
    atomic_write_text(out / "results.md", table)
    for metric in METRICS:
        if any(e.get(metric) for m in agg["panels"].values() for e in m.values()):
            plot(agg, metric, out / f"{metric}.png")
    summary = {
        "budgets": exp.table_budgets(),
        "table": {
            panel: {
                method: {
                    m: (
                        {
                            str(b): {
                                "mean": value_at(agg, e[m], b, "mean"),
                                "std": value_at(agg, e[m], b, "std"),
                            }
                            for b in exp.table_budgets()
                        }
                        if e.get(m)
                        else None
                    )
                    for m in METRICS
                }
                | {"runs": e["runs"], "naming_ceiling": e.get("naming_ceiling")}
                for method, e in methods.items()
            }
            for panel, methods in agg["panels"].items()
        },
    }
    atomic_write_json(out / "results.json", summary)
    return {"aggregate": agg, "summary": summary, "markdown": table}


def paired_comparison(
    out_a: Path,
    out_b: Path,
    metric: str = "accuracy",
    method: str = "gstlo",
    resamples: int = 10_000,
    seed: int = 0,
) -> dict[str, Any]:
    """Two grids of the same cells (two configs, say) compared cell by cell, per panel.

    A cell is a run directory ``<panel>/<method>/task<i>-seed<s>`` with a ``summary.json`` in
    both ``out_a`` and ``out_b``; its value is the summary's final ``metric``. Per panel:
    ``pairs``, the means of A and B, ``mean_difference`` (A - B), how many cells A was
    ``higher`` / ``equal`` / ``lower`` in, a 95 % percentile bootstrap interval of the mean
    difference (``resamples`` draws of the cells, seeded), the two-sided exact sign-test p-value
    over the cells that differ, every cell's pair, and the cells finished in one grid only
    (``unpaired``, left out of the numbers). Paired, so that the difficulty of each task and
    seed drops out of the difference. On the 9 x 9 protocol that removes less than one would
    hope, since a single run of a cell is noisy already: over the 18 pairs of
    ``borrow_positives`` (2026-12-16) the two arms' accuracies correlated at 0.61 and the
    differences had a standard deviation of 0.19, against 0.20 and 0.22 for the arms.
    """
    from gstlo_cli.evaluate.rundir import read_json

    def finished(root: Path) -> dict[str, float | None]:
        out = {}
        for path in sorted(Path(root).glob(f"*/{method}/task*-seed*/summary.json")):
            value = read_json(path, "run summary").get(metric)
            out[str(path.parent.relative_to(root))] = None if value is None else float(value)
        return out

    a, b = finished(out_a), finished(out_b)
    rng = np.random.default_rng(seed)
    panels: dict[str, Any] = {}
    for label in sorted(set(a) | set(b)):
        panel = label.split("/")[0]
        entry = panels.setdefault(panel, {"cells": {}, "unpaired": []})
        if label in a and label in b and a[label] is not None and b[label] is not None:
            entry["cells"][label] = [a[label], b[label]]
        else:
            entry["unpaired"].append(label)
    for entry in panels.values():
        pairs = np.array(list(entry["cells"].values()), dtype=np.float64).reshape(-1, 2)
        diff = pairs[:, 0] - pairs[:, 1]
        n = len(diff)
        entry["pairs"] = n
        if not n:
            continue
        draws = diff[rng.integers(0, n, size=(resamples, n))].mean(axis=1)
        higher, lower = int((diff > 0).sum()), int((diff < 0).sum())
        entry.update(
            a_mean=float(pairs[:, 0].mean()),
            b_mean=float(pairs[:, 1].mean()),
            mean_difference=float(diff.mean()),
            higher=higher,
            equal=n - higher - lower,
            lower=lower,
            bootstrap_95ci=[float(np.percentile(draws, 2.5)), float(np.percentile(draws, 97.5))],
            sign_test_p=sign_test(higher, lower),
        )
    return {"metric": metric, "method": method, "a": str(out_a), "b": str(out_b), "panels": panels}


def sign_test(higher: int, lower: int) -> float:
    """Two-sided exact sign-test p-value: the chance of a split at least this uneven between
    ``higher`` and ``lower`` when each differing cell goes either way with probability 1/2."""
    import math

    n = higher + lower
    if n == 0:
        return 1.0
    k = min(higher, lower)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def save_experiment(exp: Experiment, out: Path, results: list[dict[str, Any]]) -> None:
    """``experiment.json``: the experiment and the last status of every cell."""
    from gstlo_cli.evaluate.rundir import atomic_write_json, read_json

    path = Path(out) / STATUS_FILE
    status = {}
    if path.exists():
        try:
            status = read_json(path, "experiment status").get("cells", {})
        except ValueError:
            status = {}
    for r in results:
        status[r["cell"]] = {k: v for k, v in r.items() if k != "cell"}
    atomic_write_json(path, {"experiment": exp.to_json(), "cells": status})


#: Fields by which an experiment may grow in the folder of a smaller one.
GROWABLE = ("tasks", "seeds")


def grows(previous: Experiment, exp: Experiment) -> bool:
    """Whether ``exp`` is ``previous`` or the same grid with more tasks or seeds (``GROWABLE``).

    The random tasks and the seeds of a smaller grid are the first ones of a bigger one
    (``sample_tasks`` draws in order; seeds are ``range(seeds)``), so every finished cell of
    ``previous`` is a cell of ``exp``, and running ``exp`` in the same folder runs only the
    cells it adds. A smaller grid is not accepted: the report aggregates every run directory
    in the folder, so it would count cells outside the grid."""
    old, new = previous.to_json(), exp.to_json()
    if any(new[k] < old[k] for k in GROWABLE):
        return False

    def rest(fields: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in fields.items() if k not in GROWABLE}

    return rest(old) == rest(new)


def load_experiment(out: Path) -> Experiment | None:
    from gstlo_cli.evaluate.rundir import read_json

    path = Path(out) / STATUS_FILE
    if not path.exists():
        return None
    return Experiment.from_json(read_json(path, "experiment description")["experiment"])
