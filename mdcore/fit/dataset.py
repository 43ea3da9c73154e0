"""``md fit`` as a library call: find meshes, shard, skip finished ones, fit in batches,
write one record per shape and a manifest line per attempt."""

from __future__ import annotations

import os
import re
import statistics
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import torch

from mdcore.errors import MdError
from mdcore.fit.fitter import Fitter, make_target
from mdcore.geometry.mesh_io import READ_FORMATS, load_mesh
from mdcore.records.manifest import Manifest, sha256_of
from mdcore.records.record import GridRecord, load_record, record_to_mesh, save_record
from mdcore.render.sheets import render_sheet


@dataclass(frozen=True)
class Shard:
    """Take every ``count``-th shape starting at ``index`` (``--shard index/count``)."""

    index: int = 0
    count: int = 1

    @classmethod
    def parse(cls, text: str) -> Shard:
        match = re.fullmatch(r"(\d+)/(\d+)", text.strip())
        if not match or not 0 <= int(match[1]) < int(match[2]):
            raise MdError(f"--shard {text!r}: expected i/n with 0 <= i < n, e.g. 0/4")
        return cls(int(match[1]), int(match[2]))

    def select(self, items: Sequence) -> list:
        return list(items[self.index :: self.count])


@dataclass(frozen=True)
class Source:
    path: Path
    record: str  # record file name, unique within the dataset


def find_sources(inputs: Iterable[str | Path]) -> list[Source]:
    """Mesh files named directly or found recursively in folders, sorted, with record names.

    A record is named after the mesh's path relative to the folder it was found in, so the
    ShapeNet layout ``synset/id/models/model_normalized.obj`` gives ``synset--id--...``.
    """
    found: list[tuple[Path, str]] = []
    for item in inputs:
        root = Path(item)
        if root.is_dir():
            for path in sorted(p for p in root.rglob("*") if p.suffix.lower() in READ_FORMATS):
                found.append((path, "--".join(path.relative_to(root).with_suffix("").parts)))
        elif root.exists():
            found.append((root, root.stem))
        else:
            raise MdError(f"{root}: no such file or folder")
    if not found:
        raise MdError(
            f"no mesh files ({', '.join(READ_FORMATS)}) found in "
            + ", ".join(str(i) for i in inputs)
        )
    sources, taken = [], set()
    for path, stem in found:
        stem = re.sub(r"[^A-Za-z0-9._-]+", "_", stem)
        name, n = stem, 1
        while name in taken:
            n += 1
            name = f"{stem}-{n}"
        taken.add(name)
        sources.append(Source(path, f"{name}.safetensors"))
    return sources


@dataclass
class FitSummary:
    done: int = 0
    skipped: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    chamfers: list[float] = field(default_factory=list)
    seconds: float = 0.0
    fitted_records: list[Path] = field(default_factory=list)

    @property
    def median_chamfer(self) -> float:
        return statistics.median(self.chamfers) if self.chamfers else float("nan")


def fit_dataset(
    sources: Sequence[Source],
    out: str | Path,
    fitter: Fitter,
    *,
    batch: int = 1,
    on_shape: Callable[[FitSummary], None] | None = None,
    on_progress: Callable[[float], None] | None = None,
) -> FitSummary:
    """Fit every source not already done in ``out``.

    :param on_shape: called with the running summary after each shape ends (ok or failed).
    :param on_progress: called with a fraction of a shape as optimisation steps finish; the
        fractions add up to one per shape.
    """

    def advance(amount: float) -> None:
        if on_progress is not None:
            on_progress(amount)

    out = Path(out)
    manifest = Manifest(out)
    done = manifest.done()
    summary = FitSummary()
    todo = []
    for source in sources:
        if str(source.path) in done:
            summary.skipped += 1
        else:
            todo.append(source)
    grid, config = fitter.grid, fitter.config
    for start in range(0, len(todo), batch):
        chunk = todo[start : start + batch]
        began = time.perf_counter()
        ready, targets = [], []
        for source in chunk:
            try:
                targets.append(make_target(load_mesh(source.path), config, fitter.device))
                ready.append(source)
            except MdError as exc:
                _record_failure(manifest, summary, source, str(exc), time.perf_counter() - began)
                advance(1.0)
                if on_shape:
                    on_shape(summary)
        if not ready:
            continue
        step_share = len(ready) / max(1, config.iters_sdf + config.iters_offsets)
        try:
            results = fitter.fit(targets, on_step=partial(advance, step_share))
        except (MdError, RuntimeError) as exc:
            for source in ready:
                _record_failure(manifest, summary, source, f"fit failed: {exc}", 0.0)
            continue
        seconds = (time.perf_counter() - began) / len(ready)
        for source, result in zip(ready, results, strict=True):
            if not torch.isfinite(torch.tensor(result.chamfer)):
                _record_failure(
                    manifest, summary, source, "the fitted grid has no surface", seconds
                )
                continue
            record = GridRecord(
                sdf=result.sdf,
                deform=result.deform,
                grid=grid.name,
                resolution=grid.resolution,
                deform_scale=config.deform_scale,
                metadata={
                    "source": str(source.path),
                    "source_sha256": sha256_of(source.path),
                    "chamfer": result.chamfer,
                    "chamfer_unfitted": result.chamfer_unfitted,
                    "seconds": seconds,
                    "fit_config": config.as_dict(),
                },
            )
            save_record(out / source.record, record)
            manifest.append(
                {
                    "source": str(source.path),
                    "record": source.record,
                    "status": "ok",
                    "error": None,
                    "chamfer": result.chamfer,
                    "chamfer_unfitted": result.chamfer_unfitted,
                    "seconds": round(seconds, 3),
                }
            )
            summary.done += 1
            summary.chamfers.append(result.chamfer)
            summary.seconds += seconds
            summary.fitted_records.append(out / source.record)
            if on_shape:
                on_shape(summary)
    return summary


def _record_failure(manifest, summary, source, error: str, seconds: float) -> None:
    manifest.append(
        {
            "source": str(source.path),
            "record": source.record,
            "status": "failed",
            "error": error,
            "chamfer": None,
            "chamfer_unfitted": None,
            "seconds": round(seconds, 3),
        }
    )
    summary.failed.append((str(source.path), error))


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
