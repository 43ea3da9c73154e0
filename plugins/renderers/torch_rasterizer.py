"""The ``torch`` renderer: visibility in pure torch, vectorised, on any torch device.

Every (view, triangle) pair becomes one instance with a clipped pixel bounding box; its
candidate pixels are enumerated with ``repeat_interleave`` (so a 2-pixel triangle costs 2
candidates and a screen-sized one costs the screen), tested with edge functions at pixel
centres, and depth-tested by ``scatter_reduce(amin)`` on the packed int64 key
``(depth_q << 32) | face``. Depth peeling re-uses the same fragments with a per-pixel threshold.
Candidates are processed in chunks of about ``max_candidates`` (see :class:`TorchRasterConfig`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from mdcore.render.backend import DepthTest, Renderer
from mdcore.render.screen import edge_planes, view_corners
from mdcore.render.types import KEY_NONE, RasterJob


@dataclass(frozen=True)
class TorchRasterConfig:
    """:ivar max_candidates: candidate (pixel, triangle) pairs per chunk; each costs about
    150 bytes of workspace while its chunk runs. A chunk may exceed it by one triangle's
    bounding box (at most H * W). With more than one chunk, fragments are recomputed per
    layer instead of kept."""

    max_candidates: int = 1 << 22


@dataclass(eq=False)
class _Instances:
    """Per (view, face) instance ``t = k * F + f``: edge and depth planes, box, counts.

    Planes are written relative to the centre of the box's first pixel, as the warp kernel
    writes them, so that both evaluate ``e = e_origin + de/dx * dx + de/dy * dy`` alike.
    """

    floats: torch.Tensor  # [12, T] e0 e1 e2 at the origin, (de/dx, de/dy) x3, 1/z, d/dx, d/dy
    ints: torch.Tensor  # [3, T] origin pixel index, box width, face
    counts: torch.Tensor  # [T] candidate pixels
    ends: torch.Tensor  # [T] inclusive prefix sum of counts


def _instances(job: RasterJob) -> _Instances:
    views, faces = job.views, job.faces.shape[0]
    corners = view_corners(job.screen, job.faces)  # [K, F, 3, 3]
    xy = corners[..., :2]
    low = torch.ceil(xy.amin(dim=-2) - 0.5).clamp_min(0.0)  # [K, F, 2] first pixel x, y
    high = torch.floor(xy.amax(dim=-2) - 0.5)
    high = torch.stack(
        [high[..., 0].clamp_max(job.width - 1.0), high[..., 1].clamp_max(job.height - 1.0)], dim=-1
    )
    box = high - low + 1.0
    x0, y0 = low.unbind(-1)
    box_width, box_height = box.unbind(-1)
    planes, area = edge_planes(corners, (x0 + 0.5, y0 + 0.5))
    # NaN fails every comparison; area 0 is degenerate in screen space
    ok = (corners[..., 2] >= job.near).all(dim=-1) & (box > 0.0).all(dim=-1) & (area != 0.0)
    box_width = torch.where(ok, box_width, 0.0).long()
    counts = (box_width * torch.where(ok, box_height, 0.0).long()).reshape(-1)
    device = job.screen.device
    image = job.face_mesh[None, :] * views + torch.arange(views, device=device)[:, None]
    x0 = torch.where(ok, x0, 0.0).long()
    y0 = torch.where(ok, y0, 0.0).long()
    face = torch.arange(faces, device=device).expand(views, faces)
    first = (image * job.height + y0) * job.width + x0
    ints = torch.stack([first.reshape(-1), box_width.reshape(-1), face.reshape(-1)])
    floats = planes.reshape(12, -1)  # rows gather contiguously
    return _Instances(floats, ints, counts, counts.cumsum(0))


def _chunks(instances: _Instances, cap: int) -> list[tuple[int, int, int]]:
    """``(first, stop, candidates)`` instance ranges of about ``cap`` candidates each."""
    ends = instances.ends
    total = int(ends[-1]) if ends.numel() else 0
    if total <= cap:
        return [(0, ends.numel(), total)] if total else []
    marks = torch.arange(1, -(-total // cap), device=ends.device) * cap
    inner = torch.searchsorted(ends, marks, right=True)
    cuts = torch.cat([inner.new_zeros(1), inner, inner.new_full((1,), ends.numel())])
    cuts = torch.unique_consecutive(cuts)
    reached = torch.where(cuts > 0, ends[(cuts - 1).clamp_min(0)], 0)
    sizes = (reached[1:] - reached[:-1]).tolist()
    cuts = cuts.tolist()
    return [(a, b, n) for a, b, n in zip(cuts[:-1], cuts[1:], sizes, strict=True) if n > 0]


def _gather_columns(table: torch.Tensor, which: torch.Tensor) -> Sequence[torch.Tensor]:
    """Rows of ``table[:, which]`` ([R, T] -> R tensors [M]): row by row on the CPU, where
    that is about twice as fast as one 2-D gather; one gather (one launch) elsewhere."""
    if table.device.type == "cpu":
        return [row.index_select(0, which) for row in table]
    return table.index_select(1, which)


def _fragments(
    job: RasterJob, instances: _Instances, first: int, stop: int, candidates: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(pixel, key)`` [M] of the covered candidates of instances ``first:stop``."""
    device = job.screen.device
    which = torch.repeat_interleave(
        torch.arange(first, stop, device=device),
        instances.counts[first:stop],
        output_size=candidates,
    )
    starts = instances.ends - instances.counts
    local = torch.arange(candidates, device=device) - (starts[which] - starts[first])
    origin, box_width, face = _gather_columns(instances.ints, which)
    dy = local // box_width
    dx = local - dy * box_width
    fx, fy = dx.float(), dy.float()
    p = _gather_columns(instances.floats, which)
    e0 = p[0] + p[3] * fx + p[4] * fy
    e1 = p[1] + p[5] * fx + p[6] * fy
    e2 = p[2] + p[7] * fx + p[8] * fy
    inverse = p[9] + p[10] * fx + p[11] * fy
    inside = torch.minimum(torch.minimum(e0, e1), e2) >= 0.0
    keep = (inside & (inverse * job.far >= 1.0)).nonzero()[:, 0]
    q = torch.floor(job.depth_scale / inverse[keep]).long()
    pixel = origin[keep] + dy[keep] * job.width + dx[keep]
    return pixel, (q << 32) | face[keep]


class TorchRasterizer(Renderer):
    """Pure-torch visibility (CPU or CUDA); see the module docstring."""

    name = "torch"

    def __init__(
        self, device: torch.device | str | None = None, config: TorchRasterConfig | None = None
    ) -> None:
        super().__init__(device)
        self.config = config or TorchRasterConfig()

    def depth_test(self, job: RasterJob) -> DepthTest:
        device = job.screen.device
        instances = _instances(job)
        spans = _chunks(instances, self.config.max_candidates)
        kept = [_fragments(job, instances, *spans[0])] if len(spans) == 1 else None

        def test(threshold: torch.Tensor | None) -> torch.Tensor:
            keys = torch.full((job.num_pixels,), KEY_NONE, dtype=torch.int64, device=device)
            for i, span in enumerate(spans):
                pixel, key = kept[i] if kept is not None else _fragments(job, instances, *span)
                if threshold is not None:
                    key = torch.where((key >> 32) > threshold[pixel], key, KEY_NONE)
                keys.scatter_reduce_(0, pixel, key, "amin")
            return keys

        return test
