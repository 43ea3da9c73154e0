"""``md fit`` as a library call: find meshes, name their records, skip the shapes already
done, fit in batches, write one record per shape and a manifest line per attempt.

The dataset folder's rules (stable record names, checksummed resume, atomic durable writes,
temp-file clean-up) live in :mod:`mdcore.records.manifest` and :mod:`mdcore.atomic`; this
module applies them. docs/reliability.md says what they promise.
"""

from __future__ import annotations

import os
import re
import statistics
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import cached_property, partial
from pathlib import Path

import torch

from mdcore.atomic import WriteError, clean_stale_temps, ensure_folder
from mdcore.errors import FieldError, MdError, MeshError
from mdcore.fit.fitter import Fitter
from mdcore.fit.targets import Target, make_target
from mdcore.geometry.mesh_io import READ_FORMATS, load_mesh
from mdcore.records.manifest import (
    Manifest,
    ManifestIndex,
    failed_entry,
    ok_entry,
    sha256_of,
    source_key,
)
from mdcore.records.record import (
    GridRecord,
    RecordError,
    load_record,
    read_record_header,
    record_to_mesh,
    save_record,
)
from mdcore.render.sheets import render_sheet


@dataclass(frozen=True)
class Shard:
    """Take every ``count``-th shape starting at ``index`` (``md fit --shard index/count``)."""

    index: int = 0
    count: int = 1

    @classmethod
    def parse(cls, shard: str) -> Shard:
        """The shard ``i/n`` names.

        :raises FieldError: of ``shard``, not of that form or ``i`` not below ``n``.
        """
        match = re.fullmatch(r"(\d+)/(\d+)", shard.strip())
        if not match or not 0 <= int(match[1]) < int(match[2]):
            raise FieldError("shard", shard, "expected i/n with 0 <= i < n, e.g. 0/4")
        return cls(int(match[1]), int(match[2]))

    def select(self, items: Sequence) -> list:
        return list(items[self.index :: self.count])


@dataclass(frozen=True)
class Source:
    path: Path  # as the user named it, for messages
    record: str  # proposed record file name; fit_dataset keeps it unique in the dataset

    @cached_property
    def key(self) -> str:
        """The canonical identity of the mesh (see :func:`source_key`)."""
        return source_key(self.path)


