"""Where a fit starts: the SDF of each grid vertex before the first step."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from mdcore.fit.config import FitConfig
from mdcore.fit.targets import Target
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.surface_points import nearest, winding_numbers
from mdcore.geometry.tetgrid import TetGrid

#: with no grid vertex inside a shape, the vertices this near its surface (in lattice steps)
#: start inside
THIN_STEPS = 0.5


def initial_sdf(grid: TetGrid, targets: Sequence[Target], config: FitConfig) -> torch.Tensor:
    """[B, V] starting SDF values in lattice steps, clamped to [-1, 1].

    ``winding``: the sign from the source's generalised winding number at each grid vertex
    and the magnitude from the distance to its surface, so the first extraction already lies
    close to the shape; ``random``: small uniform noise, as the paper.
    """
    if targets[0].sdf is not None:
        return torch.stack([target.sdf for target in targets])
    device = targets[0].points.device
    if config.init == "random":
        generator = torch.Generator(device=device).manual_seed(config.seed)
        return (
            torch.rand(len(targets), grid.num_verts, generator=generator, device=device) - 0.5
        ) * 0.2
    verts = grid.tensors(device).verts
    rows = []
    for target in targets:
        distance = (verts - target.points[nearest(verts, target.points)]).norm(dim=1)
        inside = inside_vertices(grid, target.mesh, distance)
        if not inside.any():
            # a shape thinner than the lattice everywhere holds no vertex: start from the
            # vertices nearest its surface, a sheet that the offsets can then pull onto it
            inside = distance <= max(float(distance.min()), THIN_STEPS * grid.spacing)
        steps = (distance / grid.spacing).clamp(max=1.0)
        rows.append(torch.where(inside, -steps, steps).clamp_min_(-1.0))
    return torch.stack(rows)


def inside_vertices(
    grid: TetGrid, mesh: Mesh, distance: torch.Tensor, samples: int = 16
) -> torch.Tensor:
    """[V] bool: the mesh's generalised winding number exceeds 0.5 at each grid vertex.

    The winding number costs V x F, minutes on the CPU for a 20k-face mesh at R=64, so it
    is evaluated exactly only near the surface. A grid edge whose ends both lie farther than
    half its length (plus a margin for the sampled ``distance``) cannot cross the surface, so
    the far vertices fall into regions of one side each; ``samples`` random vertices of a
    region decide it, and a region whose samples disagree (a hole lets the winding number
    drift) is evaluated whole.

    :param distance: [V] distance of each grid vertex to points sampled on the surface.
    """
    import numpy as np
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    ends = grid.edges
    on_cpu = grid.tensors("cpu")
    longest = float(
        (on_cpu.verts[on_cpu.edges[:, 0]] - on_cpu.verts[on_cpu.edges[:, 1]]).norm(dim=1).max()
    )
    far = (distance > longest / 2 + 2 * grid.spacing).cpu().numpy()
    verts = grid.tensors(distance.device).verts
    joined = ends[far[ends[:, 0]] & far[ends[:, 1]]]
    graph = coo_matrix(
        (np.ones(len(joined), dtype=np.int8), (joined[:, 0], joined[:, 1])),
        shape=(grid.num_verts, grid.num_verts),
    )
    regions, region = connected_components(graph, directed=False)

    # up to `samples` random far vertices per region: rank within region after a shuffle
    shuffled = np.random.default_rng(0).permutation(np.flatnonzero(far))
    by_region = shuffled[np.argsort(region[shuffled], kind="stable")]
    _, first, inverse = np.unique(region[by_region], return_index=True, return_inverse=True)
    picked = by_region[np.arange(len(by_region)) - first[inverse] < samples]
    votes = _winding_inside(verts[torch.as_tensor(picked, device=verts.device)], mesh)
    votes = votes.cpu().numpy()
    yes = np.bincount(region[picked], weights=votes, minlength=regions)
    asked = np.bincount(region[picked], minlength=regions)
    decided = far & ((yes == 0) | (yes == asked))[region]

    inside = torch.as_tensor(decided & (yes > 0)[region])
    exact = torch.as_tensor(np.flatnonzero(~decided))
    inside[exact] = _winding_inside(verts[exact.to(verts.device)], mesh).cpu()
    return inside.to(distance.device)


def _winding_inside(points: torch.Tensor, mesh: Mesh) -> torch.Tensor:
    return winding_numbers(points, mesh.verts, mesh.faces) > 0.5
