"""Transfer: ground new tasks on the same map, reusing a grounded run (issue 6).

A transfer run starts from a grounded run's representation ``f_theta``, important states
``S_I``, FF heads and exploration policy. For each new task the rebuilt FSM is unfolded at once
as far as only grounded symbols can come next (``learn.rebuild.rebuilt_from_known``); the nodes
after which an ungrounded symbol may come form the frontier, so exploration discovers only what
is not grounded yet. Grounded symbols keep their important states; at the end the matching of
the new tasks is compared with the old labeling and any symbol the new evidence names
differently is reported (``contradictions``), as is the trajectory agreement (``consistency``).

The same tasks are also grounded from scratch with the same seed and budget (``compare``), so
the steps saved are measured side by side, not estimated.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from gstlo_cli.evaluate.grounding import (
    GroundJob,
    Session,
    checkpoint_heads,
    load_run_spec,
    run_session,
    start_run,
)
from gstlo_cli.evaluate.rundir import load_checkpoint, read_json


class TransferError(ValueError):
    """A transfer that cannot be done as asked (the message says why)."""


def grounded_symbols(root: Path) -> dict[str, int]:
    """symbol -> important-state index of a finished run, named unambiguously (proven states,
    which have no FF head, are left out: the new run grounds them afresh)."""
    data = read_json(Path(root) / "labeling.json", "labeling")
    rows = data.get("symbols", {})
    return {
        s: int(r["state"])
        for s, r in rows.items()
        if r.get("state") is not None and r.get("kind", "S_I") == "S_I"
    }


def prepare_transfer(
    old_root: Path,
    tasks: list[str],
    steps: int,
    out: Path,
    seed: int | None = None,
) -> tuple[Session, dict[str, int]]:
    """A new run directory whose learner starts from ``old_root``'s grounded state."""
    from gstlo_cli.envs import make
    from gstlo_cli.learn.rebuild import rebuilt_from_known
    from gstlo_cli.tl import compile_fsm, symbols_of

    old_root = Path(old_root)
    old_job, config = load_run_spec(old_root)
    checkpoint = load_checkpoint(old_root / "checkpoint.pt")
    known = grounded_symbols(old_root)

    probe = make(old_job.env, **old_job.env_options)
    available = set(probe.unwrapped.symbols)
    n_actions = int(probe.action_space.n)
    probe.close()
    missing = sorted(set().union(*(symbols_of(t) for t in tasks)) - available)
    if missing:
        raise TransferError(
            f"the new tasks use {', '.join(missing)}, which the map of {old_root} does not have "
            f"(it has {', '.join(sorted(available))})"
        )

    old_state = checkpoint["grounder"]
    heads = checkpoint_heads(checkpoint, n_actions)
    if heads is None:
        raise TransferError(f"{old_root}: its checkpoint holds no FF heads to transfer")
    needed = len(set().union(*(symbols_of(t) for t in tasks)) | set(known))
    if needed > heads:
        raise TransferError(
            f"{old_root} has FF heads for {heads} important states; the grounded and the new "
            f"tasks' symbols need {needed}"
        )
    config = copy.deepcopy(config)
    config.max_important_states = heads
    job = GroundJob(
        env=old_job.env,
        env_options=dict(old_job.env_options),
        tasks=list(tasks),
        seed=old_job.seed if seed is None else seed,
        steps=steps,
        num_envs=old_job.num_envs,
        checkpoint_every=old_job.checkpoint_every,
        method="gstlo",
    )
    session = start_run(job, config, out)
    g = session.grounder
    state = g.state_dict()
    meta = state["meta"]
    # Shared parts come from the grounded run; per-task parts start fresh.
    state["representation"] = old_state["representation"]
    state["ff"] = old_state["ff"]
    state["si_obs"] = old_state["si_obs"]
    old_si = old_state["meta"]["important_states"]
    meta["important_states"] = [
        {**s, "episode_id": -(i + 1), "task": -1, "node": "transferred", "env_steps": 0}
        for i, s in enumerate(old_si)
    ]
    if old_state["explorers"] and state["explorers"]:
        state["explorers"] = [copy.deepcopy(old_state["explorers"][0]) for _ in tasks]
    rng = np.random.default_rng(job.seed)
    meta["rebuilt"] = [
        rebuilt_from_known(
            compile_fsm(t), {s: i for s, i in known.items()}, config.rounds_without_discovery, rng
        ).to_json()
        for t in tasks
    ]
    meta["log"] = [{"event": "transferred", "from": str(old_root), "known": dict(known)}]
    g.load_state_dict(state)

    # The evaluator's truth about the transferred states, under episode ids no new episode has.
    old_record = checkpoint["recorder"]
    log = old_record["log"].numpy()
    rows = []
    important = {}
    for key, (episode, t) in old_record["important"].items():
        hit = log[(log[:, 0] == episode) & (log[:, 1] == t)]
        if len(hit):
            row = hit[0].copy()
            row[0] = -(int(key) + 1)
            rows.append(row)
            important[key] = [int(row[0]), int(t)]
    import torch

    session.recorder.load_state_dict(
        {
            "symbols": old_record["symbols"],
            "log": torch.from_numpy(np.array(rows, dtype=np.int64).reshape(-1, 5)),
            "important": important,
        }
    )
    session.save_checkpoint()
    return session, known


def contradictions(known: dict[str, int], summary: dict[str, Any]) -> list[str]:
    """Grounded symbols whose important state the new tasks' matching names differently."""
    out = []
    for symbol, state in sorted(known.items()):
        row = summary.get("labeling", {}).get(symbol)
        if row is None:
            continue
        if row.get("state") is not None and row["state"] != state:
            out.append(
                f"{symbol}: grounded as important state {state}, but the new tasks name state "
                f"{row['state']}"
            )
        elif row.get("state") is None and state not in row.get("candidates", []):
            out.append(
                f"{symbol}: grounded as important state {state}, which no labeling that fits "
                "the new tasks gives it"
            )
    return out


def run_transfer(
    old_root: Path,
    tasks: list[str],
    steps: int,
    out: Path,
    compare: bool = True,
    seed: int | None = None,
    on_progress: Callable[[str, dict[str, Any]], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """Transfer, then (``compare``) ground the same tasks from scratch; both summaries."""
    session, known = prepare_transfer(old_root, tasks, steps, out, seed)
    try:
        summary, stopped = run_session(
            session, (lambda m: on_progress("transfer", m)) if on_progress else None, should_stop
        )
    finally:
        session.close()
    result: dict[str, Any] = {
        "from_run": str(old_root),
        "known": known,
        "transfer": summary,
        "contradictions": contradictions(known, summary),
        "stopped": stopped,
    }
    if compare and not stopped:
        _, config = load_run_spec(Path(old_root))
        scratch_job = GroundJob(**{**session.job.__dict__})
        scratch = start_run(scratch_job, config, Path(out) / "from-scratch")
        try:
            scratch_summary, stopped = run_session(
                scratch,
                (lambda m: on_progress("from scratch", m)) if on_progress else None,
                should_stop,
            )
        finally:
            scratch.close()
        result["from_scratch"] = scratch_summary
        result["stopped"] = stopped
        done_t = summary["env_steps"] if summary.get("unambiguous") else None
        done_s = scratch_summary["env_steps"] if scratch_summary.get("unambiguous") else None
        result["steps_ratio"] = done_t / done_s if done_t is not None and done_s else None
    return result
