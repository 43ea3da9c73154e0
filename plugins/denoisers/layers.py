"""Pieces the built-in denoisers share: the timestep and family embeddings, input checks,
zero init."""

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


class LabelEmbedding(nn.Module):
    """A learnt vector per family and one more for "no family" (row ``num_classes``), added
    to the timestep embedding: classifier-free guidance's one network for both terms.

    :param num_classes: families, at least 1.
    :param out_dim: embedding size (the timestep embedding's).
    """

    def __init__(self, num_classes: int, out_dim: int) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.table = nn.Embedding(num_classes + 1, out_dim)

    def forward(self, label: torch.Tensor | None, batch: int) -> torch.Tensor:
        """:param label: [B] int64 in [0, num_classes], or None (no family for all).
        :returns: [B, out_dim]."""
        if label is None:
            return self.table.weight[-1:].expand(batch, -1)
        return self.table(label)


def embed_label(
    emb: torch.Tensor, embedding: LabelEmbedding | None, label: torch.Tensor | None
) -> torch.Tensor:
    """The timestep embedding ``emb`` [B, D] with the family's added, where the network has
    families; an unconditional network refuses a label."""
    if embedding is None:
        if label is not None:
            raise MdError(
                "this network was trained without families, so it takes no label; sample it "
                "without --family"
            )
        return emb
    if label is not None and (label.dim() != 1 or label.shape[0] != emb.shape[0]):
        raise MdError(
            f"label must hold one family per sample, [{emb.shape[0]}]; got {list(label.shape)}"
        )
    return emb + embedding(label, emb.shape[0])


def label_embedding(num_classes: int, out_dim: int) -> LabelEmbedding | None:
    """The family embedding of a network with ``num_classes`` families; None without (so an
    unconditional network's weights are what they were before md had families)."""
    return LabelEmbedding(num_classes, out_dim) if num_classes else None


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
