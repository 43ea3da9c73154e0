"""Post-processing of extracted meshes: drop floating bits, then (optionally) smooth.

MeshDiffusion's clean-up removes connected components that are small next to the largest
one, then takes a few explicit Laplacian steps (lambda 0.25, 5 iterations), which shrink
every surface. md keeps the component filter and offers Taubin's lambda/mu smoothing, which
does not shrink; docs/generation.md ("Clean-up") has the measurements behind each verb's
default (:data:`RECORD_CLEANUP`, :data:`SAMPLE_CLEANUP`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from mdcore.config import StrictConfig
from mdcore.errors import FieldError
from mdcore.geometry.mesh import Mesh

#: what ``CleanupConfig.smoother`` may name
SMOOTHERS = ("none", "taubin", "laplacian")


@dataclass(frozen=True)
class CleanupConfig(StrictConfig):
    """How :func:`postprocess` cleans a mesh.

    :ivar min_component_fraction: drop a connected component with fewer faces than this
        fraction of the largest component's (0.05: floaters and specks go, a second real
        part of a shape stays; 0 keeps every component).
    :ivar min_component_faces: also drop a component with fewer faces than this (0: off).
    :ivar smoother: ``none``, ``taubin`` (:func:`taubin_smooth`) or ``laplacian``
        (:func:`laplacian_smooth`, the paper's, which shrinks).
    :ivar smooth_iterations: smoothing iterations (0 disables smoothing).
    :ivar smooth_lambda: the step of each (first) umbrella step, in (0, 1].
    :ivar smooth_mu: Taubin's backward step, a little above ``smooth_lambda``.
    """

    min_component_fraction: float = 0.05
    min_component_faces: int = 0
    smoother: str = "none"
    smooth_iterations: int = 5
    smooth_lambda: float = 0.5
    smooth_mu: float = 0.53

    KIND: ClassVar[str] = "clean-up config"

    def __post_init__(self) -> None:
        if self.smoother not in SMOOTHERS:
            raise FieldError("smoother", self.smoother, f"use one of {', '.join(SMOOTHERS)}")


#: the clean-up each smoother name stands for (``md sample --smooth``, ``md extract --smooth``):
#: components alone; Taubin lambda 0.5 / mu 0.53, 5 iterations; the paper's Laplacian lambda
#: 0.25 x 5
CLEANUPS: dict[str, CleanupConfig] = {
    "none": CleanupConfig(),
    "taubin": CleanupConfig(smoother="taubin"),
    "laplacian": CleanupConfig(smoother="laplacian", smooth_lambda=0.25),
}

#: ``md extract``'s: none, the surface as extracted; on fitted records every smoother raised
#: the chamfer to the source and the component filter once dropped a table's leg
#: (docs/generation.md, "Clean-up")
RECORD_CLEANUP: CleanupConfig | None = None

#: ``md sample``'s (and complete's, interpolate's): components only; on the bundled model's
#: samples the filter took the valid share from 66% to 94%, and no smoother moved MMD or
#: 1-NNA out of the others' intervals (docs/generation.md, "Clean-up")
SAMPLE_CLEANUP = CLEANUPS["none"]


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

    No volume correction: the surface shrinks, as in the paper's post-processing (a fitted
    chair's extremes move in by about a fifth of a lattice step at R=24). Vertices no face
    uses stay where they are.

    :param mesh: verts [N, 3], faces [F, 3]; returned with the same topology.
    """
    if iterations <= 0 or lam == 0:
        return mesh

    def smooth(tm) -> None:
        import trimesh

        trimesh.smoothing.filter_laplacian(
            tm,
            lamb=lam,
            iterations=iterations,
            implicit_time_integration=False,
            volume_constraint=False,
        )

    return _smoothed(mesh, smooth)


def taubin_smooth(mesh: Mesh, lam: float = 0.5, mu: float = 0.53, iterations: int = 5) -> Mesh:
    """Taubin's lambda/mu smoothing (1995): each iteration an umbrella step of ``lam``, then
    one of ``-mu`` (mu a little above lam), which takes off the tet grid's staircase without
    shrinking the surface as the Laplacian does. Vertices no face uses stay where they are.

    :param mesh: verts [N, 3], faces [F, 3]; returned with the same topology.
    """
    if iterations <= 0 or lam == 0:
        return mesh

    def smooth(tm) -> None:
        import trimesh

        # trimesh counts the lam and -mu steps apart
        trimesh.smoothing.filter_taubin(tm, lamb=lam, nu=mu, iterations=2 * iterations)

    return _smoothed(mesh, smooth)


def _smoothed(mesh: Mesh, smooth) -> Mesh:
    """``mesh`` with ``smooth`` (in place on a trimesh of the vertices faces use) applied."""
    if mesh.is_empty:
        return mesh
    verts, faces = mesh.arrays()
    used, inverse = np.unique(faces, return_inverse=True)
    import trimesh

    tm = trimesh.Trimesh(vertices=verts[used], faces=inverse.reshape(faces.shape), process=False)
    smooth(tm)
    out = verts.copy()
    out[used] = tm.vertices
    return _like(mesh, out, faces, None)


def postprocess(mesh: Mesh, config: CleanupConfig = CLEANUPS["none"]) -> Mesh:
    """Remove small components, then smooth, as ``config`` says.

    An empty mesh comes back unchanged.
    """
    if mesh.is_empty:
        return mesh
    mesh = remove_small_components(
        mesh,
        min_fraction=config.min_component_fraction,
        min_faces=config.min_component_faces,
    )
    if config.smoother == "taubin":
        return taubin_smooth(
            mesh, config.smooth_lambda, config.smooth_mu, iterations=config.smooth_iterations
        )
    if config.smoother == "laplacian":
        return laplacian_smooth(mesh, config.smooth_lambda, config.smooth_iterations)
    return mesh
