"""Running a grounding job end to end: environments, learner, evaluator, run directory.

``GroundJob`` says what to run (environment and its options, tasks, seed, budget); ``run_job``
runs the learner of Algorithm 1 in chunks between checkpoints, writes metrics at regular step
intervals, and ends with a ``summary``: the rebuilt FSMs matched to the task FSMs, the labeling
(with candidates when ambiguous), and the evaluator's judgement.

Checkpoints: every ``checkpoint_every`` environment steps the learner abandons its episodes in
progress (``Grounder.restart_episodes``) and its whole state is saved. A run resumed from that
checkpoint therefore follows exactly the path of the uninterrupted run and ends where it ends.
A checkpoint written on Ctrl-C is taken between two scheduled ones: resuming from it continues
the same learner, but not bit for bit the uninterrupted path (its episodes restart early).

The evaluator (``TruthRecorder``, ``summary``) reads true labels; the learner never does.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gstlo_cli.evaluate.rundir import (
    RunDirError,
    append_jsonl,
    atomic_torch_save,
    atomic_write_json,
    atomic_write_text,
    load_checkpoint,
    read_json,
    read_jsonl,
)

RUN_FORMAT = "gstlo-run/1"


@dataclass
class GroundJob:
    """What a grounding run does; saved as ``run.json`` in its run directory."""

    env: str = "letter"
    env_options: dict[str, Any] = field(default_factory=dict)
    tasks: list[str] = field(default_factory=list)
    seed: int = 0
    steps: int = 200_000
    """Environment-step budget (every step counts, FF guidance included)."""
    num_envs: int = 16
    """Parallel episodes per task."""
    checkpoint_every: int = 50_000
    """Environment steps between checkpoints."""
    method: str = "gstlo"

    def to_json(self) -> dict[str, Any]:
        return {"format": RUN_FORMAT, **dataclasses.asdict(self)}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> GroundJob:
        if data.get("format") != RUN_FORMAT:
            raise RunDirError(f"not a gstlo run (run.json format is not {RUN_FORMAT!r})")
        fields = {f.name for f in dataclasses.fields(cls)}
        job = cls(**{k: v for k, v in data.items() if k in fields})
        if job.env == "room" and "max_steps" not in job.env_options:
            # Every run started since 2026-12-21 saves its time limit (``start_run``); one that
            # holds none was started before, when Room's default was half today's.
            from gstlo_cli.envs.room import default_max_steps_before_2026_12_21 as old_limit

            size = job.env_options.get("size", 11)
            if isinstance(size, int) and not isinstance(size, bool):
                job.env_options = {**job.env_options, "max_steps": old_limit(size)}
        if job.env == "minihack" and "stairs" not in job.env_options:
            # Every MiniHack run started since 2026-12-24 saves whether the arrival staircase
            # is drawn (``start_run``); one that holds nothing was started when it always was.
            job.env_options = {**job.env_options, "stairs": True}
        return job


class Paths:
    """The files of a run directory."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.job = self.root / "run.json"
        self.config = self.root / "config.toml"
        self.metrics = self.root / "metrics.jsonl"
        self.checkpoint = self.root / "checkpoint.pt"
        self.rebuilt_json = self.root / "rebuilt_fsm.json"
        self.rebuilt_dot = self.root / "rebuilt_fsm.dot"
        self.labeling = self.root / "labeling.pt"
        self.labeling_json = self.root / "labeling.json"
        self.summary = self.root / "summary.json"
        self.plot = self.root / "accuracy.png"


