"""The deformable tetrahedral grid: rest positions, topology tables, lattice embedding."""

from __future__ import annotations

from dataclasses import dataclass

import torch

#: tet-local vertex pairs of the six edges, in the order of ``TetGrid.tet_edges``
TET_EDGE_PAIRS: tuple[tuple[int, int], ...] = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))

#: how far (in lattice steps) a vertex moves at offset 1 unless a record says otherwise
DEFAULT_DEFORM_SCALE = 1.0


@dataclass(frozen=True, eq=False)
class TetGrid:
    """A tetrahedral grid embedded in an R^3 cubic lattice.

    :ivar name: grid family (``"bcc"``).
    :ivar resolution: lattice size R per axis.
    :ivar verts: [V, 3] float32 rest positions in [-0.5, 0.5]^3.
    :ivar tets: [T, 4] int64, positively oriented.
    :ivar edges: [E, 2] int64 unique, each row sorted.
    :ivar tet_edges: [T, 6] int64 index into ``edges``, pairs as ``TET_EDGE_PAIRS``.
    :ivar lattice_index: [V, 3] int64 lattice site of each vertex.
    :ivar spacing: lattice step in world units.
    """

    name: str
    resolution: int
    verts: torch.Tensor
    tets: torch.Tensor
    edges: torch.Tensor
    tet_edges: torch.Tensor
    lattice_index: torch.Tensor
    spacing: float

    @property
    def num_verts(self) -> int:
        return int(self.verts.shape[0])

    @property
    def num_tets(self) -> int:
        return int(self.tets.shape[0])

    @property
    def key(self) -> str:
        """``name-R``, as records and checkpoints name the grid they belong to."""
        return f"{self.name}-{self.resolution}"

    def positions(
        self, deform: torch.Tensor, deform_scale: float = DEFAULT_DEFORM_SCALE
    ) -> torch.Tensor:
        """Deformed vertex positions ``verts + deform * deform_scale * spacing``.

        :param deform: [..., V, 3] offsets in [-1, 1].
        :returns: [..., V, 3] positions.
        """
        verts = self.verts.to(device=deform.device, dtype=deform.dtype)
        return verts + deform * (deform_scale * self.spacing)
