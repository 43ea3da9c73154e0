"""Lattice embedding: exact round trips, zeros off the sites, gradients, dtypes, errors."""

from __future__ import annotations

import pytest
import torch

from md_plugins.grids.bcc import build
from mdcore.errors import MdError
from mdcore.geometry.lattice import flat_index, from_lattice, site_mask, to_lattice


@pytest.fixture(scope="module")
def grid():
    return build(8)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.int64])
def test_round_trip_is_exact(grid, dtype):
    x = (torch.randn(3, grid.num_verts, 4) * 100).to(dtype)
    lattice = to_lattice(grid, x)
    assert lattice.shape == (3, 4, 8, 8, 8) and lattice.dtype == dtype
    assert torch.equal(from_lattice(grid, lattice), x)


def test_values_sit_at_their_sites_and_zeros_elsewhere(grid):
    x = torch.randn(2, grid.num_verts, 3)
    lattice = to_lattice(grid, x)
    i, j, k = grid.tensors().lattice_index.T
    assert torch.equal(lattice[:, :, i, j, k], x.transpose(1, 2))
    mask = site_mask(grid)
    assert mask.shape == (8, 8, 8) and mask.dtype == torch.bool
    assert int(mask.sum()) == grid.num_verts
    assert (lattice[:, :, ~mask] == 0).all()
    # all-even or all-odd cells only, less the two unused corners
    parity = torch.stack(torch.meshgrid(*[torch.arange(8)] * 3, indexing="ij")) % 2
    assert not mask[~((parity == 0).all(0) | (parity == 1).all(0))].any()
    assert not mask[0, 0, 0] and not mask[7, 7, 7]


@pytest.mark.parametrize("resolution", [8, 12])
def test_lattice_axes_are_the_x_y_z_axes_of_space(resolution):
    """Read from the positions alone, not the grid's own index tables: lattice cell
    [i, j, k] holds the vertex at (i, j, k) lattice steps from the corner (-0.5, -0.5, -0.5),
    so a convolution's neighbours along axis d are neighbours in space along axis d."""
    grid = build(resolution)
    verts = torch.from_numpy(grid.verts).double()
    lattice = to_lattice(grid, verts[None])[0]  # [3, R, R, R]: each vertex's own x, y, z
    steps = torch.arange(resolution, dtype=torch.float64) * grid.spacing - 0.5
    cells = torch.stack(torch.meshgrid(steps, steps, steps, indexing="ij"))
    mask = site_mask(grid)
    assert int(mask.sum()) == grid.num_verts
    torch.testing.assert_close(lattice[:, mask], cells[:, mask], rtol=0, atol=1e-6)
    back = from_lattice(grid, cells[None].clone())[0]
    torch.testing.assert_close(back, verts, rtol=0, atol=1e-6)


def test_lattice_to_vertices_to_lattice_keeps_the_sites(grid):
    lattice = torch.randn(1, 2, 8, 8, 8)
    again = to_lattice(grid, from_lattice(grid, lattice))
    assert torch.equal(again, lattice * site_mask(grid))


def test_differentiable_both_ways(grid):
    x = torch.randn(1, grid.num_verts, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: to_lattice(grid, t), (x,))
    lat = torch.randn(1, 2, 8, 8, 8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: from_lattice(grid, t), (lat,))
    (from_lattice(grid, lat) ** 2).sum().backward()
    torch.testing.assert_close(lat.grad, 2 * lat.detach() * site_mask(grid))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda(grid):
    x = torch.randn(2, grid.num_verts, 4, device="cuda")
    assert torch.equal(from_lattice(grid, to_lattice(grid, x)), x)
    assert site_mask(grid, "cuda").device.type == "cuda"


def test_bad_shapes_are_md_errors(grid):
    with pytest.raises(MdError, match=r"\[B, 126, C\]"):
        to_lattice(grid, torch.zeros(1, 125, 4))
    with pytest.raises(MdError, match=r"\[B, C, 8, 8, 8\]"):
        from_lattice(grid, torch.zeros(1, 4, 8, 8))
    with pytest.raises(MdError, match=r"got \[1, 4, 8, 8, 9\]"):
        from_lattice(grid, torch.zeros(1, 4, 8, 8, 9))
    with pytest.raises(MdError, match=r"\[B, 126, C\]"):
        to_lattice(grid, torch.zeros(126, 4))


def test_an_index_given_is_the_one_used(grid):
    """A network passes its own copy of flat_index (a buffer); the functions must read that
    one, not look the grid's up again. Shown with another index: the first vertex's site
    given to every vertex."""
    x = torch.arange(1.0, grid.num_verts + 1).reshape(1, -1, 1)
    first = flat_index(grid)[:1].expand(grid.num_verts)
    lattice = to_lattice(grid, x, first)
    assert torch.count_nonzero(lattice) == 1  # every write went to the one site
    gathered = from_lattice(grid, to_lattice(grid, x), first)
    assert torch.equal(gathered, torch.ones_like(x))  # every vertex read the first one's site
    assert torch.equal(from_lattice(grid, to_lattice(grid, x)), x)
