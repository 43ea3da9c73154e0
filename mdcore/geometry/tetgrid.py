"""The deformable tetrahedral grid: rest positions, topology tables, lattice embedding.

A :class:`TetGrid` holds numpy arrays, so that grids can be built and used without torch (the
ONNX runtime extracts meshes in numpy). Torch code asks for the same tables as tensors on a
device with :meth:`TetGrid.tensors`, built once per grid and device.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

if TYPE_CHECKING:
    import torch

#: tet-local vertex pairs of the six edges, in the order of ``TetGrid.tet_edges``
TET_EDGE_PAIRS: tuple[tuple[int, int], ...] = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))

#: how far (in lattice steps) a vertex moves at offset 1 unless a record says otherwise
DEFAULT_DEFORM_SCALE = 1.0

T = TypeVar("T")


@dataclass(frozen=True, eq=False)
class GridTensors:
    """A grid's tables as torch tensors on one device (see :class:`TetGrid`).

    :ivar flat_index: [V] int64 index of each vertex's site in the flattened R^3 lattice.
    """

    verts: torch.Tensor
    tets: torch.Tensor
    edges: torch.Tensor
    tet_edges: torch.Tensor
    lattice_index: torch.Tensor
    flat_index: torch.Tensor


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
    verts: np.ndarray
    tets: np.ndarray
    edges: np.ndarray
    tet_edges: np.ndarray
    lattice_index: np.ndarray
    spacing: float
    _memo: dict[Hashable, Any] = field(default_factory=dict, init=False, repr=False)

    @property
    def num_verts(self) -> int:
        return int(self.verts.shape[0])

    @property
    def num_tets(self) -> int:
        return int(self.tets.shape[0])

    @property
    def num_edges(self) -> int:
        return int(self.edges.shape[0])

    @property
    def key(self) -> str:
        """``name-R``, as records and checkpoints name the grid they belong to."""
        return f"{self.name}-{self.resolution}"

    def hull_vertices(self) -> np.ndarray:
        """[V] bool: the vertices of the faces that only one tet has, the boundary of the
        tets' union (for the BCC grid: some sites at 0.5 and some one lattice step inside)."""

        def build() -> np.ndarray:
            faces = np.sort(self.tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]], axis=2)
            v = np.int64(self.num_verts)
            keys = ((faces[..., 0] * v + faces[..., 1]) * v + faces[..., 2]).ravel()
            keys.sort()
            repeated = np.zeros(keys.size, dtype=bool)
            repeated[1:] = keys[1:] == keys[:-1]
            repeated[:-1] |= repeated[1:]
            once = keys[~repeated]
            hull = np.zeros(self.num_verts, dtype=bool)
            hull[np.concatenate([once // (v * v), once // v % v, once % v])] = True
            return hull

        return self.memo("hull_vertices", build)

    def flat_index(self) -> np.ndarray:
        """[V] int64 index of each vertex's site in the flattened R^3 lattice."""
        r = self.resolution
        i, j, k = self.lattice_index.T
        return (i * r + j) * r + k

    def __deepcopy__(self, memo: dict) -> TetGrid:
        # immutable and shared: a copied network keeps its grid (and the device tables,
        # some of which, like Warp's, cannot be copied at all)
        return self

    def memo(self, key: Hashable, build: Callable[[], T]) -> T:
        """``build()`` once per key for this grid: where every per-(grid, device) table that
        extractors and networks derive from the grid is kept, so it lives as long as the grid."""
        if key not in self._memo:
            self._memo[key] = build()
        return self._memo[key]

    def tensors(self, device: torch.device | str = "cpu") -> GridTensors:
        """The tables as torch tensors on ``device``, built on first use per device."""
        import torch

        device = torch.device(device)

        def build() -> GridTensors:
            def put(array: np.ndarray) -> torch.Tensor:
                return torch.from_numpy(np.ascontiguousarray(array)).to(device)

            return GridTensors(
                verts=put(self.verts),
                tets=put(self.tets),
                edges=put(self.edges),
                tet_edges=put(self.tet_edges),
                lattice_index=put(self.lattice_index),
                flat_index=put(self.flat_index()),
            )

        return self.memo(("tensors", device), build)

    def positions(self, deform, deform_scale: float = DEFAULT_DEFORM_SCALE):
        """Deformed vertex positions ``verts + deform * deform_scale * spacing``.

        :param deform: [..., V, 3] offsets in [-1, 1], a torch tensor or a numpy array.
        :returns: [..., V, 3] positions of the same kind, dtype and device.
        """
        if isinstance(deform, np.ndarray):
            return self.verts.astype(deform.dtype) + deform * (deform_scale * self.spacing)
        verts = self.tensors(deform.device).verts.to(deform.dtype)
        return verts + deform * (deform_scale * self.spacing)
