"""Marching tetrahedra in numpy, for the torch-free runtime.

The same algorithm on the same tables as the torch extractor
(:mod:`md_plugins.extractors.marching_tets_extractor`), so it gives the same mesh in the same
order: vertices by crossing edge (sorted), faces by tet, then by the case's triangle slot. Not
differentiable: the runtime only samples.
"""

from __future__ import annotations

import numpy as np

from mdcore.errors import MdError
from mdcore.geometry.marching_tets_tables import CASE_KEEP, CASE_TRIANGLES
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.tetgrid import TetGrid

_WEIGHTS = np.array([1, 2, 4, 8], dtype=np.int64)


def extract_numpy(grid: TetGrid, sdf: np.ndarray, positions: np.ndarray) -> list[Mesh]:
    """The zero level set of each batch entry (sdf > 0 is outside, sdf == 0 counts outside).

    :param sdf: [B, V]; :param positions: [B, V, 3].
    :returns: B meshes of numpy arrays: ``verts`` [N, 3] (``positions``' dtype), ``faces``
        [F, 3] int64 wound outward, ``tet_index`` [F].
    """
    v = grid.num_verts
    if sdf.ndim != 2 or sdf.shape[1] != v or positions.shape != (sdf.shape[0], v, 3):
        raise MdError(
            f"sdf must be [B, {v}] and positions [B, {v}, 3] for grid {grid.key}, got "
            f"{list(sdf.shape)} and {list(positions.shape)}"
        )
    return [_one(grid, s, p) for s, p in zip(sdf, positions, strict=True)]


def _one(grid: TetGrid, sdf: np.ndarray, positions: np.ndarray) -> Mesh:
    inside = sdf < 0
    corners = inside[grid.tets]  # [T, 4]
    count = corners.sum(1)
    active = np.flatnonzero((count > 0) & (count < 4))
    case = corners[active].astype(np.int64) @ _WEIGHTS
    edge = grid.tet_edges[active[:, None], CASE_TRIANGLES[case]]  # [A, 6] grid edges

    crossing = np.unique(edge)  # sorted, each once: every crossing edge is some corner
    vertex_of_edge = np.empty(grid.num_edges, dtype=np.int64)
    vertex_of_edge[crossing] = np.arange(crossing.size)
    keep = CASE_KEEP[case]  # [A, 2]
    faces = vertex_of_edge[edge].reshape(-1, 2, 3)[keep]
    tet_index = np.repeat(active[:, None], 2, axis=1)[keep]

    a, b = grid.edges[crossing, 0], grid.edges[crossing, 1]
    s_a, s_b = sdf[a][:, None], sdf[b][:, None]
    verts = (positions[a] * s_b - positions[b] * s_a) / (s_b - s_a)
    return Mesh(verts, faces, tet_index)


class NumpyMarchingTets:
    """:func:`extract_numpy` as an extractor object (:class:`mdcore.protocols.Extractor`),
    the torch-free pipeline's."""

    def extract(self, grid: TetGrid, sdf: np.ndarray, positions: np.ndarray) -> list[Mesh]:
        return extract_numpy(grid, sdf, positions)
