"""The front end every rasterizer shares: pack, project, peel depth layers, interpolate.

A backend implements one method, :meth:`Renderer.depth_test`: for a raster job it returns a
function that, given the previous layer's depth threshold, finds the nearest fragment per
pixel behind it. The one depth-peeling loop that turns that into L layers is here.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence

import torch

from mdcore.errors import MdError
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.packed import PackedMeshes, pack_meshes
from mdcore.render.cameras import Cameras, Size, image_size
from mdcore.render.interpolate import interpolate
from mdcore.render.screen import project_packed
from mdcore.render.types import RasterJob, RenderOutput, keys_to_ids, peel_threshold

#: ``depth_test(job)`` returns this: threshold [B*K*H*W] int64 (``None`` for the first layer,
#: where every fragment passes) -> keys [B*K*H*W] int64, the smallest
#: ``(depth_q << 32) | face`` with ``depth_q > threshold`` per pixel, ``KEY_NONE`` where empty
DepthTest = Callable[[torch.Tensor | None], torch.Tensor]


class Renderer(ABC):
    """Front end every backend shares: pack, project, ask :meth:`rasterize`, interpolate.

    :param device: render there (meshes and cameras are moved); ``None`` renders on the
        device of the first mesh.
    """

    name = "renderer"

    def __init__(self, device: torch.device | str | None = None) -> None:
        self.device = torch.device(device) if device is not None else None

    @staticmethod
    def supports(device: torch.device | str) -> bool:
        """Whether this backend can render on ``device`` (``auto`` asks)."""
        return True

    @abstractmethod
    def depth_test(self, job: RasterJob) -> DepthTest:
        """Prepare ``job`` once and return its per-layer depth test (see :data:`DepthTest`)."""

    def rasterize(self, job: RasterJob) -> torch.Tensor:
        """Visibility only: [B, K, L, H, W] int64 packed face id per pixel centre, -1 empty.

        Layer 0 holds the nearest fragment per pixel (smallest ``(depth_q << 32) | face``);
        layer l+1 the nearest one with ``depth_q > peel_threshold(layer l)``.
        """
        test = self.depth_test(job)
        layers = []
        threshold = None
        for _ in range(job.layers):
            keys = test(threshold)
            layers.append(keys_to_ids(keys))
            threshold = peel_threshold(keys)
        shape = (job.num_meshes, job.views, job.height, job.width)
        return torch.stack([ids.reshape(shape) for ids in layers], dim=2)

    def prepare(
        self,
        meshes: Mesh | Sequence[Mesh],
        cameras: Cameras,
        size: Size,
        layers: int = 2,
    ) -> tuple[PackedMeshes, torch.Tensor, RasterJob]:
        """Pack and project: ``(packed, screen [K, V, 3] with autograd, job)``."""
        meshes = [meshes] if isinstance(meshes, Mesh) else list(meshes)
        if isinstance(layers, bool) or not isinstance(layers, int) or layers < 1:
            raise MdError(f"layers must be a positive integer, got {layers!r}")
        height, width = image_size(size)
        device = self.device if self.device is not None else meshes[0].verts.device
        packed = pack_meshes(meshes, device)
        cams = broadcast_cameras(cameras, packed.num_meshes).to(device, packed.verts.dtype)
        screen = project_packed(packed, cams, (height, width))
        job = RasterJob(
            screen=screen.detach().float().contiguous(),
            faces=packed.faces,
            face_mesh=packed.face_mesh,
            num_meshes=packed.num_meshes,
            views=int(cams.shape[1]),
            height=height,
            width=width,
            layers=layers,
            near=cams.near,
            far=cams.far,
        )
        return packed, screen, job

    def render(
        self,
        meshes: Mesh | Sequence[Mesh],
        cameras: Cameras,
        size: Size,
        layers: int = 2,
    ) -> RenderOutput:
        """Render B meshes from K views each into L depth layers.

        :param meshes: one mesh or B meshes (of any sizes).
        :param cameras: shape [K] (shared by all meshes) or [B, K].
        :param size: ``H`` (square) or ``(H, W)``.
        :param layers: depth layers L (depth peeling), at least 1.
        """
        packed, screen, job = self.prepare(meshes, cameras, size, layers)
        with torch.no_grad():
            ids = self.rasterize(job)
        return interpolate(packed, screen, ids)


def broadcast_cameras(cameras: Cameras, num_meshes: int) -> Cameras:
    """Cameras of shape [B, K] from [K] (shared) or [B, K]."""
    shape = tuple(cameras.shape)
    if len(shape) == 1:
        return cameras.expand(num_meshes, shape[0])
    if len(shape) == 2 and shape[0] == num_meshes:
        return cameras
    raise MdError(
        f"cameras of shape {list(shape)} do not fit {num_meshes} meshes: pass [K] cameras "
        f"shared by all meshes or [{num_meshes}, K]"
    )
