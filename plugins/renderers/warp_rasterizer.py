"""The ``warp`` renderer: visibility as a NVIDIA Warp kernel (CPU or CUDA, same code).

One thread per (view, triangle) walks the triangle's clipped pixel bounding box, tests pixel
centres with edge functions and keeps the nearest fragment per pixel with ``atomic_min`` on the
packed int64 key ``(depth_q << 32) | face``. Layer l+1 is a second launch that skips fragments
not beyond ``peel_threshold`` of layer l. The arithmetic matches the ``torch`` renderer
expression for expression, so both find the same triangles (up to exact ties, where fused
multiply-adds may round differently).
"""

import functools

import torch

from md_plugins.warp_runtime import import_warp, warp_supports
from mdcore.errors import MdError
from mdcore.render.backend import DepthTest, Renderer
from mdcore.render.types import KEY_NONE, RasterJob, no_threshold


def _warp():
    return import_warp("the warp renderer")


@functools.cache
def _depth_test_kernel():
    wp = _warp()

    @wp.func
    def edge(a: wp.vec3, b: wp.vec3, px: float, py: float):
        return (a[0] - px) * (b[1] - py) - (a[1] - py) * (b[0] - px)

    @wp.kernel(enable_backward=False, module="unique")
    def depth_test(
        screen: wp.array2d(dtype=wp.vec3),
        faces: wp.array(dtype=wp.vec3i),
        face_mesh: wp.array(dtype=wp.int32),
        views: int,
        height: int,
        width: int,
        near: float,
        far: float,
        depth_scale: float,
        threshold: wp.array(dtype=wp.int64),
        keys: wp.array(dtype=wp.int64),
    ):
        k, f = wp.tid()
        corner = faces[f]
        a = screen[k, corner[0]]
        b = screen[k, corner[1]]
        c = screen[k, corner[2]]
        if a[2] < near or b[2] < near or c[2] < near:
            return
        x0 = wp.max(wp.ceil(wp.min(wp.min(a[0], b[0]), c[0]) - 0.5), 0.0)
        x1 = wp.min(wp.floor(wp.max(wp.max(a[0], b[0]), c[0]) - 0.5), float(width) - 1.0)
        y0 = wp.max(wp.ceil(wp.min(wp.min(a[1], b[1]), c[1]) - 0.5), 0.0)
        y1 = wp.min(wp.floor(wp.max(wp.max(a[1], b[1]), c[1]) - 0.5), float(height) - 1.0)
        if not (x1 - x0 + 1.0 > 0.0 and y1 - y0 + 1.0 > 0.0):
            return
        # the planes of mdcore.render.screen.edge_planes, term for term
        ox = x0 + 0.5
        oy = y0 + 0.5
        e0 = edge(b, c, ox, oy)
        e1 = edge(c, a, ox, oy)
        e2 = edge(a, b, ox, oy)
        area = e0 + e1 + e2
        if area == 0.0:
            return
        sign = 1.0
        if area < 0.0:
            sign = -1.0
        e0 = sign * e0
        e1 = sign * e1
        e2 = sign * e2
        a0 = sign * (b[1] - c[1])
        b0 = sign * (c[0] - b[0])
        a1 = sign * (c[1] - a[1])
        b1 = sign * (a[0] - c[0])
        a2 = sign * (a[1] - b[1])
        b2 = sign * (b[0] - a[0])
        scale = 1.0 / (sign * area)
        iza = 1.0 / a[2]
        izb = 1.0 / b[2]
        izc = 1.0 / c[2]
        inv0 = (e0 * iza + e1 * izb + e2 * izc) * scale
        inv_x = (a0 * iza + a1 * izb + a2 * izc) * scale
        inv_y = (b0 * iza + b1 * izb + b2 * izc) * scale
        box_width = int(x1 - x0 + 1.0)
        box_height = int(y1 - y0 + 1.0)
        first = ((face_mesh[f] * views + k) * height + int(y0)) * width + int(x0)
        for dy in range(box_height):
            fy = float(dy)
            for dx in range(box_width):
                fx = float(dx)
                w0 = e0 + a0 * fx + b0 * fy
                w1 = e1 + a1 * fx + b1 * fy
                w2 = e2 + a2 * fx + b2 * fy
                inverse = inv0 + inv_x * fx + inv_y * fy
                if wp.min(wp.min(w0, w1), w2) >= 0.0 and inverse * far >= 1.0:
                    q = wp.int64(wp.floor(depth_scale / inverse))
                    pixel = first + dy * width + dx
                    if q > threshold[pixel]:
                        wp.atomic_min(keys, pixel, (q << wp.int64(32)) | wp.int64(f))

    return depth_test


class WarpRasterizer(Renderer):
    """Warp-kernel visibility; see the module docstring. ``auto`` prefers it wherever it
    runs (faster than the torch one on the CPU, docs/benchmarks.md)."""

    name = "warp"

    def __init__(self, device: torch.device | str | None = None) -> None:
        super().__init__(device)
        if self.device is not None and not self.supports(self.device):
            raise MdError(
                f"the warp renderer cannot run on {self.device} (warp missing or without "
                "support for it); use --renderer torch"
            )

    @staticmethod
    def supports(device: torch.device | str) -> bool:
        """Whether warp imports and can launch kernels on ``device``."""
        return warp_supports(device)

    def depth_test(self, job: RasterJob) -> DepthTest:
        device = job.screen.device
        if not self.supports(device):
            raise MdError(f"the warp renderer cannot run on {device}; use the torch renderer")

        def keys_of_none() -> torch.Tensor:
            return torch.full((job.num_pixels,), KEY_NONE, dtype=torch.int64, device=device)

        if job.faces.shape[0] == 0:
            return lambda threshold: keys_of_none()
        wp = _warp()
        kernel = _depth_test_kernel()
        wp_device = wp.device_from_torch(device)
        stream = wp.stream_from_torch(device) if wp_device.is_cuda else None
        screen = wp.from_torch(job.screen, dtype=wp.vec3)
        faces = wp.from_torch(job.faces.to(torch.int32).contiguous(), dtype=wp.vec3i)
        face_mesh = wp.from_torch(job.face_mesh.to(torch.int32).contiguous())

        def test(threshold: torch.Tensor | None) -> torch.Tensor:
            keys = keys_of_none()
            wp.launch(
                kernel,
                dim=(job.views, job.faces.shape[0]),
                inputs=[
                    screen,
                    faces,
                    face_mesh,
                    job.views,
                    job.height,
                    job.width,
                    job.near,
                    job.far,
                    job.depth_scale,
                    wp.from_torch(no_threshold(job) if threshold is None else threshold),
                    wp.from_torch(keys),
                ],
                device=wp_device,
                stream=stream,
            )
            return keys

        return test
