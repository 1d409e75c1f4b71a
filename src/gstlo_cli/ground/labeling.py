"""The learned labeling function: observation -> symbol or none (DESIGN.md section 6).

An observation gets the symbol of its most similar named important state when the cosine
similarity of their ``f_theta`` embeddings is at least ``kappa``, and no symbol otherwise.
It is saved with the run as one tensor-only file (``torch.load(..., weights_only=True)``) that
holds the representation network's weights, the important states' embeddings, the symbol of
each, and the settings needed to rebuild the network, and it loads without the learner.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "gstlo-labeling/1"


class LabelingError(ValueError):
    """A labeling file that is damaged, foreign, or of another version."""


class LabelingFunction:
    """``f(obs) -> symbol | None`` for a batch of observations."""

    def __init__(
        self,
        representation: Any,
        state_embeddings: np.ndarray,
        symbols: Mapping[int, str],
        kappa: float,
        candidates: Mapping[str, list[int]] | None = None,
        headed: int | None = None,
    ) -> None:
        self.representation = representation
        self.state_embeddings = np.asarray(state_embeddings, dtype=np.float32)
        self.symbols = {int(k): str(v) for k, v in symbols.items()}
        self.kappa = float(kappa)
        self.candidates = {k: list(v) for k, v in (candidates or {}).items()}
        n = len(self.state_embeddings)
        self.headed = n if headed is None else int(headed)
        """The first ``headed`` states are ``S_I`` (each with an FF head); the rest are end
        proven states (``learn.proven``), which the FF heads cannot lead to."""
        if not 0 <= self.headed <= n:
            raise LabelingError(f"labeling has {self.headed} headed states of only {n}")
        bad = [k for k in self.symbols if not 0 <= k < n]
        if bad:
            raise LabelingError(f"labeling names important states {bad} of only {n}")

    def nearest(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(index of the most similar important state, its similarity) per observation."""
        from gstlo_cli.learn.representation import cosine_similarity

        if len(self.state_embeddings) == 0:
            n = len(obs)
            return np.full(n, -1), np.full(n, -np.inf, dtype=np.float32)
        sim = cosine_similarity(self.representation.embed(obs), self.state_embeddings)
        best = sim.argmax(axis=1)
        return best, sim[np.arange(len(best)), best]

    def states(self, obs: np.ndarray) -> np.ndarray:
        """Index of the important state each observation is (similarity >= kappa), else -1."""
        best, sim = self.nearest(obs)
        return np.where(sim >= self.kappa, best, -1)

    def __call__(self, obs: np.ndarray) -> list[str | None]:
        """The symbol of each observation, or None (observations uint8 [N, H, W, C])."""
        obs = np.asarray(obs)
        if obs.ndim == 3:
            obs = obs[None]
        return [self.symbols.get(int(s)) if s >= 0 else None for s in self.states(obs)]

    # -- files ----------------------------------------------------------------------------

    def to_state(self) -> dict[str, Any]:
        import torch

        rep = self.representation
        net = rep.net.state_dict() if rep.net is not None else {}
        return {
            "format": FORMAT,
            "obs_shape": list(rep.obs_shape),
            "representation_config": asdict(rep.config),
            "net": net,
            "state_embeddings": torch.as_tensor(self.state_embeddings),
            "symbols": {str(k): v for k, v in self.symbols.items()},
            "candidates": self.candidates,
            "kappa": self.kappa,
            "headed": self.headed,
        }

    def save(self, path: str | Path) -> None:
        """Write atomically (a temporary file renamed into place)."""
        import torch

        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(self.to_state(), tmp)
        tmp.replace(path)

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> LabelingFunction:
        from gstlo_cli.learn.representation import Representation, RepresentationConfig

        if not isinstance(state, Mapping) or state.get("format") != FORMAT:
            raise LabelingError(f"not a gstlo labeling (expected format {FORMAT!r})")
        try:
            config = RepresentationConfig(**state["representation_config"])
            rep = Representation(tuple(state["obs_shape"]), config)
            if rep.net is not None:
                rep.net.load_state_dict(state["net"])
                rep.net.eval()
            embeddings = state["state_embeddings"].numpy()
            symbols = {int(k): v for k, v in state["symbols"].items()}
            return cls(
                rep,
                embeddings,
                symbols,
                state["kappa"],
                state.get("candidates"),
                state.get("headed"),
            )
        except (KeyError, TypeError, RuntimeError, AttributeError) as exc:
            raise LabelingError(f"damaged labeling: {exc}") from None

    @classmethod
    def load(cls, path: str | Path) -> LabelingFunction:
        """Load a labeling saved by :meth:`save`; never executes code from the file."""
        import pickle

        import torch

        try:
            state = torch.load(Path(path), map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise LabelingError(f"{path}: no such file") from None
        except (pickle.UnpicklingError, RuntimeError, EOFError, OSError) as exc:
            raise LabelingError(f"{path}: not a readable labeling file ({exc})") from None
        try:
            return cls.from_state(state)
        except LabelingError as exc:
            raise LabelingError(f"{path}: {exc}") from None
