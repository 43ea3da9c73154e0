"""Post-processing of extracted meshes: drop floating bits, then Laplacian smoothing.

This is the clean-up MeshDiffusion applies to every sampled mesh: connected components that
are small next to the largest one are removed, then a few explicit Laplacian steps
(lambda 0.25, 5 iterations, no volume correction) take off the staircase of the tet grid.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from mdcore.config import StrictConfig
from mdcore.geometry.mesh import Mesh


@dataclass(frozen=True)
class CleanupConfig(StrictConfig):
    """How :func:`postprocess` cleans a mesh.

    :ivar min_component_fraction: drop a connected component with fewer faces than this
        fraction of the largest component's (0.05: floaters and specks go, a second real
        part of a shape stays; 0 keeps every component).
    :ivar min_component_faces: also drop a component with fewer faces than this (0: off).
    :ivar smooth_iterations: explicit Laplacian steps (0 disables smoothing).
    :ivar smooth_lambda: step size of each Laplacian step, in (0, 1].
    """

    min_component_fraction: float = 0.05
    min_component_faces: int = 0
    smooth_iterations: int = 5
    smooth_lambda: float = 0.25

    KIND: ClassVar[str] = "clean-up config"


DEFAULT_CLEANUP = CleanupConfig()


def _like(mesh: Mesh, verts: np.ndarray, faces: np.ndarray, keep: np.ndarray | None) -> Mesh:
    """A mesh of ``mesh``'s kind (torch: same dtype and device; numpy: same dtype);
    ``keep`` [F] selects the tet_index kept."""
    tet = mesh.tet_index
    if not hasattr(mesh.verts, "detach"):
        tet = tet[keep] if tet is not None and keep is not None else tet
        return Mesh(verts.astype(mesh.verts.dtype), faces, tet)
    import torch

    if tet is not None and keep is not None:
        tet = tet[torch.as_tensor(keep, device=tet.device)]
    return Mesh(
        torch.as_tensor(verts, dtype=mesh.verts.dtype).to(mesh.verts.device),
        torch.as_tensor(faces, dtype=torch.int64).to(mesh.faces.device),
        tet,
    )


def _compact(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop vertices no face uses and renumber the faces."""
    used, inverse = np.unique(faces, return_inverse=True)
    return verts[used], inverse.reshape(faces.shape)


def remove_small_components(mesh: Mesh, *, min_fraction: float = 0.05, min_faces: int = 0) -> Mesh:
    """Drop connected components smaller than ``max(min_fraction * largest, min_faces)`` faces.

    Faces are connected when they share an edge. Unused vertices are dropped; ``tet_index``
    follows the kept faces.

    :param mesh: verts [N, 3], faces [F, 3].
    """
    if mesh.is_empty:
        return mesh
    verts, faces = mesh.arrays()
    import trimesh  # 0.7 s to import: not for the runtime's --help or md's start

    tm = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
    labels = trimesh.graph.connected_component_labels(tm.face_adjacency, node_count=len(faces))
    sizes = np.bincount(labels)
    threshold = max(min_fraction * sizes.max(), min_faces)
    keep = sizes[labels] >= threshold
    verts, faces = _compact(verts, faces[keep])
    return _like(mesh, verts, faces, keep)


def laplacian_smooth(mesh: Mesh, lam: float = 0.25, iterations: int = 5) -> Mesh:
    """Explicit umbrella-Laplacian smoothing, ``v += lam * (mean(neighbours) - v)`` per step.

    No volume correction: the surface shrinks a little, as in the paper's post-processing.
    Vertices no face uses stay where they are.

    :param mesh: verts [N, 3], faces [F, 3]; returned with the same topology.
    """
    if mesh.is_empty or iterations <= 0 or lam == 0:
        return mesh
    verts, faces = mesh.arrays()
    used, inverse = np.unique(faces, return_inverse=True)
    import trimesh

    tm = trimesh.Trimesh(vertices=verts[used], faces=inverse.reshape(faces.shape), process=False)
    trimesh.smoothing.filter_laplacian(
        tm,
        lamb=lam,
        iterations=iterations,
        implicit_time_integration=False,
        volume_constraint=False,
    )
    out = verts.copy()
    out[used] = tm.vertices
    return _like(mesh, out, faces, None)


def postprocess(mesh: Mesh, config: CleanupConfig = DEFAULT_CLEANUP) -> Mesh:
    """Remove small components, then Laplacian-smooth, as ``config`` says.

    An empty mesh comes back unchanged.
    """
    if mesh.is_empty:
        return mesh
    mesh = remove_small_components(
        mesh,
        min_fraction=config.min_component_fraction,
        min_faces=config.min_component_faces,
    )
    return laplacian_smooth(mesh, lam=config.smooth_lambda, iterations=config.smooth_iterations)
