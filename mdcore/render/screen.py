"""Screen-space primitives shared by the rasterizers, the interpolation and the silhouette
walk: projection of packed meshes, edge functions and planes, pixel centres."""

from __future__ import annotations

import torch

from mdcore.geometry.packed import PackedMeshes
from mdcore.render.cameras import Cameras, Size


def project_packed(packed: PackedMeshes, cameras: Cameras, size: Size) -> torch.Tensor:
    """[K, V, 3] ``(x_pixel, y_pixel, depth)`` of every vertex in each view of its own mesh.

    :param cameras: shape [B, K].
    """
    # one projection of all vertices through their own mesh's cameras, not one per mesh: a
    # batch of 32 shapes would otherwise cost some 40 launches per mesh and render call
    screen = cameras[packed.vert_mesh].project(packed.verts[:, None, None], size)  # [V, K, 1, 3]
    return screen[:, :, 0].transpose(0, 1)


def edge_function(a: torch.Tensor, b: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Twice the signed area of (p, a, b), written so that swapping a, b negates it exactly.

    :param a, b, p: [..., >=2] screen points (only x, y are read).
    """
    return (a[..., 0] - p[..., 0]) * (b[..., 1] - p[..., 1]) - (a[..., 1] - p[..., 1]) * (
        b[..., 0] - p[..., 0]
    )


def view_corners(screen: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """[K, F, 3, 3] screen corners of every face in every view, from [K, V, 3] and [F, 3]
    (one flat row gather: about twice as fast on the CPU as ``screen[:, faces]``)."""
    views, num_verts = screen.shape[:2]
    base = torch.arange(views, device=faces.device)[:, None, None] * num_verts
    rows = (base + faces).reshape(-1)
    return screen.reshape(-1, 3).index_select(0, rows).reshape(views, -1, 3, 3)


def edge_planes(
    corners: torch.Tensor, origin: tuple[torch.Tensor, torch.Tensor], *, depth: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each triangle's edge and inverse-depth planes about ``origin``, and its signed double area.

    Edge j (joining corners j+1 and j+2) is ``e_j = e_j(origin) + a_j dx + b_j dy``, flipped
    to be >= 0 inside whatever the winding; the inverse depth interpolates 1/z with
    screen-space barycentrics (exact under perspective). The rasterizers evaluate these at
    pixel centres (the warp kernel writes the same expressions in the same order); the
    silhouette walk evaluates the edge planes along pixel segments. A degenerate triangle
    (area 0) gets zero edge planes. Computed and returned one component per row, so that
    every operation runs on contiguous [...] arrays.

    :param corners: [..., 3, 3] screen ``(x, y, depth)`` of the corners.
    :param origin: ``(x, y)``, each [...]: where the planes are written about (the
        rasterizers: the centre of the bounding box's first pixel).
    :param depth: also the inverse-depth plane; without it, 9 rows.
    :returns: ``([12, ...] e0 e1 e2 a0 b0 a1 b1 a2 b2 1/z d/dx d/dy, [...] area)``.
    """
    x, y, z = corners.movedim((-1, -2), (0, 1)).contiguous()  # each [3 (corner), ...]
    xy = torch.stack([x, y])
    o = torch.stack(origin)[:, None]
    u = xy[:, [1, 2, 0]] - o  # corner j+1 of edge j, about origin
    w = xy[:, [2, 0, 1]] - o  # corner j+2
    e = u[0] * w[1] - u[1] * w[0]
    area = e[0] + e[1] + e[2]
    sign = torch.sign(area)  # 0 makes a degenerate triangle's planes vanish
    e = sign * e
    a = sign * (u[1] - w[1])
    b = sign * (w[0] - u[0])
    steps = torch.stack([a, b], dim=1).flatten(0, 1)  # a0 b0 a1 b1 a2 b2
    if not depth:
        return torch.cat([e, steps]), area
    c = torch.stack([e, a, b]) * (1.0 / z)  # [3 (plane), 3 (corner), ...]
    inverse = (c[:, 0] + c[:, 1] + c[:, 2]) * (1.0 / (sign * area))
    return torch.cat([e, steps, inverse]), area


def corner_edges(corners: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """[P, 3] edge functions at p of the three edges of each triangle; edge j joins corners
    j+1 and j+2 (the :func:`edge_function` expression, all three edges at once).

    :param corners: [P, 3, >=2] screen corners.
    :param p: [P, 2] points.
    """
    u = corners.roll(-1, dims=1)[..., :2] - p[:, None]
    w = corners.roll(-2, dims=1)[..., :2] - p[:, None]
    return u[..., 0] * w[..., 1] - u[..., 1] * w[..., 0]


def pixel_centres(index: torch.Tensor, width: int, height: int, dtype) -> torch.Tensor:
    """[P, 2] pixel-centre coordinates of flat pixel indices."""
    x = (index % width).to(dtype) + 0.5
    y = (index // width % height).to(dtype) + 0.5
    return torch.stack([x, y], dim=-1)
