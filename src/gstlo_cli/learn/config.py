"""One typed configuration for a GSTLO run (Algorithm 1, Appendix E, Table I).

``LearnerConfig`` holds every hyperparameter of the learner; its nested sections are the
configs of the parts (``representation``, ``importance``, ``ff``, ``ppo``). Every part of
Algorithm 1 has a switch here to turn it off for the ablations (``pre_fr``, ``exploration``,
``guidance``, ``representation.kind``, ``importance.l1_penalty``, ``importance.next_rule``).

Round trip: ``to_dict`` / ``from_dict`` (JSON-able, nested), ``to_toml`` / ``from_toml`` (one
``[table]`` per section). TOML has no null: ``None`` is written as the string ``"none"`` and read
back as None for fields that may be None. ``validate`` (run by ``from_dict`` and the grounder)
raises ``ConfigError`` naming the dotted key, e.g. ``importance.kappa``.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

from gstlo_cli.learn.exploration import PPOConfig
from gstlo_cli.learn.first_occupancy import FFConfig
from gstlo_cli.learn.importance import ImportanceConfig
from gstlo_cli.learn.representation import (
    GENERAL_POSITIVE_PAIRS,
    PositivePairs,
    RepresentationConfig,
)

Exploration = Literal["ppo", "random"]
Guidance = Literal["ff", "none", "options"]
FullyDiscovered = Literal["candidates", "next_states"]


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"config key {key!r}: {reason}")
        self.key = key
        self.reason = reason


class ConfigFile:
    """TOML / JSON round trip and validation on load, shared by every run config
    (``LearnerConfig`` and the baselines' configs): subclasses are dataclasses with a
    ``validate()`` that raises ``ConfigError``; nested dataclass fields become TOML tables."""

    def validate(self) -> None:
        """Raise ``ConfigError`` for values out of range."""

    def to_dict(self) -> dict[str, Any]:
        return dataclass_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ConfigFile:
        if not isinstance(data, dict):
            raise ConfigError("<root>", f"expected a table/object, got {type(data).__name__}")
        cfg = dataclass_from_dict(cls, data, "")
        cfg.validate()
        return cfg

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> ConfigFile:
        return cls.from_dict(parse_table(text, "JSON"))

    def to_toml(self) -> str:
        data = self.to_dict()
        top = [f"{k} = {toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
        parts = ["\n".join(top)]
        for k, v in data.items():
            if isinstance(v, dict):
                body = "\n".join(f"{kk} = {toml_value(vv)}" for kk, vv in v.items())
                parts.append(f"[{k}]\n{body}")
        return "\n\n".join(parts) + "\n"

    @classmethod
    def from_toml(cls, text: str) -> ConfigFile:
        return cls.from_dict(parse_table(text, "TOML"))

    @classmethod
    def load(cls, path: str | Path) -> ConfigFile:
        """Read a ``.toml`` or ``.json`` file."""
        return cls.from_dict(read_table(path))


_PARSERS = {
    "JSON": (json.loads, json.JSONDecodeError),
    "TOML": (tomllib.loads, tomllib.TOMLDecodeError),
}


def parse_table(text: str, kind: str, source: Path | None = None) -> Any:
    """``text`` parsed as ``kind`` ("TOML" or "JSON"); ``ConfigError`` (naming ``source`` when
    given) when it does not parse."""
    loads, error = _PARSERS[kind]
    try:
        return loads(text)
    except error as exc:
        where = f"{source} is " if source is not None else ""
        raise ConfigError("<root>", f"{where}not valid {kind}: {exc}") from exc


def read_table(path: str | Path) -> dict[str, Any]:
    """The table of a ``.toml`` or ``.json`` config file, unchecked (``ConfigError`` when the
    file cannot be read or parsed, naming the file)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError("<file>", f"cannot read {p}: {exc.strerror}") from exc
    data = parse_table(text, "JSON" if p.suffix.lower() == ".json" else "TOML", p)
    if not isinstance(data, dict):
        raise ConfigError("<root>", f"{p}: expected a table/object, got {type(data).__name__}")
    return data


def merge_tables(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``base`` with the values of ``over`` on top, nested tables merged key by key."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_tables(out[key], value)
        else:
            out[key] = value
    return out


def flatten_table(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Dotted keys (``ppo.lr``) for the values of a nested table."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out.update(flatten_table(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


#: Environments whose view shows each cell one way (the agent's cell is all that changes), where
#: the necessary and before-end rules of ``learn.proven`` are exact (``necessary_states``).
ONE_VIEW_ENVS = ("letter",)

#: Environments where ``pi_exp`` learns from raw advantages (``ppo.norm_adv`` false): Room, where
#: the successes they bring give more end states (measured: docs/benchmarks.md, "Room with raw
#: advantages"). Elsewhere advantages are normalised per minibatch (CleanRL's default).
RAW_ADVANTAGE_ENVS = ("room",)

#: Environments whose whole-map view makes one cell several images (a key picked up, a lock
#: opened), where the copies of a state are merged: ``similarity`` is ``COPY_SIMILARITY`` and
#: ``f_theta`` learns from ``static_swap`` pairs (``representation.positive_pairs``). Measured in
#: Room side by side (docs/benchmarks.md, "Copies merged in Room"). Elsewhere ``similarity`` is
#: ``GENERAL_SIMILARITY`` and the pairs ``representation.GENERAL_POSITIVE_PAIRS`` ("augment").
COPY_ENVS = ("room",)
GENERAL_SIMILARITY = 0.9
COPY_SIMILARITY = 0.75
COPY_POSITIVE_PAIRS: PositivePairs = "static_swap"


@dataclass
class LearnerConfig(ConfigFile):
    """Hyperparameters of the GSTLO learner (Algorithm 1); defaults follow the paper."""

    train_every: int = 5
    """T: completed episodes per parallel environment between training periods (a period
    starts after T x (number of environments over all tasks) completed episodes; the paper
    runs one episode at a time)."""
    rounds_without_discovery: int = 20
    """K: conditioned trajectories at the working node without a new next state before it is
    fully discovered (Section IV-B: "collecting K more trajectories ...")."""
    fully_discovered: FullyDiscovered = "candidates"
    """What the K trajectories of ``rounds_without_discovery`` must not change. The paper: a
    node is fully discovered when K more conditioned trajectories "cannot make the agent
    discover more important states next to v_w". "candidates": no new candidate (a state with
    importance >= kappa not yet held for the node) in K trajectories. "next_states": the next
    states chosen among the candidates (``importance.next_states``, recomputed every training
    period once the node has min_positive_per_node positives) stayed the same for K
    trajectories; a node other than v0 whose choice named none for max_stale_trajectories
    trajectories is given up on. Candidates that trickle in without changing the choice then
    stop holding a node open: in the 6 runs of seed 4 of the 9 x 9 / 7-letter protocol, 35 % of
    the 6 M environment steps went to nodes that were given up on in the end, one of them for
    330 k steps while a new candidate came every 7 to 27 k steps. Off by default: on the 12
    cells of seeds 3 and 4 of that protocol side by side it gave 0.61 against 0.70 (mean
    difference -0.10, 95 % bootstrap interval -0.21 to +0.04; 2 higher, 3 equal, 7 lower) with
    fewer important states (105 against 128). On MiniHack the choice of a period costs about
    25 s (embedding the cut positives; docs/benchmarks.md)."""
    similarity: float | None = None
    """kappa of eq. 7 and of pre_FR: cosine similarity of f_theta at which two states are one.
    None: decided by the environment (``for_env``): ``COPY_SIMILARITY`` (0.75) in ``COPY_ENVS``
    (Room, since 2026-12-22), ``GENERAL_SIMILARITY`` (0.9) elsewhere and wherever no
    environment decides (``resolved``)."""
    pre_fr: bool = True
    """pre_FR of eq. 6; False uses whole trajectories (Baseline-1 of the ablations)."""
    exploration: Exploration = "ppo"
    """pi_exp after the working node: "ppo" (GRU, recurrent PPO) or "random" (Fig. 12 ablation)."""
    guidance: Guidance = "ff"
    """How the path v0 -> working node is followed: "ff" (greedy FF heads, Algorithm 1 line 8)
    or "none" (pi_exp from the start; a trajectory is conditioned when it passes the path's
    important states in order by itself) or "options" (one separately trained option per
    learned subgoal instead of FF: the Fig. 11 ablation, ``learn.options``)."""
    ff_final_updates: int = 2000
    """F_theta steps on B_P and B_N once every task is fully rebuilt (no environment steps), so
    the heads of the last states found are trained before zero-shot use (paper silent)."""
    stage_step_limit: int = 60
    """Steps allowed to reach each important state of the path under FF guidance; on failure
    the episode goes on with pi_exp and is not conditioned on the working node."""
    min_positive_per_node: int = 10
    """Conditioned positive trajectories needed before a working node can be closed."""
    leaf_fraction: float = 0.5
    """A working node is joined to vT when at least this fraction of the episodes that reached
    its important state succeeded right there."""
    leaf_min_arrivals: int = 5
    """Arrivals at the working node's important state needed before the leaf test is made."""
    max_node_trajectories: int = 4000
    """Conditioned trajectories after which a working node with no next state is given up on."""
    borrow_negatives: bool = True
    """When fewer than importance.min_positive trajectories conditioned on the working node
    failed (pi_exp has learned to finish the task from there, so eq. 5 has nothing to contrast
    with), other stored failures of the task that pass the node's path in order are used too,
    cut where they reach its state (``Grounder._borrowed``); False: only the node's own."""
    borrow_positives: bool = False
    """Stored successes of the task not collected for the working node that pass its path's
    important states in order are positives of eq. 5 there too, cut where they reach its state,
    and count towards min_positive_per_node (``Grounder._borrowed``; not at a reopened node,
    whose positives must avoid its known children). The successes from which a node's parent
    chose it as a child already show what comes after it; without them a node waits for
    pi_exp's own successes from there. Paper: "trajectories conditioned on the current working
    node", which guidance "none" already reads as "passing its path in order". Off by default:
    nodes expand sooner, but on the 9 x 9 / 7-letter protocol at 1 M steps the 18 cells of seeds
    0 to 2 side by side gave 0.73 with it and 0.69 without (mean difference +0.04, 95 %
    bootstrap interval -0.05 to +0.13; 7 higher, 7 equal, 4 lower), and two Room runs
    (11 x 11, 2 M steps) lost 0.20 each (README, benchmark table)."""
    max_stale_trajectories: int = 400
    """A working node other than v0 with at least min_positive_per_node conditioned positives,
    candidates but no next state among them, and no new candidate in this many conditioned
    trajectories is given up on (before max_node_trajectories); so is a reopened node whose
    first this many conditioned trajectories held fewer than importance.min_positive
    successes that avoided its known children."""
    node_turn_steps: int = 0
    """Environment steps a working node may hold before it is put back into the frontier
    unclosed and another frontier node works (``RebuiltFSM.defer``); 0 turns it off (the
    paper: a working node works until it is fully discovered). A deferred node keeps its
    stored runs, its counts of positives, arrivals and conditioned trajectories (so
    ``max_node_trajectories`` counts all its turns), and finds its candidates afresh when it is
    drawn again. Why (paper silent): in the 9 x 9 / 7-letter protocol the 1 M steps ran out with
    the trees incomplete in 10 of 12 runs, and single nodes held the budget for 150 k to 500 k
    steps while others waited in the frontier (a node starved of successes, or one with
    candidates but no cover of them). Measured at 50,000 on the 12 cells of seeds 3 and 4 of
    that protocol side by side with the default (2026-12-17): 0.79 against 0.70, mean
    difference +0.08, 95 % bootstrap interval +0.02 to +0.14, 5 higher, 7 equal, 0 lower; but
    over all 30 cells (seeds 0 to 4), against the default rerun at the same learner: 0.78
    against 0.75, +0.03, interval -0.01 to +0.08, 9 higher, 17 equal, 4 lower. No effect
    shown, so it is off (docs/benchmarks.md)."""
    end_states: bool = True
    """Count the last observations of stored successes as important states too
    (``learn.proven``; not in the paper): a success ends where the task completed, and a task
    completes only at a state where some symbol holds. Like ``necessary_states``, they are read
    from ``B_P`` when the run is evaluated (and kept, ``keep_proven_every``) and change nothing
    the learner does; they count in
    the grounding accuracy (``accuracy_rebuilt`` leaves them out), get symbols by agreement
    with the stored trajectories (``ground.matching.extend``) and join the labeling function,
    but have no FF head (so ``gstlo solve`` cannot go to them). False (with
    ``necessary_states`` false): only the rebuilt FSMs' important states, the paper's method."""
    necessary_states: bool | None = None
    """Count as important states too the observations that every stored success of a task
    visits, when there are no more of them than the task has symbols that every word holds,
    and the same for the successes that end at one end state (``learn.proven``: necessary and
    before-end states; not in the paper); see ``end_states``.

    None (the default) picks by environment (``for_env``, which a run applies before it saves
    its config): on in Letter World, off in Room and MiniHack. The two rules are exact only
    where each symbol holds at one observation and nothing else is common to the successes.
    Letter World's view changes with the agent's cell alone. In Room a key held makes one cell
    several views, and one Room run (``(c|a|d)&(b;e)``, ``ppo.norm_adv = false``, 2026-12-18)
    took two cells of the way through the green lock as before-end states. In MiniHack the rules
    took only start views (now refused, ``learn.proven.provable``). Neither rule added a symbol
    in any Room or MiniHack run measured. A ``Grounder`` given none reads it as off."""
    keep_proven_every: int = 20_000
    """Every this many environment steps the grounder keeps the proven states of the moment
    (``Grounder.kept``, saved in checkpoints): a state proven once stays a subgoal state after
    the successes that showed it leave ``B_P``. 0: only the proven states of the successes
    stored at each evaluation. A cadence of the learner's own (not the metrics'), so that a
    run's result does not depend on how often it is evaluated, and a resumed run keeps what
    the uninterrupted one keeps."""
    agreement_states: bool = True
    """Count as important states too the groups of stored observations that the agreement
    search singles out for each symbol (``learn.agreement``; not in the paper): the one-to-one
    map of symbols to groups that explains the most stored success bits (the task monitor over
    each stored trajectory must complete exactly at a success's last step and never in a
    failure), where no other group could take a symbol's place with the rest held fixed.
    Like the proven states, they change nothing the learner does, count in ``accuracy`` (not
    in ``accuracy_rebuilt``), are named by agreement (``ground.matching.extend``) and join the
    labeling function without an FF head."""
    agreement_every: int = 1_000_000
    """Environment steps between agreement searches (a cadence of the learner's own, saved in
    checkpoints); a run also searches when it is evaluated at its end. 0: only at the end."""
    agreement_candidates: int = 300
    """The search groups the this-many distinct stored images that the most stored successes
    visit (``learn.agreement``)."""
    agreement_trajectories: int = 300
    """The search reads the latest this-many stored successes and as many failures of each
    task."""
    agreement_restarts: int = 32
    """Starts of the search's coordinate ascent (it stops at the first map that explains every
    trajectory read). 32, not 8: on 24 Room checkpoints searched with the runs' own draws, 8
    starts found a map that explains everything on 14 and 32 on 17, and the mean accuracy went
    from 0.87 to 0.93, for 964 s of search in all against 599 s (docs/benchmarks.md)."""
    agreement_views: int = 3
    """The most groups of observations (views that ``f_theta`` keeps apart) one symbol may
    take in the search."""
    agreement_warm: bool = True
    """Start each agreement search from the map the last one found (its groups' head images,
    saved in checkpoints; ``learn.agreement``, "Warm start"), before its random starts. Off:
    every search starts afresh, as before 2026-12-22's eighth session. A run directory saved
    before then reads it as on when resumed (its config lacks the key)."""
    agreement_by_ending: bool = True
    """Keep the successes by how they end, beside ``B_P``, and read them so
    (``buffers.EndingReserve``, ``agreement._by_ending``; not in the paper): each task's
    successes are read in turns over the images they end on, the latest of each first, so a
    way of completing a task that was taken a few times is read after ``B_P`` has dropped it.
    For the agreement search only; the learner never reads the reserve. Off: the latest
    ``agreement_trajectories`` successes of ``B_P``, as before 2026-12-23."""
    agreement_settle: bool = True
    """Settle the ties of the agreement search on everything stored (``learn.agreement``,
    "Ties settled on everything stored"; not in the paper): when the best map explains every
    trajectory read, the groups that tie in one place on the trajectories read are tried on
    every stored trajectory, and the one of them that alone explains them all (the rest of
    the map fixed) is claimed. It only adds claims; the map and the next search's warm start
    are unchanged. Off: ties claim nothing, as before 2026-12-24's twelfth session."""
    agreement_reserve_states: int = 60_000
    """Observations the reserve of successes (``agreement_by_ending``) holds at most."""
    agreement_reserve_mib: float | None = 256.0
    """Memory the reserve may take at most, in MiB of observations (None: no limit); 256 MiB
    are about 3,400 of MiniHack's 160 x 160 x 3 images."""
    agreement_min: float = 1.0
    """A map that explains less than this fraction of the trajectories read claims nothing.
    In a deterministic environment the true map explains every one (when each symbol's views
    form one group). On the 18 Room checkpoints measured, 8 of the 10 maps found below 1 (0.72
    to 0.998) would have claimed some state that is no letter of its symbols, and none of the 8
    maps at 1 did."""
    reopen_incomplete: bool = True
    """Once every task's tree is closed, put back into the frontier (once) each node with fewer
    children than the task language's shape allows at its depth (``RebuiltFSM.incomplete_nodes``:
    a branch pi_exp never took, e.g. the long branch of ``(g&e|d&b)&a&c|f`` after every success
    took ``f``). At a reopened node pi_exp is rewarded only for successes that avoid the
    node's known children, and only those successes are positives of eq. 5 (paper silent)."""
    reopen_reset_policy: bool = True
    """Re-initialise pi_exp when a node is reopened (the old policy heads straight for the
    known children); False keeps training the old one on the new reward."""
    restart_unmatched: int = 3
    """Rebuild again, at most this many times, when every task's tree is closed but no
    labeling fits them under the exact reading of the matching (a complete tree that holds
    every task word; ``ground.matching``), and the budget is not spent: the trees so far are
    kept in the log (event ``restarted``), pi_exp is re-initialised, and a fresh tree grows
    from ``v0`` with ``S_I``, the FF heads, ``f_theta`` and the buffers kept (paper silent: it
    stops when the tree is complete). 0 stops at the first complete tree, as before
    2026-12-15; the 9 x 9 run of ``(g&e|d&b)&a&c|f`` stopped so at 185 k of its 1 M steps
    with 3 letters of 7 found."""
    max_important_states: int | None = None
    """Size of S_I (and of the FF heads); None: twice the number of task symbols, at least that
    number + 2. The spare heads are for states that are no symbols: a 9 x 9 run of
    ``(f|a|d)&(b|g|c;e)`` held 3 of them with the old spare of 2, so ``S_I`` was full and the
    letter ``c`` found at its reopened ``v0`` could not be added (an FF head is one more row of
    the FF network's output layer)."""
    buffer_capacity_states: int = 300_000
    """Observations each of B_P and B_N holds at most (oldest trajectories dropped)."""
    buffer_capacity_mib: float | None = 2048.0
    """Memory each of B_P and B_N may take at most, in MiB of observations (None: no limit).
    300,000 of MiniHack's 160 x 160 x 3 images are 23 GiB per buffer, more than a 24 GiB
    machine holds, and a 30 k-step MiniHack run already wrote a 2.5 GB checkpoint; 2 GiB keeps
    about 28,000 of them (the grids of Letter and Room World never reach it)."""
    max_episode_steps: int = 1000
    """Initial per-environment episode storage; grows if an episode is longer."""
    metrics_every: int = 5000
    """Environment steps between calls of the metrics hook."""
    success_reward: float = 10.0
    """Reward R_F given to pi_exp for a successful episode (Table I), from the success bit."""
    device: str = "cpu"
    """torch device of every network."""
    representation: RepresentationConfig = field(default_factory=RepresentationConfig)
    """f_theta (Section IV-C1)."""
    importance: ImportanceConfig = field(default_factory=ImportanceConfig)
    """L_omega and discovery (eq. 5)."""
    ff: FFConfig = field(default_factory=FFConfig)
    """First-occupancy features F_theta (Appendix A, eq. 7, 8)."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """pi_exp and recurrent PPO (Section IV-C2, Table I)."""

    def for_env(self, env: str) -> LearnerConfig:
        """This config with the settings left to the environment (none) decided for ``env``:
        ``necessary_states`` on for the environments in ``ONE_VIEW_ENVS``, ``ppo.norm_adv`` off
        for those in ``RAW_ADVANTAGE_ENVS``, ``similarity`` and ``representation.positive_pairs``
        for copies merged in ``COPY_ENVS``."""
        out = self._copies_decided(merge=env in COPY_ENVS)
        if out.necessary_states is None:
            out = dataclasses.replace(out, necessary_states=env in ONE_VIEW_ENVS)
        if out.ppo.norm_adv is None:
            ppo = dataclasses.replace(out.ppo, norm_adv=env not in RAW_ADVANTAGE_ENVS)
            out = dataclasses.replace(out, ppo=ppo)
        return out

    def resolved(self) -> LearnerConfig:
        """This config with ``similarity`` and ``representation.positive_pairs`` that no
        environment decided (None) at their general values: for a learner built without
        ``for_env`` (the library's ``Grounder`` on any vector environment)."""
        return self._copies_decided(merge=False)

    def _copies_decided(self, merge: bool) -> LearnerConfig:
        """``similarity`` and ``representation.positive_pairs`` left open (None) decided:
        copies merged (``COPY_ENVS``) or not."""
        out = self
        if out.similarity is None:
            sim = COPY_SIMILARITY if merge else GENERAL_SIMILARITY
            out = dataclasses.replace(out, similarity=sim)
        if out.representation.positive_pairs is None:
            pairs = COPY_POSITIVE_PAIRS if merge else GENERAL_POSITIVE_PAIRS
            rep = dataclasses.replace(out.representation, positive_pairs=pairs)
            out = dataclasses.replace(out, representation=rep)
        return out

    # -- validation --------------------------------------------------------------------------

    def validate(self) -> None:
        """Raise ``ConfigError`` for values out of range (types are checked by ``from_dict``)."""
        _positive(self, "", ["train_every", "rounds_without_discovery", "stage_step_limit"])
        _positive(self, "", ["min_positive_per_node", "leaf_min_arrivals", "max_node_trajectories"])
        _positive(self, "", ["max_stale_trajectories"])
        _positive(self, "", ["buffer_capacity_states", "max_episode_steps", "metrics_every"])
        if self.buffer_capacity_mib is not None and not self.buffer_capacity_mib > 0:
            raise ConfigError("buffer_capacity_mib", "must be > 0 or none")
        if self.keep_proven_every < 0:
            raise ConfigError("keep_proven_every", "must be >= 0 (0 turns it off)")
        if self.agreement_every < 0:
            raise ConfigError("agreement_every", "must be >= 0 (0: only at a run's end)")
        _positive(
            self,
            "",
            [
                "agreement_candidates",
                "agreement_trajectories",
                "agreement_restarts",
                "agreement_views",
            ],
        )
        _unit_interval(self, "", ["agreement_min"])
        _positive(self, "", ["agreement_reserve_states"])
        if self.agreement_reserve_mib is not None and not self.agreement_reserve_mib > 0:
            raise ConfigError("agreement_reserve_mib", "must be > 0 or none")
        if self.node_turn_steps < 0:
            raise ConfigError("node_turn_steps", "must be >= 0 (0 turns it off)")
        if self.restart_unmatched < 0:
            raise ConfigError("restart_unmatched", "must be >= 0 (0 turns it off)")
        _unit_interval(self, "", ["leaf_fraction"])
        if self.similarity is not None:
            _unit_interval(self, "", ["similarity"])
        if self.ff_final_updates < 0:
            raise ConfigError("ff_final_updates", "must be >= 0")
        if self.max_important_states is not None and self.max_important_states < 1:
            raise ConfigError("max_important_states", "must be >= 1 or none")
        _choice(self, "", "exploration", ("ppo", "random"))
        _choice(self, "", "guidance", ("ff", "none", "options"))
        _choice(self, "", "fully_discovered", ("candidates", "next_states"))
        r = self.representation
        _choice(r, "representation.", "kind", ("infonce", "pixels"))
        if r.positive_pairs is not None:
            _choice(r, "representation.", "positive_pairs", get_args(PositivePairs))
        _unit_interval(r, "representation.", ["swap_fraction"])
        if not 0 <= r.static_tolerance <= 255:
            raise ConfigError("representation.static_tolerance", "must be in 0..255")
        _positive(r, "representation.", ["embed_dim", "batch_size"])
        if r.dim is not None and r.dim < 1:
            raise ConfigError("representation.dim", "must be >= 1 or none")
        if r.temperature <= 0:
            raise ConfigError("representation.temperature", "must be > 0")
        if r.lr <= 0:
            raise ConfigError("representation.lr", "must be > 0")
        if r.steps_per_round < 0 or r.warmup_steps < 0:
            raise ConfigError("representation.steps_per_round", "steps must be >= 0")
        i = self.importance
        _unit_interval(
            i, "importance.", ["gamma", "kappa", "coverage", "peak_fraction", "min_lift"]
        )
        _positive(i, "importance.", ["pairs_per_step", "max_trajectories", "min_positive"])
        if i.max_cover_size is not None and i.max_cover_size < 1:
            raise ConfigError("importance.max_cover_size", "must be >= 1 or none")
        _choice(i, "importance.", "next_rule", ("cover", "importance"))
        _choice(i, "importance.", "discount_by", ("time", "position"))
        _choice(i, "importance.", "cover_tie_break", ("coverage", "earliest"))
        if i.l1_penalty < 0:
            raise ConfigError("importance.l1_penalty", "must be >= 0 (0 turns it off)")
        if i.lr <= 0:
            raise ConfigError("importance.lr", "must be > 0")
        _unit_interval(self.ff, "ff.", ["gamma", "epsilon_guide"])
        _positive(self.ff, "ff.", ["batch_size", "target_update_every"])
        if self.ppo.hidden_size is not None and self.ppo.hidden_size < 1:
            raise ConfigError("ppo.hidden_size", "must be >= 1 or none")
        if not self.ppo.novelty_bonus >= 0:
            raise ConfigError("ppo.novelty_bonus", "must be >= 0 (0 turns it off)")
        if not 0 <= self.ppo.novelty_alpha <= 1:
            raise ConfigError("ppo.novelty_alpha", "must be in 0..1 (0: the plain count bonus)")
        if not 10 <= self.ppo.novelty_table_bits <= 30:
            raise ConfigError("ppo.novelty_table_bits", "must be in 10..30")
        if not self.ppo.change_bonus >= 0:
            raise ConfigError("ppo.change_bonus", "must be >= 0 (0 turns it off)")
        if not self.ppo.change_step_limit > 0:
            raise ConfigError("ppo.change_step_limit", "must be > 0 (percentage points)")
        if not 0 <= self.ppo.change_tolerance <= 254:
            raise ConfigError("ppo.change_tolerance", "must be in 0..254")
        if not self.ppo.sil_coef >= 0:
            raise ConfigError("ppo.sil_coef", "must be >= 0 (0 turns it off)")
        if not self.ppo.sil_value_coef >= 0:
            raise ConfigError("ppo.sil_value_coef", "must be >= 0")
        _positive(self.ppo, "ppo.", ["sil_updates", "sil_episodes"])


# -- helpers -------------------------------------------------------------------------------


def dataclass_to_dict(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: dataclass_to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [dataclass_to_dict(x) for x in obj]
    return obj


def dataclass_from_dict(cls: type, data: dict[str, Any], prefix: str) -> Any:
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(prefix + unknown[0], f"unknown key (known: {', '.join(sorted(names))})")
    kwargs = {}
    for name in names & set(data):
        kwargs[name] = _coerce(hints[name], data[name], prefix + name)
    return cls(**kwargs)


def _coerce(tp: Any, value: Any, key: str) -> Any:
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a table, got {type(value).__name__}")
        return dataclass_from_dict(tp, value, key + ".")
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if type(None) in args and (value is None or value in ("none", "null")):
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(a, value, key)
            except ConfigError as exc:
                errors.append(exc.reason)
        raise ConfigError(key, "; ".join(errors) or "bad value")
    if origin is Literal:
        if value not in get_args(tp):
            choices = ", ".join(repr(a) for a in get_args(tp))
            raise ConfigError(key, f"must be one of {choices}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(key, f"expected a list, got {type(value).__name__}")
        (elem, *_rest) = get_args(tp)
        return tuple(_coerce(elem, v, f"{key}[{i}]") for i, v in enumerate(value))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(key, f"expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    return value


def toml_value(v: Any) -> str:
    if v is None:
        return '"none"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def _positive(obj: Any, prefix: str, names: list[str]) -> None:
    for n in names:
        if getattr(obj, n) < 1:
            raise ConfigError(prefix + n, f"must be >= 1, got {getattr(obj, n)!r}")


def _unit_interval(obj: Any, prefix: str, names: list[str]) -> None:
    for n in names:
        v = getattr(obj, n)
        if not 0.0 <= v <= 1.0:
            raise ConfigError(prefix + n, f"must lie in [0, 1], got {v!r}")


def _choice(obj: Any, prefix: str, name: str, choices: tuple[str, ...]) -> None:
    v = getattr(obj, name)
    if v not in choices:
        raise ConfigError(prefix + name, f"must be one of {', '.join(choices)}, got {v!r}")
