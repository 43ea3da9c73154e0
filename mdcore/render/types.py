"""What renderers produce and consume: the render buffers, a raster job, and the visibility
keys of depth peeling (the packed meshes they draw: :mod:`mdcore.geometry.packed`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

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