class Session:
    """A grounding run in progress: envs, learner, evaluator and its run directory."""

    def __init__(self, job: GroundJob, config: Any, root: Path) -> None:
        from gstlo_cli.envs import make, make_vector
        from gstlo_cli.evaluate.observer import TruthRecorder
        from gstlo_cli.learn.grounder import Grounder

        self.job = job
        self.config = config = config.for_env(job.env)
        self.paths = Paths(root)
        self.vec_envs = [
            make_vector(job.env, job.num_envs, task, **job.env_options) for task in job.tasks
        ]
        # A separate environment of the same map, for the evaluator's questions only.
        self.evaluator_env = make(job.env, **job.env_options)
        self.symbols = tuple(self.evaluator_env.unwrapped.symbols)
        self.recorder = TruthRecorder(self.symbols)
        self.grounder = Grounder(self.vec_envs, job.tasks, config, job.seed, self.recorder)
        self.started = time.perf_counter()
        self._matching_cache: tuple[Any, Any] | None = None
        self._naming_ceiling: float | None = None
        self._ends: list[Any] = []
        self._obs_keys: dict[int, np.ndarray] = {}
        """episode id -> ``obs_keys`` of its stored observations (``_same_image``'s cache)."""

    def close(self) -> None:
        for env in self.vec_envs:
            env.close()
        self.evaluator_env.close()

    # -- checkpoints -----------------------------------------------------------------------

    def save_checkpoint(self) -> None:
        g = self.grounder
        # Episodes the learner may still turn into important states: its buffers (the reserve
        # of successes the agreement search reads too) and the candidates it holds pending
        # (their provenance must stay judgeable after a resume).
        pending = [s.episode_id for task in getattr(g, "_pending", []) for s in task]
        pending += [p.episode_id for p in getattr(g, "kept", [])]  # kept proven states
        pending += [p.episode_id for p in getattr(g, "agreed", [])]  # agreement states
        stored = (*g.positive, *g.negative, *getattr(g, "reserve", ()))
        self.recorder.keep_only([*(tr.episode_id for tr in stored), *pending])
        state = {
            "format": RUN_FORMAT,
            "grounder": g.state_dict(),
            "recorder": self.recorder.state_dict(),
        }
        atomic_torch_save(self.paths.checkpoint, state)

    def load_checkpoint(self) -> None:
        state = load_checkpoint(self.paths.checkpoint)
        if not isinstance(state, dict) or state.get("format") != RUN_FORMAT:
            raise RunDirError(f"{self.paths.checkpoint}: not a gstlo checkpoint")
        heads = checkpoint_heads(state, self.grounder.n_actions)
        if heads is not None and heads != self.grounder.n_heads:
            raise RunDirError(
                f"{self.paths.checkpoint}: the checkpoint has FF heads for {heads} important "
                f"states, this version makes {self.grounder.n_heads} for these tasks (gstlo "
                f"before 2026-12-13 made symbols + 2); to resume it, set "
                f"max_important_states = {heads} in {self.paths.config}"
            )
        try:
            self.grounder.load_state_dict(state["grounder"])
        except (KeyError, ValueError, RuntimeError) as exc:
            raise RunDirError(
                f"{self.paths.checkpoint}: cannot restore the learner: {exc}"
            ) from None
        self.recorder.load_state_dict(state["recorder"])

    # -- the evaluator -----------------------------------------------------------------------

    def labeling_function(
        self, labeling: dict[int, str], candidates: dict[str, list[int]], ends: Sequence[Any] = ()
    ):
        """The labeling function over ``S_I`` and then the proven states ``ends`` (indices
        ``len(S_I)`` on; ``learn.proven``)."""
        from gstlo_cli.ground.labeling import LabelingFunction

        states = self.grounder.important_states
        rows = [s["embedding"] for s in states] + [e.embedding for e in ends]
        embeddings = (
            np.stack(rows)
            if rows
            else np.zeros((0, self.grounder.representation.dim), dtype=np.float32)
        )
        return LabelingFunction(
            self.grounder.representation,
            embeddings,
            labeling,
            self.config.similarity,
            candidates,
            headed=len(states),
        )

    def proven_states(self) -> list[Any]:
        """The run's proven states now (``learn.proven``; ``LearnerConfig.end_states`` and
        ``necessary_states``)."""
        return self.grounder.proven_states()

    def _proven_symbols(self, ends: Sequence[Any]) -> dict[int, frozenset[str]]:
        """Important-state index of each proven state -> the symbols it may be."""
        n = len(self.grounder.S_I)
        return {n + j: frozenset(e.may_be) for j, e in enumerate(ends)}

    def _where(self, index: int, ends: Sequence[Any]) -> tuple[int, int] | None:
        """The evaluator's position of important state ``index`` (proven states after ``S_I``)."""
        n = len(self.grounder.S_I)
        if index < n:
            return self.recorder.position_of_important(index)
        e = ends[index - n]
        try:
            return self.recorder.position_at(e.episode_id, e.t)
        except KeyError:
            return None

    def _truth_of_proven(self, e: Any) -> frozenset[str]:
        try:
            return self.recorder.labels_at(e.episode_id, e.t)
        except KeyError:  # an episode the evaluator no longer holds (an older checkpoint)
            return frozenset()

    def _same_image(self, obs: Sequence[np.ndarray]) -> list[frozenset[str]]:
        """``TruthRecorder.labels_by_image`` of ``obs`` over the stored trajectories (B_P, B_N
        and the reserve of successes), with their observations' keys cached by episode."""
        from gstlo_cli.learn.grounder import obs_keys

        g = self.grounder
        # one trajectory per episode: the reserve holds successes that B_P holds too
        stored = {
            tr.episode_id: tr for tr in (*g.positive, *g.negative, *getattr(g, "reserve", ()))
        }
        cache = {e: self._obs_keys.get(e) for e in stored}
        for e, tr in stored.items():
            if cache[e] is None:
                cache[e] = obs_keys(tr.obs)
        self._obs_keys = cache
        return self.recorder.labels_by_image(
            list(stored.values()), obs, lambda tr: cache[tr.episode_id]
        )

    def _trajectories_per_task(self, fn, limit: int = 200) -> list[list[tuple]]:
        """Stored trajectories as (important states per step, success bit), per task: the
        latest ``limit`` successes and the latest ``limit`` failures of each (successes are
        few in a hard task, and they are what tells symbols apart)."""
        per_task: list[list[tuple]] = [[] for _ in self.job.tasks]
        chosen: list[Any] = []
        for k in range(len(self.job.tasks)):
            for buffer in (self.grounder.positive, self.grounder.negative):
                mine = sorted((tr for tr in buffer if tr.task == k), key=lambda tr: tr.episode_id)
                chosen += mine[-limit:]
        if not chosen or not len(fn.state_embeddings):
            return per_task
        obs = np.concatenate([tr.obs for tr in chosen])
        states = fn.states(obs)
        start = 0
        for tr in chosen:
            n = len(tr.obs)
            per_task[tr.task].append(
                ([[s] if s >= 0 else [] for s in states[start : start + n]], tr.success)
            )
            start += n
        return per_task

    def evaluate(self, full: bool = False) -> dict[str, Any]:
        """Matching, labeling and the evaluator's scores now. ``full`` adds the tables.

        Proven states (``learn.proven``) count in ``accuracy`` at every call; only ``full``
        names them (``matching.extend``, seconds on a large grid), so the naming accuracy of
        the metrics lines is that of the rebuilt FSMs' matching, and the summary's includes
        the proven states named by agreement."""
        from gstlo_cli.ground.matching import (
            extend,
            grounding_accuracy,
            match,
            naming_accuracy,
            naming_ceiling,
            rank,
        )

        g = self.grounder
        rebuilt = [(r.graph, r.frontier) for r in g.rebuilt]
        # The trees change only when a node is expanded, and matching with erasure (several
        # matchings when nothing fits as it is) would otherwise run at every metrics step.
        key = tuple(
            (
                tuple(sorted(graph.edges)),
                tuple(sorted((n, d.get("state", -1)) for n, d in graph.nodes(data=True))),
                tuple(frontier),
            )
            for graph, frontier in rebuilt
        )
        if self._matching_cache is not None and self._matching_cache[0] == key:
            matching = self._matching_cache[1]
        else:
            matching = match(rebuilt, g.task_fsms)
            self._matching_cache = (key, matching)
        truth = {i: self.recorder.truth_of_important(i) for i in range(len(g.S_I))}
        if full:
            g.refresh_agreement()  # the search of this step (``learn.agreement``)
        ends = self.proven_states()
        n = len(g.S_I)
        truth |= {n + j: self._truth_of_proven(e) for j, e in enumerate(ends)}
        # ``truth``: the labels of the step each state was taken from, and of every stored step
        # that shows the same image (``_same_image``); ``at_step``: the first alone.
        at_step = dict(truth)
        seen = self._same_image([s.obs for s in g.S_I] + [e.obs for e in ends])
        truth = {i: truth[i] | seen[i] for i in truth}
        consistency = None
        if full and (matching.fits or ends):
            probe = self.labeling_function(
                matching.labelings[0] if matching.fits else {}, matching.candidates(), ends
            )
            trajectories = self._trajectories_per_task(probe)
            if matching.fits:
                rank(matching, g.task_fsms, trajectories)
            if ends:
                # Named by agreement, into a new Matching (the cached one stays the trees').
                matching = extend(matching, self._proven_symbols(ends), g.task_fsms, trajectories)
            consistency = max(matching.scores) if matching.scores else None
        if full:
            self._ends = ends  # what write_outputs saves with this summary
        best = matching.best()
        candidates = matching.candidates()
        all_symbols = tuple(sorted(set(self.job_symbols())))
        accuracy = grounding_accuracy(all_symbols, list(truth.values()))
        # The same without proven states: the important states of the rebuilt FSMs (the paper's).
        rebuilt_accuracy = grounding_accuracy(all_symbols, [truth[i] for i in range(n)])
        step_accuracy = grounding_accuracy(all_symbols, list(at_step.values()))
        naming = naming_accuracy(matching, truth) if matching.fits else 0.0
        named = matching.named()
        result: dict[str, Any] = {
            "env_steps": g.env_steps,
            "episodes": g.episodes,
            "accuracy": accuracy,
            "accuracy_rebuilt": rebuilt_accuracy,
            "accuracy_at_step": step_accuracy,
            "naming_accuracy": naming,
            "success_rate": g.success_rate,
            "symbols_per_episode": self.recorder.symbols_per_episode,
            "important_states": len(g.S_I),
            "proven_states": len(ends),
            "agreement_states": sum(1 for e in ends if e.kind == "agreement"),
            "labelings_fitting": len(matching.labelings),
            "matching_exact": matching.exact,
            "matching_approximate": matching.approximate,
            "matching_erased": matching.erased,
            "rebuilt_complete": matching.complete,
            "named": len(named),
            "symbols": len(all_symbols),
            "losses": g.losses,
        }
        if not full:
            return result
        result["consistency"] = consistency
        if self._naming_ceiling is None:  # the tasks never change
            self._naming_ceiling = naming_ceiling(g.task_fsms)
        result["naming_ceiling"] = self._naming_ceiling
        result["labeling"] = {
            symbol: self._label_row(symbol, named, candidates, best, truth, ends)
            for symbol in all_symbols
        }
        result["important_state_table"] = [
            {
                "index": i,
                "kind": "S_I" if i < n else ends[i - n].kind,
                "symbols_true": sorted(truth[i]),
                "symbols_at_step": sorted(at_step[i]),
                "position": self._where(i, ends),
                "where": self._describe(self._where(i, ends)),
                "named_as": (best or {}).get(i),
            }
            | (
                {"successes": ends[i - n].successes, "may_be": sorted(ends[i - n].may_be)}
                if i >= n
                else {}
            )
            for i in range(n + len(ends))
        ]
        result["matching"] = {
            "labelings": [{str(k): v for k, v in lab.items()} for lab in matching.labelings[:50]],
            "scores": matching.scores[:50],
            "truncated": matching.truncated or len(matching.labelings) > 50,
        }
        result["unambiguous"] = bool(
            matching.fits and len(named) == len(all_symbols) and matching.complete
        )
        result["best_labeling"] = {str(k): v for k, v in (best or {}).items()}
        result["candidates"] = candidates
        return result

    def job_symbols(self) -> tuple[str, ...]:
        return self.grounder.symbols

    def _describe(self, pos) -> str | None:
        if pos is None:
            return None
        describe = getattr(self.evaluator_env.unwrapped, "describe", None)
        return describe(tuple(pos)) if describe is not None else str(tuple(pos))

    def _label_row(self, symbol, named, candidates, best, truth, ends=()) -> dict[str, Any]:
        n = len(self.grounder.S_I)
        if symbol in named:
            state = named[symbol]
            return {
                "state": state,
                "kind": "S_I" if state < n else ends[state - n].kind,
                "candidates": [state],
                "where": self._describe(self._where(state, ends)),
                "correct": symbol in truth.get(state, ()),
            }
        cands = candidates.get(symbol, [])
        return {
            "state": None,
            "candidates": cands,
            "where": None,
            "correct": None,
            "best_guess": next((s for s, g in (best or {}).items() if g == symbol), None),
        }

    # -- writing results ---------------------------------------------------------------------

    def write_outputs(self, summary: dict[str, Any]) -> None:
        from gstlo_cli.tl.formats import to_json_data

        g = self.grounder
        atomic_write_json(
            self.paths.rebuilt_json,
            [
                {"task": t, "frontier": list(r.frontier), "fsm": to_json_data(r.graph)}
                for t, r in zip(self.job.tasks, g.rebuilt, strict=True)
            ],
        )
        atomic_write_text(self.paths.rebuilt_dot, "".join(r.to_dot() for r in g.rebuilt))
        best = {int(k): v for k, v in summary.get("best_labeling", {}).items()}
        named = {
            int(s["state"]): sym for sym, s in summary["labeling"].items() if s["state"] is not None
        }
        fn = self.labeling_function(
            named if summary.get("unambiguous") else best,
            summary["candidates"],
            self._ends,
        )
        fn.save(self.paths.labeling)
        atomic_write_json(
            self.paths.labeling_json,
            {
                "symbols": summary["labeling"],
                "kappa": fn.kappa,
                "ambiguous": not summary.get("unambiguous", False),
            },
        )
        atomic_write_json(self.paths.summary, summary)
        plot_accuracy(self.paths.metrics, self.paths.plot)


