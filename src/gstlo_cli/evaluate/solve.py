"""Zero-shot solving of tasks with a grounded run: FF heads along a path of the task FSM.

The paper (Section IV-A, Appendix A, Section V-B, Fig. 9): once the important states of the
subgoals are discovered and named, the first-occupancy features ``F_theta`` let the agent reach
any of them "for the first time" by acting greedily on head ``d`` (the ``d``-th important
state), and a task over the same symbols is solved without further learning by visiting the
subgoals along a path of its FSM. This module does that for a run directory written by
``gstlo ground``.

What the agent uses (the learner's side): the FF network, the important states' observations,
the learned labeling function (``observation -> symbol | None``) and the task's FSM. What the
evaluator adds: the task wrapper's ``info["success"]`` (real success), the episode's start cell
(``info["agent_pos"]``) and ``shortest_completion`` on the true map, for the length limit only.

Decisions where the paper is vague (each switchable where it is a research choice):

- **FF values as reach probabilities.** ``max_a F_d(s, a)`` estimates the discount
  ``gamma^k`` of the first arrival at ``s_hat_d`` after ``k`` steps. With the default "next"
  indicator of ``FFConfig`` (the bit sits on the successor), ``max_a F_d(s, a) =
  gamma^(k - 1)``, so it is multiplied by ``gamma`` to read ``gamma^k`` with either indicator.
  Values are clipped to ``[1e-6, 1]`` (a network can overshoot), so products stay ranked.
- **Path choice** (:func:`node_values`, :func:`choose_path`). The value of a path
  ``w_1 .. w_m -> vT`` from the current state ``s`` is
  ``F_{w_1}(s) * prod_i F_{w_{i+1}}(s_hat_{w_i})``: the first factor at the current
  observation, the others from the previous subgoal's important-state observation (the state
  the agent will be in when it arrives). Over the loop-free FSM the best path is one dynamic
  programme, ``V(w) = max_{x in succ(w)} P(w, x) V(x)`` with ``V(vT) = 1``, done once per task;
  at run time only ``argmax_w F_w(s) V(w)`` over the nodes the agent may complete next is
  needed. Since ``F = gamma^steps``, this is the path of fewest estimated steps.
- **Progress and arrival.** The agent runs the task FSM's monitor (``BatchMonitor``, the
  paper's semantics) over the *learned* labels of its observations: a subgoal is completed
  when the labeling function gives its symbol (the nearest important state at cosine
  similarity ``>= kappa`` is one named with it). So a subgoal reached by accident, on another
  branch than the chosen one, counts as progress too, as it does for the task.
- **Replanning** (``replan``): "subgoal" (default) chooses the next target from the current
  observation when the episode starts, whenever the learned progress changes, and when the
  current target was not reached within ``stage_step_limit`` steps; "step" re-chooses at every
  step (greedy on the combined value ``max_w F_w(s, a) V(w)``, which may dither between
  branches of equal value).
- **Exploration noise** ``epsilon``: a uniform random action with this probability (default the
  run's ``ff.epsilon_guide``), so a greedy loop of an imperfect FF head cannot last forever.
- **A learned completion the environment does not confirm** (the labeling was wrong): the
  learned progress restarts from the current state and the agent tries again until the episode
  ends; such events are counted (``unconfirmed_completions``).
- **Which symbols are grounded**: those the run's labeling names with an important state; a
  symbol whose name is ambiguous in the run (several candidate states) counts only with
  ``allow_ambiguous`` (then its best-ranked guess is used).
- **Length limit** (evaluator): per episode, ``shortest`` is the fewest steps that complete the
  task from that episode's start cell on the true map, the minimum of ``shortest_completion``
  over the words of the task's language (at most ``max_words`` words, the shortest ones first);
  ``shortest_of_path`` is that of the word first chosen by the agent. ``length_ratio`` is
  ``sum(length) / sum(shortest)`` over the successful episodes (None when none succeeded).
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import networkx as nx
import numpy as np

from gstlo_cli.evaluate.rundir import RunDirError

Replan = Literal["subgoal", "step"]
MIN_VALUE = 1e-6


class SolveError(ValueError):
    """Bad input for solving: a damaged or foreign run, an unusable task (exit 2)."""


class UngroundedError(SolveError):
    """A task uses symbols that the run has not grounded (the job cannot be done: exit 1)."""

    def __init__(self, task: str, symbols: Sequence[str], reason: str) -> None:
        self.task = task
        self.symbols = tuple(symbols)
        super().__init__(reason)


# -- path choice (pure: values come in through callbacks) -----------------------------------


@dataclass(frozen=True)
class Plan:
    """A path ``v0 .. vT`` chosen through a task FSM (or from the current progress)."""

    nodes: tuple[str, ...]
    """FSM nodes of the subgoals still to complete, in order (without ``vT``)."""
    word: tuple[str, ...]
    """Their symbols."""
    value: float
    """Estimated discount of completing the word (product of the FF factors)."""


def node_values(
    fsm: nx.DiGraph, between: Callable[[str, str], float]
) -> tuple[dict[str, float], dict[str, str]]:
    """``V(w)``: best value of finishing the task after completing node ``w``, and its next node.

    ``V(vT) = 1``; ``V(w) = max_x between(sym(w), sym(x)) * V(x)`` over the successors ``x`` of
    ``w`` (``between`` of a successor ``vT`` is 1). ``v0`` gets no value of its own (its
    successors are scored from the current state by :func:`choose_path`).
    """
    end = fsm.graph["accepting"]
    value: dict[str, float] = {end: 1.0}
    best_next: dict[str, str] = {}
    for node in reversed(list(nx.topological_sort(fsm))):
        if node == end or node == fsm.graph["initial"]:
            continue
        sym = fsm.nodes[node]["symbol"]
        best, arg = -1.0, None
        for x in sorted(fsm.successors(node)):
            if x == end:
                v = 1.0
            elif x not in value:
                continue
            else:
                v = float(between(sym, fsm.nodes[x]["symbol"])) * value[x]
            if v > best:
                best, arg = v, x
        if arg is not None:
            value[node], best_next[node] = best, arg
    return value, best_next


def choose_path(
    fsm: nx.DiGraph,
    first: Callable[[str], float],
    between: Callable[[str, str], float],
    candidates: Sequence[str] | None = None,
) -> Plan:
    """The path of highest estimated value (module docstring, "Path choice").

    ``first(symbol)``: the FF value of reaching the symbol's important state from the current
    state; ``between(a, b)``: from ``a``'s important state to ``b``'s. ``candidates``: the nodes
    that may be completed next (default: the successors of ``v0``). Ties go to the node that
    sorts first, so the choice is deterministic.
    """
    value, best_next = node_values(fsm, between)
    end = fsm.graph["accepting"]
    nodes = sorted(fsm.successors(fsm.graph["initial"])) if candidates is None else list(candidates)
    best, arg = -1.0, None
    for node in nodes:
        if node == end or node not in value:
            continue
        v = float(first(fsm.nodes[node]["symbol"])) * value[node]
        if v > best:
            best, arg = v, node
    if arg is None:
        return Plan((), (), 0.0)
    path = [arg]
    while path[-1] in best_next and best_next[path[-1]] != end:
        path.append(best_next[path[-1]])
    return Plan(tuple(path), tuple(fsm.nodes[n]["symbol"] for n in path), best)


# -- reports ----------------------------------------------------------------------------------


@dataclass
class TaskReport:
    """What solving one task zero-shot gave (module docstring for the definitions)."""

    task: str
    episodes: int
    successes: int
    success_rate: float
    mean_length: float
    """Mean steps over all episodes (failed ones run to the time limit)."""
    mean_length_success: float | None
    mean_shortest: float | None
    """Mean over the episodes of the fewest steps from their start cell (evaluator)."""
    mean_shortest_of_path: float | None
    """Mean fewest steps of the word the agent first chose, from the same start cells."""
    length_ratio: float | None
    """sum(length) / sum(shortest) over the successful episodes."""
    path: list[str]
    """The most common first choice of word (from the episodes' start states)."""
    paths: dict[str, int]
    """Every first choice of word (joined by ';') and how many episodes chose it."""
    completed_words: dict[str, int]
    """The subgoal sequences the agent's learned labels recorded in successful episodes."""
    unconfirmed_completions: int
    env_steps: int
    wall_seconds: float
    seen_in_training: bool = False

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def overall(reports: Sequence[TaskReport]) -> dict[str, Any]:
    """Means over tasks (each task weighs the same)."""

    def mean(values: list[float | None]) -> float | None:
        vals = [v for v in values if v is not None]
        return float(np.mean(vals)) if vals else None

    return {
        "tasks": len(reports),
        "episodes": sum(r.episodes for r in reports),
        "success_rate": mean([r.success_rate for r in reports]),
        "mean_length": mean([r.mean_length for r in reports]),
        "mean_length_success": mean([r.mean_length_success for r in reports]),
        "mean_shortest": mean([r.mean_shortest for r in reports]),
        "length_ratio": mean([r.length_ratio for r in reports]),
        "env_steps": sum(r.env_steps for r in reports),
        "wall_seconds": sum(r.wall_seconds for r in reports),
    }


# -- the solver -------------------------------------------------------------------------------


@dataclass
class SolveSettings:
    """How episodes are run (module docstring for each choice)."""

    episodes: int = 20
    seed: int = 0
    epsilon: float | None = None
    """None: the run's ``ff.epsilon_guide``."""
    replan: Replan = "subgoal"
    stage_step_limit: int | None = None
    """None: the run's ``stage_step_limit``."""
    max_steps: int | None = None
    """Episode time limit; None: the run's environment option (or the environment default)."""
    max_words: int = 2000
    """Words of the language tried for the evaluator's shortest length."""


@dataclass
class Solver:
    """A grounded run, ready to solve tasks over its grounded symbols."""

    env: str
    env_options: dict[str, Any]
    ff_values: Callable[[np.ndarray], np.ndarray]
    """obs uint8 [B, H, W, C] -> F_theta float [B, n_actions, heads]."""
    labeling: Any
    """A ``LabelingFunction`` (``states(obs)`` -> important-state index or -1; ``symbols``)."""
    state_obs: np.ndarray
    """Observation of each important state, uint8 [N, H, W, C]."""
    gamma: float
    indicator: str = "next"
    training_tasks: list[str] = field(default_factory=list)
    epsilon: float = 0.05
    stage_step_limit: int = 60
    allow_ambiguous: bool = False
    root: Path | None = None
    _between: np.ndarray | None = None
    _eval_env: Any = None

    # -- symbols ---------------------------------------------------------------------------

    @property
    def grounded(self) -> dict[str, int]:
        """Symbol -> important state (unambiguous ones, or all named ones with
        ``allow_ambiguous``)."""
        out = {}
        cands = getattr(self.labeling, "candidates", {}) or {}
        headed = getattr(self.labeling, "headed", len(self.labeling.state_embeddings))
        for index, symbol in sorted(self.labeling.symbols.items()):
            if index >= headed:  # a proven state: no FF head leads there
                continue
            if not self.allow_ambiguous and len(cands.get(symbol, [index])) > 1:
                continue
            out[symbol] = int(index)
        return out

    @property
    def proven_named(self) -> dict[str, int]:
        """Symbols named only by a proven state (``learn.proven``), which no FF head reaches."""
        headed = getattr(self.labeling, "headed", len(self.labeling.state_embeddings))
        return {s: int(i) for i, s in self.labeling.symbols.items() if i >= headed}

    @property
    def ambiguous(self) -> dict[str, list[int]]:
        cands = getattr(self.labeling, "candidates", {}) or {}
        named = set(self.labeling.symbols.values())
        return {s: list(c) for s, c in cands.items() if len(c) > 1 or s not in named}

    def map_symbols(self) -> tuple[str, ...]:
        return tuple(self._evaluator().symbols)

    def check_task(self, task: Any) -> Any:
        """The parsed task, or ``UngroundedError`` / ``SolveError`` naming the symbols."""
        from gstlo_cli.tl import FormulaSyntaxError, as_formula, symbols_of

        try:
            formula = as_formula(task)
        except FormulaSyntaxError as exc:
            raise SolveError(str(exc)) from None
        used = symbols_of(formula)
        on_map = set(self.map_symbols())
        foreign = [s for s in used if s not in on_map]
        if foreign:
            raise SolveError(
                f"task {formula} uses {', '.join(foreign)}, which the {self.env} map does not "
                f"have (it has {', '.join(sorted(on_map))})"
            )
        grounded = self.grounded
        missing = [s for s in used if s not in grounded]
        if missing:
            parts = []
            proven_named = self.proven_named
            for s in missing:
                cands = self.ambiguous.get(s)
                if s in proven_named:
                    parts.append(
                        f"{s} (named by proven state {proven_named[s]}, which no FF head leads to)"
                    )
                elif cands and s in self.labeling.symbols.values():
                    parts.append(
                        f"{s} (ambiguous: candidate important states "
                        f"{', '.join(map(str, cands))}; --allow-ambiguous uses the best guess)"
                    )
                else:
                    parts.append(f"{s} (no important state is named {s})")
            raise UngroundedError(
                str(formula),
                missing,
                f"task {formula} uses symbols the run has not grounded: {'; '.join(parts)}; "
                f"grounded: {', '.join(sorted(grounded)) or 'none'}",
            )
        return formula

    # -- values ----------------------------------------------------------------------------

    def reach_values(self, obs: np.ndarray) -> np.ndarray:
        """Estimated ``gamma^steps`` to each head's state: float [B, heads] (module docstring)."""
        return self._reach(self.ff_values(obs))

    def _reach(self, values: np.ndarray) -> np.ndarray:
        v = np.asarray(values, dtype=np.float64).max(axis=1)
        if self.indicator == "next":
            v = v * self.gamma
        return np.clip(v, MIN_VALUE, 1.0)

    def between(self) -> np.ndarray:
        """``P[i, d]``: reach value of head ``d`` from important state ``i``'s observation."""
        if self._between is None:
            self._between = self.reach_values(self.state_obs)
        return self._between

    def plan(self, task: Any, obs: np.ndarray) -> Plan:
        """The path :func:`choose_path` picks for ``task`` from the observation ``obs``."""
        fsm = self._fsm(task)
        grounded = self.grounded
        cur = self.reach_values(np.asarray(obs)[None])[0]
        between = self.between()
        return choose_path(
            fsm,
            lambda s: cur[grounded[s]],
            lambda a, b: between[grounded[a], grounded[b]],
        )

    def _fsm(self, task: Any) -> nx.DiGraph:
        from gstlo_cli.tl import compile_fsm

        return compile_fsm(self.check_task(task))

    # -- the evaluator's view ----------------------------------------------------------------

    def _evaluator(self) -> Any:
        if self._eval_env is None:
            from gstlo_cli.envs import make

            self._eval_env = make(self.env, **self.env_options).unwrapped
        return self._eval_env

    def _shortest(self, words: list[tuple[str, ...]], start: tuple[int, int], cache: dict):
        ev = self._evaluator()
        best = None
        for w in words:
            key = (w, start)
            if key not in cache:
                cache[key] = ev.shortest_completion(list(w), start=start)
            n = cache[key]
            if n is not None and (best is None or n < best):
                best = n
        return best

    # -- solving ---------------------------------------------------------------------------

    def solve(self, task: Any, settings: SolveSettings | None = None) -> TaskReport:
        """Run ``settings.episodes`` episodes of ``task`` at once, zero-shot (module docstring)."""
        from gstlo_cli.envs import make_vector
        from gstlo_cli.tl import BatchMonitor, language, symbols_of

        s = settings if settings is not None else SolveSettings()
        if s.episodes < 1:
            raise SolveError("episodes must be at least 1")
        if s.replan not in ("subgoal", "step"):
            raise SolveError(f"replan must be 'subgoal' or 'step', got {s.replan!r}")
        formula = self.check_task(task)
        fsm = self._fsm(formula)
        started = time.perf_counter()
        grounded = self.grounded
        task_symbols = symbols_of(fsm)
        epsilon = self.epsilon if s.epsilon is None else float(s.epsilon)
        limit = self.stage_step_limit if s.stage_step_limit is None else int(s.stage_step_limit)
        options = dict(self.env_options)
        if s.max_steps is not None:
            options["max_steps"] = int(s.max_steps)
        B = int(s.episodes)
        venv = make_vector(self.env, B, formula, **options)
        rng = np.random.default_rng(s.seed)

        # Node tables over the monitor's node order.
        monitor = BatchMonitor(fsm, B, symbols=task_symbols)
        nodes = list(monitor.nodes)
        N = len(nodes)
        end = fsm.graph["accepting"]
        col = {sym: i for i, sym in enumerate(task_symbols)}
        node_sym = np.array([col.get(fsm.nodes[n].get("symbol"), -1) for n in nodes])
        has_sym = node_sym >= 0
        head_of_node = np.array(
            [grounded[fsm.nodes[n]["symbol"]] if has_sym[i] else 0 for i, n in enumerate(nodes)]
        )
        between = self.between()
        value, best_next = node_values(fsm, lambda a, b: between[grounded[a], grounded[b]])
        V = np.array([value.get(n, 0.0) if has_sym[i] else 0.0 for i, n in enumerate(nodes)])
        # Labeling: important-state index -> column of the task's symbols (or -1).
        n_states = len(self.state_obs)
        state_col = np.full(n_states + 1, -1, dtype=np.int64)  # last entry: "no state" (-1)
        for index, sym in self.labeling.symbols.items():
            if sym in col and grounded.get(sym) == index:
                state_col[index] = col[sym]

        def learned_labels(obs: np.ndarray) -> np.ndarray:
            idx = np.asarray(self.labeling.states(obs), dtype=np.int64)
            cols = state_col[np.where(idx >= 0, idx, n_states)]
            labels = np.zeros((len(obs), len(task_symbols)), dtype=bool)
            ok = cols >= 0
            labels[np.flatnonzero(ok), cols[ok]] = True
            return labels

        obs, info = venv.reset(seed=s.seed)
        starts = [tuple(int(x) for x in p) for p in np.asarray(info["agent_pos"])]
        labels = learned_labels(obs)
        monitor.reset(labels)
        done_nodes = np.zeros((B, N), dtype=bool)
        target = np.full(B, -1, dtype=np.int64)
        stage_steps = np.zeros(B, dtype=np.int64)
        first_target = np.full(B, -1, dtype=np.int64)
        completed: list[list[str]] = [[] for _ in range(B)]
        active = np.ones(B, dtype=bool)
        lengths = np.zeros(B, dtype=np.int64)
        success = np.zeros(B, dtype=bool)
        t = np.zeros(B, dtype=np.int64)
        unconfirmed = 0
        need_plan = np.ones(B, dtype=bool)
        steps_total = 0

        def choose(reach: np.ndarray, rows: np.ndarray) -> None:
            frontier = monitor.armed[rows] & ~done_nodes[rows] & has_sym[None, :]
            score = reach[rows][:, head_of_node] * V[None, :]
            score = np.where(frontier, score, -1.0)
            best = score.argmax(axis=1)
            target[rows] = np.where(score[np.arange(len(rows)), best] >= 0, best, -1)
            stage_steps[rows] = 0

        while active.any():
            values = np.asarray(self.ff_values(obs), dtype=np.float64)  # [B, A, H]
            reach = self._reach(values)
            rows = np.flatnonzero(active & (need_plan | (stage_steps > limit)))
            if s.replan == "step":
                rows = np.flatnonzero(active)
            if len(rows):
                choose(reach, rows)
                need_plan[rows] = False
                unset = rows[first_target[rows] < 0]
                first_target[unset] = target[unset]
            heads = head_of_node[np.maximum(target, 0)]
            per_head = values[np.arange(B), :, heads]  # [B, A]
            actions = per_head.argmax(axis=1)
            n_actions = values.shape[1]
            wander = (rng.random(B) < epsilon) | (target < 0)
            actions = np.where(wander, rng.integers(0, n_actions, size=B), actions)
            obs, _, term, trunc, info = venv.step(actions.astype(np.int64))
            was_active = active.copy()
            steps_total += int(was_active.sum())
            t += 1
            stage_steps += 1
            ended = (np.asarray(term) | np.asarray(trunc)) & was_active
            seen = obs
            if ended.any():
                lengths[ended] = t[ended]
                success[ended] = np.asarray(info["success"], dtype=bool)[ended]
                seen = np.array(obs, copy=True)
                seen[ended] = np.asarray(info["final_obs"])[ended]
                active &= ~ended
            # The agent's own progress, from the learned labels of what it now sees.
            labels = learned_labels(seen)
            has = labels[:, node_sym.clip(0)] & has_sym[None, :]
            hit = has & monitor.armed & ~done_nodes & was_active[:, None]
            before = monitor.completed.copy()
            monitor.step(labels)
            if hit.any():
                # One entry per step: several nodes of one symbol may complete at once.
                first_hit = hit.argmax(axis=1)
                for b in np.flatnonzero(hit.any(axis=1)):
                    completed[b].append(task_symbols[node_sym[first_hit[b]]])
                done_nodes |= hit
                need_plan |= hit.any(axis=1)
            believed = monitor.completed & ~before & was_active
            unconfirmed += int((believed & ~(ended & success)).sum())
            retry = believed & active
            if retry.any():
                monitor.reset(labels, mask=retry)
                done_nodes[retry] = False
                for b in np.flatnonzero(retry):
                    completed[b] = []
                need_plan |= retry
        venv.close()

        words = sorted(language(fsm), key=lambda w: (len(w), w))[: s.max_words]
        cache: dict = {}
        shortest = [self._shortest(words, st, cache) for st in starts]
        chosen = []
        for b in range(B):
            node = nodes[first_target[b]] if first_target[b] >= 0 else None
            path = []
            while node is not None and node != end:
                path.append(fsm.nodes[node]["symbol"])
                node = best_next.get(node)
            chosen.append(tuple(path))
        of_path = [
            self._shortest([w], st, cache) if w else None
            for w, st in zip(chosen, starts, strict=True)
        ]
        ok = success
        succ_short = [shortest[b] for b in np.flatnonzero(ok) if shortest[b]]
        succ_len = [int(lengths[b]) for b in np.flatnonzero(ok) if shortest[b]]
        path_counts = Counter(";".join(w) for w in chosen)
        done_words = Counter(";".join(completed[b]) for b in np.flatnonzero(ok))
        known = {str(t_) for t_ in self._training_formulas()}

        def mean(xs: list) -> float | None:
            xs = [x for x in xs if x is not None]
            return float(np.mean(xs)) if xs else None

        return TaskReport(
            task=str(formula),
            episodes=B,
            successes=int(ok.sum()),
            success_rate=float(ok.mean()),
            mean_length=float(lengths.mean()),
            mean_length_success=mean([int(lengths[b]) for b in np.flatnonzero(ok)]),
            mean_shortest=mean(shortest),
            mean_shortest_of_path=mean(of_path),
            length_ratio=(sum(succ_len) / sum(succ_short)) if succ_short else None,
            path=list(path_counts.most_common(1)[0][0].split(";")) if path_counts else [],
            paths=dict(path_counts.most_common()),
            completed_words=dict(done_words.most_common()),
            unconfirmed_completions=unconfirmed,
            env_steps=steps_total,
            wall_seconds=time.perf_counter() - started,
            seen_in_training=str(formula) in known,
        )

    def _training_formulas(self) -> list[Any]:
        from gstlo_cli.tl import parse

        return [parse(t) for t in self.training_tasks]

    # -- unseen tasks ----------------------------------------------------------------------

    def unseen_tasks(self, n: int, subgoals: int, seed: int = 0) -> list[Any]:
        """``n`` random satisfiable tasks over the grounded symbols, none of them a training
        task and no two the same: different formula text and different language (``a|b`` is
        ``b|a``), drawn by ``sample_tasks`` from ``seed``."""
        from gstlo_cli.tl import compile_fsm, language
        from gstlo_cli.tl.sampler import sample_tasks

        symbols = sorted(self.grounded)
        if not symbols:
            raise UngroundedError("", [], "the run has no grounded symbol to make tasks from")
        if n < 1:
            raise SolveError("the number of unseen tasks must be at least 1")
        if subgoals < 1:
            raise SolveError("subgoals must be at least 1")
        training = self._training_formulas()
        seen_languages = {frozenset(language(compile_fsm(t))) for t in training}
        extra = 2 * n + 10 * max(1, len(training))
        tasks = []
        for want in (n + extra, n):
            try:
                drawn = sample_tasks(symbols, want, subgoals, seed, exclude=training)
            except ValueError:
                continue
            tasks, languages = [], set(seen_languages)
            for t in drawn:
                lang = frozenset(language(compile_fsm(t)))
                if lang not in languages:
                    languages.add(lang)
                    tasks.append(t)
            tasks = tasks[:n]
            if len(tasks) == n:
                return tasks
        raise SolveError(
            f"found only {len(tasks)} different unseen {subgoals}-subgoal tasks over the "
            f"grounded symbols {', '.join(symbols)}; asked for {n}"
        )


# -- loading a run ----------------------------------------------------------------------------


def load_solver(root: str | Path, allow_ambiguous: bool = False) -> Solver:
    """A :class:`Solver` for the run directory ``root``; never executes code from the run.

    Raises :class:`SolveError` (a ``ValueError``) naming the file for a missing, damaged or
    foreign run.
    """
    import torch

    from gstlo_cli.evaluate.grounding import RUN_FORMAT, GroundJob, Paths
    from gstlo_cli.evaluate.rundir import load_checkpoint, read_json
    from gstlo_cli.ground.labeling import LabelingError, LabelingFunction
    from gstlo_cli.learn.config import ConfigError, LearnerConfig
    from gstlo_cli.learn.first_occupancy import FirstOccupancyNet

    root = Path(root)
    if not root.is_dir():
        raise SolveError(f"{root}: no such run directory")
    paths = Paths(root)
    try:
        job = GroundJob.from_json(read_json(paths.job, "run description"))
    except RunDirError as exc:
        text = str(exc)
        raise SolveError(text if str(paths.job) in text else f"{paths.job}: {text}") from None
    except (TypeError, AttributeError) as exc:
        raise SolveError(f"{paths.job}: damaged run description ({exc})") from None
    try:
        config = LearnerConfig.load(paths.config)
    except FileNotFoundError:
        raise SolveError(f"{paths.config}: missing (learner config)") from None
    except ConfigError as exc:
        raise SolveError(f"{paths.config}: {exc}") from None
    if not paths.labeling.exists():
        raise SolveError(
            f"{paths.labeling}: missing: the run has no labeling yet (it writes one when "
            "`gstlo ground` ends)"
        )
    try:
        labeling = LabelingFunction.load(paths.labeling)
    except LabelingError as exc:
        raise SolveError(str(exc)) from None
    try:
        state = load_checkpoint(paths.checkpoint)
    except RunDirError as exc:
        raise SolveError(str(exc)) from None
    if not isinstance(state, dict) or state.get("format") != RUN_FORMAT:
        raise SolveError(f"{paths.checkpoint}: not a gstlo checkpoint (format {RUN_FORMAT!r})")
    try:
        grounder = state["grounder"]
        net_state = grounder["ff"]["net"]
        state_obs = grounder["si_obs"].numpy()
    except (KeyError, TypeError, AttributeError) as exc:
        raise SolveError(f"{paths.checkpoint}: damaged checkpoint (missing {exc})") from None
    try:
        from gstlo_cli.envs import make
        from gstlo_cli.envs.errors import EnvOptionError

        probe = make(job.env, **job.env_options)
    except (EnvOptionError, TypeError, ValueError) as exc:
        raise SolveError(f"{paths.job}: cannot make its environment: {exc}") from None
    obs_shape = tuple(int(x) for x in probe.observation_space.shape)
    n_actions = int(probe.action_space.n)
    probe.close()
    if state_obs.ndim != 4 or tuple(state_obs.shape[1:]) != obs_shape:
        raise SolveError(
            f"{paths.checkpoint}: important states of shape {tuple(state_obs.shape[1:])} do "
            f"not fit the environment's observations {obs_shape}"
        )
    weights = [k for k in net_state if k.startswith("head.") and k.endswith(".weight")]
    if not weights:
        raise SolveError(f"{paths.checkpoint}: damaged checkpoint (no FF output layer)")
    last = max(weights, key=lambda k: int(k.split(".")[1]))
    rows = int(net_state[last].shape[0])
    if rows % n_actions:
        raise SolveError(
            f"{paths.checkpoint}: FF output of {rows} rows does not fit {n_actions} actions"
        )
    ff_cfg = dataclasses.replace(config.ff, max_heads=rows // n_actions)
    net = FirstOccupancyNet(
        obs_shape,
        n_actions,
        ff_cfg.max_heads,
        tuple(ff_cfg.hidden_sizes),
        ff_cfg.embed_dim,
        ff_cfg.arch,
    )
    try:
        net.load_state_dict(net_state)
    except (RuntimeError, KeyError, TypeError) as exc:
        raise SolveError(f"{paths.checkpoint}: FF weights do not fit its config: {exc}") from None
    net.eval()
    headed = getattr(labeling, "headed", len(labeling.state_embeddings))
    bad = [i for i in labeling.symbols if i < headed and i >= min(len(state_obs), ff_cfg.max_heads)]
    if headed > len(state_obs):
        bad = sorted(set(bad) | {i for i in labeling.symbols if len(state_obs) <= i < headed})
    if bad:
        raise SolveError(
            f"{paths.labeling}: names important states {bad}, which the checkpoint lacks"
        )

    @torch.no_grad()
    def ff_values(obs: np.ndarray) -> np.ndarray:
        return net(torch.as_tensor(np.asarray(obs))).numpy()

    return Solver(
        env=job.env,
        env_options=dict(job.env_options),
        ff_values=ff_values,
        labeling=labeling,
        state_obs=state_obs,
        gamma=float(ff_cfg.gamma),
        indicator=str(ff_cfg.indicator),
        training_tasks=list(job.tasks),
        epsilon=float(config.ff.epsilon_guide),
        stage_step_limit=int(config.stage_step_limit),
        allow_ambiguous=allow_ambiguous,
        root=root,
    )


def solve_tasks(
    solver: Solver, tasks: Sequence[Any], settings: SolveSettings | None = None
) -> list[TaskReport]:
    """Solve each task (all are checked first, so a refusal comes before any episode)."""
    formulas = [solver.check_task(t) for t in tasks]
    return [solver.solve(f, settings) for f in formulas]


def report_json(
    solver: Solver,
    reports: Sequence[TaskReport],
    mode: str,
    settings: SolveSettings,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON of ``gstlo solve``."""
    return {
        "run_dir": str(solver.root) if solver.root is not None else None,
        "env": solver.env,
        "env_options": solver.env_options,
        "mode": mode,
        "grounded": solver.grounded,
        "training_tasks": solver.training_tasks,
        "settings": dataclasses.asdict(settings),
        **(dict(extra) if extra else {}),
        "tasks": [r.to_json() for r in reports],
        "overall": overall(reports),
    }
