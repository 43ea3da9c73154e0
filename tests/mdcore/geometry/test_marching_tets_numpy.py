"""The numpy extractor of the torch-free runtime against the torch extractor."""

import numpy as np
import pytest
import torch

from md_plugins.extractors.marching_tets_extractor import MarchingTets
from md_plugins.grids.bcc import build
from mdcore.errors import MdError
from mdcore.geometry.cleanup import CLEANUPS, postprocess
from mdcore.geometry.marching_tets_numpy import extract_numpy
from mdcore.geometry.mesh import Mesh


@pytest.fixture(scope="module")
def grid():
    return build(16)


def _random_state(grid, seed):
    rng = np.random.default_rng(seed)
    sdf = rng.standard_normal((3, grid.num_verts)).astype(np.float32)
    sdf[1] = np.linalg.norm(grid.verts, axis=1) - 0.3  # a sphere, besides pure noise
    sdf[2] = 1.0  # no surface at all
    noise = rng.standard_normal((3, grid.num_verts, 3)).astype(np.float32)
    return sdf, grid.verts + 0.2 * grid.spacing * noise


@pytest.mark.parametrize("seed", [0, 1])
def test_numpy_extraction_equals_the_torch_extractor(grid, seed):
    sdf, positions = _random_state(grid, seed)
    mine = extract_numpy(grid, sdf, positions)
    theirs = MarchingTets().extract(grid, torch.from_numpy(sdf), torch.from_numpy(positions))
    assert [m.num_faces for m in mine][2] == 0 and mine[0].num_faces > 1000
    for a, b in zip(mine, theirs, strict=True):
        assert isinstance(a.verts, np.ndarray) and a.verts.dtype == np.float32
        np.testing.assert_array_equal(a.faces, b.faces.numpy())
        np.testing.assert_array_equal(a.tet_index, b.tet_index.numpy())
        np.testing.assert_allclose(a.verts, b.verts.numpy(), rtol=0, atol=1e-6)


def test_numpy_extraction_of_a_plane_puts_vertices_on_it(grid):
    # sdf = x - 0.013 is linear, so every crossing vertex lies exactly on the plane
    verts = grid.verts.astype(np.float64)
    (mesh,) = extract_numpy(grid, (verts[:, 0] - 0.013)[None], verts[None])
    np.testing.assert_allclose(mesh.verts[:, 0], 0.013, atol=1e-12)
    normals = np.cross(
        mesh.verts[mesh.faces[:, 1]] - mesh.verts[mesh.faces[:, 0]],
        mesh.verts[mesh.faces[:, 2]] - mesh.verts[mesh.faces[:, 0]],
    )
    assert (normals[:, 0] > 0).all()  # wound towards +x, the outside


def test_zero_sdf_counts_as_outside_as_in_the_torch_extractor(grid):
    verts = grid.verts.astype(np.float64)
    planes = np.unique(verts[:, 0])[[5, 10]]
    sdf = ((verts[:, 0] - planes[0]) * (verts[:, 0] - planes[1]))[None]  # zero on both planes
    assert (sdf == 0).sum() > 50
    (mesh,) = extract_numpy(grid, sdf, verts[None])
    (same,) = extract_numpy(grid, np.where(sdf == 0, 1.0, sdf), verts[None])
    (theirs,) = MarchingTets().extract(grid, torch.from_numpy(sdf), torch.from_numpy(verts[None]))
    assert mesh.num_faces > 0
    np.testing.assert_array_equal(mesh.faces, same.faces)
    np.testing.assert_array_equal(mesh.faces, theirs.faces.numpy())
    np.testing.assert_array_equal(mesh.verts, theirs.verts.numpy())


@pytest.mark.parametrize(
    ("sdf", "positions"),
    [
        ((1, 7), (1, 7, 3)),  # neither fits the grid
        ((1, 1022), (1, 7, 3)),  # the positions do not
        ((1, 1022), (2, 1022, 3)),  # nor here: another batch size
        ((1022,), (1, 1022, 3)),  # no batch dimension
    ],
)
def test_bad_shapes_are_one_error(grid, sdf, positions):
    with pytest.raises(MdError, match=r"sdf must be \[B, 1022\] and positions \[B, 1022, 3\]"):
        extract_numpy(grid, np.zeros(sdf), np.zeros(positions))


def test_cleanup_takes_numpy_meshes_and_agrees_with_torch(grid):
    sdf, positions = _random_state(grid, 0)
    (mesh,) = extract_numpy(grid, sdf[1:2], positions[1:2])
    torch_mesh = Mesh(torch.from_numpy(mesh.verts), torch.from_numpy(mesh.faces))
    smooth = CLEANUPS["taubin"]
    a, b = postprocess(mesh, smooth), postprocess(torch_mesh, smooth)
    assert isinstance(a.verts, np.ndarray) and a.verts.dtype == np.float32
    np.testing.assert_array_equal(a.faces, b.faces.numpy())
    np.testing.assert_allclose(a.verts, b.verts.numpy(), atol=1e-7)
    assert not np.allclose(a.verts, mesh.verts[np.unique(mesh.faces)])  # it did smooth
