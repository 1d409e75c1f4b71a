"""``pre_FR``: the pre-processing that turns eq. 3's Monte Carlo FR into sums over segments (eq. 6).

Given the embeddings ``f_theta(s_1) .. f_theta(s_T)`` of one trajectory (already cut so that it
starts where the working node's important state ``s`` was reached, Section IV-C1 step 1) and the
embedding of ``s``:

1. the trajectory is split into ``N(s; tau)`` segments, the ``i``-th starting at the ``i``-th
   visit of ``s`` and ending one step before the next visit (or at the end);
2. inside each segment every state already seen earlier in that segment is removed, so a state's
   discount ``gamma^t`` is the one of its *first* occupancy (the inner sum of eq. 3).

Segments keep the original indices, so a caller can discount a kept state by its time since the
segment's start (eq. 3, exactly) or by its position in the shortened segment (eq. 6 as printed,
which differs once states are removed); ``importance.ImportanceConfig.discount_by`` chooses.

"Same state" is cosine similarity of ``f_theta`` >= ``threshold`` (the paper's replacement of
the indicator). Segments come back as int arrays of indices into the trajectory.

Decisions where the paper is silent:
- ``start is None`` (the working node is ``v0``, which has no important state): the whole
  trajectory is one segment.
- A trajectory that never visits ``s`` gives no segment (it is not conditioned on the node).
- A state counts as repeated if it is similar to *any* earlier state of the segment (kept or
  removed), which is the same as comparing with kept ones when similarity is transitive and
  lets the whole computation be one matrix operation.
- ``enabled=False`` (Baseline-1 of the ablations, no ``pre_FR``): one segment, the whole
  trajectory, nothing removed.
"""

from __future__ import annotations

import numpy as np


def visits(embeddings: np.ndarray, start: np.ndarray, threshold: float) -> np.ndarray:
    """Indices ``t`` where ``cos(f(s_t), f(s)) >= threshold``."""
    z = _unit(embeddings)
    s = _unit(np.asarray(start, dtype=np.float32)[None])[0]
    return np.flatnonzero(z @ s >= threshold)


def first_occurrences(embeddings: np.ndarray, threshold: float) -> np.ndarray:
    """bool [T]: True where the state is not similar to any earlier state of the sequence."""
    z = _unit(embeddings)
    n = z.shape[0]
    if n == 0:
        return np.zeros(0, dtype=bool)
    sim = z @ z.T >= threshold
    earlier = np.tril(sim, k=-1)  # [t, j] for j < t
    return ~earlier.any(axis=1)


def pre_fr(
    embeddings: np.ndarray,
    start: np.ndarray | None,
    threshold: float,
    enabled: bool = True,
) -> list[np.ndarray]:
    """Segments of eq. 6 as index arrays into the trajectory (see the module docstring).

    ``embeddings``: float [T, d] of ``s_1 .. s_T``; ``start``: float [d], the embedding of the
    working node's important state, or None at ``v0``.
    """
    z = np.asarray(embeddings, dtype=np.float32)
    if z.ndim != 2:
        raise ValueError(f"pre_fr: embeddings must be [T, d], got shape {z.shape}")
    n = z.shape[0]
    if n == 0:
        return []
    if not enabled:
        return [np.arange(n, dtype=np.int64)]
    if start is None:
        bounds = np.array([0, n], dtype=np.int64)
    else:
        if np.shape(start) != (z.shape[1],):
            raise ValueError(
                f"pre_fr: start must be a [{z.shape[1]}] embedding, got shape {np.shape(start)}"
            )
        v = visits(z, start, threshold)
        if v.size == 0:
            return []
        bounds = np.append(v, n).astype(np.int64)
    zu = _unit(z)
    sim = zu @ zu.T >= threshold
    t = np.arange(n)
    seg_id = np.searchsorted(bounds, t, side="right") - 1  # -1 before the first visit
    same_seg = seg_id[:, None] == seg_id[None, :]
    repeated = (np.tril(sim, k=-1) & same_seg).any(axis=1)
    keep = (~repeated) & (seg_id >= 0)
    out = []
    for i in range(len(bounds) - 1):
        lo, hi = bounds[i], bounds[i + 1]
        idx = np.flatnonzero(keep[lo:hi]) + lo
        out.append(idx.astype(np.int64))
    return out


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-8)
