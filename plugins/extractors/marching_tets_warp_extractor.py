"""Marching tetrahedra with the topology in Warp kernels.

Warp classifies every tet (4-bit inside pattern and triangle count), prefix-sums the counts
into face offsets (``wp.utils.array_scan``), marks and prefix-sums the crossing edges into
vertex numbers, compacts the crossing edges and writes the faces. The vertex positions stay a
torch expression (:func:`mdcore.geometry.extract.interpolate_crossings`), so gradients flow
exactly as in the torch extractor, and the mesh is the same one, in the same order: vertices
by crossing edge, faces by tet.

The kernels are device-agnostic: they run on the device of the input tensors, on the CPU or
on CUDA, reading and writing torch memory in place.
"""

from __future__ import annotations

import functools
import itertools
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any

import torch

from md_plugins.warp_runtime import import_warp
from mdcore.errors import MdError
from mdcore.geometry.extract import check_inputs, interpolate_crossings, split_meshes
from mdcore.geometry.marching_tets_tables import CASE_COUNT, CASE_TRIANGLES
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.tetgrid import TetGrid


def _import_warp():
    return import_warp("marching-tets-warp")


@dataclass(frozen=True)
class Kernels:
    classify: Any
    mark_crossings: Any
    compact_crossings: Any
    emit_faces: Any


@functools.cache
def _kernels() -> Kernels:
    """The Warp kernels, defined on first use so that importing this module needs no warp."""
    wp = _import_warp()

    @wp.kernel(enable_backward=False)
    def classify(
        inside: wp.array2d(dtype=wp.uint8),
        tets: wp.array2d(dtype=wp.int32),
        case_count: wp.array(dtype=wp.int32),
        cases: wp.array2d(dtype=wp.int32),
        count: wp.array2d(dtype=wp.int32),
    ):
        b, t = wp.tid()
        c = wp.int32(0)
        for i in range(4):
            c += wp.int32(inside[b, tets[t, i]]) << wp.int32(i)
        cases[b, t] = c
        count[b, t] = case_count[c]

    @wp.kernel(enable_backward=False)
    def mark_crossings(
        inside: wp.array2d(dtype=wp.uint8),
        edges: wp.array2d(dtype=wp.int32),
        crosses: wp.array2d(dtype=wp.int32),
    ):
        b, e = wp.tid()
        crosses[b, e] = wp.where(inside[b, edges[e, 0]] != inside[b, edges[e, 1]], 1, 0)

    @wp.kernel(enable_backward=False)
    def compact_crossings(
        crosses: wp.array(dtype=wp.int32),
        number: wp.array(dtype=wp.int32),
        crossing: wp.array(dtype=wp.int64),
    ):
        i = wp.tid()
        if crosses[i] != 0:
            crossing[number[i]] = wp.int64(i)

    @wp.kernel(enable_backward=False)
    def emit_faces(
        cases: wp.array2d(dtype=wp.int32),
        count: wp.array2d(dtype=wp.int32),
        face_offset: wp.array2d(dtype=wp.int32),
        tet_edges: wp.array2d(dtype=wp.int32),
        number: wp.array2d(dtype=wp.int32),
        case_triangles: wp.array2d(dtype=wp.int32),
        faces: wp.array2d(dtype=wp.int64),
        tet_index: wp.array(dtype=wp.int64),
    ):
        b, t = wp.tid()
        n = count[b, t]
        if n == 0:
            return
        c = cases[b, t]
        first = face_offset[b, t]
        base = number[b, 0]  # crossing edges of earlier batch entries
        for tri in range(n):
            for j in range(3):
                e = tet_edges[t, case_triangles[c, 3 * tri + j]]
                faces[first + tri, j] = wp.int64(number[b, e] - base)
            tet_index[first + tri] = wp.int64(t)

    return Kernels(classify, mark_crossings, compact_crossings, emit_faces)


@dataclass(frozen=True)
class WarpTables:
    """A grid's tables on one device: int32 torch tensors (kept alive) and their Warp views."""

    torch_tensors: tuple[torch.Tensor, ...]
    edges_torch: torch.Tensor
    tets: Any
    edges: Any
    tet_edges: Any
    case_count: Any
    case_triangles: Any


