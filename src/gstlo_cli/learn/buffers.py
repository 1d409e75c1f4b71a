"""Positive and negative trajectory buffers ``B_P`` and ``B_N`` (Section IV-A, Algorithm 1 l. 11).

A trajectory is what the learner is allowed to keep of one episode: the observations
``s_1 .. s_T`` (uint8 images, the last one included), the actions ``a_1 .. a_{T-1}``, the success
bit ``l_k``, and bookkeeping of its own making: which task and which rebuilt-FSM node it was
collected for (the working node of Section IV-B) and the index at which the guidance by the FF
heads reached that node's important state (``cond_index``; -1 when guidance failed, so the
trajectory is not *conditioned on* the node). Nothing about true labels or positions is stored.

Capacity is counted in stored observations (images), because that is what costs memory; when a
buffer is full the oldest trajectories are dropped first. ``capacity_for`` turns a limit in
states and one in MiB into one capacity for a given observation shape: 300,000 states of a
Letter World grid (243 bytes each) are 70 MiB, but of MiniHack's 160 x 160 pixels 23 GiB, more
than this machine has, and every checkpoint writes the buffers. Sampling draws from a
caller-supplied ``numpy.random.Generator`` so runs are reproducible.
"""

from __future__ import annotations

import hashlib
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Trajectory:
    """One episode as the learner saw it.

    ``obs`` has one more row than ``actions``: ``obs[t + 1]`` is the state reached by
    ``actions[t]``.
    """

    obs: np.ndarray
    """uint8 [T, H, W, C]: every observation of the episode, the final one included."""
    actions: np.ndarray
    """int64 [T - 1]: the action taken in ``obs[t]``."""
    success: bool
    """The episode's binary task-completion label ``l_k``."""
    task: int
    """Index of the task (in the grounder's task list) the episode was run for."""
    node: str
    """Rebuilt-FSM node the episode was conditioned on (the working node when it started)."""
    cond_index: int
    """Index in ``obs`` where the node's important state was reached; -1 if it never was."""
    episode_id: int
    """Grounder-wide episode number (the observer's key together with a step index)."""
    stage_indices: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """int64 [len(path)]: index in ``obs`` where each important state of the path was reached."""
    novel: bool = False
    """Collected at a reopened node (``RebuiltFSM.reopen``) and, after reaching the node's
    state, it visited none of the node's children known then."""

    def __post_init__(self) -> None:
        if self.obs.ndim != 4 or self.obs.dtype != np.uint8:
            raise ValueError(
                f"Trajectory.obs must be uint8 [T, H, W, C], got {self.obs.dtype} {self.obs.shape}"
            )
        if self.actions.shape != (self.obs.shape[0] - 1,):
            raise ValueError(
                f"Trajectory.actions must have len(obs) - 1 = {self.obs.shape[0] - 1} entries, "
                f"got shape {self.actions.shape}"
            )
        if not -1 <= self.cond_index < self.obs.shape[0]:
            raise ValueError(
                f"Trajectory.cond_index {self.cond_index} outside [-1, {self.obs.shape[0]})"
            )

    @property
    def conditioned(self) -> bool:
        """True when the episode reached the important state of its node (Section IV-B)."""
        return self.cond_index >= 0

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    def to_dict(self) -> dict:
        """Arrays and plain values only (checkpoint-safe)."""
        return {
            "obs": self.obs,
            "actions": self.actions,
            "success": bool(self.success),
            "task": int(self.task),
            "node": str(self.node),
            "cond_index": int(self.cond_index),
            "episode_id": int(self.episode_id),
            "stage_indices": self.stage_indices,
            "novel": bool(self.novel),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Trajectory:
        return cls(
            obs=np.asarray(d["obs"], dtype=np.uint8),
            actions=np.asarray(d["actions"], dtype=np.int64),
            success=bool(d["success"]),
            task=int(d["task"]),
            node=str(d["node"]),
            cond_index=int(d["cond_index"]),
            episode_id=int(d["episode_id"]),
            stage_indices=np.asarray(d["stage_indices"], dtype=np.int64),
            novel=bool(d.get("novel", False)),
        )


def capacity_for(
    capacity_states: int, capacity_mib: float | None, obs_shape: tuple[int, ...]
) -> int:
    """Observations a buffer may hold: at most ``capacity_states``, and at most ``capacity_mib``
    MiB of uint8 observations of ``obs_shape`` (None: no memory limit); at least 1."""
    states = int(capacity_states)
    if capacity_mib is not None:
        per_obs = max(1, int(np.prod(obs_shape, dtype=np.int64)))
        states = min(states, int(float(capacity_mib) * 2**20) // per_obs)
    return max(1, states)


class TrajectoryBuffer:
    """A FIFO store of trajectories bounded by the number of observations it holds."""

    def __init__(self, capacity_states: int) -> None:
        if capacity_states < 1:
            raise ValueError(
                f"TrajectoryBuffer: capacity_states must be >= 1, got {capacity_states}"
            )
        self.capacity_states = int(capacity_states)
        self._items: deque[Trajectory] = deque()
        self._n_states = 0
        self.n_added = 0

    def __len__(self) -> int:
        return len(self._items)

    def __iter__(self) -> Iterator[Trajectory]:
        return iter(self._items)

    @property
    def n_states(self) -> int:
        """Observations held."""
        return self._n_states

    def add(self, traj: Trajectory) -> None:
        """Append ``traj``, dropping the oldest ones while over capacity (never ``traj``)."""
        self._items.append(traj)
        self._n_states += len(traj)
        self.n_added += 1
        while self._n_states > self.capacity_states and len(self._items) > 1:
            old = self._items.popleft()
            self._n_states -= len(old)

    def select(
        self, task: int | None = None, node: str | None = None, conditioned: bool | None = None
    ) -> list[Trajectory]:
        """Trajectories matching every filter given (Algorithm 1, line 16)."""
        return [
            t
            for t in self._items
            if (task is None or t.task == task)
            and (node is None or t.node == node)
            and (conditioned is None or t.conditioned == conditioned)
        ]

    def sample(self, n: int, rng: np.random.Generator) -> list[Trajectory]:
        """``n`` trajectories drawn uniformly with replacement (empty list when empty)."""
        if not self._items or n <= 0:
            return []
        idx = rng.integers(0, len(self._items), size=n)
        return [self._items[i] for i in idx]

    def state_dict(self) -> dict:
        """The buffer as a few flat arrays (``PACKED``): every trajectory's actions in one
        array, one entry per trajectory for the rest, and the observations as a list of each
        trajectory's own array (not copied).

        A checkpoint of a 1 M-step Letter run holds some 11,000 trajectories; saved as one
        dict of small arrays each, ``torch.save`` took 3.1 s of its 200 MB (every 50 k steps).
        The observations were one concatenated array until 2026-12-25 (``"packed/1"``, still
        loaded): a copy of every image, so a MiniHack run with 2 GiB buffers held twice that
        while it wrote a checkpoint, and again while it loaded one (the kernel killed such runs
        at 10.5 GB). One array per trajectory costs no copy either way, and some time where
        the trajectories are many and small (``bench/bench_checkpoint.py``, docs/benchmarks.md,
        "Checkpoints").
        """
        return _pack(list(self._items), self.capacity_states, self.n_added)

    def load_state_dict(self, state: dict) -> None:
        """Restore ``state_dict``'s output, or the list of ``Trajectory.to_dict`` of
        checkpoints written before the packed format (``"items"``)."""
        self.capacity_states = int(state["capacity_states"])
        self.n_added = int(state["n_added"])
        if "items" in state:
            self._items = deque(Trajectory.from_dict(d) for d in state["items"])
        elif state.get("format") in (PACKED, PACKED_V1):
            self._items = deque(_unpack(state))
        else:
            raise ValueError(f"TrajectoryBuffer: unknown state format {state.get('format')!r}")
        self._n_states = sum(len(t) for t in self._items)


def _pack(items: list[Trajectory], capacity_states: int, n_added: int) -> dict:
    """Trajectories as a few flat arrays (``PACKED``)."""
    head = {
        "format": PACKED,
        "capacity_states": int(capacity_states),
        "n_added": int(n_added),
        "n": len(items),
    }
    if not items:
        return head
    return {
        **head,
        "lengths": np.array([len(t) for t in items], dtype=np.int64),
        "obs": [np.ascontiguousarray(t.obs) for t in items],
        "actions": np.concatenate([t.actions for t in items]).astype(np.int64),
        "success": np.array([t.success for t in items], dtype=bool),
        "task": np.array([t.task for t in items], dtype=np.int64),
        "node": [str(t.node) for t in items],
        "cond_index": np.array([t.cond_index for t in items], dtype=np.int64),
        "episode_id": np.array([t.episode_id for t in items], dtype=np.int64),
        "stage_lengths": np.array([len(t.stage_indices) for t in items], dtype=np.int64),
        "stage_indices": np.concatenate([t.stage_indices for t in items]).astype(np.int64),
        "novel": np.array([t.novel for t in items], dtype=bool),
    }


PACKED = "packed/2"
"""``TrajectoryBuffer.state_dict``'s layout."""
PACKED_V1 = "packed/1"
"""The layout before 2026-12-25: the observations of every trajectory in one array."""


def ending_key(traj: Trajectory) -> tuple[int, bytes]:
    """How a trajectory ends, as the learner may see it: its task and the exact bytes of its
    last observation (a digest of them): the image in which the task completed, for a
    success."""
    return int(traj.task), hashlib.blake2b(traj.obs[-1].tobytes(), digest_size=16).digest()


class EndingReserve:
    """Successes kept by how they end, for the agreement search (``learn.agreement``) and, with
    ``ppo.sil_by_ending``, for ``pi_exp``'s self-imitation; not in the paper.

    Why (docs/benchmarks.md): ``B_P`` is a FIFO, so the successes of a rarely taken branch
    leave it. In Room's ``b&a|(d;e;c)`` the successes by ``d;e;c`` came while ``v0`` was
    reopened, and by 2 M steps none of the 4,181 stored successes ended on ``c``: no search over
    the stored trajectories could place ``d`` and ``e``.

    The reserve holds successes up to ``capacity_states`` observations. Each belongs to the
    class of its ``ending_key`` (its task and its last image, in which the task completed);
    when over capacity, the oldest success of the largest class goes (ties: the class whose
    oldest is oldest). So a way of completing a task that was taken a few times stays as long
    as any class is larger, and where every ending is its own (images that never repeat) the
    reserve is a FIFO.
    """

    def __init__(self, capacity_states: int) -> None:
        if capacity_states < 1:
            raise ValueError(f"EndingReserve: capacity_states must be >= 1, got {capacity_states}")
        self.capacity_states = int(capacity_states)
        self._classes: dict[tuple[int, bytes], deque[Trajectory]] = {}
        self._n_states = 0
        self.n_added = 0

    def __len__(self) -> int:
        return sum(len(q) for q in self._classes.values())

    def __iter__(self) -> Iterator[Trajectory]:
        """Every success held, oldest first."""
        return iter(sorted((t for q in self._classes.values() for t in q), key=_episode))

    @property
    def n_states(self) -> int:
        """Observations held."""
        return self._n_states

    @property
    def n_classes(self) -> int:
        return len(self._classes)

    def add(self, traj: Trajectory) -> None:
        """Keep the success ``traj``; over capacity, drop the oldest of the largest class (never
        ``traj`` itself while anything else is held)."""
        if not traj.success:
            raise ValueError("EndingReserve.add: only successes are kept")
        self._classes.setdefault(ending_key(traj), deque()).append(traj)
        self._n_states += len(traj)
        self.n_added += 1
        while self._n_states > self.capacity_states:
            key = max(
                (k for k, q in self._classes.items() if q[0] is not traj),
                key=lambda k: (len(self._classes[k]), -self._classes[k][0].episode_id),
                default=None,
            )
            if key is None:  # traj is all that is held
                break
            queue = self._classes[key]
            self._n_states -= len(queue.popleft())
            if not queue:
                del self._classes[key]

    def state_dict(self) -> dict:
        """``TrajectoryBuffer.state_dict``'s packed layout, oldest first."""
        return _pack(list(self), self.capacity_states, self.n_added)

    def load_state_dict(self, state: dict) -> None:
        if state.get("format") not in (PACKED, PACKED_V1):
            raise ValueError(f"EndingReserve: unknown state format {state.get('format')!r}")
        self.capacity_states = int(state["capacity_states"])
        self.n_added = int(state["n_added"])
        self._classes = {}
        for traj in _unpack(state):
            self._classes.setdefault(ending_key(traj), deque()).append(traj)
        self._n_states = sum(len(t) for q in self._classes.values() for t in q)


def _episode(traj: Trajectory) -> int:
    return traj.episode_id


def _unpack(state: dict) -> list[Trajectory]:
    n = int(state["n"])
    if n == 0:
        return []
    lengths = np.asarray(state["lengths"], dtype=np.int64)
    stage_lengths = np.asarray(state["stage_lengths"], dtype=np.int64)
    actions = np.asarray(state["actions"], dtype=np.int64)
    stages = np.asarray(state["stage_indices"], dtype=np.int64)
    o_end = np.cumsum(lengths)
    a_end = np.cumsum(lengths - 1)
    s_end = np.cumsum(stage_lengths)
    if isinstance(state["obs"], list):  # one array per trajectory, each its own memory
        own = [np.asarray(o, dtype=np.uint8) for o in state["obs"]]
        total = sum(len(o) for o in own)
        if len(own) != n or any(len(o) != m for o, m in zip(own, lengths, strict=False)):
            raise ValueError("TrajectoryBuffer: packed state with inconsistent lengths")
    else:  # "packed/1": slices of one array, copied so that dropping one frees its memory
        packed = np.asarray(state["obs"], dtype=np.uint8)
        total = len(packed)
        own = [packed[o_end[i] - lengths[i] : o_end[i]].copy() for i in range(n)]
    if len(lengths) != n or o_end[-1] != total or a_end[-1] != len(actions):
        raise ValueError("TrajectoryBuffer: packed state with inconsistent lengths")
    per_item = ("success", "task", "node", "cond_index", "episode_id", "novel")
    return [
        Trajectory.from_dict(
            {
                "obs": own[i],
                "actions": actions[a_end[i] - lengths[i] + 1 : a_end[i]].copy(),
                "stage_indices": stages[s_end[i] - stage_lengths[i] : s_end[i]].copy(),
                **{key: state[key][i] for key in per_item},
            }
        )
        for i in range(n)
    ]


def choose(items: list, n: int, rng: np.random.Generator) -> list:
    """Up to ``n`` distinct items drawn uniformly without replacement, in drawing order."""
    if len(items) <= n:
        return list(items)
    idx = rng.choice(len(items), size=n, replace=False)
    return [items[i] for i in idx]


def sample_transitions(
    trajectories: list[Trajectory], n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` transitions ``(s_t, a_t, s_{t+1})`` drawn uniformly over all steps of ``trajectories``.

    Returns ``(obs [n, H, W, C], actions [n], next_obs [n, H, W, C])`` (Algorithm 1, line 23).
    """
    lengths = np.array([len(t.actions) for t in trajectories], dtype=np.int64)
    keep = np.flatnonzero(lengths > 0)
    if keep.size == 0:
        raise ValueError("sample_transitions: no trajectory has a transition")
    lengths = lengths[keep]
    cum = np.cumsum(lengths)
    flat = rng.integers(0, int(cum[-1]), size=n)
    which = np.searchsorted(cum, flat, side="right")
    step = flat - (cum[which] - lengths[which])
    obs = np.stack([trajectories[keep[w]].obs[s] for w, s in zip(which, step, strict=True)])
    nxt = np.stack([trajectories[keep[w]].obs[s + 1] for w, s in zip(which, step, strict=True)])
    act = np.array(
        [trajectories[keep[w]].actions[s] for w, s in zip(which, step, strict=True)], dtype=np.int64
    )
    return obs, act, nxt
