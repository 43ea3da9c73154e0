"""One depth image and its camera: rendered from a mesh, or read from a ``.npy`` or ``.png``
file, and where a point lies against the surface it sees.

A view says this much of a shape: along each pixel's ray, free space up to the depth the
pixel records and surface there; nothing behind that surface, nothing outside the image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mdcore.errors import MdError
from mdcore.fit.view_camera import ViewCamera
from mdcore.geometry.mesh import Mesh
from mdcore.render.types import BACKGROUND_DEPTH


@dataclass(eq=False)
class DepthView:
    """One depth image and its camera.

    :ivar camera: the camera and image size.
    :ivar depth: [H, W] view depth (along the view axis, as the renderer's),
        ``BACKGROUND_DEPTH`` where nothing is seen.
    :ivar mask: [H, W] bool, where a surface is seen.
    """

    camera: ViewCamera
    depth: torch.Tensor
    mask: torch.Tensor

    def saved_depth(self) -> np.ndarray:
        """[H, W] float32 depth with 0 where nothing is seen: what :func:`load_depth` reads
        back from a ``.npy`` file."""
        return torch.where(self.mask, self.depth, 0.0).cpu().numpy().astype(np.float32)


def render_view(mesh: Mesh, camera: ViewCamera, renderer) -> DepthView:
    """The depth image ``camera`` takes of ``mesh`` (one layer, the nearest surface)."""
    out = renderer.render(mesh, camera.cameras(mesh.verts.device), camera.size, layers=1)
    mask = out.tri_id[0, 0, 0] >= 0  # what a depth sensor gives: no antialiased coverage
    return DepthView(camera, torch.where(mask, out.depth[0, 0, 0], BACKGROUND_DEPTH), mask)


def load_depth(path: str | Path, camera: ViewCamera) -> DepthView:
    """A depth image file: ``.npy`` (float depth in world units) or ``.png`` (one grey
    channel, 8 or 16 bits, ``camera.depth_unit`` world units per step); 0, negative or
    non-finite values mean nothing is seen there."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        values = _read_npy(path)
    elif suffix == ".png":
        values = _read_png(path) * camera.depth_unit
    else:
        raise MdError(
            f"{path}: give a depth image as .npy (world units) or .png (grey, depth_unit per step)"
        )
    if values.ndim == 3 and values.shape[2] == 1:
        values = values[..., 0]
    if values.shape != camera.size:
        raise MdError(
            f"{path}: the depth image is {list(values.shape)} (height, width) but the camera "
            f"file says size {list(camera.size)}; give the image the camera took, or fix size"
        )
    depth = torch.from_numpy(np.asarray(values, dtype=np.float32))
    mask = torch.isfinite(depth) & (depth > 0)
    if not bool(mask.any()):
        raise MdError(f"{path}: the depth image sees nothing (every value is 0 or not finite)")
    return DepthView(camera, torch.where(mask, depth, BACKGROUND_DEPTH), mask)


def _read_npy(path: Path) -> np.ndarray:
    try:
        values = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise MdError(f"{path}: not a readable .npy array ({exc})") from None
    if values.dtype.kind not in "fiu":
        raise MdError(f"{path}: a depth image holds numbers, got dtype {values.dtype}")
    return values.astype(np.float64)


def _read_png(path: Path) -> np.ndarray:
    # Pillow comes with matplotlib, a dependency; PNG depth is 16-bit grey, which md's own
    # encoder does not read
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            if image.mode not in ("L", "I", "I;16", "I;16B", "I;16L"):
                raise MdError(
                    f"{path}: a depth PNG has one grey channel (8 or 16 bits), got mode "
                    f"{image.mode}"
                )
            return np.asarray(image).astype(np.float64)
    except (OSError, UnidentifiedImageError) as exc:
        raise MdError(f"{path}: not a readable PNG ({exc})") from None


def behind_surface(view: DepthView, points: torch.Tensor) -> torch.Tensor:
    """How far behind the surface the view sees each point lies, along the view axis.

    :param points: [N, 3] world points.
    :returns: [N] world units: negative in front of the seen surface (``-inf`` where the
        point's pixel sees nothing: free space all along), ``+inf`` where the view says
        nothing (outside the image or the camera's near/far range).
    """
    pixel, depth, in_view = view.camera.cameras(points.device).pixels(points, view.camera.size)
    pixel, depth, in_view = pixel[0], depth[0], in_view[0]  # one camera: [N]
    seen = view.mask.to(points.device).flatten()[pixel]
    surface = torch.where(seen, view.depth.to(points.device).flatten()[pixel], math.inf)
    return torch.where(in_view, depth - surface, math.inf)