def plot_accuracy(metrics_path: Path, out: Path) -> None:
    """PNG of grounding / naming accuracy and success rate against environment steps."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_jsonl(metrics_path)
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=100)
    if records:
        x = [r["env_steps"] for r in records]
        for key, label in (
            ("accuracy", "grounding accuracy"),
            ("naming_accuracy", "naming accuracy"),
            ("success_rate", "success rate"),
        ):
            ax.plot(x, [r.get(key, 0.0) for r in records], label=label)
    ax.set_xlabel("environment steps")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    from gstlo_cli.evaluate.rundir import atomic_write_bytes

    atomic_write_bytes(out, buffer.getvalue())


ProgressHook = Callable[[dict[str, Any]], None]


def checkpoint_heads(state: dict[str, Any], n_actions: int) -> int | None:
    """How many important states the FF output layer of a checkpoint holds (None if unknown):
    the layer is [actions * heads, hidden], so its size fixes how many states fit."""
    try:
        net = state["grounder"]["ff"]["net"]
        weights = [v for k, v in net.items() if k.endswith("weight")]
        return int(weights[-1].shape[0]) // int(n_actions)
    except (KeyError, TypeError, IndexError, AttributeError):
        return None


def run_session(
    session: Session,
    on_progress: ProgressHook | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> tuple[dict[str, Any], bool]:
    """Run to the budget (or until fully rebuilt / stopped); returns (summary, stopped)."""
    job, g, paths = session.job, session.grounder, session.paths

    def on_metrics(_: dict[str, Any]) -> None:
        record = session.evaluate(full=False)
        record["wall_seconds"] = g.metrics()["wall_seconds"]
        append_jsonl(paths.metrics, record)
        if on_progress is not None:
            on_progress({**g.metrics(), **record})

    stopped = False
    while g.env_steps < job.steps and not g.done:
        next_checkpoint = (g.env_steps // job.checkpoint_every + 1) * job.checkpoint_every
        target = min(next_checkpoint, job.steps)
        g.run(target, on_metrics=on_metrics, should_stop=should_stop)
        if should_stop is not None and should_stop():
            stopped = True
            break
        if g.env_steps >= next_checkpoint:
            g.restart_episodes()
            session.save_checkpoint()
    session.save_checkpoint()
    summary = session.evaluate(full=True)
    summary["wall_seconds"] = g.metrics()["wall_seconds"]
    summary["run_dir"] = str(paths.root)
    summary["tasks"] = list(job.tasks)
    summary["env"] = job.env
    summary["stopped"] = stopped
    summary["budget_exhausted"] = not g.done and g.env_steps >= job.steps
    append_jsonl(paths.metrics, {k: summary[k] for k in _METRIC_KEYS if k in summary})
    session.write_outputs(summary)
    if on_progress is not None:
        on_progress({**g.metrics(), **summary})
    return summary, stopped


_METRIC_KEYS = (
    "env_steps",
    "episodes",
    "accuracy",
    "accuracy_rebuilt",
    "accuracy_at_step",
    "naming_accuracy",
    "success_rate",
    "symbols_per_episode",
    "important_states",
    "proven_states",
    "agreement_states",
    "labelings_fitting",
    "named",
    "symbols",
    "losses",
    "wall_seconds",
)


def _make_session(job: GroundJob, config: Any, root: Path) -> Any:
    """The session of ``job.method``: GSTLO and its variants here, the baselines beside."""
    from gstlo_cli.evaluate.baselines import BASELINE_METHODS, BaselineSession

    if job.method in BASELINE_METHODS:
        return BaselineSession(job, config, root)
    return Session(job, config, root)


def start_run(job: GroundJob, config: Any, root: Path) -> Any:
    """A new run directory (refusing a non-empty one) and its session, for any method."""
    from gstlo_cli.evaluate.methods import check_method

    check_method(job.method)
    root = Path(root)
    if root.exists() and any(root.iterdir()):
        raise RunDirError(f"{root}: the run directory exists and is not empty (use --resume)")
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_json(root / "run.json", job.to_json())
    if hasattr(config, "for_env"):  # what the environment decides is saved as decided
        config = config.for_env(job.env)
    atomic_write_text(root / "config.toml", config.to_toml())
    session = _make_session(job, config, root)
    # The environment's time limit is saved as decided too, so that a later change of a
    # default (Room's, 2026-12-21) does not change a run when it is resumed.
    # So is MiniHack's arrival staircase (drawn or not: its default changed on 2026-12-24).
    unwrapped = session.evaluator_env.unwrapped
    decided: dict[str, Any] = {}
    limit = getattr(unwrapped, "max_steps", None)
    if "max_steps" not in job.env_options and isinstance(limit, int):
        decided["max_steps"] = limit
    if job.env == "minihack" and "stairs" not in job.env_options:
        decided["stairs"] = bool(unwrapped.stairs)
    if decided:
        job.env_options = {**job.env_options, **decided}
        atomic_write_json(root / "run.json", job.to_json())
    return session


def load_run_spec(root: Path) -> tuple[GroundJob, Any]:
    """The job and config of an existing run directory (clear errors when damaged)."""
    from gstlo_cli.evaluate.methods import load_config

    root = Path(root)
    if not root.is_dir():
        raise RunDirError(f"{root}: no such run directory")
    job = GroundJob.from_json(read_json(root / "run.json", "run description"))
    return job, load_config(job.method, root / "config.toml")


def resume_run(root: Path) -> Any:
    """The session of an existing run directory, restored from its last checkpoint."""
    root = Path(root)
    job, config = load_run_spec(root)
    session = _make_session(job, config, root)
    if (root / "checkpoint.pt").exists():
        session.load_checkpoint()
    # Metrics written after the checkpoint will be written again by the resumed run.
    steps = session.grounder.env_steps
    kept = [r for r in read_jsonl(session.paths.metrics) if r.get("env_steps", 0) <= steps]
    atomic_write_text(session.paths.metrics, "".join(json.dumps(r) + "\n" for r in kept))
    return session
