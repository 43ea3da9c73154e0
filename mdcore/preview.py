"""Preview sheets of fitted records beside their sources."""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch

from mdcore.image import render_sheet
from mdcore.mesh_io import load_mesh
from mdcore.record_mesh import record_to_mesh
from mdcore.records import load_record


def write_fit_preview(
    records: Sequence[str | os.PathLike],
    path: str | os.PathLike,
    *,
    device: torch.device | str = "cpu",
    views: int = 4,
    size: int = 160,
) -> None:
    """Two rows per record: its source mesh, then the mesh extracted from the record."""
    meshes = []
    for record_path in records:
        record = load_record(record_path)
        meshes.append(load_mesh(record.metadata["source"]))
        meshes.append(record_to_mesh(record, device=device))
    render_sheet(meshes, path, views=views, size=size, device=device)
