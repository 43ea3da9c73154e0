"""The fit's normal-smoothness term against counts and angles worked out by hand."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
import trimesh

from mdcore.fit.smoothness import adjacent_faces, normal_smoothness
from mdcore.geometry.mesh import Mesh


def as_mesh(tm: trimesh.Trimesh) -> Mesh:
    return Mesh(torch.tensor(tm.vertices, dtype=torch.float64), torch.tensor(tm.faces))


def test_a_cube_has_eighteen_adjacent_pairs_and_twelve_right_angles():
    cube = as_mesh(trimesh.creation.box())
    pairs = adjacent_faces(cube.faces, cube.num_verts)
    assert pairs.shape == (18, 2)  # one per edge of the triangulated cube
    # 6 diagonals join coplanar triangles (1 - cos 0 = 0); 12 cube edges join faces at 90 deg
    assert float(normal_smoothness(cube)) == pytest.approx(12 / 18)


def test_pairs_equal_a_loop_over_faces_on_an_icosphere():
    sphere = as_mesh(trimesh.creation.icosphere(2))
    faces = sphere.faces.tolist()
    expected = {
        (i, j)
        for i, j in itertools.combinations(range(len(faces)), 2)
        if len(set(faces[i]) & set(faces[j])) == 2
    }
    pairs = adjacent_faces(sphere.faces, sphere.num_verts)
    assert {tuple(sorted(p)) for p in pairs.tolist()} == expected
    normals = torch.tensor(trimesh.Trimesh(sphere.verts.numpy(), faces).face_normals)
    reference = sum(1 - float(normals[i] @ normals[j]) for i, j in expected) / len(expected)
    assert float(normal_smoothness(sphere)) == pytest.approx(reference, rel=1e-9)


def test_a_flat_grid_is_zero_and_a_bump_raises_it_with_a_gradient_that_flattens_it():
    n = 5  # a 5 x 5 grid of points in z = 0, two triangles a cell
    xs, ys = torch.meshgrid(torch.linspace(-1, 1, n), torch.linspace(-1, 1, n), indexing="ij")
    points = torch.stack([xs, ys, torch.zeros_like(xs)], dim=-1).reshape(-1, 3).double()
    cells = [
        (i * n + j, (i + 1) * n + j, i * n + j + 1) for i in range(n - 1) for j in range(n - 1)
    ]
    faces = [f for a, b, c in cells for f in ((a, b, c), (b, b + 1, c))]
    flat = Mesh(points, torch.tensor(faces))
    assert float(normal_smoothness(flat)) == pytest.approx(0.0, abs=1e-12)
    verts = flat.verts.clone()
    centre = int(((verts[:, :2]).norm(dim=1)).argmin())
    verts[centre, 2] = 0.3
    verts.requires_grad_(True)
    value = normal_smoothness(Mesh(verts, flat.faces))
    assert float(value) > 0.01
    value.backward()
    assert float(verts.grad[centre, 2]) > 0  # descending lowers the bump
    assert math.isfinite(float(verts.grad.abs().sum()))
