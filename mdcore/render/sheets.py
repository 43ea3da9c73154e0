"""Preview images: contact sheets and ``render_sheet`` — shaded turntable views of meshes,
one row per mesh."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np
import torch

from mdcore.errors import FieldError, MdError
from mdcore.geometry.mesh import Mesh
from mdcore.render.backend import Renderer
from mdcore.render.cameras import DEFAULT_FOV_DEG, Cameras, Size, image_size, orbit_cameras
from mdcore.render.png import write_png
from mdcore.render.shade import shade

#: light directions in camera space (x right, y up, +z towards the viewer), length = intensity
PREVIEW_LIGHTS = ((-0.35, 0.55, 0.65), (0.45, 0.05, 0.3), (0.0, -0.3, -0.2))
#: pixels rendered in one call of the renderer (about 1 GB of buffers on the CPU): more views
#: than that are rendered a few at a time
RENDER_CHUNK_PIXELS = 2**23
#: the most pixels of a contact sheet (one row of 8 views of 4096 px fits): its float tiles take
#: 1.8 GB
MAX_SHEET_PIXELS = 150_000_000
SHEET_PAD = 4
#: bytes a sheet's pixel takes while it is laid out: its tiles, the tiles stacked and the
#: float32 sheet (measured: 35 B for camera_row's strips of 300 and 1,000 tiles)
SHEET_BYTES_PER_PIXEL = 36
#: the most pixels of one view md renders and fits to (md complete's view): 4096 x 4096,
#: md render's largest view
MAX_VIEW_PIXELS = 4096**2
#: bytes a pixel of such a view takes on the CPU (measured: 140 B to render it, 190-270 B
#: for the one-view fit at 1024 and 2048 px)
VIEW_BYTES_PER_PIXEL = 300


def contact_sheet(
    tiles: np.ndarray | torch.Tensor, *, pad: int = SHEET_PAD, background: float = 1.0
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
    renderer: Renderer,
    *,
    views: int = 8,
    size: int = 256,
    elevation_deg: float = 20.0,
) -> torch.Tensor:
    """[views, size, size, 3] shaded turntable views of ``mesh``, framed to fit.

    The mesh is centred on its bounding box and the cameras are put far enough away that its
    bounding sphere fills the frame.
    """
    mesh = mesh.as_torch()
    device = renderer.device or mesh.verts.device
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
    return shaded_render(Mesh(verts, mesh.faces.to(device)), cameras, size, renderer)


def shaded_render(
    mesh: Mesh,
    cameras: Cameras,
    size: Size,
    renderer: Renderer,
    *,
    chunk_pixels: int = RENDER_CHUNK_PIXELS,
) -> torch.Tensor:
    """[K, H, W, 3] views of ``mesh`` from ``cameras`` [K], shaded under the preview lights
    (white where nothing is seen, all white for an empty mesh).

    :param chunk_pixels: the views are rendered a few at a time, at most this many pixels a
        call (at least one view)."""
    height, width = image_size(size)
    if mesh.is_empty:
        return torch.ones(len(cameras), height, width, 3)
    mesh = mesh.as_torch()
    device = renderer.device or mesh.verts.device
    cameras, mesh = cameras.to(device), mesh.to(device)
    camera_lights = torch.tensor(PREVIEW_LIGHTS, device=device)
    step = max(1, chunk_pixels // (height * width))
    parts = []
    for start in range(0, len(cameras), step):
        chunk = cameras[start : start + step]
        out = renderer.render(mesh, chunk, size, layers=1)
        lights = camera_lights @ chunk.rotation  # camera -> world, [k, M, 3]
        normal, mask = out.normal[0, :, 0], out.mask[0, :, 0]
        parts.append(shade(normal, mask, lights=lights, forward=chunk.forward).cpu())
    return torch.cat(parts)


def check_sheet_size(meshes: int, views: int, size: int) -> None:
    """:raises MdError: a sheet of ``meshes`` rows of ``views`` views of ``size`` px would be
    over :data:`MAX_SHEET_PIXELS` (it would take gigabytes before the PNG is written)."""
    height = meshes * size + (meshes + 1) * SHEET_PAD
    width = views * size + (views + 1) * SHEET_PAD
    if height * width > MAX_SHEET_PIXELS:
        raise MdError(
            f"a sheet of {meshes} mesh(es) x {views} views of {size} px would be {width:,} x "
            f"{height:,} px, over the {MAX_SHEET_PIXELS:,} pixels a sheet may have; lower the "
            "size or the views, or render fewer meshes a sheet"
        )


def sheet_shape(rows: int, cols: int, size: int) -> tuple[int, int]:
    """(height, width) in pixels of :func:`contact_sheet` of ``rows`` x ``cols`` tiles of
    ``size`` px."""
    return rows * size + (rows + 1) * SHEET_PAD, cols * size + (cols + 1) * SHEET_PAD


def check_tile_count(
    field: str,
    count: int,
    *,
    across: int,
    size: int,
    extra: int = 0,
    columns: bool = False,
    sheet: str = "the sheet",
) -> None:
    """Check, before the work whose results a sheet shows, that it can be laid out: ``count``
    (+ ``extra``) rows of ``across`` tiles of ``size`` px, or with ``columns`` that many
    columns of ``across`` tiles (one row for a strip).

    :param field: what asked for ``count`` (an interpolation's ``frames``), for the error.
    :param sheet: the picture, for the error (``strip.png``).
    :raises FieldError: the sheet would be over :data:`MAX_SHEET_PIXELS`; the message says
        its size, the memory it would take and the most ``count`` that fits.
    """
    height, width = sheet_shape(count + extra, across, size)
    if height * width <= MAX_SHEET_PIXELS:
        return
    fitting = (MAX_SHEET_PIXELS // width - SHEET_PAD) // (size + SHEET_PAD) - extra
    shown = (height, width) if columns else (width, height)
    raise FieldError(
        field,
        count,
        f"{sheet} would be {shown[0]:,} x {shown[1]:,} px and take about "
        f"{_gigabytes(height * width * SHEET_BYTES_PER_PIXEL)} to lay out, over the "
        f"{MAX_SHEET_PIXELS:,} pixels a sheet may have; at most {max(fitting, 0):,}",
    )


def check_view_size(field: str, size: int) -> None:
    """Check, before anything is rendered, a square view of ``size`` px (md complete's).

    :raises FieldError: over :data:`MAX_VIEW_PIXELS`; the message says the memory it would
        take."""
    pixels = size * size
    if pixels > MAX_VIEW_PIXELS:
        raise FieldError(
            field,
            size,
            f"a view of {size:,} x {size:,} px would take about "
            f"{_gigabytes(pixels * VIEW_BYTES_PER_PIXEL)} to render and fit to (about "
            f"{VIEW_BYTES_PER_PIXEL} bytes a pixel), over the {MAX_VIEW_PIXELS:,} pixels a view "
            f"may have; give {math.isqrt(MAX_VIEW_PIXELS)} or less",
        )


def _gigabytes(count: int) -> str:
    return f"{count / 1e9:,.1f} GB"


def render_sheet(
    meshes: Sequence[Mesh],
    path: str | os.PathLike,
    renderer: Renderer,
    *,
    views: int = 8,
    size: int = 256,
    progress: bool = False,
) -> np.ndarray:
    """Write a contact-sheet PNG of ``meshes``: one row per mesh, ``views`` shaded views each.

    :returns: the sheet, [H, W, 3] floats in [0, 1].
    """
    if not meshes:
        raise MdError("no meshes to render")
    check_sheet_size(len(meshes), views, size)
    rows = []
    iterator = meshes
    if progress:
        from tqdm import tqdm

        iterator = tqdm(meshes, desc="render", unit="mesh", leave=False)
    for mesh in iterator:
        rows.append(shaded_views(mesh, renderer, views=views, size=size))
    sheet = contact_sheet(torch.stack(rows))
    write_png(path, sheet)
    return sheet


def camera_row(
    meshes: Sequence[Mesh], camera: Cameras, size: Size, renderer: Renderer
) -> np.ndarray:
    """One row of a contact sheet: every mesh from the same ``camera`` [1], so the shapes
    are comparable (an interpolation's frames); [H, W, 3] floats in [0, 1]."""
    tiles = [shaded_render(mesh, camera, size, renderer)[0] for mesh in meshes]
    return contact_sheet(torch.stack(tiles)[None])
