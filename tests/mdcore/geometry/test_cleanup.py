"""cleanup: floating components go, Laplacian smoothing is the plain (shrinking) kind, Taubin's
lambda/mu does not shrink, and the presets are what the docs say."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from mdcore.errors import FieldError
from mdcore.geometry.cleanup import (
    CLEANUPS,
    RECORD_CLEANUP,
    CleanupConfig,
    laplacian_smooth,
    postprocess,
    remove_small_components,
    taubin_smooth,
)
from mdcore.geometry.mesh import Mesh


def _sphere_and_speck() -> tuple[Mesh, int]:
    big = trimesh.creation.icosphere(subdivisions=3)  # 1280 faces, radius 1
    speck = trimesh.creation.box(extents=[0.1, 0.1, 0.1])  # 12 faces
    speck.apply_translation([3.0, 0.0, 0.0])
    both = Mesh.from_trimesh(trimesh.util.concatenate([big, speck]))
    both.tet_index = torch.arange(both.num_faces) * 10
    return both, len(big.faces)


def test_remove_small_components_drops_the_speck_and_keeps_the_sphere() -> None:
    mesh, big_faces = _sphere_and_speck()
    kept = remove_small_components(mesh)
    assert kept.num_faces == big_faces
    assert kept.num_verts == 642  # the speck's vertices are gone too
    np.testing.assert_allclose(kept.verts.norm(dim=1).numpy(), 1.0, atol=1e-5)
    assert torch.equal(kept.tet_index, torch.arange(big_faces) * 10)
    assert int(kept.faces.max()) == kept.num_verts - 1
    assert kept.verts.dtype == torch.float32


def test_thresholds_by_fraction_and_by_face_count() -> None:
    mesh, big_faces = _sphere_and_speck()
    assert remove_small_components(mesh, min_fraction=0.0).num_faces == big_faces + 12
    only_count = remove_small_components(mesh, min_fraction=0.0, min_faces=13)
    assert only_count.num_faces == big_faces
    assert remove_small_components(mesh, min_fraction=0.0, min_faces=12).num_faces == big_faces + 12


def test_equal_components_are_both_kept() -> None:
    a = trimesh.creation.box()
    b = trimesh.creation.box()
    b.apply_translation([5.0, 0.0, 0.0])
    mesh = Mesh.from_trimesh(trimesh.util.concatenate([a, b]))
    assert remove_small_components(mesh).num_faces == 24


def test_one_step_is_the_umbrella_update() -> None:
    # regular tetrahedron about the origin: each vertex's neighbour mean is -v/3, so one
    # step gives v + lam * (-v/3 - v); no volume correction undoes the shrink
    verts = torch.tensor([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])
    faces = torch.tensor([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    out = laplacian_smooth(Mesh(verts, faces), lam=0.25, iterations=5)
    factor = (1 - 0.25 * 4 / 3) ** 5
    np.testing.assert_allclose(out.verts.numpy(), verts.numpy() * factor, rtol=1e-6)


def test_smoothing_pulls_a_noisy_sphere_toward_the_sphere() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=3)
    rng = np.random.default_rng(0)
    noisy = sphere.vertices * (1 + 0.05 * rng.standard_normal((len(sphere.vertices), 1)))
    mesh = Mesh.from_trimesh(trimesh.Trimesh(noisy, sphere.faces, process=False))
    smoothed = laplacian_smooth(mesh)
    before = mesh.verts.norm(dim=1)
    after = smoothed.verts.norm(dim=1)
    assert after.std() < 0.5 * before.std()
    assert torch.equal(smoothed.faces, mesh.faces)


def test_smoothing_does_not_restore_the_volume() -> None:
    cube = trimesh.creation.box(extents=[1.0, 1.0, 1.0]).subdivide().subdivide()
    mesh = Mesh.from_trimesh(cube)
    smoothed = laplacian_smooth(mesh, lam=0.25, iterations=5)
    assert smoothed.verts.norm(dim=1).mean() < mesh.verts.norm(dim=1).mean() - 0.01
    assert smoothed.to_trimesh().volume < 0.95 * cube.volume


def test_unused_vertices_stay_put() -> None:
    verts = torch.tensor(
        [[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0], [7.0, 7.0, 7.0]]
    )
    faces = torch.tensor([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    out = laplacian_smooth(Mesh(verts, faces))
    assert out.verts[4].tolist() == [7.0, 7.0, 7.0]
    assert out.verts[:4].norm(dim=1).max() < verts[:4].norm(dim=1).min()


def test_postprocess_does_both_and_zero_iterations_leaves_vertices_alone() -> None:
    mesh, big_faces = _sphere_and_speck()
    cleaned = postprocess(mesh, CLEANUPS["laplacian"])
    assert cleaned.num_faces == big_faces
    assert cleaned.verts.norm(dim=1).max() < 1.0 - 1e-4  # smoothed: the sphere shrank

    for unsmoothed in (
        postprocess(mesh),
        postprocess(mesh, CleanupConfig(smoother="taubin", smooth_iterations=0)),
    ):
        assert unsmoothed.num_faces == big_faces
        assert torch.equal(unsmoothed.verts, mesh.verts[: unsmoothed.num_verts])

    untouched = postprocess(mesh, CleanupConfig(min_component_fraction=0.0))
    assert torch.equal(untouched.verts, mesh.verts) and torch.equal(untouched.faces, mesh.faces)


def test_the_presets_are_the_documented_ones() -> None:
    paper = CLEANUPS["laplacian"]
    assert (paper.smoother, paper.smooth_lambda, paper.smooth_iterations) == ("laplacian", 0.25, 5)
    taubin = CLEANUPS["taubin"]
    assert (taubin.smoother, taubin.smooth_lambda, taubin.smooth_mu) == ("taubin", 0.5, 0.53)
    assert taubin.smooth_iterations == 5
    assert CLEANUPS["none"].smoother == "none" and RECORD_CLEANUP is None
    assert all(c.min_component_fraction == pytest.approx(0.05) for c in CLEANUPS.values())
    with pytest.raises(FieldError, match="smoother"):
        CleanupConfig(smoother="hc")


def _umbrella(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[N, 3] mean of each vertex's edge neighbours minus the vertex, written out."""
    neighbours: list[set[int]] = [set() for _ in verts]
    for f in faces:
        for i in range(3):
            a, b = int(f[i]), int(f[(i + 1) % 3])
            neighbours[a].add(b)
            neighbours[b].add(a)
    return np.array([verts[sorted(n)].mean(0) for n in neighbours]) - verts


