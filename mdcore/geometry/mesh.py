"""The triangle mesh every stage hands on: torch tensors, outward winding (the module itself
imports no torch, so that ``import mdcore`` stays torch-free)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch


@dataclass(eq=False)
class Mesh:
    """One triangle mesh.

    The arrays are torch tensors, or numpy arrays in the torch-free runtime; clean-up and
    mesh I/O take either.

    :ivar verts: [N, 3] float vertex positions.
    :ivar faces: [F, 3] int64 vertex indices, counter-clockwise seen from outside.
    :ivar tet_index: [F] int64 source tet of each face (extracted meshes), else ``None``.
    """

    verts: torch.Tensor
    faces: torch.Tensor
    tet_index: torch.Tensor | None = None

    @property
    def num_verts(self) -> int:
        return int(self.verts.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def is_empty(self) -> bool:
        return self.num_faces == 0

    def detach(self) -> Mesh:
        tet = None if self.tet_index is None else self.tet_index.detach()
        return Mesh(self.verts.detach(), self.faces.detach(), tet)

    def to(self, device: torch.device | str) -> Mesh:
        tet = None if self.tet_index is None else self.tet_index.to(device)
        return Mesh(self.verts.to(device), self.faces.to(device), tet)

    def as_torch(self) -> Mesh:
        """This mesh with torch tensors: itself if it holds them, else its numpy arrays as
        tensors on the CPU (same dtypes)."""
        if hasattr(self.verts, "detach"):
            return self
        import torch

        tet = None if self.tet_index is None else torch.from_numpy(self.tet_index)
        return Mesh(torch.from_numpy(self.verts), torch.from_numpy(self.faces), tet)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(verts [N, 3] float64, faces [F, 3] int64)`` as numpy, from torch or numpy."""
        return (
            np.asarray(_host(self.verts), dtype=np.float64),
            np.asarray(_host(self.faces), dtype=np.int64),
        )

    def to_trimesh(self):
        """A ``trimesh.Trimesh`` copy (float64 on the CPU), without merging or repair."""
        import trimesh

        verts, faces = self.arrays()
        return trimesh.Trimesh(vertices=verts, faces=faces, process=False)

    @classmethod
    def from_trimesh(cls, mesh, dtype: torch.dtype | None = None) -> Mesh:
        """A mesh of torch tensors (``dtype`` default float32) from a ``trimesh.Trimesh``."""
        import torch

        dtype = dtype if dtype is not None else torch.float32
        return cls(
            torch.as_tensor(np.asarray(mesh.vertices), dtype=dtype),
            torch.as_tensor(np.asarray(mesh.faces), dtype=torch.int64),
        )


def _host(array):
    """A numpy view of a numpy array or of a torch tensor (detached, on the CPU)."""
    return array.detach().cpu().numpy() if hasattr(array, "detach") else array
