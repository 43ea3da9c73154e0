"""How close a mesh is to a reference surface: chamfer, normal consistency and F-score.

All three compare point samples of the two surfaces (uniform by area, the same number on
each), both ways:

* chamfer: the mean squared nearest-neighbour distance from each sample set to the other,
  summed (as :func:`mdcore.geometry.surface_points.chamfer`);
* normal consistency: the mean of ``|n . n'|`` between each sample's face normal and the
  face normal at the nearest point of the other surface, averaged over both directions
  (1 for the same surface; unsigned, so it ignores winding);
* F-score at ``tau``: the harmonic mean of precision (the share of the mesh's samples within
  ``tau`` of the reference surface) and recall (the share of the reference's samples within
  ``tau`` of the mesh); ``tau`` defaults to 1% of the reference's bounding-box diagonal.

The reference is sampled on the boundary of the solid it encloses
(:func:`~mdcore.geometry.surface_points.boundary_samples`): faces that overlapping parts
leave inside it are no surface a fit could have.

"The nearest point of a surface" (for the normals and the F-score) is looked up among
``DENSE`` times as many samples of it: at 30k samples the spacing of one cloud (~0.007 on a
chair) is close to tau itself, so sample-to-sample distances would count a perfect fit as
a miss, and near creases half the look-ups would land on the other side.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mdcore.geometry.mesh import Mesh
from mdcore.geometry.surface_points import (
    boundary_samples,
    face_normals,
    nearest,
    sample_surface_faces,
)

#: F-score threshold as a fraction of the reference's bounding-box diagonal
F_SCORE_FRACTION = 0.01

#: how many times more samples stand for a surface in the F-score's distance look-up
DENSE = 10


@dataclass(frozen=True)
class SurfaceQuality:
    chamfer: float
    normal_consistency: float
    f_score: float
    tau: float


def oriented_samples(
    mesh: Mesh, n: int, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(points [n, 3], unit normals [n, 3])``: samples by area and their faces' normals."""
    points, face = sample_surface_faces(mesh.verts, mesh.faces, n, generator)
    return points, face_normals(mesh.verts, mesh.faces)[face]


def _nearest_of(p: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For each p: its squared distance to the nearest q, and that q's index."""
    index = nearest(p, q)
    return (p - q[index]).square().sum(-1), index


def surface_quality(
    mesh: Mesh, reference: Mesh, *, points: int = 30_000, tau: float | None = None, seed: int = 0
) -> SurfaceQuality:
    """Compare ``mesh`` with ``reference`` on ``points`` samples of each (see the module)."""
    device = reference.verts.device
    generator = torch.Generator(device).manual_seed(seed)
    mesh, reference = mesh.detach().to(device), reference.detach()
    if tau is None:
        extent = reference.verts.amax(0) - reference.verts.amin(0)
        tau = F_SCORE_FRACTION * float(extent.norm())
    if mesh.is_empty or reference.is_empty:
        return SurfaceQuality(float("inf"), 0.0, 0.0, tau)
    p, n_p = oriented_samples(mesh, points, generator)
    boundary, n_boundary = boundary_samples(
        reference.verts, reference.faces, (DENSE + 1) * points, generator
    )
    q, dense_q = boundary[:points], boundary[points:]
    n_q, n_dq = n_boundary[:points], n_boundary[points:]
    dense_p, n_dp = oriented_samples(mesh, DENSE * points, generator)
    chamfer = _nearest_of(p, q)[0].mean() + _nearest_of(q, p)[0].mean()
    to_q, at_q = _nearest_of(p, dense_q)
    to_p, at_p = _nearest_of(q, dense_p)
    agreement = 0.5 * (
        (n_p * n_dq[at_q]).sum(-1).abs().mean() + (n_q * n_dp[at_p]).sum(-1).abs().mean()
    )
    precision = float((to_q <= tau * tau).to(p.dtype).mean())
    recall = float((to_p <= tau * tau).to(p.dtype).mean())
    f_score = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return SurfaceQuality(
        chamfer=float(chamfer),
        normal_consistency=float(agreement),
        f_score=f_score,
        tau=tau,
    )
