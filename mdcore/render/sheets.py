"""Preview images: contact sheets and ``render_sheet`` — shaded turntable views of meshes,
one row per mesh."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np
import torch

from mdcore.errors import MdError
from mdcore.geometry.mesh import Mesh
from mdcore.render.backend import make_renderer
from mdcore.render.cameras import DEFAULT_FOV_DEG, Cameras, Size, image_size, orbit_cameras
from mdcore.render.png import write_png
from mdcore.render.shade import shade

#: light directions in camera space (x right, y up, +z towards the viewer), length = intensity
PREVIEW_LIGHTS = ((-0.35, 0.55, 0.65), (0.45, 0.05, 0.3), (0.0, -0.3, -0.2))


def contact_sheet(
    tiles: np.ndarray | torch.Tensor, *, pad: int = 4, background: float = 1.0
) -> np.ndarray:
    """Tile [R, C, H, W, 3] images into one [R*H + (R+1)*pad, C*W + (C+1)*pad, 3] float image."""
    if torch.is_tensor(tiles):
        tiles = tiles.detach().cpu().float().numpy()
    rows, cols, height, width, channels = tiles.shape
    sheet = np.full(
        (rows * height + (rows + 1) * pad, cols * width + (cols + 1) * pad, channels),
        background,
        dtype=np.float32,
    )
    for r in range(rows):
        for c in range(cols):
            y, x = pad + r * (height + pad), pad + c * (width + pad)
            sheet[y : y + height, x : x + width] = tiles[r, c]
    return sheet


def shaded_views(
    mesh: Mesh,
    *,
    views: int = 8,
    size: int = 256,
    renderer: str = "auto",
    device: torch.device | str | None = None,
    elevation_deg: float = 20.0,
) -> torch.Tensor:
    """[views, size, size, 3] shaded turntable views of ``mesh``, framed to fit.

    The mesh is centred on its bounding box and the cameras are put far enough away that its
    bounding sphere fills the frame.
    """
    device = torch.device(device) if device is not None else mesh.verts.device
    if mesh.is_empty:
        return torch.ones(views, size, size, 3)
    verts = mesh.verts.detach().to(device=device, dtype=torch.float32)
    centre = 0.5 * (verts.amin(dim=0) + verts.amax(dim=0))
    verts = verts - centre
    extent = float(verts.norm(dim=-1).max().clamp_min(1e-6))
    distance = 1.05 * extent / math.sin(math.radians(0.5 * DEFAULT_FOV_DEG))
    cameras = orbit_cameras(views, elevation_deg=elevation_deg, radius=distance, device=device)
    cameras.near = min(cameras.near, 0.05 * distance)
    cameras.far = max(cameras.far, 4.0 * distance)
    return shaded_render(
        Mesh(verts, mesh.faces.to(device)), cameras, size, renderer=renderer, device=device
    )


def shaded_render(
    mesh: Mesh,
    cameras: Cameras,
    size: Size,
    *,
    renderer: str = "auto",
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """[K, H, W, 3] views of ``mesh`` from ``cameras`` [K], shaded under the preview lights
    (white where nothing is seen, all white for an empty mesh)."""
    height, width = image_size(size)
    if mesh.is_empty:
        return torch.ones(len(cameras), height, width, 3)
    device = torch.device(device) if device is not None else mesh.verts.device
    cameras = cameras.to(device)
    out = make_renderer(renderer, device).render(mesh.to(device), cameras, size, layers=1)
    camera_lights = torch.tensor(PREVIEW_LIGHTS, device=device)
    lights = camera_lights @ cameras.rotation  # camera -> world, [K, M, 3]
    rgb = shade(out.normal[0, :, 0], out.mask[0, :, 0], lights=lights, forward=cameras.forward)
    return rgb.cpu()


def render_sheet(
    meshes: Sequence[Mesh],
    path: str | os.PathLike,
    *,
    views: int = 8,
    size: int = 256,
    renderer: str = "auto",
    device: torch.device | str | None = None,
    progress: bool = False,
) -> np.ndarray:
    """Write a contact-sheet PNG of ``meshes``: one row per mesh, ``views`` shaded views each.

    :returns: the sheet, [H, W, 3] floats in [0, 1].
    """
    if not meshes:
        raise MdError("no meshes to render")
    rows = []
    iterator = meshes
    if progress:
        from tqdm import tqdm

        iterator = tqdm(meshes, desc="render", unit="mesh", leave=False)
    for mesh in iterator:
        rows.append(shaded_views(mesh, views=views, size=size, renderer=renderer, device=device))
    sheet = contact_sheet(torch.stack(rows))
    write_png(path, sheet)
    return sheet
