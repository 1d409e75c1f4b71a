"""State representation ``f_theta`` trained with InfoNCE (Section IV-C1, Algorithm 1 line 15).

``f_theta`` maps an image to a unit vector of ``dim`` dimensions (64 for letter / room, 256 for
MiniHack, Appendix E) through the CNN of Appendix E. Cosine similarity of two embeddings is how
the learner decides that two observations show the same state: in ``pre_FR`` (eq. 6), for the
features ``phi_d`` of the FF heads (Appendix A) and to tell whether a candidate state is already in
``S_I``.

Decision (the paper names InfoNCE and nothing else): the positive pair of an anchor is
``positive_pairs = "augment"`` (the default outside Room) two views of the same observation,
each with independent pixel noise of standard deviation ``augment_noise`` (instance
discrimination: every other observation of the batch is a negative, which is what a similarity
threshold needs: distinct states far apart, noisy copies of one state together); or
``"temporal"``: the observation and its successor in the trajectory (CPC-style; makes
neighbouring cells similar, which blurs the threshold, kept for comparison); or
``"static_swap"``: two noisy views of the observation in which the pixels that the step does
*not* change are taken from another observation of the batch (below). Identical observations
drawn twice into one batch are masked out of each other's negatives.

``"static_swap"`` (2026-12-16; Room's default since 2026-12-22): where the view is the whole map
(Room, MiniHack), the same cell with a key picked up or a lock opened is another image, a few
pixels away, and instance discrimination put such copies about as far apart as two neighbouring
cells (cosine -0.15 to 0.86, mean 0.60, on the 264 (cell, keys) states of an 11 x 11 Room after
400 steps on 300 random walks; neighbouring cells -0.46 to 0.92, mean 0.18): ``S_I`` then held
the same letter up to four times. What tells the agent's cell from the rest of the map needs no
label: it is what the step changes. Each anchor ``s_t`` comes with its successor ``s_{t+1}``; a
pixel is *moving* when some channel differs by more than ``static_tolerance`` between them (the
agent's old and new cell), and *static* otherwise. Each view takes every pixel that is static in
both the anchor and a donor (a random permutation of the batch) from the donor, with probability
``swap_fraction``, and keeps the moving ones. Rows whose step changed nothing (a bump into a
wall) are left as they are. The network so learns to ignore what the step leaves alone (keys,
locks, eaten objects elsewhere) and to keep what it moves. On the same Room data
(``swap_fraction = 1``, views only): copies 0.61 to 0.98, mean 0.91 (74 % of the pairs >= 0.9),
neighbours -0.42 to 0.69. Two copies drawn into one batch are still each other's negatives,
though, so unless ``static_copies_negative``, anchors that agree on every pixel that either
one's step changes (``Representation.static_copies``) are masked out of each other's negatives,
as identical anchors are (random walks: copies 0.65 to 0.98, mean 0.92).

Measured in the learner (Room 11 x 11, seed 0, 2 M steps; README, benchmark table): the copies
come closer but mostly stay under ``similarity`` = 0.9 (0.76 to 0.87 in the run of
``a|e;c|d|b``, whose ``S_I`` still held ``a``, ``b`` and ``c`` twice and ``d`` three times,
accuracy 0.80 as without it; with the masking too, ``a``, ``b`` and ``c`` were held twice
at 850 k steps). With ``similarity = 0.75`` that run kept one copy and found ``e`` for the
first time, but the 6 tasks' mean accuracy was 0.23 against 0.27 by default, so the default
stayed "augment". At the Room default of 2026-12-22 (400-step episodes, raw advantages, proven
states) the two together gave 0.80 against 0.67 on the 6 tasks of seed 4 (3 higher, 3 equal)
and 0.80 against 0.40 on ``e&(a;d&c;b)`` with seed 3 too: since then Room decides
"static_swap" and ``similarity = 0.75`` (``LearnerConfig.for_env``, ``COPY_ENVS``), and every
other environment "augment" and 0.9.

In an egocentric view (Letter World) every step shifts the image, so the pixels static in a
step are the uniform floor, which a donor's static pixels match: a swap changed no pixel on a
2,000-step random walk of the 9 x 9 map, and the same updates give the same network as
"augment" bit for bit (the donors come from a generator of their own; tested).

``kind = "pixels"`` replaces the network by the normalised, centred raw pixels (an ablation: no
learned representation).

Speed only: ``embed_cached`` keeps the embedding of every observation seen since the last
``update`` (``ObsCache``, keyed by the observation's bytes); the learner's per-step uses go
through it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch
from torch import nn

from gstlo_cli.learn.networks import Arch, ImageEncoder, adam

PositivePairs = Literal["augment", "temporal", "static_swap"]
RepresentationKind = Literal["infonce", "pixels"]


#: InfoNCE pairs where no environment decides them (``RepresentationConfig.positive_pairs``
#: None): the general value, also ``LearnerConfig``'s outside ``COPY_ENVS``.
GENERAL_POSITIVE_PAIRS: PositivePairs = "augment"


@dataclass
class RepresentationConfig:
    """Hyperparameters of ``f_theta`` (Section IV-C1, Appendix E)."""

    kind: RepresentationKind = "infonce"
    """"infonce": the learned CNN of the paper; "pixels": raw pixels (ablation, no training)."""
    dim: int | None = None
    """Embedding size; None picks the paper's: 64 for small (letter/room) images, 256 otherwise."""
    embed_dim: int = 512
    """Size of the CNN embedding before the projection to ``dim`` (Appendix E: 512)."""
    arch: Arch = "auto"
    """CNN family of Appendix E ("auto" picks by observation size)."""
    positive_pairs: PositivePairs | None = None
    """How InfoNCE positives are made: "augment" (noisy views), "temporal" (successor) or
    "static_swap" (noisy views whose pixels left unchanged by the step come from another
    observation of the batch; module docstring). None: decided by the environment
    (``LearnerConfig.for_env``: "static_swap" in Room since 2026-12-22, "augment" elsewhere); a
    ``Representation`` given None uses "augment"."""
    swap_fraction: float = 1.0
    """"static_swap": probability that a pixel static in anchor and donor comes from the donor."""
    static_copies_negative: bool = False
    """"static_swap": whether anchors that differ only in pixels neither one's step changes
    (``Representation.static_copies``) are InfoNCE negatives of each other; False masks them
    out, as identical anchors are (module docstring)."""
    static_tolerance: int = 16
    """"static_swap": a pixel is moving when a channel changes by more than this (0-255 units),
    so observation noise does not make every pixel move."""
    augment_noise: float = 0.03
    """Std of the Gaussian pixel noise of each view, in units of the [0, 1] pixel range."""
    temperature: float = 0.1
    """InfoNCE temperature."""
    lr: float = 3e-4
    """Adam learning rate."""
    batch_size: int = 128
    """Anchors per InfoNCE step, drawn from B_P and B_N."""
    steps_per_round: int = 2
    """InfoNCE steps per training period T (Algorithm 1, line 15)."""
    warmup_steps: int = 150
    """Extra steps at the first training period, before any similarity is trusted."""


