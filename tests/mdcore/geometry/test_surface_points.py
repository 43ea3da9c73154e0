"""Surface sampling, nearest neighbours, chamfer and winding numbers against exact values."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh

from mdcore.geometry.surface_points import chamfer, nearest, sample_surface, winding_numbers


def sphere(radius=0.3, subdivisions=3):
    m = trimesh.creation.icosphere(subdivisions, radius=radius)
    return torch.tensor(m.vertices, dtype=torch.float64), torch.tensor(m.faces)


def test_samples_lie_on_the_surface_spread_by_area():
    verts, faces = sphere()
    points = sample_surface(verts, faces, 20000, torch.Generator().manual_seed(0))
    assert points.norm(dim=1).min() > 0.3 * math.cos(0.1) and points.norm(dim=1).max() <= 0.3001
    # uniform by area: each octant holds an eighth of the points
    octant = (points > 0).long() @ torch.tensor([1, 2, 4])
    assert torch.bincount(octant, minlength=8).float().div(20000).sub(1 / 8).abs().max() < 0.01


def test_sampling_is_seeded_and_handles_one_face_and_none():
    from mdcore.geometry.surface_points import sample_surface_faces

    verts, faces = sphere(subdivisions=1)
    a = sample_surface(verts, faces, 300, torch.Generator().manual_seed(7))
    b = sample_surface(verts, faces, 300, torch.Generator().manual_seed(7))
    c = sample_surface(verts, faces, 300, torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)
    # one triangle: every point inside it, as barycentric weights >= 0 show
    tri = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]], dtype=torch.float64)
    points, face = sample_surface_faces(tri, torch.tensor([[0, 1, 2]]), 500)
    assert torch.equal(face, torch.zeros(500, dtype=torch.int64))
    u, v = points[:, 0], points[:, 1] / 2
    assert (u >= 0).all() and (v >= 0).all() and (u + v <= 1).all() and (points[:, 2] == 0).all()
    assert 0.3 < float(u.mean()) < 0.37  # uniform over the triangle: mean weight 1/3
    # no faces: zero points on no face
    points, face = sample_surface_faces(tri, torch.zeros(0, 3, dtype=torch.int64), 4)
    assert points.shape == (4, 3) and points.dtype == torch.float64 and (points == 0).all()
    assert face.dtype == torch.int64 and face.tolist() == [-1] * 4


def test_samples_carry_gradients_to_the_vertices():
    verts, faces = sphere(subdivisions=1)
    verts.requires_grad_(True)
    sample_surface(verts, faces, 500, torch.Generator().manual_seed(1)).sum().backward()
    # each point is a convex combination of three vertices: the weights sum to one per point
    assert verts.grad[:, 0].sum().item() == pytest.approx(500.0)


def test_nearest_matches_brute_force():
    a, b = torch.rand(300, 3), torch.rand(500, 3)
    assert torch.equal(nearest(a, b), torch.cdist(a, b).argmin(dim=1))


def test_chamfer_of_a_shifted_copy():
    axis = torch.arange(10, dtype=torch.float64) / 10
    points = torch.cartesian_prod(axis, axis, axis)  # lattice of step 0.1
    assert chamfer(points, points).item() == 0.0
    shifted = points + torch.tensor([0.01, 0.0, 0.0], dtype=torch.float64)
    # each point's nearest neighbour is its twin, 0.01 away: 1e-4 squared, each way
    assert chamfer(points, shifted).item() == pytest.approx(2e-4, rel=1e-9)


def test_chamfer_is_symmetric_and_counts_both_directions():
    from scipy.spatial.distance import cdist

    g = torch.Generator().manual_seed(2)
    a = torch.rand(200, 3, generator=g, dtype=torch.float64)
    b = torch.cat([a[:50], torch.rand(150, 3, generator=g, dtype=torch.float64) + 0.5])
    squared = cdist(a.numpy(), b.numpy(), "sqeuclidean")
    expected = squared.min(1).mean() + squared.min(0).mean()
    assert chamfer(a, b).item() == pytest.approx(expected, rel=1e-12)
    assert chamfer(b, a).item() == pytest.approx(expected, rel=1e-12)
    # a subset is at distance 0 from its superset one way only; both ways count
    subset = a[:50]
    one_way = cdist(a.numpy(), subset.numpy(), "sqeuclidean").min(1).mean()
    assert one_way > 0.01 and chamfer(subset, a).item() == pytest.approx(one_way, rel=1e-12)
    batched = chamfer(torch.stack([a, b]), torch.stack([b, a]))
    torch.testing.assert_close(batched, torch.tensor([expected, expected], dtype=torch.float64))


def test_chamfer_uses_the_nearest_index_it_is_given():
    # the fitter hands in a_to_b it already has; pairing every point of a with b[0] instead
    # must show in the a -> b half, or the index would be looked up again and wasted
    g = torch.Generator().manual_seed(3)
    a, b = (torch.rand(40, 3, generator=g, dtype=torch.float64) for _ in range(2))
    squared = (a[:, None] - b[None]).square().sum(-1)  # [40 a, 40 b], brute force
    b_to_a = squared.min(0).values.mean()
    to_first = torch.zeros(40, dtype=torch.int64)
    expected = squared[:, 0].mean() + b_to_a
    assert chamfer(a, b, to_first).item() == pytest.approx(expected.item(), rel=1e-12)
    expected = squared.min(1).values.mean() + b_to_a
    assert chamfer(a, b, nearest(a, b)).item() == pytest.approx(expected.item(), rel=1e-12)


def test_winding_numbers_inside_outside_and_overlaps():
    verts, faces = sphere()
    points = torch.tensor([[0.0, 0.0, 0.0], [0.1, -0.1, 0.2], [0.4, 0.0, 0.0], [0.0, 0.5, 0.5]])
    w = winding_numbers(points, verts, faces)
    assert w.tolist() == pytest.approx([1.0, 1.0, 0.0, 0.0], abs=1e-6)
    box_a = trimesh.creation.box([0.4, 0.4, 0.4])
    box_b = trimesh.creation.box([0.4, 0.4, 0.4])
    box_b.apply_translation([0.2, 0, 0])
    both = trimesh.util.concatenate([box_a, box_b])
    w = winding_numbers(
        torch.tensor([[0.1, 0.0, 0.0], [-0.15, 0.0, 0.0], [0.6, 0.0, 0.0]], dtype=torch.float64),
        torch.tensor(both.vertices),
        torch.tensor(both.faces),
    )
    assert w.tolist() == pytest.approx([2.0, 1.0, 0.0], abs=1e-6)


def test_batched_sampling_keeps_each_mesh_apart():
    from mdcore.geometry.mesh import Mesh
    from mdcore.geometry.surface_points import sample_oriented_surfaces

    small, large = sphere(0.1, 2), sphere(0.4, 1)
    empty = Mesh(torch.zeros(0, 3, dtype=torch.float64), torch.zeros(0, 3, dtype=torch.int64))
    meshes = [Mesh(*small), empty, Mesh(*large)]
    points, _ = sample_oriented_surfaces(meshes, 3000, torch.Generator().manual_seed(2))
    assert points.shape == (3, 3000, 3)
    radius = points.norm(dim=-1)
    assert radius[0].max() <= 0.1001 and radius[0].min() > 0.09
    assert torch.all(points[1] == 0)
    assert radius[2].max() <= 0.4001 and radius[2].min() > 0.3
    # batched chamfer equals the per-row one
    other = torch.rand(3, 500, 3, dtype=torch.float64)
    rows = torch.stack([chamfer(points[i], other[i]) for i in range(3)])
    assert torch.allclose(chamfer(points, other), rows)


def test_winding_numbers_of_no_points_is_empty():
    verts = torch.eye(3)
    assert winding_numbers(torch.zeros(0, 3), verts, torch.tensor([[0, 1, 2]])).shape == (0,)


def overlapping_boxes():
    a, b = trimesh.creation.box([1.0, 1.0, 1.0]), trimesh.creation.box([1.0, 1.0, 1.0])
    b.apply_translation([0.5, 0.5, 0.5])
    both = trimesh.util.concatenate([a, b])
    return torch.tensor(both.vertices), torch.tensor(both.faces)


def test_boundary_samples_skip_faces_inside_the_solid():
    from mdcore.geometry.surface_points import boundary_samples

    verts, faces = overlapping_boxes()
    points, normals = boundary_samples(verts, faces, 6000, torch.Generator().manual_seed(0))
    assert points.shape == normals.shape == (6000, 3)
    # no sample strictly inside either box (where the other box's inner faces lie)...
    margin = 1e-6
    in_a = ((points > -0.5 + margin) & (points < 0.5 - margin)).all(1)
    in_b = ((points > margin) & (points < 1.0 - margin)).all(1)
    assert not (in_a | in_b).any()
    # ...each lies on a face of the union, its normal along the face's axis
    assert torch.allclose(normals.norm(dim=1), torch.ones(6000, dtype=torch.float64))
    assert torch.allclose(normals.abs().amax(1), torch.ones(6000, dtype=torch.float64))
    # and by area: the union's 12 faces' worth of area minus the 1.5 hidden, 10.5 in all; a
    # quarter-face (0.25) of the union, x = -0.5 with y, z < 0, holds its share
    corner = (points[:, 0] == -0.5) & (points[:, 1] < 0) & (points[:, 2] < 0)
    assert float(corner.double().mean()) == pytest.approx(0.25 / 10.5, rel=0.15)


def test_boundary_samples_of_a_closed_mesh_cover_it_with_outward_normals():
    from mdcore.geometry.surface_points import boundary_samples

    verts, faces = sphere()
    points, normals = boundary_samples(verts, faces, 4000, torch.Generator().manual_seed(4))
    radius = points.norm(dim=1)
    assert radius.max() <= 0.3001 and radius.min() > 0.29
    assert points.mean(0).abs().max() < 0.01  # spread over the whole sphere
    assert ((normals * points).sum(1) > 0).all()
