"""A dataset folder of fitted grid records as one tensor, and the order training reads it in.

The order is a pure function of the step: the samples form an endless stream of epochs, each a
permutation drawn from ``(seed, epoch)``, and step s takes stream positions
``[s * B, (s + 1) * B)``. A resumed run therefore needs nothing but the step to read exactly
what an uninterrupted run reads, and every process of a data-parallel run computes the same
global batch and keeps its own items ``rank::world``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from mdcore.errors import MdError
from mdcore.geometry.tetgrid import TetGrid
from mdcore.records.manifest import MANIFEST, Manifest
from mdcore.records.record import GridRecord, load_record

#: channels of the learning tensor: sdf, dx, dy, dz
CHANNELS = 4


@dataclass(frozen=True, eq=False)
class GridDataset:
    """The fitted records of one dataset folder.

    :ivar folder: the dataset folder.
    :ivar x: [N, V, 4] float32 (sdf, dx, dy, dz) per record, records sorted by source.
    :ivar names: [N] record file names, in the order of ``x``.
    :ivar grid: grid family of every record (``"bcc"``).
    :ivar resolution: grid resolution R of every record.
    :ivar deform_scale: lattice steps an offset of 1 moves a vertex, shared by every record.
    :ivar families: the family names of a dataset of several folders (:meth:`load_families`),
        empty for one folder.
    :ivar labels: [N] int64 each record's family, an index into ``families``; None without.
    """

    folder: Path
    x: torch.Tensor
    names: tuple[str, ...]
    grid: str
    resolution: int
    deform_scale: float
    families: tuple[str, ...] = ()
    labels: torch.Tensor | None = None

    @property
    def grid_key(self) -> str:
        return f"{self.grid}-{self.resolution}"

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @classmethod
    def load(cls, folder: str | Path) -> GridDataset:
        """Every record whose latest manifest entry is ``ok``, read strictly."""
        folder = Path(folder)
        records = _fitted_records(folder)
        first_name, first = records[0]
        for name, record in records[1:]:
            if record.grid_key != first.grid_key:
                raise MdError(
                    f"records in {folder} mix grids: {first_name} is {first.grid_key} but "
                    f"{name} is {record.grid_key}; train on one grid (refit or move the "
                    f"others to their own folder)"
                )
            if record.deform_scale != first.deform_scale:
                raise MdError(
                    f"records in {folder} mix deform scales: {first_name} has "
                    f"{first.deform_scale} but {name} has {record.deform_scale}; refit them "
                    f"with one fit preset"
                )
        x = torch.stack([torch.cat([r.sdf[:, None], r.deform], dim=1) for _, r in records])
        return cls(
            folder=folder,
            x=x.float().contiguous(),
            names=tuple(name for name, _ in records),
            grid=first.grid,
            resolution=first.resolution,
            deform_scale=first.deform_scale,
        )

    @classmethod
    def load_families(cls, folders: Sequence[str | Path]) -> GridDataset:
        """The records of several dataset folders as one dataset of families, each folder a
        family named by the folder (``grids/chair grids/table``: chair and table); one folder
        is :meth:`load`'s dataset, without families.

        :raises MdError: two folders of one name, or folders of other grids or deform scales.
        """
        folders = [Path(folder) for folder in folders]
        if len(folders) == 1:
            return cls.load(folders[0])
        names = [folder.name for folder in folders]
        twice = sorted({name for name in names if names.count(name) > 1})
        if twice:
            raise MdError(
                f"two dataset folders are named {', '.join(twice)}: a family is named by its "
                "folder, so give each family's records a folder of its own name"
            )
        parts = [cls.load(folder) for folder in folders]
        first = parts[0]
        for part in parts[1:]:
            if (part.grid_key, part.deform_scale) != (first.grid_key, first.deform_scale):
                raise MdError(
                    f"records in {part.folder} are {part.grid_key} with deform_scale "
                    f"{part.deform_scale} but those in {first.folder} are {first.grid_key} with "
                    f"{first.deform_scale}; fit every family on one grid with one fit preset"
                )
        labels = [torch.full((len(part),), i, dtype=torch.int64) for i, part in enumerate(parts)]
        return replace(
            first,
            x=torch.cat([part.x for part in parts]),
            names=tuple(f"{part.folder.name}/{name}" for part in parts for name in part.names),
            families=tuple(names),
            labels=torch.cat(labels),
        )

    def source(self) -> dict[str, object]:
        """Where the records came from, as a run's config.json keeps it: the folder and the
        record count, and for families each one's folder and count."""
        if not self.families:
            return {"folder": str(self.folder), "records": len(self)}
        counts = torch.bincount(self.labels, minlength=len(self.families)).tolist()
        return {
            "folder": str(self.folder.parent),
            "records": len(self),
            "families": {name: n for name, n in zip(self.families, counts, strict=True)},
        }

    def check_grid(self, grid: TetGrid, what: str = "the run") -> None:
        """Raise unless the records were fitted on ``grid``."""
        if self.grid_key != grid.key:
            raise MdError(
                f"records in {self.folder} are {self.grid_key} but {what} is {grid.key}; train "
                f"a new run on this data in another folder, or use data fitted on {grid.key}"
            )
        if self.x.shape[1] != grid.num_verts:
            raise MdError(
                f"records of {self.grid_key} hold {self.x.shape[1]} vertices but the grid "
                f"{grid.key} built here has {grid.num_verts}; refit the records with this md"
            )


def _fitted_records(folder: Path) -> list[tuple[str, GridRecord]]:
    """(record file name, record) of every ok manifest entry, sorted by source."""
    if not folder.is_dir():
        raise MdError(f"{folder}: no such dataset folder; fit meshes into it first (md fit)")
    latest = Manifest(folder).latest()
    fitted = sorted(
        (source, entry["record"])
        for source, entry in latest.items()
        if entry.get("status") == "ok" and entry.get("record")
    )
    if not fitted:
        raise MdError(
            f"{folder} has no fitted records ({MANIFEST} with status ok); run md fit first"
        )
    return [(name, load_record(folder / name)) for _, name in fitted]


@lru_cache(maxsize=8)
def epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    """[n] int64 permutation of the samples for one epoch, from ``(seed, epoch)``."""
    order = np.random.default_rng([seed, epoch]).permutation(n)
    order.setflags(write=False)  # cached and shared
    return order


@dataclass(frozen=True)
class BatchOrder:
    """Which samples each step reads.

    :ivar size: N, samples in the dataset.
    :ivar batch: B, the global batch (all processes together).
    :ivar seed: seeds every epoch's permutation.
    :ivar rank, world: this process keeps global batch items ``rank::world``.
    """

    size: int
    batch: int
    seed: int
    rank: int = 0
    world: int = 1

    def global_indices(self, step: int) -> np.ndarray:
        """[B] int64 sample indices of the global batch of step ``step`` (0-based)."""
        stream = np.arange(step * self.batch, (step + 1) * self.batch)
        epochs, positions = np.divmod(stream, self.size)
        picked = [
            epoch_order(self.size, self.seed, int(e))[p]
            for e, p in zip(epochs, positions, strict=True)
        ]
        return np.array(picked, dtype=np.int64)

    def indices(self, step: int) -> np.ndarray:
        """[B / world] int64 the samples this process reads at step ``step``."""
        return self.global_indices(step)[self.rank :: self.world]

    def position(self, step: int) -> tuple[int, int]:
        """(epoch, samples of that epoch already read) once ``step`` steps are done."""
        epoch, position = divmod(step * self.batch, self.size)
        return int(epoch), int(position)
