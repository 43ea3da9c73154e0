"""From a grid record back to a triangle mesh."""

from __future__ import annotations

import torch

from mdcore import registry
from mdcore.mesh import Mesh
from mdcore.mesh_cleanup import CleanupConfig, postprocess
from mdcore.records import GridRecord


def grid_of(record: GridRecord):
    """The tet grid a record was fitted on."""
    grid = registry.get("grid", record.grid)(resolution=record.resolution)
    record.check_grid(grid)
    return grid


def record_to_mesh(
    record: GridRecord,
    *,
    extractor: str = "marching-tets",
    cleanup: CleanupConfig | None = None,
    device: torch.device | str = "cpu",
) -> Mesh:
    """Extract the record's surface; ``cleanup`` (if given) removes small parts and smooths."""
    grid = grid_of(record)
    sdf = record.sdf.to(device)[None]
    positions = grid.positions(record.deform.to(device)[None], record.deform_scale)
    with torch.no_grad():
        (mesh,) = registry.get("extractor", extractor)().extract(grid, sdf, positions)
    mesh = mesh.detach().to("cpu")
    return postprocess(mesh, cleanup) if cleanup is not None else mesh
