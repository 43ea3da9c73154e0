"""Points on triangle meshes: area-weighted sampling, nearest neighbours, chamfer distance."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from mdcore.geometry.mesh import Mesh
from mdcore.geometry.packed import pack_meshes

#: draws of :func:`boundary_samples` before it repeats the samples it has
BOUNDARY_ROUNDS = 8


def sample_surface(
    verts: torch.Tensor, faces: torch.Tensor, n: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """``n`` points uniformly by area on a mesh, differentiable w.r.t. ``verts``.

    :param verts: [N, 3] vertex positions.
    :param faces: [F, 3] int64.
    :returns: [n, 3] points (zero rows for a mesh without faces).
    """
    return sample_surface_faces(verts, faces, n, generator)[0]


def sample_surface_faces(
    verts: torch.Tensor, faces: torch.Tensor, n: int, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`sample_surface` with the face each point lies on: ``(points [n, 3], face [n])``
    (face -1 for a mesh without faces)."""
    if faces.shape[0] == 0:
        return verts.new_zeros(n, 3), torch.full((n,), -1, dtype=torch.int64)
    corners = verts[faces]  # [F, 3, 3]
    with torch.no_grad():
        areas = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        weights = areas.norm(dim=1).clamp_min(1e-20)
        chosen = torch.multinomial(weights, n, replacement=True, generator=generator)
        u, v = torch.rand(2, n, 1, device=verts.device, dtype=verts.dtype, generator=generator)
        flip = (u + v) > 1  # fold the unit square onto the triangle
        u, v = torch.where(flip, 1 - u, u), torch.where(flip, 1 - v, v)
    tri = corners[chosen]
    return tri[:, 0] + u * (tri[:, 1] - tri[:, 0]) + v * (tri[:, 2] - tri[:, 0]), chosen


