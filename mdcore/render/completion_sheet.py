"""``complete.png`` of ``md complete``: the input view, then the one-view fit and each
completion from the input view and from the opposite side."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

from mdcore.geometry.mesh import Mesh
from mdcore.render.backend import Renderer
from mdcore.render.cameras import look_at
from mdcore.render.sheets import contact_sheet, shaded_render

if TYPE_CHECKING:
    from mdcore.fit.depth_view import DepthView

#: the longest side of a tile, in pixels
TILE = 256


def completion_sheet(view: DepthView, meshes: Sequence[Mesh], renderer: Renderer) -> np.ndarray:
    """Rows: one per mesh (the one-view fit, then each completion); columns: the input depth,
    the mesh from the input view, the mesh from the opposite side. [H, W, 3] in [0, 1]."""
    camera = view.camera
    height, width = camera.size
    scale = min(1.0, TILE / max(height, width))
    size = (max(1, round(height * scale)), max(1, round(width * scale)))
    both = look_at(
        torch.tensor([camera.eye, camera.opposite().eye], dtype=torch.float32),
        camera.target,
        camera.up,
        fov_deg=camera.fov_deg,
        near=camera.near,
        far=camera.far,
    )
    shown = depth_tile(view, size)
    rows = [torch.cat([shown[None], shaded_render(mesh, both, size, renderer)]) for mesh in meshes]
    return contact_sheet(torch.stack(rows))


def depth_tile(view: DepthView, size: tuple[int, int]) -> torch.Tensor:
    """[H, W, 3] the depth image in grey, nearer darker, white where nothing is seen,
    resampled to ``size`` (nearest pixel)."""
    height, width = view.camera.size
    rows = ((torch.arange(size[0]) + 0.5) * height / size[0]).long()
    cols = ((torch.arange(size[1]) + 0.5) * width / size[1]).long()
    depth = view.depth.cpu()[rows][:, cols]
    mask = view.mask.cpu()[rows][:, cols]
    seen = view.depth[view.mask]
    near, far = float(seen.min()), float(seen.max())
    grey = 0.15 + 0.6 * (depth - near) / max(far - near, 1e-6)
    return torch.where(mask, grey, 1.0)[..., None].expand(-1, -1, 3)
