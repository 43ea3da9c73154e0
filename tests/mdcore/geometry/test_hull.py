"""Surfaces closed at the grid's hull: the hull's vertices against an independent count, and
boxes and spheres of the size md normalises shapes to, watertight at every R."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from md_plugins.grids.bcc import build
from mdcore.geometry.hull import close_at_hull
from mdcore.geometry.marching_tets_numpy import extract_numpy
from mdcore.geometry.mesh_io import EXTENT


def faces_of_one_tet(tets: np.ndarray) -> np.ndarray:
    """[F, 3] sorted faces that exactly one tet has, by np.unique over rows."""
    faces = np.concatenate(
        [tets[:, [0, 1, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 3]], tets[:, [1, 2, 3]]]
    )
    rows, counts = np.unique(np.sort(faces, axis=1), axis=0, return_counts=True)
    return rows[counts == 1]


@pytest.mark.parametrize("resolution", [8, 16, 24])
def test_the_hull_is_the_vertices_of_the_faces_only_one_tet_has(resolution):
    grid = build(resolution)
    expected = np.zeros(grid.num_verts, dtype=bool)
    expected[faces_of_one_tet(grid.tets).ravel()] = True
    assert np.array_equal(grid.hull_vertices(), expected)
    # the BCC grid's hull: every site on the cube's faces, and one lattice step inside on some
    corner = np.abs(grid.verts).max(axis=1)
    assert np.isclose(corner[expected].min(), 0.5 - grid.spacing)
    assert (expected[np.isclose(corner, 0.5)]).all()


def test_the_r24_hull_is_where_the_issue_found_it():
    grid = build(24)
    hull = grid.hull_vertices()
    inside = np.isclose(np.abs(grid.verts[hull]).max(axis=1), 0.5 - 1 / 23)
    assert hull.sum() == 1454 and inside.sum() == 662


def closed(mesh) -> bool:
    """Every edge of two faces, consistently wound (the raw extraction, vertices unmerged)."""
    shape = trimesh.Trimesh(mesh.verts, mesh.faces, process=False)
    edges, counts = np.unique(np.sort(shape.edges, axis=1), axis=0, return_counts=True)
    return len(shape.faces) > 0 and bool((counts == 2).all()) and shape.is_winding_consistent


def extracted(grid, sdf: np.ndarray, hull: bool = True):
    sdf = sdf[None].astype(np.float32)
    if hull:
        sdf = close_at_hull(grid, sdf)
    return extract_numpy(grid, sdf, grid.verts[None])[0]


def box(grid, half: float) -> np.ndarray:
    return np.abs(grid.verts.astype(np.float64)).max(axis=1) - half


def sphere(grid, radius: float) -> np.ndarray:
    return np.linalg.norm(grid.verts.astype(np.float64), axis=1) - radius


VOLUME = {box: lambda s: (2 * s) ** 3, sphere: lambda s: 4 / 3 * np.pi * s**3}


@pytest.mark.parametrize("resolution", [16, 24, 32, 64])
@pytest.mark.parametrize("shape", [box, sphere])
def test_shapes_of_the_normalised_size_and_larger_come_out_watertight(resolution, shape):
    grid = build(resolution)
    for size in (EXTENT / 2, 0.5 - grid.spacing, 0.5, 0.7):
        mesh = extracted(grid, shape(grid, size))
        assert closed(mesh), (resolution, size)
        assert np.abs(mesh.verts).max() <= 0.5 + 1e-6  # capped by the hull beyond it
    if resolution >= 24:  # the hull is beyond the normalised size: the shape is held whole
        mesh = extracted(grid, shape(grid, EXTENT / 2))
        volume = trimesh.Trimesh(mesh.verts, mesh.faces, process=False).volume
        assert volume == pytest.approx(VOLUME[shape](EXTENT / 2), rel=0.015)


def test_without_the_closure_a_shape_that_reaches_the_hull_is_open():
    grid = build(24)
    assert closed(extracted(grid, box(grid, 0.45), hull=False))  # inside the hull: closed
    assert not closed(extracted(grid, box(grid, 0.46), hull=False))
    assert closed(extracted(grid, box(grid, 0.46)))


def test_the_closure_keeps_inside_vertices_and_a_fits_gradient():
    grid = build(8)
    hull = grid.hull_vertices()
    sdf = torch.linspace(-1, 1, grid.num_verts, dtype=torch.float64).requires_grad_(True)
    held = close_at_hull(grid, sdf)
    assert torch.equal(held[~torch.from_numpy(hull)], sdf[~torch.from_numpy(hull)])
    assert (held[torch.from_numpy(hull)] >= 0).all()
    held.sum().backward()
    expected = np.where(hull, np.sign(sdf.detach().numpy()), 1.0)
    np.testing.assert_array_equal(sdf.grad.numpy(), expected)
    as_numpy = close_at_hull(grid, sdf.detach().numpy())
    np.testing.assert_array_equal(as_numpy, held.detach().numpy())
