"""What a fit matches: a whole mesh (:func:`make_target`) or fixed views alone, such as one
depth image (:mod:`mdcore.fit.one_view`): then only the image losses of those views apply."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from mdcore.errors import MdError
from mdcore.fit.config import FitConfig
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.surface_points import boundary_samples
from mdcore.render.cameras import Cameras


@dataclass(eq=False)
class Views:
    """Images a fit matches and their cameras; leading dims [B, K] (shape, view) for a
    batch, [K] for one target.

    :ivar cameras: [B, K].
    :ivar depth: [B, K, L, H, W] view depth, ``BACKGROUND_DEPTH`` where nothing is seen.
    :ivar mask: [B, K, L, H, W] coverage in [0, 1].
    """

    cameras: Cameras
    depth: torch.Tensor
    mask: torch.Tensor


@dataclass(eq=False)
class Target:
    """What one shape is fitted to, on the fitting device.

    :ivar mesh: the normalised source mesh (None for a target of views alone).
    :ivar points: [P, 3] pool of samples on the boundary of its solid
        (:func:`~mdcore.geometry.surface_points.boundary_samples`) for the chamfer and normal
        terms; None: neither term.
    :ivar normals: [P, 3] the unit normals of ``points``' faces (None with ``points``).
    :ivar views: fixed views to match (cameras [K], depth and mask [K, L, H, W]); None: a
        bank of random views rendered from ``mesh``.
    :ivar sdf: [V] starting SDF values; None: from the config's ``init``.
    """

    mesh: Mesh | None
    points: torch.Tensor | None
    normals: torch.Tensor | None = None
    views: Views | None = None
    sdf: torch.Tensor | None = None


def make_target(mesh: Mesh, config: FitConfig, device: torch.device) -> Target:
    """The target of a whole mesh on ``device``: ``config.eval_points`` boundary samples
    and their normals, drawn with ``config.seed``; its views are rendered by the fitter."""
    if mesh.num_faces == 0:
        raise MdError("the mesh has no faces")
    mesh = mesh.to(device)
    generator = torch.Generator(device=device).manual_seed(config.seed)
    # one pool serves the per-step draws and the reported chamfer
    points, normals = boundary_samples(mesh.verts, mesh.faces, config.eval_points, generator)
    return Target(mesh, points, normals)