def _warp_tables(wp, grid: TetGrid, device: torch.device) -> WarpTables:
    def build() -> WarpTables:
        on_device = grid.tensors(device)
        tables = (on_device.tets, on_device.edges, on_device.tet_edges)
        tables += tuple(torch.from_numpy(t.copy()) for t in (CASE_COUNT, CASE_TRIANGLES))
        tensors = tuple(t.to(device=device, dtype=torch.int32).contiguous() for t in tables)
        return WarpTables(tensors, on_device.edges, *(wp.from_torch(t) for t in tensors))

    return grid.memo(("marching-tets-warp", device), build)


class MarchingTetsWarp:
    """The ``marching-tets-warp`` extractor: topology in Warp, positions in torch."""

    def __init__(self) -> None:
        self._wp = _import_warp()
        self._kernels = _kernels()

    def _device(self, device: torch.device):
        try:
            return self._wp.device_from_torch(device)
        except Exception as exc:
            raise MdError(
                f"warp cannot run on {device} ({exc}); use the marching-tets extractor there"
            ) from None

    def extract(self, grid: TetGrid, sdf: torch.Tensor, positions: torch.Tensor) -> list[Mesh]:
        """The same meshes as the ``marching-tets`` extractor's
        (:class:`md_plugins.extractors.marching_tets_extractor.MarchingTets`), in the same
        order."""
        check_inputs(grid, sdf, positions)
        if sdf.shape[0] * max(grid.num_edges, 2 * grid.num_tets) >= 2**31:
            raise MdError(
                f"batch of {sdf.shape[0]} on {grid.key} overflows the int32 numbering of "
                "marching-tets-warp; extract in smaller batches"
            )
        device = sdf.device
        wp_device = self._device(device)
        stream = (
            self._wp.ScopedStream(self._wp.stream_from_torch(torch.cuda.current_stream(device)))
            if device.type == "cuda"
            else nullcontext()
        )
        with stream:
            return self._extract(grid, sdf, positions, wp_device)

    def _extract(
        self, grid: TetGrid, sdf: torch.Tensor, positions: torch.Tensor, wp_device
    ) -> list[Mesh]:
        wp, k = self._wp, self._kernels
        tables = _warp_tables(wp, grid, sdf.device)
        batch, t_count, e_count = sdf.shape[0], grid.num_tets, grid.num_edges

        def ints(*shape: int, dtype=torch.int32) -> torch.Tensor:
            return torch.empty(shape, dtype=dtype, device=sdf.device)

        inside = (sdf.detach() < 0).to(torch.uint8)
        case, count, face_offset = ints(batch, t_count), ints(batch, t_count), ints(batch, t_count)
        crosses, number = ints(batch, e_count), ints(batch, e_count)
        w = wp.from_torch
        wp.launch(
            k.classify,
            dim=(batch, t_count),
            inputs=[w(inside), tables.tets, tables.case_count, w(case), w(count)],
            device=wp_device,
        )
        wp.launch(
            k.mark_crossings,
            dim=(batch, e_count),
            inputs=[w(inside), tables.edges, w(crosses)],
            device=wp_device,
        )
        wp.utils.array_scan(w(count.view(-1)), w(face_offset.view(-1)), inclusive=False)
        wp.utils.array_scan(w(crosses.view(-1)), w(number.view(-1)), inclusive=False)

        # the one host read-back: where each entry's faces and vertices start, and the totals
        sizes = torch.cat(
            [
                face_offset[:, 0],
                face_offset[-1, -1:] + count[-1, -1:],
                number[:, 0],
                number[-1, -1:] + crosses[-1, -1:],
            ]
        ).tolist()
        face_starts, vert_starts = sizes[: batch + 1], sizes[batch + 1 :]

        crossing = ints(vert_starts[-1], dtype=torch.int64)
        faces = ints(face_starts[-1], 3, dtype=torch.int64)
        tet_index = ints(face_starts[-1], dtype=torch.int64)
        if face_starts[-1] > 0:
            wp.launch(
                k.compact_crossings,
                dim=batch * e_count,
                inputs=[w(crosses.view(-1)), w(number.view(-1)), w(crossing)],
                device=wp_device,
            )
            wp.launch(
                k.emit_faces,
                dim=(batch, t_count),
                inputs=[
                    w(case),
                    w(count),
                    w(face_offset),
                    tables.tet_edges,
                    w(number),
                    tables.case_triangles,
                    w(faces),
                    w(tet_index),
                ],
                device=wp_device,
            )
        verts = interpolate_crossings(tables.edges_torch, sdf, positions, crossing)
        return split_meshes(
            verts,
            faces,
            tet_index,
            [b - a for a, b in itertools.pairwise(vert_starts)],
            [b - a for a, b in itertools.pairwise(face_starts)],
        )
