"""Every marching-tets implementation against a reference built from first principles.

The reference shares nothing with the extractors: no case table, no ``TET_EDGE_PAIRS``, no
``interpolate_crossings``. Per tet it finds the corner pairs of opposite sign, puts each
surface point where the linear SDF along that pair is zero, orders the points by angle about
the direction from the inside corners to the outside ones, and takes the polygon's vector area
(the same whichever diagonal splits a quad). The inside volume of each tet is cut out
geometrically. The torch, Warp, numpy (runtime) and classic (benchmark baseline) extractors
must all agree with it: vertices, per-tet oriented area, signed volume, closed orientable
surface.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import mdcore
from md_cli.bench.classic_marching_tets import ClassicMarchingTets
from md_plugins.grids.bcc import build
from mdcore.geometry.marching_tets_numpy import extract_numpy

EXTRACTORS = ["marching-tets", "marching-tets-warp", "numpy", "classic"]


def run(name: str, grid, sdf: np.ndarray, positions: np.ndarray):
    """``(verts [N, 3], faces [F, 3], tet_index [F] or None)`` as float64/int64 numpy."""
    if name == "numpy":
        mesh = extract_numpy(grid, sdf[None], positions[None])[0]
    else:
        ex = ClassicMarchingTets(torch.device("cpu")) if name == "classic" else None
        ex = ex or mdcore.get("extractor", name)()
        (mesh,) = ex.extract(grid, torch.from_numpy(sdf[None]), torch.from_numpy(positions[None]))
    verts, faces = mesh.arrays()
    tet = None if mesh.tet_index is None else np.asarray(mesh.tet_index, dtype=np.int64)
    return verts, faces, tet


def reference(grid, sdf: np.ndarray, positions: np.ndarray):
    """``(points {(a, b): [3]}, vector_area [T, 3], inside_volume float)`` of the level set."""
    points, areas, volume = {}, np.zeros((grid.num_tets, 3)), 0.0
    for t, corners in enumerate(grid.tets):
        s, p = sdf[corners], positions[corners]
        ins, outs = np.flatnonzero(s < 0), np.flatnonzero(s >= 0)
        whole = abs(np.linalg.det(p[1:] - p[0])) / 6
        if len(outs) == 0:
            volume += whole
        if len(ins) == 0 or len(outs) == 0:
            continue
        crossing = {}
        for i in ins:
            for o in outs:
                fraction = s[i] / (s[i] - s[o])  # the zero of the linear sdf from i to o
                crossing[(i, o)] = p[i] + fraction * (p[o] - p[i])
                points[tuple(sorted((corners[i], corners[o])))] = crossing[(i, o)]
        ring = np.array(list(crossing.values()))
        up = p[outs].mean(0) - p[ins].mean(0)  # into the outside: along the sdf gradient
        up /= np.linalg.norm(up)
        u = ring[0] - ring.mean(0)
        u -= (u @ up) * up
        w = np.cross(up, u)
        angle = np.arctan2((ring - ring.mean(0)) @ w, (ring - ring.mean(0)) @ u)
        ring = ring[np.argsort(angle)]  # counter-clockwise seen from outside
        areas[t] = 0.5 * np.cross(ring, np.roll(ring, -1, axis=0)).sum(0)
        volume += inside_volume(p, ins, outs, crossing, whole)
    return points, areas, volume


def inside_volume(p, ins, outs, crossing, whole) -> float:
    """Volume of the tet where the linear sdf is negative."""

    def tet(a, b, c, d):
        return abs(np.linalg.det(np.stack([b - a, c - a, d - a]))) / 6

    if len(ins) == 1:
        return tet(p[ins[0]], *(crossing[(ins[0], o)] for o in outs))
    if len(ins) == 3:
        return whole - tet(p[outs[0]], *(crossing[(i, outs[0])] for i in ins))
    # two inside (a, b): a wedge with end caps (a, ac, ad) and (b, bc, bd), planar sides
    (a, b), (c, d) = ins, outs
    top = [p[a], crossing[(a, c)], crossing[(a, d)]]
    bottom = [p[b], crossing[(b, c)], crossing[(b, d)]]
    return (
        tet(top[0], top[1], top[2], bottom[0])
        + tet(top[1], top[2], bottom[0], bottom[1])
        + tet(top[2], bottom[0], bottom[1], bottom[2])
    )


@pytest.fixture(scope="module")
def grid():
    return build(12)


@pytest.fixture(scope="module", params=[0, 1])
def case(request, grid):
    """A random sdf (outside on the grid's boundary, so the surface is closed) on jittered
    positions, in float64, and its reference."""
    rng = np.random.default_rng(request.param)
    sdf = rng.standard_normal(grid.num_verts) + 0.3
    sides = np.sort(grid.tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]], axis=2)
    sides, count = np.unique(sides.reshape(-1, 3), axis=0, return_counts=True)
    boundary = np.unique(sides[count == 1])  # on a triangle of one tet only
    sdf[boundary] = np.abs(sdf[boundary]) + 0.1
    jitter = rng.uniform(-0.2, 0.2, (grid.num_verts, 3)) * grid.spacing
    positions = grid.verts.astype(np.float64) + jitter
    return sdf, positions, reference(grid, sdf, positions)


@pytest.mark.parametrize("name", EXTRACTORS)
def test_vertices_are_the_welded_zero_crossings(grid, case, name):
    sdf, positions, (points, _, _) = case
    verts, faces, _ = run(name, grid, sdf, positions)
    assert len(points) > 300 and len(verts) == len(points)
    assert len(np.unique(faces)) == len(verts)  # every vertex is used
    expected = np.array(sorted(map(tuple, points.values())))
    np.testing.assert_allclose(np.array(sorted(map(tuple, verts))), expected, atol=1e-12)


@pytest.mark.parametrize("name", EXTRACTORS)
def test_surface_is_closed_oriented_and_encloses_the_inside_volume(grid, case, name):
    sdf, positions, (_, _, volume) = case
    verts, faces, _ = run(name, grid, sdf, positions)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    unique, count = np.unique(directed, axis=0, return_counts=True)
    assert (count == 1).all()  # no edge is walked twice the same way...
    forward = {tuple(e) for e in unique.tolist()}
    assert all((b, a) in forward for a, b in forward)  # ...and each once back: closed
    corners = verts[faces]
    signed = np.einsum("fi,fi->f", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])) / 6
    assert volume > 0.01
    assert signed.sum() == pytest.approx(volume, rel=1e-9)


@pytest.mark.parametrize("name", ["marching-tets", "marching-tets-warp", "numpy"])
def test_each_tet_gets_its_polygon_wound_outward(grid, case, name):
    sdf, positions, (_, areas, _) = case
    verts, faces, tet = run(name, grid, sdf, positions)
    corners = verts[faces]
    per_face = 0.5 * np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    per_tet = np.zeros_like(areas)
    np.add.at(per_tet, tet, per_face)
    np.testing.assert_allclose(per_tet, areas, atol=1e-12)
    # every face, not only each tet's sum, faces away from its tet's inside corners
    inside = sdf[grid.tets[tet]] < 0
    tet_corners = positions[grid.tets[tet]]
    outward = (tet_corners * ~inside[..., None]).sum(1) / (~inside).sum(1, keepdims=True) - (
        tet_corners * inside[..., None]
    ).sum(1) / inside.sum(1, keepdims=True)
    assert (np.einsum("fi,fi->f", per_face, outward) > 0).all()
    assert len(np.unique(tet)) == (np.abs(areas).sum(1) > 0).sum()
