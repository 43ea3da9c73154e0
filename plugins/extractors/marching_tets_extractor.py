"""Marching tetrahedra in torch, on precomputed grid tables.

Per call the only work is: a sign per vertex, a 4-bit inside pattern per tet, the tets that
straddle the surface, their triangles from a 16-case table, a prefix sum over the grid's
unique edges that numbers the crossing edges (one welded vertex each), and the interpolation
``(v_a s_b - v_b s_a) / (s_b - s_a)`` along each crossing edge — the only differentiable step.

Conventions: sdf > 0 is outside and sdf == 0 counts as outside, so a crossing edge always has
``s_a < 0 <= s_b`` (or the reverse) and a non-zero denominator. Faces are wound
counter-clockwise seen from outside.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mdcore.geometry.extract import check_inputs, interpolate_crossings, split_meshes
from mdcore.geometry.marching_tets_tables import CASE_KEEP, CASE_TRIANGLES
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.tetgrid import TetGrid

#: the byte pattern of a tet whose four corners are all inside (read as one int32)
_ALL_INSIDE = 0x01010101


@dataclass(frozen=True)
class GridTables:
    """A grid's tables on one device, laid out for extraction.

    :ivar tets_flat: [T * 4] corner vertices, row-major.
    :ivar tet_edges_flat: [T * 6] edge of each tet-local edge, row-major.
    :ivar edges: [E, 2] edge end vertices.
    :ivar case_triangles: [16, 6] see :mod:`mdcore.geometry.marching_tets_tables`.
    :ivar case_keep: [16, 2] bool.
    :ivar case_weights: [4] bit weight of each corner.
    """

    num_tets: int
    num_edges: int
    tets_flat: torch.Tensor
    tet_edges_flat: torch.Tensor
    edges: torch.Tensor
    case_triangles: torch.Tensor
    case_keep: torch.Tensor
    case_weights: torch.Tensor


def grid_tables(grid: TetGrid, device: torch.device) -> GridTables:
    """The grid's extraction tables on ``device``, built once per grid and device."""

    def build() -> GridTables:
        tensors = grid.tensors(device)
        return GridTables(
            num_tets=grid.num_tets,
            num_edges=grid.num_edges,
            tets_flat=tensors.tets.reshape(-1),
            tet_edges_flat=tensors.tet_edges.reshape(-1),
            edges=tensors.edges,
            case_triangles=torch.from_numpy(CASE_TRIANGLES.copy()).to(device),
            case_keep=torch.from_numpy(CASE_KEEP.copy()).to(device),
            case_weights=torch.tensor([1, 2, 4, 8], dtype=torch.uint8, device=device),
        )

    return grid.memo(("marching-tets", device), build)


class MarchingTets:
    """The ``marching-tets`` extractor: batched, vectorised, table driven.

    ``auto`` prefers it everywhere: on the CPU it is 3x faster than the Warp one at R=64
    (docs/benchmarks.md), and Warp is not measured on GPUs.
    """

    def extract(self, grid: TetGrid, sdf: torch.Tensor, positions: torch.Tensor) -> list[Mesh]:
        """Extract the zero level set of each batch entry.

        :param sdf: [B, V] signed distance per vertex, > 0 outside.
        :param positions: [B, V, 3] vertex positions.
        :returns: B meshes; ``verts`` [N, 3], ``faces`` [F, 3] int64 wound outward,
            ``tet_index`` [F] source tet of each face.
        """
        check_inputs(grid, sdf, positions)
        tables = grid_tables(grid, sdf.device)
        batch = sdf.shape[0]
        t_count, e_count = tables.num_tets, tables.num_edges

        # A tet's four inside bytes read as one int32 are 0 (all outside) or 0x01010101 (all
        # inside) exactly when it does not straddle the surface, whatever the byte order.
        inside = (sdf.detach() < 0).view(torch.uint8)
        corners = torch.gather(inside, 1, tables.tets_flat.expand(batch, -1))
        packed = corners.view(torch.int32).view(-1)
        active = torch.nonzero((packed != 0) & (packed != _ALL_INSIDE)).squeeze(1)  # b * T + t
        case = (corners.view(-1, 4)[active] * tables.case_weights).sum(1, dtype=torch.int64)

        tet = active % t_count if batch > 1 else active
        edge = tables.tet_edges_flat[tet.unsqueeze(1) * 6 + tables.case_triangles[case]]
        if batch > 1:
            edge += (active // t_count * e_count).unsqueeze(1)  # [A, 6] as b * E + e

        # Every triangle corner is a crossing edge and every crossing edge is some triangle's
        # corner: marking the corners finds the crossing edges, sorted and each once.
        marked = torch.zeros(batch * e_count, dtype=torch.bool, device=sdf.device)
        marked[edge.view(-1)] = True
        crossing = torch.nonzero(marked).squeeze(1)
        number = torch.arange(crossing.shape[0], device=sdf.device)
        if batch > 1:
            entry_starts = torch.arange(batch + 1, device=sdf.device) * e_count
            starts = torch.searchsorted(crossing, entry_starts)  # [B + 1] first vertex of each
            number -= starts[crossing // e_count]
        # only the crossing entries are ever read, so the rest may stay uninitialised
        vertex_of_edge = torch.empty(batch * e_count, dtype=torch.int64, device=sdf.device)
        vertex_of_edge[crossing] = number

        keep = tables.case_keep[case]  # [A, 2]
        faces = vertex_of_edge[edge].view(-1, 2, 3)[keep]
        tet_index = tet.unsqueeze(1).expand(-1, 2)[keep]
        verts = interpolate_crossings(tables.edges, sdf, positions, crossing)

        if batch == 1:
            return [Mesh(verts, faces, tet_index)]
        face_entry = (active // t_count).unsqueeze(1).expand(-1, 2)[keep]
        # one transfer to the host for all the sizes
        sizes = torch.cat([starts.diff(), torch.bincount(face_entry, minlength=batch)]).tolist()
        return split_meshes(verts, faces, tet_index, sizes[:batch], sizes[batch:])
