"""Embedding per-vertex grid tensors in the grid's R^3 cubic lattice and back.

A denoiser that wants a dense volume (the U-Net) scatters ``x`` [B, V, C] into
[B, C, R, R, R] with :func:`to_lattice` and reads its output back with :func:`from_lattice`;
:func:`site_mask` marks the lattice cells that hold a grid vertex. Both directions are plain
index operations, so they are exact inverses on the sites, differentiable, and work on any
device and dtype.
"""

from __future__ import annotations

import torch

from mdcore.errors import MdError
from mdcore.geometry.tetgrid import TetGrid


def flat_index(grid: TetGrid, device: torch.device | str = "cpu") -> torch.Tensor:
    """[V] int64 index of each vertex's site in the flattened R^3 lattice, on ``device``."""
    return grid.tensors(device).flat_index


def _check_vertices(grid: TetGrid, x: torch.Tensor) -> None:
    if x.dim() != 3 or x.shape[1] != grid.num_verts:
        raise MdError(
            f"expected per-vertex values [B, {grid.num_verts}, C] for grid {grid.key}, "
            f"got {list(x.shape)}"
        )


def to_lattice(grid: TetGrid, x: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
    """Scatter per-vertex values into the lattice.

    :param x: [B, V, C] values per grid vertex.
    :param index: the grid's :func:`flat_index` on ``x``'s device, where the caller keeps it
        (a network, as a buffer: a compiled forward that looked it up in the grid's
        per-device tables would be recompiled once those tables exist).
    :returns: [B, C, R, R, R], zero at lattice cells that hold no vertex.
    """
    _check_vertices(grid, x)
    b, _, c = x.shape
    r = grid.resolution
    index = flat_index(grid, x.device) if index is None else index
    out = x.new_zeros(b, c, r**3).index_copy(2, index, x.transpose(1, 2))
    return out.view(b, c, r, r, r)


def from_lattice(
    grid: TetGrid, lattice: torch.Tensor, index: torch.Tensor | None = None
) -> torch.Tensor:
    """Gather per-vertex values from the lattice.

    :param lattice: [B, C, R, R, R].
    :param index: as for :func:`to_lattice`.
    :returns: [B, V, C] the values at each vertex's site.
    """
    r = grid.resolution
    if lattice.dim() != 5 or tuple(lattice.shape[2:]) != (r, r, r):
        raise MdError(
            f"expected a lattice [B, C, {r}, {r}, {r}] for grid {grid.key}, "
            f"got {list(lattice.shape)}"
        )
    b, c = lattice.shape[:2]
    flat = lattice.reshape(b, c, r**3)
    index = flat_index(grid, lattice.device) if index is None else index
    return flat.index_select(2, index).transpose(1, 2)


def site_mask(grid: TetGrid, device: torch.device | str = "cpu") -> torch.Tensor:
    """[R, R, R] bool, true at the lattice cells that hold a grid vertex."""
    r = grid.resolution
    mask = torch.zeros(r**3, dtype=torch.bool, device=device)
    mask[flat_index(grid, device)] = True
    return mask.view(r, r, r)