def find_sources(inputs: Iterable[str | Path]) -> list[Source]:
    """Mesh files named directly or found recursively in folders, sorted, with record names.

    A record is named after the mesh's path relative to the folder it was found in, so the
    ShapeNet layout ``synset/id/models/model_normalized.obj`` gives ``synset--id--...``. A file
    reached twice (a folder and a file in it, a symlink) is one source.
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
    sources, taken, seen = [], set(), set()
    for path, stem in found:
        if source_key(path) in seen:
            continue
        seen.add(source_key(path))
        # no leading dot: names of the form .NAME.TOKEN.tmp are temp files (mdcore.atomic)
        stem = re.sub(r"[^A-Za-z0-9._-]+", "_", stem).lstrip(".") or "shape"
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


class FitStopped(MdError):
    """A write failed (disk full, folder made read-only) and the run stopped; every record
    of ``summary`` and its manifest line are whole."""

    def __init__(self, message: str, summary: FitSummary) -> None:
        super().__init__(message)
        self.summary = summary


class FitInterrupted(KeyboardInterrupt):
    """Ctrl-C between two whole writes; ``summary`` says what this run finished."""

    def __init__(self, summary: FitSummary) -> None:
        super().__init__()
        self.summary = summary


def fit_dataset(
    sources: Sequence[Source],
    out: str | Path,
    fitter: Fitter,
    *,
    batch: int = 1,
    shard: Shard | None = None,
    on_shape: Callable[[FitSummary], None] | None = None,
    on_progress: Callable[[float], None] | None = None,
    on_note: Callable[[str], None] | None = None,
) -> FitSummary:
    """Fit every source of ``shard`` (default: all) not already done in ``out``.

    Record names are settled over all ``sources`` before the shard is taken, so processes
    sharing ``out`` agree on them. A shape counts as done while its manifest line is ``ok``
    and its record and mesh still match their sha256.

    :param on_shape: called with the running summary after each shape ends (ok or failed).
    :param on_progress: called with a fraction of a shape as optimisation steps finish; the
        fractions add up to one per shape.
    :param on_note: called with one line for each thing the user should know: a shape
        fitted again and why, a record name given elsewhere, temp files removed.
    :raises FitStopped: a record or manifest line could not be written.
    :raises FitInterrupted: on Ctrl-C.
    """
    out = ensure_folder(out)
    note = on_note or (lambda text: None)
    if removed := clean_stale_temps(out):
        note(f"removed {removed} temp file(s) that killed runs left in {out}")
    manifest = Manifest(out)
    index = manifest.index()
    check_same_grid(out, fitter, index)
    mine = (shard or Shard()).select(_name_records(sources, index, note))
    summary = FitSummary()
    run = _Run(out, fitter, manifest, summary, on_shape, on_progress)
    try:
        todo = _todo(mine, index, summary, note)
        for start in range(0, len(todo), batch):
            run.fit_batch(todo[start : start + batch])
    except KeyboardInterrupt:
        raise FitInterrupted(summary) from None
    except WriteError as exc:
        raise FitStopped(
            f"{exc}; md fit stopped there, keeping the {summary.done} record(s) it had "
            "fitted (a rerun resumes)",
            summary,
        ) from None
    return summary


def check_same_grid(out: Path, fitter: Fitter, index: ManifestIndex | None = None) -> None:
    """:raises MdError: ``out`` already holds records of another grid or deform scale (md
    train refuses a folder that mixes them; better said before any fitting).
    :param index: ``out``'s manifest index, read when not given."""
    grid, scale = fitter.grid, fitter.config.deform_scale
    if index is None:
        index = Manifest(out).index()
    for entry in index.by_source.values():
        if entry["status"] != "ok":
            continue
        try:
            header = read_record_header(out / entry["record"])
        except RecordError:
            continue  # refitted when its turn comes
        key = f"{header['grid']}-{header['resolution']}"
        if key != grid.key:
            raise MdError(
                f"{out} holds {key} records ({entry['record']}), this fit is on {grid.key}; "
                "refit with the grid those records have, or write to another folder"
            )
        if header["deform_scale"] != scale:
            raise MdError(
                f"{out} holds records of deform scale {header['deform_scale']}, this fit's is "
                f"{scale}; refit with the deform scale those records have, or write to "
                "another folder"
            )
        return


def _name_records(
    sources: Sequence[Source], index: ManifestIndex, note: Callable[[str], None]
) -> list[Source]:
    """Each source with the record name it owns in the dataset (never another's)."""
    taken: set[str] = set()
    named = []
    for source in sources:
        name = index.claim(source.key, source.record, taken)
        before = index.by_source.get(source.key, {}).get("record")
        if name != source.record and name != before:
            owner = index.owners.get(source.record, "another source of this run")
            note(f"{source.path}: {source.record} belongs to {owner}; writing {name} instead")
        named.append(Source(source.path, name))
    return named


def _todo(
    sources: Sequence[Source],
    index: ManifestIndex,
    summary: FitSummary,
    note: Callable[[str], None],
) -> list[Source]:
    """The sources to fit; those whose ``ok`` record still checks out are counted skipped."""
    todo = []
    for source in sources:
        entry = index.by_source.get(source.key)
        if entry is None or entry["status"] != "ok":
            todo.append(source)
            continue
        try:
            reason = index.why_refit(source.key, sha256_of(source.path))
        except OSError:
            reason = "the mesh cannot be read"
        if reason is None:
            summary.skipped += 1
        else:
            note(f"{source.path}: fitting again: {reason}")
            todo.append(source)
    return todo


