"""Surface quality against direct references: brute-force numpy and closed forms."""

import numpy as np
import pytest
import torch
import trimesh

from mdcore.eval.surface_quality import DENSE, oriented_samples, surface_quality
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.surface_points import boundary_samples


def mesh_of(tm: trimesh.Trimesh) -> Mesh:
    return Mesh.from_trimesh(tm, dtype=torch.float64)


CUBE = mesh_of(trimesh.creation.box((1.0, 1.0, 1.0)))
SPHERE = mesh_of(trimesh.creation.icosphere(4, radius=0.5))


def brute_force(mesh, reference, points, tau, seed):
    """The same metrics by a full distance matrix in numpy, the samples drawn as md does."""
    generator = torch.Generator().manual_seed(seed)
    p, n_p = (a.numpy() for a in oriented_samples(mesh, points, generator))
    boundary, normals = (
        a.numpy()
        for a in boundary_samples(reference.verts, reference.faces, (DENSE + 1) * points, generator)
    )
    q, dense_q, n_q, n_dq = boundary[:points], boundary[points:], normals[:points], normals[points:]
    dense_p, n_dp = (a.numpy() for a in oriented_samples(mesh, DENSE * points, generator))

    def squared(a, b):
        return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)

    chamfer = squared(p, q).min(1).mean() + squared(q, p).min(1).mean()
    to_q, to_p = squared(p, dense_q), squared(q, dense_p)
    nc_p = np.abs((n_p * n_dq[to_q.argmin(1)]).sum(1)).mean()
    nc_q = np.abs((n_q * n_dp[to_p.argmin(1)]).sum(1)).mean()
    precision, recall = (to_q.min(1) <= tau**2).mean(), (to_p.min(1) <= tau**2).mean()
    f = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return chamfer, 0.5 * (nc_p + nc_q), f


def test_metrics_equal_a_brute_force_reference():
    quality = surface_quality(CUBE, SPHERE, points=300, tau=0.05, seed=3)
    chamfer, nc, f = brute_force(CUBE, SPHERE, 300, 0.05, 3)
    assert quality.chamfer == pytest.approx(chamfer, rel=1e-9)
    assert quality.normal_consistency == pytest.approx(nc, rel=1e-9)
    assert quality.f_score == pytest.approx(f, rel=1e-9)
    assert 0.0 < quality.f_score < 0.5  # the sphere touches the cube's faces, not its corners


def test_a_cube_against_itself_is_consistent_and_close():
    quality = surface_quality(CUBE, CUBE, points=20000, seed=0)
    # independent samples: only look-ups across an edge disagree (normals at 90 degrees),
    # within about half the dense spacing of the 12 edges: ~0.3% of the area
    assert quality.normal_consistency > 0.99
    assert quality.f_score == 1.0
    assert quality.tau == pytest.approx(0.01 * np.sqrt(3))


def test_a_cube_against_a_sphere_is_bounded_by_the_closed_form():
    # Each sphere point's nearest cube sample is on the face its direction d points most
    # towards, so |n . n'| = max_i |d_i| there; its mean over the sphere is about 0.83, and
    # the cube's side of the average lies in (0.5, 1): the total lies in (0.65, 0.95).
    directions = np.random.default_rng(0).normal(size=(200000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    sphere_side = np.abs(directions).max(1).mean()
    quality = surface_quality(SPHERE, CUBE, points=20000, seed=1)
    assert sphere_side == pytest.approx(0.83, abs=0.01)
    assert 0.65 < quality.normal_consistency < 0.95


def test_f_score_at_the_threshold():
    offset = torch.tensor([0.002, 0.0, 0.0], dtype=torch.float64)
    shifted = Mesh(CUBE.verts + offset, CUBE.faces)
    assert surface_quality(shifted, CUBE, points=20000, tau=0.01).f_score > 0.999
    far = Mesh(CUBE.verts * 1.2, CUBE.faces)  # every face 0.1 away
    assert surface_quality(far, CUBE, points=5000, tau=0.01).f_score == 0.0


def test_an_empty_mesh_scores_nothing():
    empty = Mesh(torch.zeros(0, 3, dtype=torch.float64), torch.zeros(0, 3, dtype=torch.int64))
    quality = surface_quality(empty, CUBE)
    assert (quality.chamfer, quality.normal_consistency, quality.f_score) == (np.inf, 0.0, 0.0)
    assert quality.tau == pytest.approx(0.01 * np.sqrt(3))


def test_the_default_threshold_is_a_share_of_the_reference_box_diagonal():
    slab = mesh_of(trimesh.creation.box((4.0, 1.0, 2.0)))
    quality = surface_quality(slab, slab, points=2000)
    assert quality.tau == pytest.approx(0.01 * np.sqrt(16 + 1 + 4))


def test_faces_inside_the_reference_solid_are_not_scored():
    # a cube with a smaller cube inside it: the inner faces bound no surface of the solid,
    # so the outer cube alone scores as a perfect fit of it
    inner = trimesh.creation.box((0.5, 0.5, 0.5))
    soup = mesh_of(trimesh.util.concatenate([trimesh.creation.box((1.0, 1.0, 1.0)), inner]))
    quality = surface_quality(CUBE, soup, points=20000)
    assert quality.normal_consistency > 0.99
    assert quality.f_score == 1.0
    assert quality.chamfer < 1e-3
    # the inner cube is a fifth of the soup's area: scored, it would cost that share of F
    assert surface_quality(soup, CUBE, points=20000).f_score < 0.95
