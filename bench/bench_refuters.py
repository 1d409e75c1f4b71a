"""Which walks of a grounding run could tell each symbol's cell from the others? (evaluator only)

One Room grounding run (the protocol's command: ``gstlo ground --env room --size 11 --letters 5
--task T --seed S --steps N``, ``metrics_every = 40000``) whose evaluator also keeps the cell
sequence of every walk. After the run, for each symbol ``s`` and each floor, key or lock cell
``X``, a walk *refutes* ``X`` when its outcome changes with ``s``'s letter moved to ``X`` (every
other letter in place), by the task's own monitor: a success that no longer completes exactly
at its last step, or a failure that completes. For each ``(s, X)`` it counts the refuting walks
of the whole run, those still stored at the end (``B_P``, ``B_N``, the reserve) and those the
final agreement search reads. A tie that no walk refutes is the evidence's (exploration); one
that stored walks refute is the search's sample's (docs/benchmarks.md, "Ties settled on
everything stored"). It reads the true map: an evaluator's question, never the learner's.

Run: python bench/bench_refuters.py --task "b&a|(d;e;c)" --seed 1 --out /tmp/r1   (prints JSON;
about 25 min and 2.5 min of analysis on the 2-core machine)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _machine import machine_info  # noqa: E402


def recording_recorder(walks: list):
    """A ``TruthRecorder`` that also appends ``(episode_id, cells [T, 2], env steps)`` to
    ``walks`` for every episode that ends."""
    from gstlo_cli.evaluate.observer import TruthRecorder

    class Recording(TruthRecorder):
        def __init__(self, symbols):
            super().__init__(symbols)
            self._live: dict[int, list] = {}
            self._steps = 0

        def on_reset(self, task, episode_ids, infos):
            super().on_reset(task, episode_ids, infos)
            for e, p in zip(episode_ids, np.asarray(infos["agent_pos"]), strict=True):
                self._live[int(e)] = [tuple(p)]

        def on_step(self, task, episode_ids, steps, ended, new_episode_ids, infos):
            super().on_step(task, episode_ids, steps, ended, new_episode_ids, infos)
            self._steps += len(episode_ids)
            pos = np.asarray(infos["agent_pos"])
            ended = np.asarray(ended, dtype=bool)
            last = np.asarray(infos["final_info"]["agent_pos"]) if ended.any() else None
            for i, e in enumerate(map(int, episode_ids)):
                if ended[i]:
                    cells = self._live.pop(e, None)
                    if cells is not None:
                        cells.append(tuple(last[i]))
                        walks.append((e, np.array(cells, dtype=np.int16), self._steps))
                    self._live[int(new_episode_ids[i])] = [tuple(pos[i])]
                else:
                    self._live.setdefault(e, []).append(tuple(pos[i]))

    return Recording


def refuting(walk: np.ndarray, fsm, symbols, true_cell, alts) -> tuple[bool, np.ndarray]:
    """The walk's true outcome, and which of ``alts`` ((symbol, cell) moves) it refutes."""
    from gstlo_cli.tl.monitor import BatchMonitor

    T = len(walk)
    true = np.stack([(walk == true_cell[s]).all(1) for s in symbols], axis=1)
    labels = np.repeat(true[None], len(alts) + 1, axis=0)
    for i, (s, cell) in enumerate(alts, start=1):
        labels[i, :, symbols.index(s)] = (walk == np.array(cell)).all(1)
    monitor = BatchMonitor(fsm, len(alts) + 1, symbols)
    monitor.reset(labels[:, 0])
    done = np.full(len(alts) + 1, -1)
    for t in range(1, T):
        now = monitor.step(labels[:, t])
        done[now & (done < 0)] = t
    success = bool(done[0] == T - 1)
    return success, (done[1:] != T - 1) if success else (done[1:] >= 0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=2_000_000)
    parser.add_argument("--out", type=Path, required=True, help="a new run directory")
    args = parser.parse_args()

    import torch

    import gstlo_cli.evaluate.observer as observer
    from gstlo_cli.envs.render import FLOOR, KEY, LETTER, LOCK
    from gstlo_cli.evaluate.grounding import GroundJob, run_session, start_run
    from gstlo_cli.learn.agreement import trajectories_read
    from gstlo_cli.learn.config import LearnerConfig
    from gstlo_cli.tl import compile_fsm

    torch.set_num_threads(1)
    walks: list = []
    observer.TruthRecorder = recording_recorder(walks)  # Session imports it when it starts
    job = GroundJob(
        env="room", env_options={"size": 11, "letters": 5}, tasks=[args.task], seed=args.seed
    )
    job.steps = args.steps
    config = LearnerConfig(metrics_every=40_000)
    session = start_run(job, config, args.out)
    started = time.perf_counter()
    summary, _ = run_session(session)
    learn_s = time.perf_counter() - started

    g = session.grounder
    m = session.evaluator_env.unwrapped.map
    symbols = list(m.symbols)
    true_cell = {
        s: np.argwhere((m.kind == LETTER) & (m.item == j))[0] for j, s in enumerate(symbols)
    }
    cells = [tuple(map(int, rc)) for rc in np.argwhere(np.isin(m.kind, [FLOOR, KEY, LOCK]))]
    alts = [(s, cell) for s in symbols for cell in cells]
    stored = {tr.episode_id: tr for tr in (*g.positive, *g.negative, *g.reserve)}
    cfg = g.config
    picked = trajectories_read(
        stored.values(), 1, cfg.agreement_trajectories, cfg.agreement_by_ending
    )
    read = {t.episode_id for t in picked}
    fsm = compile_fsm(args.task)
    counts = np.zeros((len(alts), 6), dtype=np.int64)  # succ, fail, stored s/f, read s/f
    first = np.zeros(len(alts), dtype=np.int64)
    started = time.perf_counter()
    successes = 0
    for episode, walk, at in walks:
        success, refutes = refuting(walk, fsm, symbols, true_cell, alts)
        successes += success
        col = 0 if success else 1
        hit = np.flatnonzero(refutes)
        counts[hit, col] += 1
        if episode in stored:
            counts[hit, 2 + col] += 1
        if episode in read:
            counts[hit, 4 + col] += 1
        first[hit[first[hit] == 0]] = at
    analysis_s = time.perf_counter() - started

    def row(i: int) -> dict:
        c = counts[i]
        return {
            "refuting_walks": {"successes": int(c[0]), "failures": int(c[1])},
            "stored": {"successes": int(c[2]), "failures": int(c[3])},
            "read": {"successes": int(c[4]), "failures": int(c[5])},
            "first_at_step": int(first[i]),
        }

    open_ = [i for i in range(len(alts)) if counts[i, 4:].sum() == 0]
    ties = {s: {str(alts[i][1]): row(i) for i in open_ if alts[i][0] == s} for s in symbols}
    print(json.dumps({
        "task": args.task, "seed": args.seed, "env_steps": summary["env_steps"],
        "accuracy": summary["accuracy"],
        "true_cells": {s: [int(v) for v in c] for s, c in true_cell.items()},
        "walks": len(walks), "successes": successes, "stored": len(stored), "read": len(read),
        "ties_on_the_walks_read": ties, "learn_s": round(learn_s, 1),
        "analysis_s": round(analysis_s, 1), "run_dir": str(args.out), "machine": machine_info(),
    }, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
