"""Pieces both built-in denoisers use: the timestep embedding, input checks, zero init."""

from __future__ import annotations

import math

import torch
from torch import nn

from mdcore.errors import MdError
from mdcore.geometry.tetgrid import TetGrid

#: channels per vertex: sdf and the three offsets
GRID_CHANNELS = 4


def sinusoidal_frequencies(dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """[dim // 2] float32 frequencies from 1 down to ``1 / max_period``, as in DDPM."""
    if dim < 4 or dim % 2:
        raise MdError(f"a timestep embedding needs an even size >= 4, got {dim}")
    half = dim // 2
    exponent = torch.arange(half, dtype=torch.float32) / (half - 1)
    return torch.exp(-math.log(max_period) * exponent)


class TimestepEmbedding(nn.Module):
    """Sinusoidal features of ``t`` followed by a two-layer MLP, as in DDPM.

    :param dim: sinusoid size (even).
    :param out_dim: embedding size.
    """

    def __init__(self, dim: int, out_dim: int) -> None:
        super().__init__()
        self.register_buffer("frequencies", sinusoidal_frequencies(dim), persistent=False)
        self.mlp = nn.Sequential(nn.Linear(dim, out_dim), nn.SiLU(), nn.Linear(out_dim, out_dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """:param t: [B] int64 timesteps. :returns: [B, out_dim]."""
        angles = t.to(self.frequencies.dtype)[:, None] * self.frequencies[None, :]
        return self.mlp(torch.cat([angles.sin(), angles.cos()], dim=1))


def check_inputs(grid: TetGrid, x: torch.Tensor, t: torch.Tensor) -> None:
    """Raise :class:`MdError` unless ``x`` is [B, V, 4] for ``grid`` and ``t`` is [B]."""
    if x.dim() != 3 or x.shape[1] != grid.num_verts or x.shape[2] != GRID_CHANNELS:
        raise MdError(
            f"grid {grid.key} has {grid.num_verts} vertices, so x must be "
            f"[B, {grid.num_verts}, {GRID_CHANNELS}]; got {list(x.shape)}"
        )
    if t.dim() != 1 or t.shape[0] != x.shape[0]:
        raise MdError(f"t must hold one timestep per sample, [{x.shape[0]}]; got {list(t.shape)}")


def zero_init(layer: nn.Module) -> nn.Module:
    """``layer`` with weight and bias zeroed, so a fresh network predicts eps = 0."""
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer
