"""Points on triangle meshes: area-weighted sampling, nearest neighbours, chamfer distance."""

from __future__ import annotations

import torch


def sample_surface(
    verts: torch.Tensor, faces: torch.Tensor, n: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """``n`` points uniformly by area on a mesh, differentiable w.r.t. ``verts``.

    :param verts: [N, 3] vertex positions.
    :param faces: [F, 3] int64.
    :returns: [n, 3] points (zero rows for a mesh without faces).
    """
    if faces.shape[0] == 0:
        return verts.new_zeros(n, 3)
    corners = verts[faces]  # [F, 3, 3]
    with torch.no_grad():
        areas = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        weights = areas.norm(dim=1).clamp_min(1e-20)
        chosen = torch.multinomial(weights, n, replacement=True, generator=generator)
        u, v = torch.rand(2, n, 1, device=verts.device, dtype=verts.dtype, generator=generator)
        flip = (u + v) > 1  # fold the unit square onto the triangle
        u, v = torch.where(flip, 1 - u, u), torch.where(flip, 1 - v, v)
    tri = corners[chosen]
    return tri[:, 0] + u * (tri[:, 1] - tri[:, 0]) + v * (tri[:, 2] - tri[:, 0])


def nearest(query: torch.Tensor, points: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """Index of the nearest of ``points`` [M, 3] for each of ``query`` [N, 3]; no gradient.

    A KD-tree on the CPU, blocked brute force on other devices (where it is faster).
    """
    if query.device.type == "cpu":
        from scipy.spatial import cKDTree

        _, index = cKDTree(points.detach().double().numpy()).query(
            query.detach().double().numpy(), workers=-1
        )
        return torch.as_tensor(index, dtype=torch.int64)
    found = []
    with torch.no_grad():
        for start in range(0, query.shape[0], chunk):
            found.append(torch.cdist(query[start : start + chunk], points).argmin(dim=1))
    return torch.cat(found)


def one_sided(query: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """[N] squared distance from each query point to its nearest point, differentiable."""
    return (query - points[nearest(query, points)]).square().sum(dim=1)


def chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric chamfer distance: mean squared nearest-neighbour distance, both ways.

    :param a: [N, 3] points.
    :param b: [M, 3] points.
    :returns: scalar, differentiable w.r.t. both.
    """
    return one_sided(a, b).mean() + one_sided(b, a).mean()


def winding_numbers(
    points: torch.Tensor, verts: torch.Tensor, faces: torch.Tensor, chunk: int = 2**16
) -> torch.Tensor:
    """Generalised winding number of a triangle soup at each point (Jacobson et al. 2013).

    About 1 inside a closed outward-wound surface, 0 outside, and it degrades gracefully on
    meshes with small holes or overlapping parts (overlaps count twice, still > 0.5).

    :param points: [P, 3].
    :param verts: [N, 3].
    :param faces: [F, 3] int64.
    :param chunk: point-triangle pairs evaluated at once (bounds memory).
    :returns: [P] winding numbers.
    """
    corners = verts[faces].to(points.dtype)  # [F, 3, 3]
    per_block = max(1, chunk // max(1, faces.shape[0]))
    total = []
    for start in range(0, points.shape[0], per_block):
        d = corners[None] - points[start : start + per_block, None, None]  # [p, F, 3, 3]
        a, b, c = d[:, :, 0], d[:, :, 1], d[:, :, 2]
        la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
        det = (a * torch.linalg.cross(b, c, dim=-1)).sum(-1)
        dots = (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        total.append(torch.atan2(det, la * lb * lc + dots).sum(dim=1))
    return torch.cat(total) / (2 * torch.pi)
