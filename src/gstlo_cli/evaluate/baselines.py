"""Run sessions of the baselines that are not GSTLO learners: Baseline-2 and the naive PPO agent.

``BaselineSession(job, config, root)`` has the public surface of ``evaluate.grounding.Session``
(``job``, ``paths``, ``grounder``, ``evaluate(full)``, ``write_outputs(summary)``,
``save_checkpoint()``, ``load_checkpoint()``, ``close()``), so ``run_session`` drives it
unchanged and every method writes the same metrics (``env_steps``, ``accuracy``,
``naming_accuracy``, ``success_rate``) to its run directory with the same step accounting.

**Judging a classifier's labeling so that it compares with GSTLO's accuracies** (paper Section
V-B, DESIGN.md 7). The evaluator takes one observation of every reachable agent state
(``evaluator_env.unwrapped.enumerate_states()``) with its true label set, and lets the learner
label each (``predict``: a symbol or none). For every symbol ``x`` the states labelled ``x`` form
the classifier's *cluster* ``P_x``; the cluster *is* symbol ``h`` when a strict majority of its
states truly hold ``h``. The cluster plays the part of GSTLO's important state: GSTLO's
grounding accuracy counts the symbols some discovered important state truly is, whatever name
the matching gives it; its naming accuracy counts the symbols named correctly. Here:

- ``accuracy`` = fraction of the task symbols ``h`` such that some cluster (of any name) is
  ``h``: the classifier found ``h``'s states as one class of its own;
- ``naming_accuracy`` = fraction of the task symbols ``x`` whose own cluster ``P_x`` is ``x``.

A classifier that labels everything ``a`` (a cluster of mostly non-``a`` states) scores nothing;
one that labels only some of ``a``'s states (Room: a cell seen with different keys held) still
grounds ``a``, as GSTLO's single important state does. The full summary adds, per symbol, the
cluster's size, how many of its states are right, and the symbol's recall.

The naive PPO agent grounds nothing: its ``accuracy`` and ``naming_accuracy`` are None.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from gstlo_cli.evaluate.grounding import RUN_FORMAT, GroundJob, Paths, plot_accuracy
from gstlo_cli.evaluate.rundir import (
    RunDirError,
    atomic_torch_save,
    atomic_write_json,
    load_checkpoint,
)

BASELINE_METHODS = ("baseline2", "naive-ppo")
LABELING_FORMAT = "gstlo-classifier-labeling/1"


def judge_labeling(
    symbols: tuple[str, ...], predicted: list[str | None], truth: list[frozenset[str]]
) -> dict[str, Any]:
    """Accuracy, naming accuracy and a per-symbol table of a state labeling (module docstring).

    ``predicted[i]`` is the learner's symbol (or None) for state ``i``, ``truth[i]`` its true
    label set; ``symbols`` are the task symbols the accuracies are over.
    """
    pred = np.array([p if p is not None else "" for p in predicted], dtype=object)
    holds = {h: np.array([h in t for t in truth], dtype=bool) for h in symbols}
    found: set[str] = set()
    table: dict[str, dict[str, Any]] = {}
    for x in symbols:
        cluster = pred == x
        size = int(cluster.sum())
        counts = {h: int((cluster & holds[h]).sum()) for h in symbols}
        best = max(symbols, key=lambda h: counts[h]) if symbols else None
        is_symbol = best if best is not None and size and 2 * counts[best] > size else None
        if is_symbol is not None:
            found.add(is_symbol)
        true_states = int(holds[x].sum())
        table[x] = {
            "cluster_size": size,
            "cluster_is": is_symbol,
            "correct_states": counts.get(x, 0),
            "true_states": true_states,
            "recall": counts.get(x, 0) / true_states if true_states else None,
            "correct": is_symbol == x,
        }
    n = len(symbols)
    return {
        "accuracy": len(found & set(symbols)) / n if n else 0.0,
        "naming_accuracy": sum(row["correct"] for row in table.values()) / n if n else 0.0,
        "table": table,
    }


class BaselineSession:
    """A Baseline-2 or naive-PPO run in progress (same surface as ``grounding.Session``)."""

    def __init__(self, job: GroundJob, config: Any, root: Path) -> None:
        from gstlo_cli.envs import make, make_vector

        if job.method not in BASELINE_METHODS:
            raise ValueError(
                f"BaselineSession: method {job.method!r} is not one of "
                f"{', '.join(BASELINE_METHODS)}"
            )
        self.job = job
        self.config = config
        self.paths = Paths(root)
        self.vec_envs = [
            make_vector(job.env, job.num_envs, task, **job.env_options) for task in job.tasks
        ]
        self.evaluator_env = make(job.env, **job.env_options)
        self.symbols = tuple(self.evaluator_env.unwrapped.symbols)
        if job.method == "baseline2":
            from gstlo_cli.learn.baseline2 import Baseline2

            self.grounder = Baseline2(self.vec_envs, job.tasks, config, job.seed)
        else:
            from gstlo_cli.learn.naive_ppo import NaivePPO

            self.grounder = NaivePPO(self.vec_envs, job.tasks, config, job.seed)
        self._states: tuple[np.ndarray, list[frozenset[str]], Any] | None = None
        self.started = time.perf_counter()

    def close(self) -> None:
        for env in self.vec_envs:
            env.close()
        self.evaluator_env.close()

    # -- checkpoints -----------------------------------------------------------------------

    def save_checkpoint(self) -> None:
        state = {
            "format": RUN_FORMAT,
            "method": self.job.method,
            "grounder": self.grounder.state_dict(),
        }
        atomic_torch_save(self.paths.checkpoint, state)

    def load_checkpoint(self) -> None:
        state = load_checkpoint(self.paths.checkpoint)
        if not isinstance(state, dict) or state.get("format") != RUN_FORMAT:
            raise RunDirError(f"{self.paths.checkpoint}: not a gstlo checkpoint")
        if state.get("method") != self.job.method:
            raise RunDirError(
                f"{self.paths.checkpoint}: a checkpoint of method {state.get('method')!r}, "
                f"not {self.job.method!r}"
            )
        try:
            self.grounder.load_state_dict(state["grounder"])
        except (KeyError, ValueError, RuntimeError) as exc:
            raise RunDirError(
                f"{self.paths.checkpoint}: cannot restore the learner: {exc}"
            ) from None

    # -- the evaluator -----------------------------------------------------------------------

    def job_symbols(self) -> tuple[str, ...]:
        return self.grounder.symbols

    def states(self) -> tuple[np.ndarray, list[frozenset[str]], Any]:
        """Every reachable agent state of the map (evaluator only), computed once."""
        if self._states is None:
            self._states = self.evaluator_env.unwrapped.enumerate_states()
        return self._states

    def evaluate(self, full: bool = False) -> dict[str, Any]:
        g = self.grounder
        result: dict[str, Any] = {
            "env_steps": g.env_steps,
            "episodes": g.episodes,
            "accuracy": None,
            "naming_accuracy": None,
            "success_rate": g.success_rate,
            "symbols": len(g.symbols),
            "losses": g.losses,
        }
        if self.job.method == "naive-ppo":
            return result
        obs, truth, positions = self.states()
        predicted = g.predict(obs)
        judged = judge_labeling(tuple(g.symbols), predicted, list(truth))
        result["accuracy"] = judged["accuracy"]
        result["naming_accuracy"] = judged["naming_accuracy"]
        result["named"] = sum(1 for row in judged["table"].values() if row["cluster_size"])
        if full:
            describe = getattr(self.evaluator_env.unwrapped, "describe", None)
            for x, row in judged["table"].items():
                where = [
                    tuple(int(v) for v in positions[i]) for i, p in enumerate(predicted) if p == x
                ]
                row["where"] = [describe(p) if describe else str(p) for p in where[:5]]
            result["labeling"] = judged["table"]
        return result

    # -- writing results ---------------------------------------------------------------------

    def write_outputs(self, summary: dict[str, Any]) -> None:
        """summary.json, the accuracy plot, and (Baseline-2) the classifier as the labeling."""
        if self.job.method == "baseline2":
            g = self.grounder
            atomic_torch_save(
                self.paths.labeling,
                {
                    "format": LABELING_FORMAT,
                    "symbols": list(g.symbols),
                    "obs_shape": list(g.obs_shape),
                    "config": g.config.to_dict(),
                    "classifier": g.classifier.state_dict(),
                },
            )
            atomic_write_json(self.paths.labeling_json, {"symbols": summary.get("labeling", {})})
        atomic_write_json(self.paths.summary, summary)
        plot_accuracy(self.paths.metrics, self.paths.plot)