def boundary_samples(
    verts: torch.Tensor, faces: torch.Tensor, n: int, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` points by area on the boundary of the solid a mesh encloses, with their faces'
    unit normals: ``(points [n, 3], normals [n, 3])``; no gradient.

    Meshes built from overlapping parts (a chair's leg pushed into its seat, most ShapeNet
    models) have faces inside the solid, 7-9% of a procedural chair's area: nothing fitted to
    the solid has a surface there, so a target or reference sampled on them pulls a fit
    towards, and scores it against, surfaces it cannot have. A sample is dropped where the
    generalised winding number is above 1/2 on both sides of its face (the solid on both
    sides), whatever the face's winding. Only samples within the bounding box of another
    connected part than their own are tested (a part without self-intersections has no
    inside faces of its own), each at the cost of two winding numbers against every face.
    """
    if faces.shape[0] == 0:
        return verts.new_zeros(n, 3), verts.new_zeros(n, 3)
    step = 1e-4 * float((verts.amax(0) - verts.amin(0)).norm())
    part, boxes = _part_boxes(verts, faces, step)
    kept_points, kept_normals, count = [], [], 0
    draw = n + n // 8
    for _ in range(BOUNDARY_ROUNDS):
        points, face = sample_surface_faces(verts, faces, draw, generator)
        with torch.no_grad():
            points = points.detach()
            normals = face_normals(verts, faces[face])
            tested = _in_other_part(points, part[face], boxes).nonzero()[:, 0]
            p, n_p = points[tested], normals[tested]
            sides = torch.cat([p + step * n_p, p - step * n_p])
            inside = (winding_numbers(sides, verts, faces) > 0.5).reshape(2, -1)
            keep = torch.ones(len(face), dtype=torch.bool, device=points.device)
            keep[tested] = ~(inside[0] & inside[1])
        kept_points.append(points[keep])
        kept_normals.append(normals[keep])
        count += int(keep.sum())
        if count >= n:
            break
        # draw what is still missing at the share kept so far, with a margin
        draw = max(64, int((n - count) * draw / max(1, int(keep.sum())) * 1.25))
    if count == 0:  # no boundary found (a mesh of internal faces alone): keep every sample
        points, face = sample_surface_faces(verts, faces, n, generator)
        kept_points, kept_normals = [points.detach()], [face_normals(verts, faces[face])]
    points, normals = torch.cat(kept_points), torch.cat(kept_normals)
    repeat = -(-n // points.shape[0])
    return points.repeat(repeat, 1)[:n], normals.repeat(repeat, 1)[:n]


def _part_boxes(
    verts: torch.Tensor, faces: torch.Tensor, margin: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The connected part of each face (faces joined by shared vertices), ``[F]``, and each
    part's bounding box grown by ``margin``, ``[C, 2, 3]`` (min, max)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = faces.cpu().numpy()
    pairs = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(verts),) * 2)
    count, label = connected_components(graph, directed=False)
    part = torch.as_tensor(label, device=faces.device)[faces[:, 0]]
    corners = verts[faces].detach()  # [F, 3, 3]
    index = part[:, None].expand(-1, 3)
    low = corners.new_full((count, 3), torch.inf).scatter_reduce(0, index, corners.amin(1), "amin")
    high = corners.new_full((count, 3), -torch.inf).scatter_reduce(
        0, index, corners.amax(1), "amax"
    )
    return part, torch.stack([low - margin, high + margin], dim=1)


def _in_other_part(
    points: torch.Tensor, own: torch.Tensor, boxes: torch.Tensor, chunk: int = 2**22
) -> torch.Tensor:
    """[P] bool: whether each point lies in the box of a part other than its ``own``."""
    per_block = max(1, chunk // max(1, boxes.shape[0]))
    found = []
    for start in range(0, points.shape[0], per_block):
        p, mine = points[start : start + per_block, None], own[start : start + per_block]
        inside = ((p >= boxes[:, 0]) & (p <= boxes[:, 1])).all(-1)  # [p, C]
        inside[torch.arange(inside.shape[0], device=p.device), mine] = False
        found.append(inside.any(1))
    return torch.cat(found) if found else own.new_zeros(0, dtype=torch.bool)


def face_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """[F, 3] unit normals, right-handed in the face's corner order (outward for CCW faces)."""
    v = verts[faces]
    n = torch.linalg.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return n / n.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(verts.dtype).tiny)


def sample_oriented_surfaces(
    meshes: Sequence[Mesh], n: int, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` points by area on each of B meshes at once, with the unit normal of each point's
    face, both differentiable w.r.t. the vertices: ``(points [B, n, 3], normals [B, n, 3])``;
    rows of meshes without faces are zeros."""
    most = max(m.num_faces for m in meshes)
    if most == 0:
        blank = meshes[0].verts.new_zeros(len(meshes), n, 3)
        return blank, blank.clone()
    # indexed packed, not per mesh: the launches of a step do not grow with the batch
    packed = pack_meshes(meshes)
    corners = packed.verts[packed.faces]  # [F, 3, 3]
    with torch.no_grad():
        slot = torch.arange(most, device=corners.device)
        row = packed.face_offsets[:-1, None] + slot  # [B, most]: packed face of each slot
        real = slot < packed.face_offsets.diff()[:, None]
        row = row.clamp_(max=corners.shape[0] - 1)
        area = torch.linalg.cross(
            corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
        ).norm(dim=-1)
        areas = torch.where(real, area[row], 0.0)
        empty = areas.sum(dim=1) == 0
        areas[empty] = 1.0  # any valid row; these samples are zeroed below
        chosen = torch.multinomial(areas, n, replacement=True, generator=generator)  # [B, n]
        u, v = torch.rand(
            2, len(meshes), n, 1, device=corners.device, dtype=corners.dtype, generator=generator
        )
        flip = (u + v) > 1
        u, v = torch.where(flip, 1 - u, u), torch.where(flip, 1 - v, v)
    tri = corners[torch.gather(row, 1, chosen)]  # [B, n, 3, 3]
    edge1, edge2 = tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0]
    points = tri[:, :, 0] + u * edge1 + v * edge2
    normals = torch.linalg.cross(edge1, edge2)
    normals = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-20)
    blank = empty[:, None, None]
    return points.masked_fill(blank, 0.0), normals.masked_fill(blank, 0.0)


def nearest(query: torch.Tensor, points: torch.Tensor, block: int = 2**28) -> torch.Tensor:
    """Index of the nearest of ``points`` for each ``query`` point; no gradient.

    :param query: [N, 3] or [B, N, 3].
    :param points: [M, 3] or [B, M, 3].
    :param block: most distances held at once on an accelerator (bounds memory).
    :returns: [N] or [B, N] int64 indices into ``points``.

    A KD-tree on the CPU, blocked brute force elsewhere (where it is faster). The query runs
    on one thread (``workers=1``): scipy's worker threads, torn down by Ctrl-C mid-query,
    could crash the process instead of raising KeyboardInterrupt, and they bought nothing —
    building the tree dominates (20k queries into 80k points: 52 ms with 1 or all threads on
    2 cores) while torch's own threads already keep the other cores busy.
    """
    if query.dim() == 2:
        return nearest(query[None], points[None], block)[0]
    if query.device.type == "cpu":
        from scipy.spatial import cKDTree

        rows = [
            cKDTree(p.detach().double().numpy()).query(q.detach().double().numpy(), workers=1)[1]
            for q, p in zip(query, points, strict=True)
        ]
        return torch.as_tensor(np.stack(rows), dtype=torch.int64)
    per_row = max(1, block // (points.shape[0] * max(1, points.shape[1])))
    with torch.no_grad():
        found = [
            torch.cdist(query[:, s : s + per_row], points).argmin(dim=2)
            for s in range(0, query.shape[1], per_row)
        ]
    return torch.cat(found, dim=1)


def one_sided(
    query: torch.Tensor, points: torch.Tensor, index: torch.Tensor | None = None
) -> torch.Tensor:
    """Squared distance from each query point to its nearest point, differentiable.

    :param query: [N, 3] or [B, N, 3]; ``points`` likewise. :returns: [N] or [B, N].
    :param index: ``nearest(query, points)`` if the caller has it already.
    """
    if index is None:
        index = nearest(query, points)
    found = torch.gather(points, -2, index[..., None].expand(*index.shape, 3))
    return (query - found).square().sum(dim=-1)


def chamfer(a: torch.Tensor, b: torch.Tensor, a_to_b: torch.Tensor | None = None) -> torch.Tensor:
    """Symmetric chamfer distance: mean squared nearest-neighbour distance, both ways.

    :param a: [N, 3] or [B, N, 3] points.
    :param b: [M, 3] or [B, M, 3] points.
    :param a_to_b: ``nearest(a, b)`` if the caller has it already.
    :returns: scalar or [B], differentiable w.r.t. both.
    """
    return one_sided(a, b, a_to_b).mean(dim=-1) + one_sided(b, a).mean(dim=-1)


def winding_numbers(
    points: torch.Tensor, verts: torch.Tensor, faces: torch.Tensor, chunk: int = 2**19
) -> torch.Tensor:
    """Generalised winding number of a triangle soup at each point (Jacobson et al. 2013).

    About 1 inside a closed outward-wound surface, 0 outside, and it degrades gracefully on
    meshes with small holes or overlapping parts (overlaps count twice, still > 0.5).

    :param points: [P, 3].
    :param verts: [N, 3].
    :param faces: [F, 3] int64.
    :param chunk: point-triangle pairs evaluated at once (about 200 bytes of temporaries each).
    :returns: [P] winding numbers.
    """
    corners = verts[faces].to(points.dtype)  # [F, 3, 3]
    per_block = max(1, chunk // max(1, faces.shape[0]))
    total = [points.new_zeros(0)]
    for start in range(0, points.shape[0], per_block):
        d = corners[None] - points[start : start + per_block, None, None]  # [p, F, 3, 3]
        a, b, c = d[:, :, 0], d[:, :, 1], d[:, :, 2]
        la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
        det = (a * torch.linalg.cross(b, c, dim=-1)).sum(-1)
        dots = (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        total.append(torch.atan2(det, la * lb * lc + dots).sum(dim=1))
    return torch.cat(total) / (2 * torch.pi)
