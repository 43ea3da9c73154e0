"""What renderers produce and consume: the render buffers, packed meshes, a raster job, and
the visibility keys of depth peeling."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mdcore.errors import MdError
from mdcore.geometry.mesh import Mesh

#: depth written where no surface is seen (the paper's constant)
BACKGROUND_DEPTH = 20.0

#: visibility key of an empty pixel: ``(depth_q << 32) | face`` never reaches it
KEY_NONE = torch.iinfo(torch.int64).max

#: layer l+1 starts this relative depth gap (2**-13, about 1.2e-4) behind layer l, so the
#: surface already peeled (and its neighbours at a shared edge) is not found again
PEEL_SHIFT = 13


@dataclass(eq=False)
class RenderOutput:
    """Per-pixel render buffers, leading dims [B, K, L] (mesh, view, depth layer).

    :ivar mask: [B, K, L, H, W] coverage in [0, 1]; antialiased at silhouettes (differentiable).
    :ivar depth: [B, K, L, H, W] view depth, ``BACKGROUND_DEPTH`` where nothing is seen.
    :ivar normal: [B, K, L, H, W, 3] world-space unit face normal, 0 on background.
    :ivar tri_id: [B, K, L, H, W] int64 face index into that mesh's faces, -1 on background.
    :ivar bary: [B, K, L, H, W, 3] perspective-correct barycentrics, 0 on background.
    """

    mask: torch.Tensor
    depth: torch.Tensor
    normal: torch.Tensor
    tri_id: torch.Tensor
    bary: torch.Tensor


@dataclass(eq=False)
class PackedMeshes:
    """B meshes concatenated into one vertex and one face list (face indices offset).

    :ivar verts: [V, 3] all vertices.
    :ivar faces: [F, 3] int64 indices into ``verts``.
    :ivar face_mesh: [F] int64 mesh of each face.
    :ivar vert_offsets: B + 1 vertex offsets (host ints).
    :ivar face_offsets: [B + 1] int64 face offsets.
    """

    verts: torch.Tensor
    faces: torch.Tensor
    face_mesh: torch.Tensor
    vert_offsets: list[int]
    face_offsets: torch.Tensor

    @property
    def num_meshes(self) -> int:
        return len(self.vert_offsets) - 1


def pack_meshes(meshes: Sequence[Mesh], device: torch.device | str | None = None) -> PackedMeshes:
    """Concatenate ``meshes`` (vertices keep their autograd history)."""
    if not meshes:
        raise MdError("nothing to render: pass at least one mesh")
    device = torch.device(device) if device is not None else meshes[0].verts.device
    dtype = meshes[0].verts.dtype if meshes[0].verts.is_floating_point() else torch.float32
    vert_offsets, face_offsets = [0], [0]
    verts, faces, face_mesh = [], [], []
    for b, mesh in enumerate(meshes):
        verts.append(mesh.verts.to(device=device, dtype=dtype))
        faces.append(mesh.faces.to(device=device, dtype=torch.int64) + vert_offsets[-1])
        face_mesh.append(torch.full((mesh.num_faces,), b, dtype=torch.int64, device=device))
        vert_offsets.append(vert_offsets[-1] + mesh.num_verts)
        face_offsets.append(face_offsets[-1] + mesh.num_faces)
    return PackedMeshes(
        torch.cat(verts).reshape(-1, 3),
        torch.cat(faces).reshape(-1, 3),
        torch.cat(face_mesh),
        vert_offsets,
        torch.tensor(face_offsets, dtype=torch.int64, device=device),
    )


@dataclass(frozen=True, eq=False)
class RasterJob:
    """What a backend needs to decide visibility; image ``n = b * views + k``.

    :ivar screen: [K, V, 3] float32 ``(x_pixel, y_pixel, depth)`` of every packed vertex in
        view k of its own mesh, detached and contiguous.
    :ivar faces: [F, 3] int64 packed faces.
    :ivar face_mesh: [F] int64 mesh of each face.
    """

    screen: torch.Tensor
    faces: torch.Tensor
    face_mesh: torch.Tensor
    num_meshes: int
    views: int
    height: int
    width: int
    layers: int
    near: float
    far: float

    @property
    def num_pixels(self) -> int:
        """Pixels of all images of one layer, ``B * K * H * W``."""
        return self.num_meshes * self.views * self.height * self.width

    @property
    def depth_scale(self) -> float:
        """Power of two turning a depth in [0, far] into an integer of at most 2**30, so that
        rounding can never carry a quantised depth into the key's sign bit."""
        return 2.0 ** math.floor(math.log2(2**30 / self.far))


def no_threshold(job: RasterJob) -> torch.Tensor:
    """[B*K*H*W] int64 threshold of the first layer: every fragment passes."""
    return torch.full((job.num_pixels,), -1, dtype=torch.int64, device=job.screen.device)


def peel_threshold(keys: torch.Tensor) -> torch.Tensor:
    """Depth-key threshold of the next layer from this layer's keys (same shape, int64).

    A fragment of quantised depth ``q`` enters the next layer only if ``q > threshold``; empty
    pixels get a threshold no fragment exceeds.
    """
    q = keys >> 32
    return q + (q >> PEEL_SHIFT)


def keys_to_ids(keys: torch.Tensor) -> torch.Tensor:
    """Packed face ids (-1 where empty) from visibility keys."""
    return torch.where(keys == KEY_NONE, -1, keys & 0xFFFFFFFF)
