"""Marching tetrahedra, torch and Warp: geometry, winding, welding, parity, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import mdcore
from md_plugins.grids.bcc import build
from mdcore.errors import MdError
from mdcore.geometry.marching_tets_tables import CASE_COUNT, CASE_TRIANGLES
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.tetgrid import TET_EDGE_PAIRS

EXTRACTORS = ["marching-tets", "marching-tets-warp"]


@pytest.fixture(scope="module")
def grid16():
    return build(16)


@pytest.fixture(scope="module")
def grid64():
    return build(64)


def extractor(name: str):
    return mdcore.get("extractor", name)()


def jittered(grid, batch: int, seed: int = 0) -> torch.Tensor:
    """[B, V, 3] rest positions moved by up to 0.2 lattice steps (tets stay positive)."""
    g = torch.Generator().manual_seed(seed)
    noise = torch.rand(batch, grid.num_verts, 3, generator=g) * 2 - 1
    return grid.tensors().verts + 0.2 * grid.spacing * noise


def canonical(mesh: Mesh) -> tuple[np.ndarray, set[tuple[int, ...]]]:
    """Sorted vertex rows, and (source tet, face) with the face over those rows rotated to start
    at its smallest index (a rotation keeps the winding): equal meshes up to ordering."""
    verts = mesh.verts.detach().double().numpy()
    order = np.lexsort(verts.T[::-1])
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    faces = set()
    for tet, face in zip(mesh.tet_index.tolist(), rank[mesh.faces.numpy()].tolist(), strict=True):
        i = face.index(min(face))
        faces.add((tet, *face[i:], *face[:i]))
    return verts[order], faces


def test_case_tables_cover_every_crossing_pattern():
    for case in range(16):
        inside = [case >> i & 1 for i in range(4)]
        crossing = {e for e, (a, b) in enumerate(TET_EDGE_PAIRS) if inside[a] != inside[b]}
        count = int(CASE_COUNT[case])
        assert count == {0: 0, 3: 1, 4: 2}[len(crossing)]
        used = set(CASE_TRIANGLES[case, : 3 * count].tolist()) if count else set()
        assert used == crossing


@pytest.mark.parametrize("name", EXTRACTORS)
def test_sphere_is_watertight_outward_and_accurate(grid64, name):
    radius = 0.3
    positions = grid64.tensors().verts[None]
    sdf = positions.norm(dim=-1) - radius
    (mesh,) = extractor(name).extract(grid64, sdf, positions)
    assert mesh.faces.dtype == torch.int64 and mesh.tet_index.dtype == torch.int64
    tm = mesh.to_trimesh()
    assert tm.is_watertight
    assert tm.euler_number == 2
    assert tm.volume > 0
    assert tm.area == pytest.approx(4 * math.pi * radius**2, rel=5e-3)
    assert tm.volume == pytest.approx(4 / 3 * math.pi * radius**3, rel=1e-2)
    # every face normal points away from the centre, not only on balance
    assert (np.einsum("ij,ij->i", tm.face_normals, tm.triangles_center) > 0).all()
    # welded: no two vertices coincide, and every vertex lies on the sphere up to the grid error
    assert np.unique(tm.vertices.round(9), axis=0).shape[0] == mesh.num_verts
    assert np.abs(np.linalg.norm(tm.vertices, axis=1) - radius).max() < grid64.spacing / 4


def test_vertices_follow_the_interpolation_formula(grid16):
    positions = jittered(grid16, 1)
    sdf = torch.randn(1, grid16.num_verts, generator=torch.Generator().manual_seed(3))
    (mesh,) = extractor("marching-tets").extract(grid16, sdf, positions)
    a, b = grid16.tensors().edges.T
    crossing = (sdf[0, a] < 0) != (sdf[0, b] < 0)
    sa, sb = sdf[0, a[crossing], None], sdf[0, b[crossing], None]
    pa, pb = positions[0, a[crossing]], positions[0, b[crossing]]
    torch.testing.assert_close(mesh.verts, (pa * sb - pb * sa) / (sb - sa))  # in edge order


def test_faces_lie_in_their_tets_and_wind_along_the_gradient(grid16):
    """On a linear sdf, each face sits inside its source tet and faces along +gradient."""
    positions = jittered(grid16, 1, seed=5)
    direction = torch.tensor([0.3, -0.5, 0.8])
    sdf = positions @ direction + 0.01
    (mesh,) = extractor("marching-tets").extract(grid16, sdf, positions)
    corners = positions[0, grid16.tensors().tets[mesh.tet_index]].double()  # [F, 4, 3]
    points = mesh.verts[mesh.faces].double()  # [F, 3, 3]
    frame = (corners[:, 1:] - corners[:, :1]).transpose(1, 2)
    weights = torch.linalg.solve(frame, (points - corners[:, :1]).transpose(1, 2))
    assert (weights > -1e-5).all() and (weights.sum(1) < 1 + 1e-5).all()  # float32 inputs
    normal = torch.linalg.cross(points[:, 1] - points[:, 0], points[:, 2] - points[:, 0])
    assert (normal @ direction.double() > 0).all()
    assert mesh.num_faces > 100


def test_torch_and_warp_give_the_same_mesh_on_random_sdfs(grid16):
    g = torch.Generator().manual_seed(1)
    sdf = torch.randn(2, grid16.num_verts, generator=g)
    positions = jittered(grid16, 2, seed=2)
    by_torch = extractor("marching-tets").extract(grid16, sdf, positions)
    by_warp = extractor("marching-tets-warp").extract(grid16, sdf, positions)
    assert len(by_torch) == len(by_warp) == 2
    for a, b in zip(by_torch, by_warp, strict=True):
        assert a.num_faces > 1000
        verts_a, faces_a = canonical(a)
        verts_b, faces_b = canonical(b)
        np.testing.assert_array_equal(verts_a, verts_b)
        assert faces_a == faces_b and len(faces_a) == a.num_faces == b.num_faces


@pytest.mark.parametrize("name", EXTRACTORS)
def test_batch_matches_one_by_one(grid16, name):
    g = torch.Generator().manual_seed(4)
    sdf = torch.randn(3, grid16.num_verts, generator=g)
    positions = jittered(grid16, 3, seed=4)
    ex = extractor(name)
    batched = ex.extract(grid16, sdf, positions)
    for i, mesh in enumerate(batched):
        (alone,) = ex.extract(grid16, sdf[i : i + 1], positions[i : i + 1])
        assert torch.equal(mesh.verts, alone.verts)
        assert torch.equal(mesh.faces, alone.faces)
        assert torch.equal(mesh.tet_index, alone.tet_index)


def test_gradcheck_wrt_sdf_and_positions():
    grid = build(6)
    g = torch.Generator().manual_seed(0)
    positions = jittered(grid, 1).double().requires_grad_()
    noise = torch.rand(1, grid.num_verts, generator=g, dtype=torch.float64)
    # keep every |sdf| >= 0.05 so the finite-difference steps never flip a sign
    sdf = positions.detach().norm(dim=-1) - 0.3
    sdf = (sdf.sign() * (sdf.abs() + 0.05 + 0.1 * noise)).requires_grad_()
    ex = extractor("marching-tets")
    (mesh,) = ex.extract(grid, sdf, positions)
    assert mesh.num_verts > 20

    def verts(s, p):
        return ex.extract(grid, s, p)[0].verts

    assert torch.autograd.gradcheck(verts, (sdf, positions))
    weights = torch.randn(mesh.num_verts, 3, generator=g, dtype=torch.float64)
    (sdf_grad_torch, pos_grad_torch) = torch.autograd.grad(
        (mesh.verts * weights).sum(), (sdf, positions)
    )
    (warp_mesh,) = extractor("marching-tets-warp").extract(grid, sdf, positions)
    sdf_grad_warp, pos_grad_warp = torch.autograd.grad(
        (warp_mesh.verts * weights).sum(), (sdf, positions)
    )
    torch.testing.assert_close(sdf_grad_warp, sdf_grad_torch)
    torch.testing.assert_close(pos_grad_warp, pos_grad_torch)


@pytest.mark.parametrize("name", EXTRACTORS)
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_no_crossing_gives_empty_meshes(grid16, name, sign):
    sdf = torch.full((2, grid16.num_verts), sign)
    meshes = extractor(name).extract(grid16, sdf, grid16.tensors().verts.expand(2, -1, -1))
    for mesh in meshes:
        assert mesh.is_empty and mesh.verts.shape == (0, 3) and mesh.faces.shape == (0, 3)
        assert mesh.faces.dtype == torch.int64 and mesh.tet_index.shape == (0,)


@pytest.mark.parametrize("name", EXTRACTORS)
def test_zero_sdf_counts_as_outside(grid16, name):
    positions = grid16.tensors().verts[None]
    sdf = (positions[..., 0] * 15).round() / 15  # whole lattice planes exactly at zero
    (mesh,) = extractor(name).extract(grid16, sdf, positions)
    assert torch.isfinite(mesh.verts).all() and mesh.num_faces > 0
    (same,) = extractor(name).extract(grid16, torch.where(sdf == 0, 1.0, sdf), positions)
    assert torch.equal(mesh.faces, same.faces) and torch.equal(mesh.tet_index, same.tet_index)
    # a zero vertex is the surface point of each of its crossing edges
    zero = positions[0, sdf[0] == 0]
    assert ((mesh.verts[:, None] - zero[None]).abs().sum(-1).min(1).values == 0).all()


@pytest.mark.parametrize("name", EXTRACTORS)
def test_float64_inputs_give_float64_vertices(grid16, name):
    positions = grid16.tensors().verts[None].double()
    (mesh,) = extractor(name).extract(grid16, positions.norm(dim=-1) - 0.3, positions)
    assert mesh.verts.dtype == torch.float64 and mesh.num_faces > 0


@pytest.mark.parametrize("name", EXTRACTORS)
def test_bad_shapes_are_md_errors(grid16, name):
    ex = extractor(name)
    with pytest.raises(MdError, match=r"sdf must be \[B, 1022\]"):
        ex.extract(grid16, torch.zeros(1, 10), grid16.tensors().verts[None])
    with pytest.raises(MdError, match=r"positions must be \[2, 1022, 3\]"):
        ex.extract(grid16, torch.zeros(2, grid16.num_verts), grid16.tensors().verts[None])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("name", EXTRACTORS)
def test_cuda_matches_cpu(grid16, name):
    if name == "marching-tets-warp":
        pytest.importorskip("warp", reason="warp-lang is not installed on this machine")
    sdf = torch.randn(2, grid16.num_verts)
    positions = jittered(grid16, 2)
    ex = extractor(name)
    on_cpu = ex.extract(grid16, sdf, positions)
    on_gpu = ex.extract(grid16, sdf.cuda(), positions.cuda())
    for a, b in zip(on_cpu, on_gpu, strict=True):
        assert torch.equal(a.faces, b.faces.cpu())
        torch.testing.assert_close(a.verts, b.verts.cpu())
