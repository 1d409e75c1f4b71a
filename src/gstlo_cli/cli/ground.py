"""``gstlo ground``: learn the labeling function of a map's symbols online (Algorithm 1).

Exit 0 when every symbol is grounded and named unambiguously, 1 when the budget ran out first
or the run was interrupted (the partial result is printed and saved), 2 for bad input.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from gstlo_cli.cli.app import app
from gstlo_cli.cli.common import EXIT_FAILED, EXIT_OK, console, err_console, fail, print_json

#: ``gstlo ground`` with no arguments: Letter World 7 x 7, 3 letters, examples/tasks/default.txt.
DEFAULT_ENV_OPTIONS = {"size": 7, "letters": 3}
DEFAULT_TASK_FILE = "default.txt"
DEFAULT_STEPS = 300_000


def _default_tasks():
    from importlib import resources

    from gstlo_cli.tl.tasks import parse_tasks

    path = resources.files("gstlo_cli").joinpath("examples", "tasks", DEFAULT_TASK_FILE)
    return parse_tasks(path.read_text("utf-8"), f"examples/tasks/{DEFAULT_TASK_FILE}")


def _env_options(**given: Any) -> dict[str, Any]:
    return {k: v for k, v in given.items() if v is not None}


@app.command("ground")
def ground_command(
    env: Annotated[str, typer.Option(help="Environment: letter, room or minihack.")] = "letter",
    task: Annotated[
        str | None,
        typer.Option(help="A task file (one formula per line) or a formula. Default: built in."),
    ] = None,
    method: Annotated[
        str,
        typer.Option(
            help="gstlo, baseline1, baseline2, gstlo-options, gstlo-random-explore or naive-ppo."
        ),
    ] = "gstlo",
    seed: Annotated[int, typer.Option(help="Seed of the learner and the episodes.")] = 0,
    steps: Annotated[
        int | None, typer.Option(help="Environment-step budget (every step counts).")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="Run directory (default: runs/<name>).")] = None,
    size: Annotated[int | None, typer.Option(help="Map size n (letter: n x n).")] = None,
    letters: Annotated[int | None, typer.Option(help="Number of letters on the map.")] = None,
    symbols: Annotated[
        str | None, typer.Option(help="The map's letters, e.g. 'abc' (instead of --letters).")
    ] = None,
    layout_seed: Annotated[int | None, typer.Option(help="Seed of the map layout.")] = None,
    obs: Annotated[str | None, typer.Option(help="Observation mode: grid or pixels.")] = None,
    noise: Annotated[float | None, typer.Option(help="Observation noise (pixel std).")] = None,
    cell_px: Annotated[
        int | None,
        typer.Option(
            "--cell-px",
            help="Pixels per map cell of the observation (letter/room with --obs pixels; "
            "minihack: 16, the paper's, or 8, 4, 2, 1, its tiles shrunk).",
        ),
    ] = None,
    max_steps: Annotated[int | None, typer.Option(help="Episode time limit.")] = None,
    envs: Annotated[int, typer.Option(help="Parallel episodes per task.")] = 16,
    threads: Annotated[
        int,
        typer.Option(
            help="Torch CPU threads (1 leaves the other cores to parallel runs; 2 ran the "
            "9 x 9 learner benchmark 14 % faster on an idle 2-core machine)."
        ),
    ] = 1,
    checkpoint_every: Annotated[
        int, typer.Option(help="Environment steps between checkpoints.")
    ] = 50_000,
    config: Annotated[
        Path | None,
        typer.Option(
            help="Learner hyperparameters: a TOML file of the keys to change, over the "
            "method's defaults (see config.toml of a run)."
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print only a JSON summary.")] = False,
    resume: Annotated[
        Path | None, typer.Option(help="Resume the run in this directory from its checkpoint.")
    ] = None,
) -> None:
    """Ground the symbols of the tasks on a map from image observations and success bits."""
    from gstlo_cli.envs.errors import EnvOptionError
    from gstlo_cli.evaluate.rundir import RunDirError
    from gstlo_cli.learn.config import ConfigError
    from gstlo_cli.tl import FormulaSyntaxError, symbols_of
    from gstlo_cli.tl.tasks import TaskFileError, read_task_argument

    if threads < 1:
        fail("--threads must be at least 1")
    import torch

    torch.set_num_threads(threads)
    if resume is not None:
        # A resumed run keeps the settings it was started with (so that it ends where the
        # uninterrupted run ends); only --steps may change its budget.
        given = {
            "--task": task,
            "--out": out,
            "--config": config,
            "--size": size,
            "--letters": letters,
            "--symbols": symbols,
            "--layout-seed": layout_seed,
            "--obs": obs,
            "--noise": noise,
            "--cell-px": cell_px,
            "--max-steps": max_steps,
        }
        named = [flag for flag, value in given.items() if value is not None]
        if named:
            fail(
                f"--resume continues {resume} with the settings it was started with; "
                f"{', '.join(named)} cannot be given with it (only --steps can)"
            )
    try:
        if resume is not None:
            from gstlo_cli.evaluate.grounding import resume_run

            session = resume_run(resume)
            if steps is not None:
                session.job.steps = steps
        else:
            from gstlo_cli.evaluate.grounding import GroundJob, start_run

            options = _env_options(
                size=size,
                letters=letters,
                symbols=symbols,
                layout_seed=layout_seed,
                obs=obs,
                noise=noise,
                cell_px=cell_px,
                max_steps=max_steps,
            )
            if task is None:
                tasks = _default_tasks()
                if env == "letter" and not options:
                    options = dict(DEFAULT_ENV_OPTIONS)
            else:
                tasks = read_task_argument(task)
            if steps is not None and steps < 1:
                fail("--steps must be at least 1")
            if envs < 1:
                fail("--envs must be at least 1")
            if checkpoint_every < 1:
                fail("--checkpoint-every must be at least 1")
            from gstlo_cli.evaluate.methods import check_method, config_from_file, default_config

            try:
                check_method(method)
            except ValueError as exc:
                fail(f"--method: {exc}")
            learner_config = config_from_file(method, config) if config else default_config(method)
            if hasattr(learner_config, "validate"):
                learner_config.validate()
            # Check the tasks against the map before any learning starts.
            from gstlo_cli.envs import make

            probe = make(env, **options)
            available = set(probe.unwrapped.symbols)
            probe.close()
            for t in tasks:
                missing = sorted(set(symbols_of(t.formula)) - available)
                if missing:
                    fail(
                        f"{t.where()}: task {t.formula} uses {', '.join(missing)}, which the "
                        f"{env} map does not have (it has {', '.join(sorted(available))})"
                    )
            job = GroundJob(
                env=env,
                env_options=options,
                tasks=[str(t.formula) for t in tasks],
                seed=seed,
                steps=steps if steps is not None else DEFAULT_STEPS,
                num_envs=envs,
                checkpoint_every=checkpoint_every,
                method=method,
            )
            root = (
                out
                if out is not None
                else Path("runs") / time.strftime(f"{env}-s{seed}-%Y%m%d-%H%M%S")
            )
            session = start_run(job, learner_config, root)
    except (FormulaSyntaxError, TaskFileError, EnvOptionError, ConfigError, RunDirError) as exc:
        fail(str(exc))
    except FileNotFoundError as exc:
        fail(f"{exc.filename}: no such file")

    try:
        summary, stopped = _run_with_progress(session, quiet=as_json)
    finally:
        session.close()
    grounds = hasattr(session.grounder, "rebuilt")  # GSTLO variants; the baselines do not
    if as_json:
        print_json(_json_summary(summary))
    elif grounds:
        _print_result(session, summary)
    else:
        _print_baseline_result(summary)
    if stopped:
        resume_command = f"gstlo ground --resume {session.paths.root}"
        err_console.print(f"interrupted: checkpoint written; resume with: {resume_command}")
        raise typer.Exit(EXIT_FAILED)
    if grounds:
        succeeded = bool(summary.get("unambiguous"))
    else:  # a baseline succeeds when it names every symbol correctly
        succeeded = summary.get("naming_accuracy") == 1.0
    raise typer.Exit(EXIT_OK if succeeded else EXIT_FAILED)


def _run_with_progress(session, quiet: bool):
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from gstlo_cli.evaluate.grounding import run_session

    interrupted = {"flag": False}

    def on_sigint(signum, frame):  # noqa: ARG001
        if interrupted["flag"]:
            raise KeyboardInterrupt
        interrupted["flag"] = True
        err_console.print("stopping: writing a checkpoint (Ctrl-C again to abort)", markup=False)

    previous = signal.signal(signal.SIGINT, on_sigint)
    progress = Progress(
        TextColumn("[bold]grounding"),
        BarColumn(),
        TextColumn("{task.completed:,.0f}/{task.total:,.0f} steps"),
        TimeElapsedColumn(),
        TextColumn("{task.fields[status]}"),
        console=err_console,
        disable=quiet,
        transient=False,
    )
    job = session.job
    try:
        with progress:
            bar = progress.add_task(
                "ground", total=job.steps, completed=session.grounder.env_steps, status=""
            )

            def on_progress(m: dict[str, Any]) -> None:
                frontier = m.get("frontier", [])
                status = (
                    f"episodes {m.get('episodes', 0):,}  success {m.get('success_rate', 0):.2f}  "
                    f"S_I {m.get('important_states', 0)}  working {m.get('working_node')}  "
                    f"frontier {sum(frontier) if isinstance(frontier, list) else frontier}"
                )
                progress.update(bar, completed=m.get("env_steps", 0), status=status)

            return run_session(session, on_progress, lambda: interrupted["flag"])
    finally:
        signal.signal(signal.SIGINT, previous)


def _json_summary(summary: dict[str, Any]) -> dict[str, Any]:
    keys = (
        "accuracy",
        "accuracy_rebuilt",
        "accuracy_at_step",
        "naming_accuracy",
        "naming_ceiling",
        "consistency",
        "env_steps",
        "episodes",
        "wall_seconds",
        "success_rate",
        "labeling",
        "candidates",
        "unambiguous",
        "rebuilt_complete",
        "matching_erased",
        "important_states",
        "proven_states",
        "agreement_states",
        "important_state_table",
        "tasks",
        "env",
        "budget_exhausted",
        "stopped",
        "run_dir",
    )
    return {k: summary.get(k) for k in keys}


def _print_result(session, summary: dict[str, Any]) -> None:
    from rich.columns import Columns
    from rich.table import Table
    from rich.tree import Tree

    from gstlo_cli.ground.matching import node_correspondence

    g = session.grounder
    best = {int(k): v for k, v in summary.get("best_labeling", {}).items()}
    erased = int(summary.get("matching_erased") or 0)
    unnamed = "none" if erased and best else "?"
    for k, (task, rebuilt) in enumerate(zip(session.job.tasks, g.rebuilt, strict=True)):
        fsm = g.task_fsms[k]
        corr = node_correspondence(rebuilt.graph, fsm, best)
        tree = Tree(f"rebuilt FSM of task {k + 1}")
        nodes = {"v0": tree.add("v0")}
        import networkx as nx

        for node in nx.topological_sort(rebuilt.graph):
            if node in ("v0", "vT"):
                continue
            parent = next(iter(rebuilt.graph.predecessors(node)))
            state = rebuilt.graph.nodes[node]["state"]
            flags = []
            if rebuilt.graph.has_edge(node, "vT"):
                flags.append("-> vT")
            if node in rebuilt.frontier:
                flags.append("frontier")
            label = (
                f"{node}: state {state} = {best.get(state, unnamed)}  ~ task "
                f"{','.join(corr.get(node, [])) or '-'} {' '.join(flags)}"
            )
            nodes[node] = nodes.get(parent, tree).add(label)
        table = Table(title=f"task FSM: {task}", box=None)
        table.add_column("node")
        table.add_column("symbol")
        table.add_column("next")
        for node, data in fsm.nodes(data=True):
            table.add_row(node, data.get("symbol", ""), ", ".join(fsm.successors(node)))
        console.print(Columns([tree, table], padding=(0, 4)))
    labels = Table(title="labeling", show_lines=False)
    for col in ("symbol", "important state", "where (evaluator)", "candidates", "correct"):
        labels.add_column(col)
    # proven states (learn.proven) are marked with their rule: "3 (end)"
    kinds = {r["index"]: r.get("kind", "S_I") for r in summary.get("important_state_table", [])}

    def state(i: int) -> str:
        return str(i) if kinds.get(i, "S_I") == "S_I" else f"{i} ({kinds[i]})"

    for symbol, row in summary.get("labeling", {}).items():
        correct = row.get("correct")
        labels.add_row(
            symbol,
            "-" if row.get("state") is None else state(row["state"]),
            row.get("where") or "-",
            ", ".join(map(state, row.get("candidates", []))) or "none",
            "yes" if correct else ("no" if correct is False else "?"),
        )
    console.print(labels)
    consistency = summary.get("consistency")
    ends = summary.get("proven_states") or 0
    console.print(
        f"accuracy {summary['accuracy']:.2f}"
        + (
            f" (rebuilt FSMs {summary['accuracy_rebuilt']:.2f}, with {ends} proven states"
            + (
                f", {summary['agreement_states']} of them by agreement"
                if summary.get("agreement_states")
                else ""
            )
            + ")"
            if ends
            else ""
        )
        + f"  naming accuracy {summary['naming_accuracy']:.2f}"
        + (
            f" (at most {summary['naming_ceiling']:.2f} for these tasks)"
            if summary.get("naming_ceiling") is not None and summary["naming_ceiling"] < 1
            else ""
        )
        + "  "
        f"consistency {'-' if consistency is None else f'{consistency:.2f}'}  "
        f"env steps {summary['env_steps']:,}  wall {summary['wall_seconds']:.0f} s  "
        f"run {summary['run_dir']}"
    )
    at_step = summary.get("accuracy_at_step")
    if at_step is not None and at_step != summary["accuracy"]:
        console.print(
            f"accuracy {at_step:.2f} with each important state judged by the labels of the step "
            "it was taken from alone (the accuracy above also counts every stored step that "
            "shows the same image)"
        )
    if erased:
        console.print(
            f"no labeling fits every important state: each fitting one reads {erased} of them "
            "as no symbol"
        )
    if not summary.get("unambiguous"):
        console.print(
            "not every symbol is grounded and named unambiguously"
            + (" (budget exhausted)" if summary.get("budget_exhausted") else "")
        )


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _print_baseline_result(summary: dict[str, Any]) -> None:
    from rich.table import Table

    labeling = summary.get("labeling") or {}
    if labeling:
        table = Table(title="labeling (read from the classifier)")
        columns = sorted({k for row in labeling.values() for k in row})
        table.add_column("symbol")
        for col in columns:
            table.add_column(col)
        for symbol, row in labeling.items():
            table.add_row(symbol, *(str(row.get(c, "-")) for c in columns))
        console.print(table)
    console.print(
        f"accuracy {_fmt(summary.get('accuracy'))}  "
        f"naming accuracy {_fmt(summary.get('naming_accuracy'))}  "
        f"success rate {_fmt(summary.get('success_rate'))}  "
        f"env steps {summary.get('env_steps', 0):,}  run {summary.get('run_dir')}"
    )
