"""The evaluator's record of true labels, kept apart from the learner (DESIGN.md sections 4, 7).

The grounder hands every raw ``info`` of its vector environments to an observer and never reads
them itself. :class:`TruthRecorder` keeps, for every state of every episode, the true label set
(as a bit mask over the map's symbols) and the agent's position, so that an important state
found at ``(episode_id, t)`` can be judged later: which symbols truly hold there, and where on
the map it is.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from gstlo_cli.learn.grounder import Observer, obs_keys


class TruthRecorder(Observer):
    """Records true labels and positions per (episode, state) from the vector env infos.

    Expects the layout of ``gstlo_cli.envs.make_vector``: ``info["labels"]`` bool [B, S] and
    ``info["agent_pos"]`` int [B, 2] of the returned observation, and ``info["final_info"]`` with
    the same keys for the last state of episodes that ended at this step.
    """

    def __init__(self, symbols: Sequence[str]) -> None:
        self.symbols = tuple(symbols)
        if len(self.symbols) > 62:
            raise ValueError("TruthRecorder keeps label sets as 64-bit masks: at most 62 symbols")
        self._weights = (1 << np.arange(len(self.symbols), dtype=np.int64)).astype(np.int64)
        # Append-only log of (episode, t, label mask, row, col), one numpy block per vector step;
        # indexed lazily when the evaluator asks.
        self._blocks: list[np.ndarray] = []
        self._sorted: tuple[np.ndarray, np.ndarray] | None = None
        """(sorted ``episode << 20 | t`` keys, the log's rows in that order): the index that
        ``labels_at``, ``position_at`` and ``masks_at`` read (states ``t < 2 ** 20``)."""
        self.important: dict[int, tuple[int, int]] = {}
        """S_I index -> (episode_id, t) of its representative observation."""
        self._running: dict[int, np.ndarray] = {}
        """task -> int64 [B]: the union of the label masks of each env's episode so far."""
        self._touched: dict[int, deque[int]] = {}
        """task -> the number of distinct symbols that held in each of its last 100 ended
        episodes (``symbols_per_episode``)."""

    def _masks(self, labels) -> np.ndarray:
        """int64 [B]: each row's label set as a bit mask over ``symbols``."""
        return np.asarray(labels, dtype=bool).astype(np.int64) @ self._weights

    def _log(self, episodes, steps, masks, positions) -> None:
        block = np.empty((len(masks), 5), dtype=np.int64)
        block[:, 0] = episodes
        block[:, 1] = steps
        block[:, 2] = masks
        block[:, 3:] = np.asarray(positions, dtype=np.int64).reshape(len(masks), 2)
        self._blocks.append(block)
        self._sorted = None

    def on_reset(self, task: int, episode_ids: np.ndarray, infos: dict) -> None:
        masks = self._masks(infos["labels"])
        self._log(episode_ids, 0, masks, infos["agent_pos"])
        self._running[task] = masks

    @property
    def symbols_per_episode(self) -> float | None:
        """The mean number of distinct symbols that held somewhere in an episode, over the last
        (up to) 100 ended episodes of each task, pooled; None before any ended. An evaluator's
        view of how widely the agent explores (a learner never sees it): in MiniHack, the
        objects eaten or kicked in an episode."""
        counts = [c for d in self._touched.values() for c in d]
        return float(np.mean(counts)) if counts else None

    def on_step(
        self,
        task: int,
        episode_ids: np.ndarray,
        steps: np.ndarray,
        ended: np.ndarray,
        new_episode_ids: np.ndarray,
        infos: dict,
    ) -> None:
        ended = np.asarray(ended, dtype=bool)
        going = ~ended
        masks = self._masks(infos["labels"])
        positions = np.asarray(infos["agent_pos"])
        self._log(episode_ids[going], steps[going], masks[going], positions[going])
        running = self._running.setdefault(task, np.zeros(len(masks), dtype=np.int64))
        running[going] |= masks[going]
        if ended.any():
            final = infos["final_info"]
            last_masks = self._masks(final["labels"])[ended]
            last_pos = np.asarray(final["agent_pos"])[ended]
            self._log(episode_ids[ended], steps[ended], last_masks, last_pos)
            self._log(new_episode_ids[ended], 0, masks[ended], positions[ended])
            whole = running[ended] | last_masks
            recent = self._touched.setdefault(task, deque(maxlen=100))
            recent.extend(int(m).bit_count() for m in whole)
            running[ended] = masks[ended]

    def _find(self, episode_ids, ts) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(the log's rows in key order, the row of each ``(episode_ids[i], ts[i])``, whether it
        is recorded); a state logged twice reads its last entry."""
        if self._sorted is None:
            rows = np.concatenate(self._blocks) if self._blocks else np.zeros((0, 5), np.int64)
            keys = rows[:, 0] << 20 | rows[:, 1]
            order = np.argsort(keys, kind="stable")
            self._sorted = (keys[order], rows[order])
        keys, rows = self._sorted
        want = np.asarray(episode_ids, dtype=np.int64) << 20 | np.asarray(ts, dtype=np.int64)
        at = np.clip(np.searchsorted(keys, want, side="right") - 1, 0, None)
        hit = keys[at] == want if len(keys) else np.zeros(want.shape, dtype=bool)
        return rows, at, hit

    def _lookup(self, episode_id: int, t: int) -> tuple[int, int, int]:
        rows, at, hit = self._find([episode_id], [t])
        if not hit[0]:
            raise KeyError((int(episode_id), int(t)))
        _, _, mask, row, col = (int(v) for v in rows[at[0]])
        return mask, row, col

    def on_important_state(self, index: int, episode_id: int, t: int, task: int) -> None:
        self.important[int(index)] = (int(episode_id), int(t))

    # -- what the evaluator asks -------------------------------------------------------------

    def labels_at(self, episode_id: int, t: int) -> frozenset[str]:
        return self.symbols_of(self._lookup(episode_id, t)[0])

    def symbols_of(self, mask: int) -> frozenset[str]:
        """The symbols of a label mask."""
        return frozenset(s for j, s in enumerate(self.symbols) if int(mask) >> j & 1)

    def masks_at(self, episode_ids: np.ndarray, ts: np.ndarray) -> np.ndarray:
        """int64 [N]: the label mask of state ``ts[i]`` of episode ``episode_ids[i]``, 0 where
        none is recorded (vectorised ``labels_at``)."""
        rows, at, hit = self._find(episode_ids, ts)
        return np.where(hit, rows[at, 2], 0) if len(rows) else np.zeros(len(hit), np.int64)

    def labels_by_image(
        self,
        trajectories: Sequence[Any],
        images: Sequence[np.ndarray],
        keys_of: Callable[[Any], np.ndarray] | None = None,
    ) -> list[frozenset[str]]:
        """For each of ``images``: the symbols that truly hold at some state of
        ``trajectories`` (``learn.buffers.Trajectory``: ``obs``, ``episode_id``) whose
        observation is that image, byte for byte (by ``learn.grounder.obs_keys``; ``keys_of``
        gives a trajectory's, cached by the caller).

        Why (2026-12-25): an important state is an observation, and the true labels are the
        environment's at a step. Where one image shows steps with other labels, judging a state
        by the step it was taken from alone undercounts: in MiniHack the hero's tile hides its
        cell, so the hero standing on an uneaten orange and the hero that has just eaten it are
        one image, and a state taken the step before the meal was judged no symbol, although
        ``orange`` holds at that very image (the evaluator's own ``enumerate_states`` labels it
        so too). Where every image has one label set (Letter World, Room) this adds nothing;
        with observation noise no image repeats, and it adds nothing either."""
        if not len(trajectories) or not len(images):
            return [frozenset() for _ in images]
        keys = np.concatenate([keys_of(tr) if keys_of else obs_keys(tr.obs) for tr in trajectories])
        ids = np.concatenate([np.full(len(tr.obs), tr.episode_id) for tr in trajectories])
        ts = np.concatenate([np.arange(len(tr.obs)) for tr in trajectories])
        masks = self.masks_at(ids, ts)
        order = np.argsort(keys, kind="stable")
        keys, masks = keys[order], masks[order]
        unique, starts = np.unique(keys, return_index=True)
        union = np.bitwise_or.reduceat(masks, starts)
        want = obs_keys(np.stack(list(images)))
        at = np.minimum(np.searchsorted(unique, want), len(unique) - 1)
        return [
            self.symbols_of(union[a]) if unique[a] == w else frozenset()
            for a, w in zip(at, want, strict=True)
        ]

    def position_at(self, episode_id: int, t: int) -> tuple[int, int]:
        _, row, col = self._lookup(episode_id, t)
        return row, col

    def truth_of_important(self, index: int) -> frozenset[str]:
        """The symbols that truly hold in important state ``index`` (empty if unknown)."""
        where = self.important.get(index)
        return self.labels_at(*where) if where is not None else frozenset()

    def position_of_important(self, index: int) -> tuple[int, int] | None:
        where = self.important.get(index)
        return self.position_at(*where) if where is not None else None

    def keep_only(self, episode_ids) -> None:
        """Forget the episodes the learner no longer stores (important states are kept)."""
        keep = set(map(int, episode_ids)) | {e for e, _ in self.important.values()}
        if not self._blocks:
            return
        rows = np.concatenate(self._blocks)
        mask = np.isin(rows[:, 0], np.fromiter(keep, dtype=np.int64, count=len(keep)))
        self._blocks = [rows[mask]]
        self._sorted = None

    def state_dict(self) -> dict:
        """The log (call :meth:`keep_only` first to bound it) and the important states."""
        import torch

        rows = np.concatenate(self._blocks) if self._blocks else np.zeros((0, 5), np.int64)
        return {
            "symbols": list(self.symbols),
            "log": torch.from_numpy(rows),
            "important": {str(i): [e, t] for i, (e, t) in self.important.items()},
            "touched": {str(k): list(d) for k, d in self._touched.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        if list(state["symbols"]) != list(self.symbols):
            raise ValueError("the checkpoint's evaluator record has other symbols")
        self._blocks = [state["log"].numpy().astype(np.int64)]
        self._sorted = None
        self.important = {int(i): (int(e), int(t)) for i, (e, t) in state["important"].items()}
        # checkpoints written before 2026-12-24 (fifteenth session) keep no such counts
        self._touched = {
            int(k): deque(map(int, d), maxlen=100) for k, d in state.get("touched", {}).items()
        }
        self._running = {}  # the episodes in progress restart after a checkpoint
