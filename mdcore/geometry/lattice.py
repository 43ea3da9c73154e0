"""Embedding per-vertex grid tensors in dense volumes and back: the grid's R^3 cubic
lattice, or (for a BCC grid) its two sublattices stacked as channels.

A denoiser that wants a dense volume (the U-Net) scatters ``x`` [B, V, C] into
[B, C, R, R, R] with :func:`to_lattice` and reads its output back with :func:`from_lattice`;
:func:`site_mask` marks the lattice cells that hold a grid vertex. Both directions are plain
index operations, so they are exact inverses on the sites, differentiable, and work on any
device and dtype; so are :func:`to_sublattices` and :func:`from_sublattices`.
"""

from __future__ import annotations

import numpy as np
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


# the BCC grid's two sublattices ---------------------------------------------------------
#
# A BCC grid's sites are the lattice cells whose indices are all even or all odd: two cubic
# lattices of S = ceil(R / 2) cells a side, the odd one offset by half a cell along the
# diagonal. Stacked as channels, [B, 2C, S, S, S] holds a vertex in every cell (but the two
# corners no tet reaches), against one cell in four of the R^3 embedding. A vertex's 14 edge
# neighbours (8 diagonal on the other sublattice, 6 axial on its own) all lie in the 3x3x3
# block of cells around its own.


def sublattice_size(grid: TetGrid) -> int:
    """S, the cells per axis of each of the BCC grid's two sublattices."""
    return -(-grid.resolution // 2)


def sublattice_index(grid: TetGrid) -> np.ndarray:
    """[V] int64 row of each vertex in the sublattice volume's rows [S^3 * 2]: its cell
    (a, b, c) = (i, j, k) // 2 in the order of a flattened [S, S, S], times two, plus 1 on
    the odd sublattice.

    :raises MdError: a site's indices are not all even or all odd (not a BCC grid).
    """
    parity = grid.lattice_index % 2
    if not (parity == parity[:, :1]).all():
        raise MdError(
            f"grid {grid.key} is not a BCC grid (a site's indices are neither all even nor all "
            "odd), so it has no two sublattices; use the unet3d denoiser"
        )
    s = sublattice_size(grid)
    a, b, c = (grid.lattice_index // 2).T
    return ((a * s + b) * s + c) * 2 + parity[:, 0]


def to_sublattices(grid: TetGrid, x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Scatter per-vertex values into the two sublattices stacked as channels.

    :param x: [B, V, C] values per grid vertex.
    :param index: :func:`sublattice_index` as a tensor on ``x``'s device.
    :returns: [B, 2C, S, S, S], channels ``[0, C)`` the even sites (2a, 2b, 2c) and
        ``[C, 2C)`` the odd ones (2a+1, 2b+1, 2c+1); laid out channels-last (NDHWC), zero
        at the two corners no tet reaches.
    """
    _check_vertices(grid, x)
    b, _, c = x.shape
    s = sublattice_size(grid)
    rows = x.new_zeros(b, 2 * s**3, c).index_copy(1, index, x)
    return rows.view(b, s, s, s, 2 * c).permute(0, 4, 1, 2, 3)


def from_sublattices(grid: TetGrid, volume: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Gather per-vertex values from the stacked sublattices (:func:`to_sublattices`'s inverse).

    :param volume: [B, 2C, S, S, S].
    :param index: as for :func:`to_sublattices`.
    :returns: [B, V, C].
    """
    s = sublattice_size(grid)
    if volume.dim() != 5 or tuple(volume.shape[2:]) != (s, s, s) or volume.shape[1] % 2:
        raise MdError(
            f"expected two stacked sublattices [B, 2C, {s}, {s}, {s}] for grid {grid.key}, "
            f"got {list(volume.shape)}"
        )
    b, c2 = volume.shape[:2]
    rows = volume.permute(0, 2, 3, 4, 1).reshape(b, 2 * s**3, c2 // 2)
    return rows.index_select(1, index)
