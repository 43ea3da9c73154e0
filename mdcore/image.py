"""Preview images: PNG encoding (zlib + struct, no imaging library), contact sheets, and
``render_sheet`` — shaded turntable views of meshes, one row per mesh."""

from __future__ import annotations

import math
import os
import struct
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from mdcore.cameras import DEFAULT_FOV_DEG, orbit_cameras
from mdcore.errors import MdError
from mdcore.mesh import Mesh
from mdcore.render import make_renderer, shade

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_COLOUR_TYPES = {1: 0, 3: 2, 4: 6}  # channels -> PNG colour type (grey, RGB, RGBA)

#: light directions in camera space (x right, y up, +z towards the viewer), length = intensity
PREVIEW_LIGHTS = ((-0.35, 0.55, 0.65), (0.45, 0.05, 0.3), (0.0, -0.3, -0.2))


def to_uint8(image: np.ndarray | torch.Tensor) -> np.ndarray:
    """uint8 pixels from floats in [0, 1] (clipped) or from uint8."""
    if torch.is_tensor(image):
        image = image.detach().cpu().numpy()
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def encode_png(image: np.ndarray | torch.Tensor) -> bytes:
    """PNG bytes of an [H, W] grey, [H, W, 3] RGB or [H, W, 4] RGBA image (8 bits per channel).

    :param image: floats in [0, 1] or uint8.
    """
    pixels = to_uint8(image)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    if pixels.ndim != 3 or pixels.shape[2] not in _COLOUR_TYPES or 0 in pixels.shape:
        raise MdError(f"cannot write an image of shape {list(pixels.shape)}: need [H, W, 1|3|4]")
    height, width, channels = pixels.shape
    rows = np.concatenate(  # filter type 0 (none) before every row
        [np.zeros((height, 1), np.uint8), pixels.reshape(height, width * channels)], axis=1
    )
    header = struct.pack(">IIBBBBB", width, height, 8, _COLOUR_TYPES[channels], 0, 0, 0)
    return (
        PNG_SIGNATURE
        + _chunk(b"IHDR", header)
        + _chunk(b"IDAT", zlib.compress(np.ascontiguousarray(rows).tobytes(), 6))
        + _chunk(b"IEND", b"")
    )


def _chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def write_png(path: str | os.PathLike, image: np.ndarray | torch.Tensor) -> Path:
    """Write ``image`` (see :func:`encode_png`) to ``path`` atomically; parents are created."""
    path = Path(path)
    data = encode_png(image)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.name + ".partial")
        partial.write_bytes(data)
        os.replace(partial, path)
    except OSError as exc:
        raise MdError(f"cannot write {path}: {exc.strerror or exc}") from None
    return path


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
    out = make_renderer(renderer, device).render(
        Mesh(verts, mesh.faces.to(device)), cameras, size, layers=1
    )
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