def resolve_dim(config: RepresentationConfig, obs_shape: tuple[int, int, int]) -> int:
    """The embedding size: ``config.dim`` or the paper's 64 (small images) / 256 (MiniHack)."""
    if config.dim is not None:
        return int(config.dim)
    from gstlo_cli.learn.networks import paper_width

    return paper_width(obs_shape)


class RepresentationNet(nn.Module):
    """CNN of Appendix E, then a linear projection to ``dim``, L2-normalised."""

    def __init__(self, obs_shape: tuple[int, int, int], dim: int, embed_dim: int, arch: Arch):
        super().__init__()
        self.encoder = ImageEncoder(obs_shape, embed_dim=embed_dim, arch=arch)
        self.proj = nn.Linear(embed_dim, dim)

    def forward_float(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: float images [B, H, W, C] in [0, 1] (already augmented)."""
        h = self.encoder.head(self.encoder.conv(x.permute(0, 3, 1, 2)))
        return nn.functional.normalize(self.proj(h), dim=1)


def cosine_similarity(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise cosine similarity of rows: [N, d] x [M, d] -> [N, M] (rows need not be unit)."""
    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    an = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-8)
    bn = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-8)
    return an @ bn.T


def unique_rows(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact-duplicate removal of images: ``(first_index [U], inverse [N])``.

    Only a speed-up (identical inputs give identical embeddings); nothing relies on two views of
    one state being identical.
    """
    flat = np.ascontiguousarray(obs.reshape(obs.shape[0], -1))
    view = flat.view(np.dtype((np.void, flat.shape[1])))
    _, first, inverse = np.unique(view.ravel(), return_index=True, return_inverse=True)
    return first, inverse.ravel()


class ObsCache:
    """Outputs of a deterministic function of single observations, keyed by the exact bytes of
    each observation (a speed-up only: a hit returns the value computed when the observation
    was first seen, which is the function's value as long as the owner clears the cache
    whenever the function's weights change).

    ``lookup(obs, compute)`` returns float32 [N, ...] rows; ``compute`` is called once, on the
    distinct observations not cached yet (in order of first occurrence). The cache empties
    itself before its keys and values would take more than ``max_bytes``.
    """

    def __init__(self, max_bytes: int = 128 << 20) -> None:
        self.max_bytes = int(max_bytes)
        self._index: dict[bytes, int] = {}
        self._values: np.ndarray | None = None
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def clear(self) -> None:
        self._index = {}
        self._values = None
        self._n = 0

    def lookup(self, obs: np.ndarray, compute) -> np.ndarray:
        n = obs.shape[0]
        if n == 0:
            return np.asarray(compute(obs), dtype=np.float32)
        flat = np.ascontiguousarray(obs).reshape(n, -1)
        keys = [flat[i].tobytes() for i in range(n)]
        get = self._index.get
        idx = [get(k, -1) for k in keys]
        if -1 in idx:
            row_bytes = flat.shape[1] + (self._values[0].nbytes if self._values is not None else 0)
            if self._values is not None and (self._n + n) * row_bytes > self.max_bytes:
                self.clear()
                idx = [-1] * n
            new: dict[bytes, int] = {}
            rows = []
            for i, k in enumerate(keys):
                if idx[i] < 0 and k not in new:
                    new[k] = self._n + len(rows)
                    rows.append(i)
            values = np.asarray(compute(obs[rows]), dtype=np.float32)
            if self._values is None:
                self._values = np.empty((max(64, 2 * len(rows)), *values.shape[1:]), np.float32)
            elif self._n + len(rows) > len(self._values):
                grown = np.empty((2 * (self._n + len(rows)), *values.shape[1:]), np.float32)
                grown[: self._n] = self._values[: self._n]
                self._values = grown
            self._values[self._n : self._n + len(rows)] = values
            self._n += len(rows)
            self._index.update(new)
            idx = [j if j >= 0 else new[k] for j, k in zip(idx, keys, strict=True)]
        return self._values[idx]


class Representation:
    """``f_theta`` with its optimiser: ``embed`` (numpy in, unit vectors out) and ``update``."""

    def __init__(
        self,
        obs_shape: tuple[int, int, int],
        config: RepresentationConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ) -> None:
        config = config if config is not None else RepresentationConfig()
        if config.positive_pairs is None:  # no environment decided (LearnerConfig.for_env)
            config = replace(config, positive_pairs=GENERAL_POSITIVE_PAIRS)
        self.config = config
        self.obs_shape = tuple(int(x) for x in obs_shape)
        self.dim = resolve_dim(config, self.obs_shape)
        self.device = torch.device(device)
        self._gen = torch.Generator().manual_seed(int(seed))
        # The donors of "static_swap" come from a generator of their own, so that the noise of
        # the views is drawn exactly as with "augment" (where a swap changes nothing, as in
        # Letter World, the two settings give the same run).
        self._swap_gen = torch.Generator().manual_seed(int(seed) + 1)
        self.n_updates = 0
        self._cache = ObsCache()
        if config.kind == "pixels":
            self.net = None
            self.optimizer = None
            self.dim = int(np.prod(self.obs_shape))
            return
        if config.kind != "infonce":
            raise ValueError(
                f"RepresentationConfig.kind must be 'infonce' or 'pixels', got {config.kind!r}"
            )
        torch.manual_seed(int(seed))
        self.net = RepresentationNet(self.obs_shape, self.dim, config.embed_dim, config.arch).to(
            self.device
        )
        self.optimizer = adam(self.net.parameters(), config.lr, self.device)

    @property
    def trainable(self) -> bool:
        return self.net is not None

    @torch.no_grad()
    def embed(self, obs: np.ndarray, batch: int = 4096) -> np.ndarray:
        """``f_theta(obs)``: float32 [N, dim], unit rows (Section IV-C1)."""
        obs = np.asarray(obs)
        if obs.ndim != 4 or tuple(obs.shape[1:]) != self.obs_shape:
            raise ValueError(
                f"Representation.embed: expected observations [N, {self.obs_shape}], "
                f"got {obs.shape}"
            )
        if self.net is None:
            x = obs.reshape(obs.shape[0], -1).astype(np.float32) / 255.0
            x = x - x.mean(axis=1, keepdims=True)
            return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-8)
        out = np.empty((obs.shape[0], self.dim), dtype=np.float32)
        for i in range(0, obs.shape[0], batch):
            x = torch.as_tensor(obs[i : i + batch], device=self.device).float() / 255.0
            out[i : i + batch] = self.net.forward_float(x).cpu().numpy()
        return out

    def embed_cached(self, obs: np.ndarray) -> np.ndarray:
        """``embed`` through a per-observation cache that ``update``, ``load_state_dict`` and
        ``clear_cache`` empty (for the learner's per-step use between training periods)."""
        return self._cache.lookup(np.asarray(obs), self.embed)

    def clear_cache(self) -> None:
        self._cache.clear()

    def embed_unique(self, obs: np.ndarray) -> np.ndarray:
        """``embed`` computed once per distinct image (same result, faster on repeated states)."""
        first, inverse = unique_rows(obs)
        return self.embed(obs[first])[inverse]

    def _augment(self, x: torch.Tensor) -> torch.Tensor:
        noise = torch.randn(x.shape, generator=self._gen) * self.config.augment_noise
        return (x + noise.to(x.device)).clamp(0.0, 1.0)

    def _static(self, anchors: np.ndarray, successors: np.ndarray) -> torch.Tensor:
        """bool [B, H, W]: the pixels each anchor's step leaves alone ("static_swap"); none in a
        row whose step changed nothing."""
        a = torch.as_tensor(anchors, device=self.device).short()
        diff = (a - torch.as_tensor(successors, device=self.device).short()).abs()
        moving = (diff > self.config.static_tolerance).any(dim=-1)
        return ~moving & moving.flatten(1).any(dim=1)[:, None, None]

    def _static_swap_views(
        self, anchors: np.ndarray, successors: np.ndarray, static: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Two views of each anchor for ``positive_pairs = "static_swap"`` (module docstring);
        ``static``: ``_static(anchors, successors)`` when the caller has it."""
        cfg = self.config
        a = torch.as_tensor(anchors, device=self.device)
        if static is None:
            static = self._static(anchors, successors)
        views = []
        for _ in range(2):
            donor = torch.randperm(len(a), generator=self._swap_gen).to(self.device)
            take = static & static[donor]
            if cfg.swap_fraction < 1.0:
                draw = torch.rand(take.shape, generator=self._swap_gen).to(self.device)
                take &= draw < cfg.swap_fraction
            mixed = torch.where(take[..., None], a[donor], a)
            views.append(self._augment(mixed.float() / 255.0))
        return views[0], views[1]

    def static_copies(
        self, anchors: np.ndarray, successors: np.ndarray, static: torch.Tensor | None = None
    ) -> torch.Tensor:
        """bool [B, B]: anchors ``i, j`` that agree (within ``static_tolerance``) on every pixel
        that the step of ``i`` or of ``j`` changes, so that they differ only where neither
        step moves anything: "static_swap" views cannot tell them apart (module docstring)."""
        a = torch.as_tensor(anchors, device=self.device).short().flatten(1, 2)  # [B, P, C]
        if static is None:
            static = self._static(anchors, successors)
        static = static.flatten(1)  # [B, P]
        guard = ~static
        # A row whose step changed nothing has no static pixel: only an identical image agrees
        # with it everywhere, and identical anchors are masked already.
        agree = torch.zeros((len(a), len(a)), dtype=torch.bool, device=self.device)
        for i in torch.nonzero(static.any(dim=1)).flatten().tolist():
            g = guard[i]
            close = (a[:, g] - a[i, g]).abs() <= self.config.static_tolerance  # [B, |g|, C]
            agree[i] = close.flatten(1).all(dim=1)
        agree.fill_diagonal_(True)
        return agree & agree.T

    def update(self, anchors: np.ndarray, positives: np.ndarray | None = None) -> dict[str, float]:
        """One InfoNCE step. ``anchors``: uint8 [B, H, W, C]; ``positives``: their temporal
        successors (required when ``positive_pairs`` is "temporal" or "static_swap", ignored
        with "augment")."""
        if self.net is None:
            return {}
        self._cache.clear()
        cfg = self.config
        if cfg.positive_pairs == "augment":
            a = torch.as_tensor(anchors, device=self.device).float() / 255.0
            v1, v2 = self._augment(a), self._augment(a)
        elif cfg.positive_pairs in ("temporal", "static_swap"):
            if positives is None:
                raise ValueError(
                    f"Representation.update: {cfg.positive_pairs} positives need `positives` "
                    "(the anchors' successors)"
                )
            if cfg.positive_pairs == "temporal":
                v1 = torch.as_tensor(anchors, device=self.device).float() / 255.0
                v2 = torch.as_tensor(positives, device=self.device).float() / 255.0
            else:
                static = self._static(anchors, positives)
                v1, v2 = self._static_swap_views(anchors, positives, static)
        else:
            raise ValueError(
                "RepresentationConfig.positive_pairs must be 'augment', 'temporal' or "
                "'static_swap', "
                f"got {cfg.positive_pairs!r}"
            )
        # Both views in one forward pass (the network has no batch statistics: same values).
        z1, z2 = self.net.forward_float(torch.cat([v1, v2])).split(len(v1))
        logits = z1 @ z2.T / cfg.temperature
        # Identical anchors are not negatives of each other.
        first, inverse = unique_rows(np.asarray(anchors))
        inv = torch.as_tensor(inverse, device=self.device)
        same = inv[:, None] == inv[None, :]
        if cfg.positive_pairs == "static_swap" and not cfg.static_copies_negative:
            same |= self.static_copies(anchors, positives, static)
        eye = torch.eye(len(inv), dtype=torch.bool, device=self.device)
        logits = logits.masked_fill(same & ~eye, float("-inf"))
        labels = torch.arange(len(inv), device=self.device)
        loss = 0.5 * (
            nn.functional.cross_entropy(logits, labels)
            + nn.functional.cross_entropy(logits.T, labels)
        )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.n_updates += 1
        with torch.no_grad():
            acc = (logits.argmax(dim=1) == labels).float().mean()
        return {"repr_loss": float(loss.detach()), "repr_acc": float(acc)}

    def state_dict(self) -> dict:
        out: dict = {
            "n_updates": self.n_updates,
            "generator": self._gen.get_state(),
            "swap_generator": self._swap_gen.get_state(),
        }
        if self.net is not None:
            out["net"] = self.net.state_dict()
            out["optimizer"] = self.optimizer.state_dict()
        return out

    def load_state_dict(self, state: dict) -> None:
        self._cache.clear()
        self.n_updates = int(state["n_updates"])
        self._gen.set_state(state["generator"])
        if "swap_generator" in state:  # checkpoints written before "static_swap" lack it
            self._swap_gen.set_state(state["swap_generator"])
        if self.net is not None:
            self.net.load_state_dict(state["net"])
            self.optimizer.load_state_dict(state["optimizer"])
