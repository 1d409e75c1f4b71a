"""``gstlo experiment``: the grid of methods x random tasks x seeds behind the paper's figures.

Runs every cell (a local process pool by default, a Ray cluster with ``--ray``), skipping
finished runs and resuming cut-off ones (more ``--tasks`` or ``--seeds`` with the same other
options in the same ``--out`` add cells to an experiment), then aggregates into
``results.csv``, ``results.md``, ``results.json`` and one PNG per metric under ``--out`` (see
``evaluate.experiment``).
Exit 0 when every run finished, 1 when some failed (the others are still aggregated), 2 for bad
input.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gstlo_cli.cli.app import app
from gstlo_cli.cli.common import EXIT_FAILED, EXIT_OK, console, err_console, fail, print_json

EXIT_INTERRUPTED = 130  # the shell's code for a run stopped by a signal (128 + SIGINT)


@app.command("experiment")
def experiment_command(
    out: Annotated[Path, typer.Option(help="Output folder (runs, tables, plots).")],
    env: Annotated[
        str | None,
        typer.Option(
            help="Environment: letter, room or minihack (with a preset: keep its "
            "panels of this environment only)."
        ),
    ] = None,
    methods: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated methods: gstlo, baseline1, baseline2, gstlo-options, "
            "gstlo-random-explore, naive-ppo."
        ),
    ] = None,
    tasks: Annotated[int | None, typer.Option(help="Random tasks per environment.")] = None,
    seeds: Annotated[int | None, typer.Option(help="Seeds per task and method.")] = None,
    steps: Annotated[int | None, typer.Option(help="Environment-step budget per run.")] = None,
    subgoals: Annotated[
        int | None, typer.Option(help="Symbol occurrences per task (default: all map symbols).")
    ] = None,
    size: Annotated[int | None, typer.Option(help="Map size (without a preset).")] = None,
    letters: Annotated[int | None, typer.Option(help="Letters on the map (no preset).")] = None,
    layout_seed: Annotated[
        int | None,
        typer.Option(help="Seed of the map layout (no preset; default: the environment's, 0)."),
    ] = None,
    cell_px: Annotated[
        int | None,
        typer.Option(
            "--cell-px",
            help="Pixels per map cell of the observation (no preset; minihack: 16, the "
            "paper's, or 8, 4, 2, 1).",
        ),
    ] = None,
    envs: Annotated[int | None, typer.Option(help="Parallel episodes per run.")] = None,
    task_seed: Annotated[int, typer.Option(help="Seed of the random tasks.")] = 0,
    workers: Annotated[
        int | None,
        typer.Option(help="Runs at a time, one core each (default 1; with --quick: 2)."),
    ] = None,
    ray: Annotated[
        str | None,
        typer.Option("--ray", help="Ray cluster address ('local' starts a local Ray instance)."),
    ] = None,
    preset: Annotated[
        str | None,
        typer.Option(
            help="A paper figure: accuracy (Fig. 7), success (Fig. 8), generalisation "
            "(Fig. 9), ff-ablation (Fig. 11), explore-ablation (Fig. 12)."
        ),
    ] = None,
    quick: Annotated[
        bool,
        typer.Option(help="Small maps, 2 tasks x 2 seeds, 100k steps (about 20 min on 2 cores)."),
    ] = False,
    aggregate_only: Annotated[
        bool, typer.Option(help="Only aggregate the runs already under --out.")
    ] = False,
    generalisation: Annotated[
        str | None,
        typer.Option(
            help="Fig. 9: after the runs, zero-shot success of each finished GSTLO-variant run "
            "on 10 unseen tasks per number of subgoals, e.g. '2,3,4'."
        ),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(
            help="Learner hyperparameters for the GSTLO variants (gstlo, baseline1, "
            "gstlo-options, gstlo-random-explore): a TOML file of the keys to change, as "
            "gstlo ground --config takes; baseline2 and naive-ppo keep their defaults."
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print only a JSON summary.")] = False,
) -> None:
    """Run methods x random tasks x seeds and aggregate accuracy and success curves."""
    from gstlo_cli.envs.errors import EnvOptionError
    from gstlo_cli.evaluate import experiment as ex

    try:
        exp = _build(
            env,
            methods,
            tasks,
            seeds,
            steps,
            subgoals,
            size,
            letters,
            envs,
            task_seed,
            preset,
            quick,
            layout_seed,
            cell_px,
        )
        if config is not None:
            exp.overrides = ex.config_overrides(exp.methods, config, exp.overrides)
        cells = ex.plan(exp, out)
    except (ValueError, EnvOptionError) as exc:
        fail(str(exc))
    if workers is None:
        workers = 2 if quick else 1
    if workers < 1:
        fail("--workers must be at least 1")
    previous = ex.load_experiment(out)
    if previous is not None and not ex.grows(previous, exp):
        fail(
            f"{out} holds another experiment (see {out / ex.STATUS_FILE}); use a new --out, or "
            "the same options (more --tasks or --seeds add cells to it)"
        )
    results: list[dict] = []
    if not aggregate_only:
        out.mkdir(parents=True, exist_ok=True)
        ex.save_experiment(exp, out, [])
        results = _run(ex, exp, cells, workers, ray, out, quiet=as_json)
    report = ex.write_report(exp, out)
    failed = [r for r in results if r["status"] == "failed"]
    general = None
    if preset == "generalisation" and not generalisation:
        generalisation = "2,3,4,5"
    if generalisation:
        from gstlo_cli.evaluate.generalisation import generalisation as zero_shot
        from gstlo_cli.evaluate.generalisation import markdown

        try:
            counts = [int(k) for k in generalisation.split(",") if k.strip()]
        except ValueError:
            fail(f"--generalisation: {generalisation!r} is not a list of numbers such as '2,3,4'")
        if not counts or min(counts) < 1:
            fail("--generalisation: give subgoal counts of at least 1, e.g. '2,3,4'")
        general = zero_shot(out, counts)
    if as_json:
        data = {"out": str(out), "runs": results, "results": report["summary"]}
        if general is not None:
            data["generalisation"] = general["table"]
        print_json(data)
    else:
        if general is not None:
            console.print(markdown(general["table"]), markup=False, soft_wrap=True)
        console.print(report["markdown"], markup=False, soft_wrap=True)
        console.print(
            f"tables and plots in {out}: results.csv, results.md, results.json, "
            + ", ".join(f"{m}.png" for m in ex.METRICS),
            markup=False,
        )
    for r in failed:
        err_console.print(f"failed: {r['cell']}: {r.get('error')}", markup=False)
    raise typer.Exit(EXIT_FAILED if failed else EXIT_OK)


def _build(
    env,
    methods,
    tasks,
    seeds,
    steps,
    subgoals,
    size,
    letters,
    envs,
    task_seed,
    preset,
    quick,
    layout_seed=None,
    cell_px=None,
):
    from gstlo_cli.evaluate import experiment as ex
    from gstlo_cli.evaluate.methods import check_method

    if preset is not None and preset not in ex.PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(ex.PRESETS)}")
    base = ex.PRESETS.get(preset, {})
    method_list = (
        [m.strip() for m in methods.split(",") if m.strip()]
        if methods
        else list(base.get("methods", ["gstlo", "baseline1", "baseline2"]))
    )
    if not method_list:
        raise ValueError("--methods names no method")
    for m in method_list:
        check_method(m)
    if layout_seed is not None and (quick or preset is not None):
        raise ValueError(
            "--layout-seed sets the map of a panel given by --env; a preset or "
            "--quick keeps its own maps"
        )
    if cell_px is not None and (quick or preset is not None):
        raise ValueError(
            "--cell-px sets the observation of a panel given by --env; a preset or "
            "--quick keeps its own"
        )
    if quick:
        names = [env] if env else sorted({p.env for p in base.get("panels", [])}) or ["letter"]
        if any(n not in ex.QUICK["panels"] for n in names):
            raise ValueError(f"--quick knows letter, room and minihack, not {names}")
        panels = [ex.QUICK["panels"][n] for n in names]
    elif preset is not None:
        panels = [p for p in base["panels"] if env is None or p.env == env]
        if not panels:
            raise ValueError(f"preset {preset} has no panel on {env}")
    else:
        name = env or "letter"
        given = (
            ("size", size),
            ("letters", letters),
            ("layout_seed", layout_seed),
            ("cell_px", cell_px),
        )
        options = {k: v for k, v in given if v is not None}
        label = name + "".join(f"-{k}{v}" for k, v in options.items())
        panels = [ex.Panel(label, name, options)]
    for p in panels:
        ex.map_symbols(p)  # bad environment options fail here, before any run starts
    q = ex.QUICK if quick else {}
    exp = ex.Experiment(
        panels=panels,
        methods=method_list,
        tasks=tasks if tasks is not None else q.get("tasks", 6),
        seeds=seeds if seeds is not None else q.get("seeds", 5),
        steps=steps if steps is not None else q.get("steps", 1_000_000),
        subgoals=subgoals,
        task_seed=task_seed,
        num_envs=envs if envs is not None else q.get("num_envs", 16),
        checkpoint_every=q.get("checkpoint_every", 50_000),
        overrides=ex.quick_overrides(method_list) if quick else {},
    )
    for name, value in (("tasks", exp.tasks), ("seeds", exp.seeds), ("steps", exp.steps)):
        if value < 1:
            raise ValueError(f"--{name} must be at least 1")
    if exp.num_envs < 1:
        raise ValueError("--envs must be at least 1")
    return exp


def _run(ex, exp, cells, workers, ray, out, quiet):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    progress = Progress(
        TextColumn("[bold]experiment"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[status]}"),
        console=err_console,
        disable=quiet,
    )
    with progress:
        bar = progress.add_task("runs", total=len(cells), status="")

        def on_result(result, counts):
            progress.update(
                bar,
                completed=counts["done"] + counts["failed"],
                status=f"done {counts['done']}  running {counts['running']}  "
                f"failed {counts['failed']}",
            )
            if result["status"] == "failed":
                progress.console.print(
                    f"failed: {result['cell']}: {result.get('error')}", markup=False
                )
            if result["status"] != "started":
                ex.save_experiment(exp, out, [result])

        try:
            return ex.run_grid(cells, workers=workers, ray_address=ray, on_result=on_result)
        except RuntimeError as exc:
            fail(str(exc))
        except KeyboardInterrupt:
            err_console.print(
                "interrupted: finished runs are kept; the same command resumes the others "
                "from their last checkpoints",
                markup=False,
            )
            raise typer.Exit(EXIT_INTERRUPTED) from None
