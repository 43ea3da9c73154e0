"""Grid records: one fitted shape per ``.safetensors`` file, and back to a mesh."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from mdcore.atomic import atomic_write
from mdcore.errors import MdError

if TYPE_CHECKING:
    from mdcore.geometry.cleanup import CleanupConfig
    from mdcore.geometry.mesh import Mesh

FORMAT_VERSION = 1


class RecordError(MdError):
    """A grid record that cannot be read or does not belong where it is used."""


@dataclass(eq=False)
class GridRecord:
    """One shape's grid state and where it came from.

    :ivar sdf: [V] float; ±1 after fitting (stored as int8 then), else float16.
    :ivar deform: [V, 3] float offsets in [-1, 1] (stored as float16).
    :ivar grid: grid family name (``"bcc"``).
    :ivar resolution: grid resolution R.
    :ivar deform_scale: lattice steps an offset of 1 moves a vertex.
    :ivar metadata: source path and sha256, fit metrics, fit config (JSON-serialisable).
    """

    sdf: torch.Tensor
    deform: torch.Tensor
    grid: str
    resolution: int
    deform_scale: float
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def grid_key(self) -> str:
        return f"{self.grid}-{self.resolution}"

    def check_grid(self, grid) -> None:
        """Raise a clear error unless this record was fitted on ``grid``."""
        if (self.grid, self.resolution) != (grid.name, grid.resolution) or (
            self.sdf.shape[0] != grid.num_verts
        ):
            raise RecordError(
                f"grid record was fitted on {self.grid_key} ({self.sdf.shape[0]} vertices) but "
                f"{grid.key} ({grid.num_verts} vertices) was asked for; pass --grid "
                f"{self.grid} --res {self.resolution} or refit"
            )


def save_record(path: str | Path, record: GridRecord) -> None:
    sdf = record.sdf.detach().cpu()
    binary = bool(torch.all(sdf.abs() == 1))
    tensors = {
        "sdf": sdf.to(torch.int8) if binary else sdf.to(torch.float16),
        "deform": record.deform.detach().cpu().to(torch.float16).contiguous(),
    }
    metadata = {
        "format_version": str(FORMAT_VERSION),
        "grid": record.grid,
        "resolution": str(record.resolution),
        "deform_scale": repr(float(record.deform_scale)),
        "metadata": json.dumps(record.metadata, sort_keys=True),
    }
    atomic_write(path, lambda tmp: save_file(tensors, str(tmp), metadata=metadata))


def load_record(path: str | Path) -> GridRecord:
    path = Path(path)
    if not path.is_file():
        raise RecordError(f"{path}: no such grid record")
    try:
        tensors = load_file(str(path))
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as exc:
        raise RecordError(f"{path}: not a readable grid record ({exc})") from None
    missing = ({"sdf", "deform"} - set(tensors)) | (
        {"format_version", "grid", "resolution"} - set(meta)
    )
    if missing:
        raise RecordError(f"{path}: not a grid record (missing {', '.join(sorted(missing))})")
    if int(meta["format_version"]) > FORMAT_VERSION:
        raise RecordError(
            f"{path}: record format {meta['format_version']} is newer than this md "
            f"(reads up to {FORMAT_VERSION}); upgrade meshdiffusion"
        )
    return GridRecord(
        sdf=tensors["sdf"].float(),
        deform=tensors["deform"].float(),
        grid=meta["grid"],
        resolution=int(meta["resolution"]),
        deform_scale=float(meta.get("deform_scale", "1.0")),
        metadata=json.loads(meta.get("metadata", "{}")),
    )


def grid_of(record: GridRecord):
    """The tet grid a record was fitted on."""
    from mdcore import registry

    grid = registry.get("grid", record.grid)(resolution=record.resolution)
    record.check_grid(grid)
    return grid


def record_to_mesh(
    record: GridRecord,
    *,
    extractor: str = "auto",
    cleanup: CleanupConfig | None = None,
    device: torch.device | str = "cpu",
) -> Mesh:
    """Extract the record's surface; ``cleanup`` (if given) removes small parts and smooths."""
    grid = grid_of(record)
    sdf = record.sdf.to(device)[None]
    positions = grid.positions(record.deform.to(device)[None], record.deform_scale)
    from mdcore import registry
    from mdcore.geometry.cleanup import postprocess

    name = registry.pick("extractor", extractor, torch.device(device))
    with torch.no_grad():
        (mesh,) = registry.get("extractor", name)().extract(grid, sdf, positions)
    mesh = mesh.detach().to("cpu")
    return postprocess(mesh, cleanup) if cleanup is not None else mesh
