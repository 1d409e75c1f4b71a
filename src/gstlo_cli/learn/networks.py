"""Image encoders of Appendix E of the paper, shared by f_theta, F_theta and pi_exp.

- Letter / Room (small maps, ``grid`` observations of a few pixels a side): a 3-layer CNN with
  16, 32, 64 channels, stride 1, kernel ``l`` in {2, 3, 4} with the map size divisible by ``l``.
  The paper is silent on padding and on sizes no ``l`` divides (7 and 11): we take the first of
  3, 2, 4 that divides the side, else 3, with no padding, shrinking the kernel when the image is
  too small for three valid convolutions.
- MiniHack and any larger image (``pixels`` observations): the Nature DQN CNN of Mnih et al.
  (32 channels 8x8 stride 4, 64 4x4 stride 2, 64 3x3 stride 1).
Both end in a linear layer to an embedding of ``embed_dim`` (512 in the paper) with ReLU.

Which family is used is decided by the observation size (``small_cnn_max_side``): a research
choice kept switchable through the ``arch`` argument.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

Arch = Literal["auto", "small", "nature"]
SMALL_CNN_MAX_SIDE = 32


def paper_width(obs_shape: tuple[int, ...]) -> int:
    """Appendix E's width for an observation: 64 for letter/room (small images, the state
    representation and the GRU of ``pi_exp``), 256 for MiniHack (pixel images)."""
    return 64 if max(obs_shape[:2]) <= SMALL_CNN_MAX_SIDE else 256


def small_kernel(side: int) -> int:
    """Kernel size for the stride-1 CNN on a ``side`` x ``side`` image (Appendix E)."""
    for k in (3, 2, 4):
        if side % k == 0 and side - 3 * (k - 1) >= 1:
            return k
    for k in (3, 2):
        if side - 3 * (k - 1) >= 1:
            return k
    return 1


class ImageEncoder(nn.Module):
    """uint8 image batch [B, H, W, C] -> embedding [B, embed_dim].

    Pixel values are scaled to [0, 1] inside, so callers pass raw observations.
    """

    def __init__(
        self,
        obs_shape: tuple[int, int, int],
        embed_dim: int = 512,
        arch: Arch = "auto",
    ) -> None:
        super().__init__()
        h, w, c = obs_shape
        if arch == "auto":
            arch = "small" if max(h, w) <= SMALL_CNN_MAX_SIDE else "nature"
        self.arch = arch
        if arch == "small":
            k = small_kernel(min(h, w))
            self.conv = nn.Sequential(
                nn.Conv2d(c, 16, k),
                nn.ReLU(),
                nn.Conv2d(16, 32, k),
                nn.ReLU(),
                nn.Conv2d(32, 64, k),
                nn.ReLU(),
                nn.Flatten(),
            )
        elif arch == "nature":
            self.conv = nn.Sequential(
                nn.Conv2d(c, 32, 8, stride=4),
                nn.ReLU(),
                nn.Conv2d(32, 64, 4, stride=2),
                nn.ReLU(),
                nn.Conv2d(64, 64, 3, stride=1),
                nn.ReLU(),
                nn.Flatten(),
            )
        else:
            raise ValueError(f"unknown encoder arch {arch!r}")
        with torch.no_grad():
            n_flat = self.conv(torch.zeros(1, c, h, w)).shape[1]
        self.head = nn.Sequential(nn.Linear(n_flat, embed_dim), nn.ReLU())
        self.embed_dim = embed_dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.permute(0, 3, 1, 2).float() / 255.0
        return self.head(self.conv(x))


def mlp(sizes: list[int], activate_last: bool = False) -> nn.Sequential:
    """Fully connected layers with ReLU between them."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or activate_last:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def adam(
    params, lr: float, device: torch.device | str = "cpu", eps: float = 1e-8
) -> torch.optim.Adam:
    """Adam (the optimiser every part uses) with PyTorch's fused kernel where the device has
    one (CPU, CUDA): the same update rule, one kernel for all parameters instead of a dozen
    small operations per tensor."""
    fused = torch.device(device).type in ("cpu", "cuda")
    return torch.optim.Adam(params, lr=lr, eps=eps, fused=fused or None)


def seeded(build, seed: int | None):
    """``build()`` with torch seeded by ``seed``, leaving the caller's global torch RNG alone
    (with ``seed=None``: ``build()`` on the global RNG)."""
    if seed is None:
        return build()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        return build()


def generator(seed: int | None) -> torch.Generator:
    """A torch Generator seeded by ``seed`` (from entropy when None)."""
    gen = torch.Generator()
    if seed is None:
        gen.seed()
    else:
        gen.manual_seed(int(seed))
    return gen
