"""The differentiable half of rendering, shared by every rasterizer backend.

A backend only decides visibility: which triangle covers each pixel centre in each depth layer
(:meth:`mdcore.render.backend.Renderer.rasterize`, run without autograd). Everything that
carries gradients — perspective-correct barycentrics, depth, normals and the antialiased
silhouette mask — is recomputed here from the vertex positions for those triangle ids
(:func:`interpolate`), so the gradients are the same whichever backend ran. See
docs/rendering.md.
"""

from __future__ import annotations

import torch

from mdcore.geometry.packed import PackedMeshes
from mdcore.geometry.surface_points import face_normals
from mdcore.render.antialias import SILHOUETTE_STEPS, silhouette_mask
from mdcore.render.screen import corner_edges, pixel_centres
from mdcore.render.types import BACKGROUND_DEPTH, RenderOutput


def interpolate(
    packed: PackedMeshes,
    screen: torch.Tensor,
    tri_id: torch.Tensor,
    *,
    silhouette_steps: int = SILHOUETTE_STEPS,
) -> RenderOutput:
    """Differentiable buffers for given visibility.

    :param packed: the meshes; gradients flow to ``packed.verts``.
    :param screen: [K, V, 3] projected vertices (:func:`project_packed`), with autograd.
    :param tri_id: [B, K, L, H, W] int64 packed face ids, -1 empty (a backend's result).
    :param silhouette_steps: triangles walked to find a silhouette edge between two pixels.
    """
    num_meshes, views, layers, height, width = tri_id.shape
    lead = (num_meshes, views, layers, height, width)
    flat = tri_id.reshape(-1)
    pixel = (flat >= 0).nonzero()[:, 0]
    tri = flat[pixel]
    view = pixel // (width * height * layers) % views
    # flat row gathers: much faster than 2-D advanced indexing on the CPU
    corner_rows = (view[:, None] * screen.shape[1] + packed.faces.index_select(0, tri)).reshape(-1)
    corners = screen.reshape(-1, 3).index_select(0, corner_rows).reshape(-1, 3, 3)  # [P, 3, 3]
    edges = corner_edges(corners, pixel_centres(pixel, width, height, screen.dtype))
    weight = edges / (edges.sum(dim=-1, keepdim=True) * corners[..., 2])
    inverse_depth = weight.sum(dim=-1, keepdim=True)
    normal = face_normals(packed.verts, packed.faces).index_select(0, tri)
    values = torch.cat([1.0 / inverse_depth, weight / inverse_depth, normal], dim=-1)
    dense = torch.zeros(flat.numel(), 7, dtype=screen.dtype, device=flat.device)
    dense[:, 0] = BACKGROUND_DEPTH
    dense = dense.index_put((pixel,), values)

    first_face = packed.face_offsets[:num_meshes].reshape(-1, 1, 1, 1, 1)
    return RenderOutput(
        mask=silhouette_mask(packed, screen, tri_id, silhouette_steps),
        depth=dense[:, 0].reshape(lead),
        normal=dense[:, 4:].reshape(*lead, 3),
        tri_id=torch.where(tri_id >= 0, tri_id - first_face, -1),
        bary=dense[:, 1:4].reshape(*lead, 3),
    )