def _load_source(source: Source, fitter: Fitter) -> tuple[Target, str]:
    """The fitting target and the sha256 of the file it was read from."""
    target = make_target(load_mesh(source.path), fitter.config, fitter.device)
    try:
        return target, sha256_of(source.path)
    except OSError as exc:  # the file went away or lost permissions after it was read
        raise MeshError(f"{source.path}: cannot read ({exc.strerror or exc})") from None


@dataclass
class _Run:
    """One fit_dataset call's state, so each batch is one small method."""

    out: Path
    fitter: Fitter
    manifest: Manifest
    summary: FitSummary
    on_shape: Callable[[FitSummary], None] | None
    on_progress: Callable[[float], None] | None

    def advance(self, amount: float) -> None:
        if self.on_progress is not None:
            self.on_progress(amount)

    def shape_ended(self) -> None:
        if self.on_shape is not None:
            self.on_shape(self.summary)

    def fit_batch(self, chunk: Sequence[Source]) -> None:
        config = self.fitter.config
        began = time.perf_counter()
        ready, targets, digests = [], [], []
        for source in chunk:
            try:
                target, digest = _load_source(source, self.fitter)
            except MdError as exc:
                self.fail(source, None, str(exc), time.perf_counter() - began)
                self.advance(1.0)
                continue
            ready.append(source)
            targets.append(target)
            digests.append(digest)
        if not ready:
            return
        step_share = len(ready) / max(1, config.iters)
        try:
            results = self.fitter.fit(targets, on_step=partial(self.advance, step_share))
        except (MdError, RuntimeError) as exc:
            for source, digest in zip(ready, digests, strict=True):
                self.fail(source, digest, f"fit failed: {exc}", 0.0)
            return
        seconds = (time.perf_counter() - began) / len(ready)
        for source, digest, result in zip(ready, digests, results, strict=True):
            if not torch.isfinite(torch.tensor(result.chamfer)):
                self.fail(source, digest, "the fitted grid has no surface", seconds)
            else:
                self.save(source, digest, result, seconds)

    def save(self, source: Source, source_sha256: str, result, seconds: float) -> None:
        """The record first (renamed into place, fsynced), then the line that points at it."""
        grid, config = self.fitter.grid, self.fitter.config
        record = GridRecord(
            sdf=result.sdf,
            deform=result.deform,
            grid=grid.name,
            resolution=grid.resolution,
            deform_scale=config.deform_scale,
            metadata={
                "source": source.key,
                "source_sha256": source_sha256,
                "chamfer": result.chamfer,
                "chamfer_unfitted": result.chamfer_unfitted,
                "seconds": seconds,
                "fit_config": config.to_dict(),
            },
        )
        written = save_record(self.out / source.record, record)
        self.manifest.append(
            ok_entry(
                source.key,
                source_sha256,
                source.record,
                written,
                chamfer=result.chamfer,
                chamfer_unfitted=result.chamfer_unfitted,
                seconds=round(seconds, 3),
            )
        )
        self.summary.done += 1
        self.summary.chamfers.append(result.chamfer)
        self.summary.seconds += seconds
        self.summary.fitted_records.append(self.out / source.record)
        self.shape_ended()

    def fail(self, source: Source, source_sha256: str | None, error: str, seconds: float):
        self.manifest.append(
            failed_entry(
                source.key,
                source_sha256,
                source.record,
                error,
                chamfer=None,
                chamfer_unfitted=None,
                seconds=round(seconds, 3),
            )
        )
        self.summary.failed.append((str(source.path), error))
        self.shape_ended()


def write_fit_preview(
    records: Sequence[str | os.PathLike],
    path: str | os.PathLike,
    fitter: Fitter,
    *,
    views: int = 4,
    size: int = 160,
) -> None:
    """Two rows per record: its source mesh, then the mesh extracted from the record, with
    ``fitter``'s extractor and renderer on its device."""
    meshes = []
    for record_path in records:
        record = load_record(record_path)
        meshes.append(load_mesh(record.metadata["source"]))
        meshes.append(record_to_mesh(record, fitter.extractor, device=fitter.device))
    render_sheet(meshes, path, fitter.renderer, views=views, size=size)
