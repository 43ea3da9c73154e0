"""The files a gallery holds per entry: each mesh as a GLB inside a script, and a turntable
thumbnail strip rendered by md's own renderer."""

from __future__ import annotations

import base64
import json
from collections.abc import Sequence

import numpy as np
import torch

from mdcore.geometry.mesh import Mesh
from mdcore.render.backend import Renderer
from mdcore.render.sheets import shaded_views

#: where a turntable starts, as a share of the turn: 45 degrees round from the front
FIRST_FRAME = 1 / 8


def mesh_script(mesh: Mesh, name: str) -> str:
    """``mdGalleryMesh(name, "<the GLB, base64>");``: the page loads this with a
    ``<script src>``, which works from file://, where fetching the GLB itself is refused."""
    glb = mesh.to_trimesh().export(file_type="glb")
    return f'mdGalleryMesh({json.dumps(name)},"{base64.b64encode(glb).decode("ascii")}");\n'


def turntable(
    meshes: Sequence[Mesh | None], renderer: Renderer, *, frames: int, size: int
) -> np.ndarray:
    """[size, frames * P * size, 3] floats in [0, 1]: ``frames`` shaded views around the P
    meshes (one turn at 20 degrees elevation), each frame the P views side by side (white
    for a missing mesh), the frames left to right.

    The first frame looks from :func:`first_azimuth` (the viewer starts there too): a
    three-quarter view shows a shape's depth, the front view (md's previews start there)
    hides it."""
    views = [
        torch.ones(frames, size, size, 3)
        if mesh is None
        else shaded_views(mesh, renderer, views=frames, size=size).cpu()
        for mesh in meshes
    ]
    strip = torch.cat(views, dim=2)  # [frames, size, P * size, 3], from the front
    strip = strip.roll(-round(frames * FIRST_FRAME), dims=0)
    return strip.permute(1, 0, 2, 3).reshape(size, -1, 3).numpy()


def first_azimuth(frames: int) -> float:
    """Degrees from the front of :func:`turntable`'s first frame of ``frames``."""
    return 360.0 * round(frames * FIRST_FRAME) / frames
