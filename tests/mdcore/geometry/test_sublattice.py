"""The BCC grid's two sublattices as channels: exact round trips, the vertices each cell
holds by the grid's own geometry, one 3x3x3 convolution reaching all 14 edge neighbours."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from md_plugins.grids.bcc import build
from mdcore.errors import MdError
from mdcore.geometry.lattice import (
    from_sublattices,
    sublattice_index,
    sublattice_size,
    to_sublattices,
)


def rows(grid) -> torch.Tensor:
    return torch.from_numpy(sublattice_index(grid))


@pytest.mark.parametrize("r", [8, 10, 24])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.int64])
def test_round_trip_is_exact(r, dtype):
    grid = build(r)
    x = (torch.randn(3, grid.num_verts, 4) * 100).to(dtype)
    volume = to_sublattices(grid, x, rows(grid))
    s = r // 2
    assert volume.shape == (3, 8, s, s, s) and volume.dtype == dtype
    assert torch.equal(from_sublattices(grid, volume, rows(grid)), x)
    # channels-last as built; a channels-first copy reads back the same
    assert volume.is_contiguous(memory_format=torch.channels_last_3d)
    assert torch.equal(from_sublattices(grid, volume.contiguous(), rows(grid)), x)


@pytest.mark.parametrize("r", [8, 10])
def test_each_cell_holds_the_even_and_the_odd_vertex_the_geometry_puts_there(r):
    grid = build(r)
    s = sublattice_size(grid)
    verts = torch.from_numpy(grid.verts)[None]  # [1, V, 3]: the positions themselves
    volume = to_sublattices(grid, verts, rows(grid))[0]  # [6, S, S, S]
    filled = to_sublattices(grid, torch.ones(1, grid.num_verts, 1), rows(grid))[0]  # [2, S^3]
    cells = np.stack(np.meshgrid(*[np.arange(s)] * 3, indexing="ij"), -1)  # [S, S, S, 3]
    for sub in (0, 1):
        site = 2 * cells + sub  # (2a, 2b, 2c) or (2a+1, 2b+1, 2c+1)
        expected = torch.from_numpy((site * grid.spacing - 0.5).astype(np.float32))
        held = volume[3 * sub : 3 * sub + 3].permute(1, 2, 3, 0)
        real = filled[sub].bool()
        torch.testing.assert_close(held[real], expected[real], rtol=0, atol=1e-6)
        assert torch.count_nonzero(held[~real]) == 0
    # every cell a vertex but the two corners no tet reaches
    assert int(filled.sum()) == grid.num_verts == 2 * s**3 - 2
    assert not filled[0, 0, 0, 0] and not filled[1, -1, -1, -1]


def test_one_3x3x3_convolution_reaches_all_14_edge_neighbours():
    grid = build(16)
    v = int(np.abs(grid.lattice_index - 8).sum(1).argmin())
    a, b = grid.edges.T
    neighbours = np.unique(np.concatenate([b[a == v], a[b == v]]))
    assert len(neighbours) == 14
    x = torch.zeros(1, grid.num_verts, 1, dtype=torch.float64)
    x[0, v] = 1.0
    volume = to_sublattices(grid, x, rows(grid))
    reached = F.conv3d(volume, torch.ones(2, 2, 3, 3, 3, dtype=torch.float64), padding=1)
    change = from_sublattices(grid, reached, rows(grid))[0, :, 0].numpy()
    assert (change[neighbours] > 0).all()
    # and exactly the vertices whose cell is within one of the vertex's own, on either
    # sublattice: 2 x 27
    cells = grid.lattice_index // 2
    near = np.abs(cells - cells[v]).max(1) <= 1
    assert np.array_equal(change > 0, near) and near.sum() == 54
    # on the cubic lattice, a 3x3x3 reaches only the 8 diagonal ones: axial ones are 2 away
    steps = np.abs(grid.lattice_index - grid.lattice_index[v]).max(1)
    assert (steps[neighbours] == 2).sum() == 6


def test_a_grid_that_is_not_bcc_is_one_line_naming_the_fix():
    grid = build(8)
    shifted = grid.lattice_index.copy()
    shifted[0] = [0, 0, 1]
    with pytest.raises(MdError, match="not a BCC grid.*use the unet3d denoiser"):
        sublattice_index(dataclasses.replace(grid, lattice_index=shifted))


def test_a_volume_of_another_size_is_an_md_error():
    grid = build(8)
    with pytest.raises(MdError, match=r"\[B, 2C, 4, 4, 4\] for grid bcc-8"):
        from_sublattices(grid, torch.zeros(1, 8, 5, 5, 5), rows(grid))
    with pytest.raises(MdError, match="expected per-vertex values"):
        to_sublattices(grid, torch.zeros(1, 5, 4), rows(grid))


def test_differentiable_both_ways():
    grid = build(8)
    x = torch.randn(2, grid.num_verts, 4, requires_grad=True)
    weights = torch.randn(2, grid.num_verts, 4)
    (
        from_sublattices(grid, to_sublattices(grid, x, rows(grid)), rows(grid)) * weights
    ).sum().backward()
    assert torch.equal(x.grad, weights)
