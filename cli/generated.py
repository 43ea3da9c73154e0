"""Writing generated grid states: a record for ``md extract`` and, when it has a surface, a
mesh file; shared by the verbs that generate from a run (``md complete``, ``md interpolate``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from mdcore.atomic import atomic_write_text
from mdcore.geometry.mesh import Mesh
from mdcore.geometry.mesh_io import save_mesh
from mdcore.records.record import GridRecord, save_record
from mdcore.train.checkpoint import RunConfig


def write_state(
    out: Path,
    stem: str,
    x: torch.Tensor,
    mesh: Mesh,
    fmt: str,
    run: RunConfig,
    metadata: dict[str, Any],
) -> dict[str, Any]:
    """OUT/STEM.safetensors from the grid state ``x`` [V, 4] and OUT/STEM.<fmt> from
    ``mesh`` unless it is empty; returns the log fields ``faces``, ``mesh`` (None when
    empty) and ``record``."""
    record = GridRecord(
        sdf=x[:, 0],
        deform=x[:, 1:],
        grid=run.grid,
        resolution=run.resolution,
        deform_scale=run.deform_scale,
        metadata={"step": run.step, **metadata},
    )
    save_record(out / f"{stem}.safetensors", record)
    mesh_file = None
    if not mesh.is_empty:
        mesh_file = f"{stem}.{fmt}"
        save_mesh(mesh, out / mesh_file)
    return {"faces": mesh.num_faces, "mesh": mesh_file, "record": f"{stem}.safetensors"}


def write_log(path: Path, lines: list[dict[str, Any]]) -> None:
    """One JSON object per line, keys sorted, written atomically."""
    atomic_write_text(path, "".join(json.dumps(line, sort_keys=True) + "\n" for line in lines))