def test_a_taubin_iteration_is_a_lambda_step_then_a_minus_mu_step() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=1)
    rng = np.random.default_rng(0)
    verts = sphere.vertices * (1 + 0.05 * rng.standard_normal((len(sphere.vertices), 1)))
    expected = verts.copy()
    for _ in range(2):
        expected = expected + 0.5 * _umbrella(expected, sphere.faces)
        expected = expected - 0.53 * _umbrella(expected, sphere.faces)
    mesh = Mesh(torch.from_numpy(verts), torch.from_numpy(sphere.faces))
    out = taubin_smooth(mesh, lam=0.5, mu=0.53, iterations=2)
    np.testing.assert_allclose(out.verts.numpy(), expected, rtol=0, atol=1e-12)
    assert torch.equal(out.faces, mesh.faces)


def test_taubin_takes_off_noise_without_shrinking_where_the_laplacian_shrinks() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=3)  # radius 1
    rng = np.random.default_rng(1)
    radial = 1 + 0.02 * rng.standard_normal((len(sphere.vertices), 1))
    mesh = Mesh(torch.from_numpy(sphere.vertices * radial), torch.from_numpy(sphere.faces))
    taubin = postprocess(mesh, CLEANUPS["taubin"]).verts.norm(dim=1)
    paper = postprocess(mesh, CLEANUPS["laplacian"]).verts.norm(dim=1)
    assert abs(float(taubin.mean()) - 1.0) < 0.005  # measured 1.001
    assert float(paper.mean()) < 0.99  # measured 0.985: the plain Laplacian shrinks
    assert float(taubin.std()) < 0.6 * float(radial.std())  # measured 0.45: noise halved


def test_an_empty_mesh_comes_back() -> None:
    empty = Mesh(torch.zeros(0, 3), torch.zeros(0, 3, dtype=torch.int64))
    out = postprocess(empty)
    assert out.num_verts == 0 and out.num_faces == 0
