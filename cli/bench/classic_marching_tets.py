"""Marching tetrahedra as the original MeshDiffusion / nvdiffrec DMTet code does it, the
baseline ``md bench extract`` times the registered extractors against.

Every call finds the tets that straddle the surface, gathers their six edges, sorts them and
numbers the crossing ones with ``torch.unique(..., return_inverse=True)``, one shape at a time.
"""

from __future__ import annotations

import torch

from mdcore.geometry.marching_tets_tables import CASE_COUNT, CASE_TRIANGLES
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.tetgrid import TET_EDGE_PAIRS, TetGrid


class ClassicMarchingTets:
    """The per-call ``torch.unique`` algorithm, one shape at a time (a baseline only)."""

    def __init__(self, device: torch.device) -> None:
        self.pairs = torch.tensor(TET_EDGE_PAIRS, device=device)
        self.triangles = torch.from_numpy(CASE_TRIANGLES.copy()).to(device)
        self.count = torch.from_numpy(CASE_COUNT.copy()).to(device)
        self.weights = torch.tensor([1, 2, 4, 8], device=device)

    def extract(self, grid: TetGrid, sdf: torch.Tensor, positions: torch.Tensor) -> list[Mesh]:
        """One mesh per batch entry of sdf [B, V], positions [B, V, 3]."""
        tets = grid.tensors(sdf.device).tets
        return [self._one(tets, s, p) for s, p in zip(sdf, positions, strict=True)]

    def _one(self, tets: torch.Tensor, sdf: torch.Tensor, positions: torch.Tensor):
        inside = sdf < 0
        occupancy = inside[tets]  # [T, 4]
        occupied = occupancy.sum(-1)
        valid = (occupied > 0) & (occupied < 4)
        edges = tets[valid][:, self.pairs].reshape(-1, 2)
        edges = edges.sort(dim=1).values
        unique, inverse = torch.unique(edges, dim=0, return_inverse=True)
        crossing = inside[unique].sum(-1) == 1
        number = torch.full((unique.shape[0],), -1, dtype=torch.int64, device=sdf.device)
        number[crossing] = torch.arange(int(crossing.sum()), device=sdf.device)
        tet_vertex = number[inverse].reshape(-1, 6)

        ends = unique[crossing]
        s = sdf[ends]
        p = positions[ends]
        verts = (p[:, 0] * s[:, 1:] - p[:, 1] * s[:, :1]) / (s[:, 1:] - s[:, :1])

        case = (occupancy[valid] * self.weights).sum(-1)
        count = self.count[case]
        one, two = count == 1, count == 2
        faces = torch.cat(
            [
                tet_vertex[one].gather(1, self.triangles[case[one], :3]),
                tet_vertex[two].gather(1, self.triangles[case[two]]).reshape(-1, 3),
            ]
        )
        return Mesh(verts, faces)
