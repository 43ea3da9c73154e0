"""A residual message-passing denoiser on the grid's edges.

Every vertex carries a feature vector, first from an MLP of its values and rest position.
Each block then lets every vertex i average the messages ``MLP([h_i, h_j, p_j - p_i])`` of its
edge neighbours j (offsets in lattice steps, so the same weights fit any R) and adds
``MLP([h_i, mean_j])`` to its features; the time embedding is added to the features at the
start of every block. A network of k blocks therefore sees exactly k hops around a vertex.

Gathers and the scatter-mean are ``index_select`` and ``index_add`` over edge tables built
once from the grid. ``index_add`` becomes ONNX ScatterND(add) with ``torch.onnx.export(...,
dynamo=True)``, about 4x faster in onnxruntime than the ScatterElements that ``scatter_add``
needs. The TorchScript exporter (``dynamo=False``) does not support repeated indices in
``index_add``: it warns and writes a wrong model, so export this network with ``dynamo=True``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from md_plugins.denoisers.gnn import GNNConfig
from md_plugins.denoisers.layers import (
    GRID_CHANNELS,
    TimestepEmbedding,
    check_inputs,
    embed_label,
    label_embedding,
    zero_init,
)
from mdcore.geometry.tetgrid import TetGrid


@dataclasses.dataclass(frozen=True)
class EdgeTables:
    """The module's edge buffers, handed to every block together.

    :ivar dst, src: [2E] int64 receiving and sending vertex of each directed edge.
    :ivar offsets: [2E, 3] ``p_src - p_dst`` in lattice steps.
    :ivar inv_degree: [V, 1] one over each vertex's neighbour count.
    """

    dst: torch.Tensor
    src: torch.Tensor
    offsets: torch.Tensor
    inv_degree: torch.Tensor


class EdgeMessage(nn.Module):
    """``MLP([h_i, h_j, offset_ij])`` for every directed edge j -> i.

    The first linear layer is split by input, so that the vertex terms are computed once per
    vertex and gathered, rather than once per edge on a concatenation; the result is the same.
    """

    def __init__(self, width: int) -> None:
        super().__init__()
        self.receiver = nn.Linear(width, width)
        self.sender = nn.Linear(width, width, bias=False)
        self.offset = nn.Linear(3, width, bias=False)
        self.out = nn.Linear(width, width)

    def forward(self, h: torch.Tensor, edges: EdgeTables) -> torch.Tensor:
        """:param h: [B, V, W]. :returns: [B, 2E, W] one message per directed edge."""
        receiving = self.receiver(h).index_select(1, edges.dst)
        sending = self.sender(h).index_select(1, edges.src)
        return self.out(F.silu(receiving + sending + self.offset(edges.offsets)))


class Block(nn.Module):
    """Pre-norm residual message passing: ``h += MLP([u, mean of messages])``."""

    def __init__(self, width: int, emb_dim: int, dropout: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.emb = nn.Linear(emb_dim, width)
        self.message = EdgeMessage(width)
        self.update = nn.Sequential(
            nn.Linear(2 * width, width), nn.SiLU(), nn.Dropout(dropout), nn.Linear(width, width)
        )

    def forward(self, h: torch.Tensor, emb: torch.Tensor, edges: EdgeTables) -> torch.Tensor:
        """:param h: [B, V, W]. :param emb: [B, E]. :returns: [B, V, W]."""
        u = self.norm(h) + self.emb(F.silu(emb))[:, None, :]
        messages = self.message(u, edges)
        total = messages.new_zeros(u.shape).index_add(1, edges.dst, messages)
        return h + self.update(torch.cat([u, total * edges.inv_degree], dim=-1))


class GNN(nn.Module):
    """The message-passing denoiser: ``GNN(grid, config)``, ``forward(x [B,V,4], t [B])``.

    :param grid: the grid whose edges the messages travel.
    :param config: a :class:`GNNConfig`; ``None`` means the ``small`` preset.
    """

    def __init__(self, grid: TetGrid, config: GNNConfig | None = None) -> None:
        super().__init__()
        cfg = GNNConfig.resolve(config)
        self.grid = grid
        self.config = cfg
        self._register_grid_buffers(grid)
        emb_dim = 4 * cfg.width
        self.embed_time = TimestepEmbedding(cfg.width, emb_dim)
        self.embed_label = label_embedding(cfg.num_classes, emb_dim)
        self.embed_in = nn.Sequential(
            nn.Linear(GRID_CHANNELS + 3, cfg.width), nn.SiLU(), nn.Linear(cfg.width, cfg.width)
        )
        self.blocks = nn.ModuleList(
            [Block(cfg.width, emb_dim, cfg.dropout) for _ in range(cfg.num_blocks)]
        )
        self.out = nn.Sequential(
            nn.LayerNorm(cfg.width), nn.SiLU(), zero_init(nn.Linear(cfg.width, GRID_CHANNELS))
        )

    def _register_grid_buffers(self, grid: TetGrid) -> None:
        # torch.tensor copies onto the default device, so `with torch.device(...)` builds there
        for name, value in edge_buffers(grid).items():
            self.register_buffer(name, torch.tensor(value), persistent=False)

    def forward(
        self, x: torch.Tensor, t: torch.Tensor, label: torch.Tensor | None = None
    ) -> torch.Tensor:
        """:param x: [B, V, 4] noisy grids. :param t: [B] int64. :param label: [B] int64
        families (:class:`~mdcore.diffusion.denoiser.Denoiser`). :returns: eps [B, V, 4]."""
        check_inputs(self.grid, x, t)
        emb = embed_label(self.embed_time(t), self.embed_label, label)
        verts = self.verts.expand(x.shape[0], -1, -1)
        h = self.embed_in(torch.cat([x, verts], dim=-1))
        edges = EdgeTables(self.dst, self.src, self.offsets, self.inv_degree)
        for block in self.blocks:
            h = block(h, emb, edges)
        return self.out(h)


def edge_buffers(grid: TetGrid) -> dict[str, np.ndarray]:
    """The grid tables a :class:`GNN` keeps: ``verts`` [V, 3] rest positions and the
    directed-edge tables of :class:`EdgeTables`, both directions of every grid edge."""
    first, second = grid.edges.T
    dst = np.concatenate([first, second])
    src = np.concatenate([second, first])
    # grids drop unused vertices, but a grid from elsewhere may keep isolated ones
    degree = np.maximum(np.bincount(dst, minlength=grid.num_verts), 1)
    return {
        "verts": grid.verts.astype(np.float32),
        "dst": dst.astype(np.int64),
        "src": src.astype(np.int64),
        "offsets": ((grid.verts[src] - grid.verts[dst]) / grid.spacing).astype(np.float32),
        "inv_degree": (1.0 / degree).astype(np.float32)[:, None],
    }
