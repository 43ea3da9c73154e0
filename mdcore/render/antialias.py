"""Analytic antialiasing of silhouettes: coverage moved across the silhouette edges found by
walking from a covered pixel's triangle towards its uncovered neighbour."""

from __future__ import annotations

import torch

from mdcore.geometry.packed import PackedMeshes
from mdcore.render.screen import edge_function, edge_planes, pixel_centres, view_corners

#: how many triangles the silhouette search walks through between two pixel centres
SILHOUETTE_STEPS = 6


def face_adjacency(faces: torch.Tensor, num_verts: int | None = None) -> torch.Tensor:
    """[F, 3] int64 face across the edge opposite each corner; -1 at boundary or non-manifold.

    Edge j of a face joins its corners j+1 and j+2. Written without host syncs when
    ``num_verts`` (more than the largest vertex index) is given.
    """
    num = faces.shape[0]
    if num == 0:
        return torch.empty(0, 3, dtype=torch.int64, device=faces.device)
    a = faces[:, [1, 2, 0]].reshape(-1)
    b = faces[:, [2, 0, 1]].reshape(-1)
    base = num_verts if num_verts is not None else int(faces.max()) + 1
    sorted_key, order = torch.sort(torch.minimum(a, b) * base + torch.maximum(a, b))
    # half-edges i, i+1 of the sorted list are a 2-face edge when their run has length 2
    joined = torch.nn.functional.pad(sorted_key[1:] == sorted_key[:-1], (1, 1))
    pair = joined[1:-1] & ~joined[:-2] & ~joined[2:]
    first, second = order[:-1], order[1:]
    spare = 3 * num  # unpaired half-edges write into one spare slot, dropped below
    adjacency = torch.full((3 * num + 1,), -1, dtype=torch.int64, device=faces.device)
    adjacency.scatter_(0, torch.where(pair, first, spare), torch.where(pair, second // 3, -1))
    adjacency.scatter_(0, torch.where(pair, second, spare), torch.where(pair, first // 3, -1))
    return adjacency[:-1].reshape(num, 3)


def silhouette_mask(
    packed: PackedMeshes, screen: torch.Tensor, tri_id: torch.Tensor, steps: int
) -> torch.Tensor:
    """[B, K, L, H, W] coverage: 1 on covered pixels, moved by analytic edge antialiasing.

    For each pair of horizontal or vertical neighbours of which exactly one, p, is covered
    in that layer, walk from p's triangle along the segment towards q until the segment
    leaves the surface across a silhouette edge (a boundary edge, or one whose neighbour faces
    the other way in that view). With alpha in [0, 1] the crossing along p -> q and 1-pixel
    box filters, p keeps ``min(1, alpha + 0.5)`` and q gains ``max(0, alpha - 0.5)``. Each edge
    serves one kind of pair only: horizontal pairs for steep edges (|dy| >= |dx|), vertical
    pairs for the others. Pairs where no silhouette edge is found within ``steps`` triangles
    keep the hard value.
    """
    height, width = tri_id.shape[-2:]
    views, layers = tri_id.shape[1:3]
    covered = tri_id >= 0
    coverage = covered.to(screen.dtype).reshape(-1)
    lead = torch.zeros((2, *covered.shape), dtype=torch.bool, device=covered.device)
    for kind, dim in enumerate((-1, -2)):  # horizontal pairs (x, x+1), vertical (y, y+1)
        size = covered.shape[dim]
        lead[kind].narrow(dim, 0, size - 1).copy_(
            covered.narrow(dim, 0, size - 1) != covered.narrow(dim, 1, size - 1)
        )
    kind, first = lead.reshape(2, -1).nonzero().unbind(-1)  # the one host sync here
    if first.numel() == 0:
        return coverage.reshape(tri_id.shape)
    vertical = kind == 1
    second = first + torch.where(vertical, width, 1)
    first_covered = coverage[first] > 0
    inside = torch.where(first_covered, first, second)
    outside = torch.where(first_covered, second, first)
    view = inside // (width * height * layers) % views
    p, q = pixel_centres(torch.stack([inside, outside]), width, height, screen.dtype)
    num_verts = screen.shape[1]
    with torch.no_grad():
        crossed = _walk_to_silhouette(
            screen.detach(),
            packed.faces,
            face_adjacency(packed.faces, num_verts),
            view,
            tri_id.reshape(-1)[inside],
            p,
            q,
            steps,
            compact=screen.device.type == "cpu",
        )
    edge_verts = packed.faces[:, [1, 2, 2, 0, 0, 1]].reshape(-1, 2)  # half-edge j: j+1 -> j+2
    ends = edge_verts.index_select(0, crossed.clamp_min(0)) + (view * num_verts)[:, None]
    segment = screen.reshape(-1, 3).index_select(0, ends.t().reshape(-1)).reshape(2, -1, 3)
    a, b = segment[0], segment[1]  # [P, 3] each: the crossed edge a -> b
    with torch.no_grad():
        delta = (b - a).abs()
        keep = (crossed >= 0) & ((delta[:, 1] >= delta[:, 0]) != vertical)
    # every pair is computed and the others weighted out: no host sync, and the dropped
    # pairs get a unit denominator so that no inf or NaN reaches the gradients
    e_p, e_q = edge_function(a, b, torch.stack([p, q]))
    alpha = e_p / torch.where(keep, e_p - e_q, 1.0)
    coverage = coverage.index_add(0, inside, torch.where(keep, -torch.relu(0.5 - alpha), 0.0))
    coverage = coverage.index_add(0, outside, torch.where(keep, torch.relu(alpha - 0.5), 0.0))
    return coverage.clamp(0.0, 1.0).reshape(tri_id.shape)


def _walk_to_silhouette(
    screen: torch.Tensor,
    faces: torch.Tensor,
    adjacency: torch.Tensor,
    view: torch.Tensor,
    face: torch.Tensor,
    p: torch.Tensor,
    q: torch.Tensor,
    steps: int,
    *,
    compact: bool,
) -> torch.Tensor:
    """Follow segments p -> q across faces to the first silhouette edge.

    Edge planes, orientations and silhouette edges are tabulated once per (view, face), so
    a step is a few gathers and elementwise ops on the segments. ``compact`` drops finished
    segments after each step (fastest on the CPU, where most stop in the first step, at one
    host sync per step); otherwise every step runs on all segments with a mask and no sync,
    which is what a GPU, bound by launches and syncs, wants. Both give the same result.

    :param view, face, p, q: [P], [P], [P, 2], [P, 2]: each segment's view, starting face and
        pixel centres.
    :returns: [P] int64 half-edge ``3 * face + j`` crossed (edge j of that face, opposite its
        corner j), -1 where none was found within ``steps`` faces.
    """
    views = screen.shape[0]
    num_faces = faces.shape[0]
    base = torch.arange(views, device=faces.device)[:, None, None]
    corners = view_corners(screen, faces)
    origins = corners[..., 0, :2].reshape(-1, 2).t().contiguous()  # [2, K*F]
    planes, area = edge_planes(corners, tuple(origins.reshape(2, views, -1)), depth=False)
    planes = planes.reshape(9, -1)
    orientation = torch.sign(area)  # [K, F]
    across = adjacency.clamp_min(0)
    next_row = (base * num_faces + across).reshape(-1)  # the face across, same view
    silhouette = (adjacency < 0).reshape(1, -1) | (
        orientation.reshape(-1).index_select(0, next_row).reshape(views, -1)
        != orientation.repeat_interleave(3, dim=1)
    )
    silhouette = silhouette.reshape(-1)

    ends = torch.stack([p, q]).movedim(-1, 1)  # [2 (p, q), 2 (x, y), P]
    count = face.shape[0]
    row = view * num_faces + face  # (view, face) row of the tables
    crossed = torch.full((count,), -1, dtype=torch.int64, device=face.device)  # in K*F*3
    walking = torch.arange(count, device=face.device)  # compact: the segments still walking
    active = torch.ones(count, dtype=torch.bool, device=face.device)  # masked: the same
    entered = torch.zeros(count, dtype=screen.dtype, device=face.device)
    for _ in range(steps):
        t = planes.index_select(1, row)  # [9, A]
        d = (ends.index_select(2, walking) if compact else ends) - origins.index_select(1, row)
        e = t[None, 0:3] + d[:, 0:1] * t[None, 3:9:2] + d[:, 1:2] * t[None, 4:9:2]  # [2, 3, A]
        fall = e[0] - e[1]  # > 0 for the edges the segment leaves through; e >= 0 inside
        alpha = torch.where(fall > 0, e[0] / fall, torch.inf)
        exit_alpha, exit_edge = torch.maximum(alpha, entered).min(dim=0)
        slot = row * 3 + exit_edge
        crossing = exit_alpha < 1.0  # else the face reaches q: no crossing to find
        at_silhouette = silhouette[slot]
        going = crossing & ~at_silhouette
        if compact:
            crossed[walking] = torch.where(crossing & at_silhouette, slot, -1)
            going = going.nonzero()[:, 0]
            if going.numel() == 0:
                break
            walking, slot, entered = walking[going], slot[going], exit_alpha[going]
        else:
            crossed = torch.where(active & crossing & at_silhouette, slot, crossed)
            active &= going
            entered = exit_alpha
        row = next_row[slot]
    return torch.where(crossed >= 0, crossed - view * (3 * num_faces), -1)
