"""The four kinds of folder ``md view`` shows, and how each is read into a :class:`Gallery`:
a sample set (``samples.jsonl``), a fit dataset (``manifest.jsonl``: each fit beside its
source), a training run (``config.json``: its loss and its newest sample set) and any folder
of mesh files."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

from md_cli.commands.sample import LOG as SAMPLE_LOG
from md_cli.gallery.entries import Entry, Gallery, Pane
from mdcore.errors import MdError
from mdcore.geometry.mesh_io import READ_FORMATS, load_mesh
from mdcore.records.manifest import MANIFEST, Manifest, json_object
from mdcore.train.logs import read_metrics
from mdcore.train.run_config import CONFIG, read_run_config

#: the log md shapes writes beside its meshes: file, family, index, seed, split, params
SHAPE_LOG = "params.jsonl"
#: a sample's fields in the order the viewer lists them; the rest follow, sorted
SAMPLE_FIELDS = ("seed", "sampler", "steps", "refine", "family", "guidance", "faces", "seconds")
#: a fit's fields, in that order
FIT_FIELDS = ("source", "status", "error", "chamfer", "chamfer_unfitted", "seconds", "record")

#: what an extractor factory is: called once, when the first fit is extracted
ExtractorFactory = Callable[[], Any]


def read(path: Path, extractor: ExtractorFactory) -> Gallery:
    """The gallery of ``path``, by what it holds (in this order): samples.jsonl, a
    manifest.jsonl, a run's config.json, else the mesh files in it at any depth.

    :param extractor: makes the extractor that turns a dataset's records into meshes.
    :raises MdError: ``path`` is no folder, or holds none of those.
    """
    if not path.is_dir():
        what = "is a file" if path.exists() else "does not exist"
        raise MdError(
            f"{path} {what}: give a folder md wrote (a sample set, a dataset, a run) or any "
            "folder of meshes"
        )
    if (path / SAMPLE_LOG).is_file():
        return sample_set(path)
    if (path / MANIFEST).is_file():
        return dataset(path, extractor)
    if (path / CONFIG).is_file():
        return run(path)
    return mesh_folder(path)


def _scalar(value: Any) -> Any:
    """A value the viewer can list: JSON scalars as they are, anything else (and a NaN or
    infinity, which JSON has not) as text."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, str | int | float | bool):
        return value
    return json.dumps(value, sort_keys=True)


def _fields(line: dict[str, Any], first: tuple[str, ...], hidden: set[str]) -> dict[str, Any]:
    """``line``'s keys ``first`` in that order, then the others sorted; nulls left out."""
    rest = sorted(key for key in line if key not in first and key not in hidden)
    keys = [key for key in first if key in line] + rest
    return {key: _scalar(line[key]) for key in keys if line[key] is not None}


def _log_lines(path: Path) -> list[dict[str, Any]]:
    """The JSON-object lines of a log (lines cut by a kill skipped)."""
    text = path.read_text(encoding="utf-8", errors="replace")
    return [line for line in map(json_object, text.splitlines()) if line is not None]


def _same(lines: list[dict[str, Any]], key: str) -> Any:
    """The value of ``key`` that every line shares, else None (and for no lines)."""
    values = {json.dumps(line.get(key)) for line in lines}
    return lines[0].get(key) if len(values) == 1 else None


def sample_set(path: Path) -> Gallery:
    """The samples md sample wrote into ``path``, by index."""
    lines = [line for line in _log_lines(path / SAMPLE_LOG) if isinstance(line.get("index"), int)]
    lines.sort(key=lambda line: line["index"])
    entries = [_sample_entry(path, line) for line in lines]
    sampler, steps = _same(lines, "sampler"), _same(lines, "steps")
    how = f" · {sampler}, {steps} steps" if sampler and steps else ""
    return Gallery(
        "samples", f"samples: {path.name}", f"{len(entries)} samples in {path}{how}", entries
    )


def _sample_entry(folder: Path, line: dict[str, Any]) -> Entry:
    mesh = line.get("mesh")
    if isinstance(mesh, str) and Path(mesh).name == mesh:
        pane = Pane("sample", partial(load_mesh, folder / mesh, normalize=False))
    else:
        pane = Pane("sample", None, "empty: no surface")
    family = f" · {line['family']}" if line.get("family") else ""
    return Entry(
        f"sample {line['index']}",
        [pane],
        _fields(line, SAMPLE_FIELDS, {"index"}),
        caption=f"seed {line.get('seed')}{family}",
    )


def dataset(path: Path, extractor: ExtractorFactory) -> Gallery:
    """The shapes md fit wrote into ``path``: each source mesh beside its fit."""
    lines = list(Manifest(path).latest().values())
    entries = [_fit_entry(path, line, extractor) for line in lines]
    ok = sum(line["status"] == "ok" for line in lines)
    about = f"{len(lines)} shapes fitted into {path}: {ok} ok, {len(lines) - ok} failed"
    return Gallery("dataset", f"dataset: {path.name}", about, entries)


def _fit_entry(folder: Path, line: dict[str, Any], extractor: ExtractorFactory) -> Entry:
    # load_mesh normalises as md fit did, so source and fit share one frame
    source = Pane("source", partial(load_mesh, _source_path(folder, line["source"])))
    ok = line["status"] == "ok"
    if ok:
        fit = Pane("fit", partial(_fit_mesh, folder / line["record"], extractor))
    else:
        fit = Pane("fit", None, "the fit failed")
    chamfer = line.get("chamfer")
    caption = f"chamfer {chamfer:.2e}" if ok and isinstance(chamfer, float) else line["status"]
    return Entry(
        Path(line["record"]).stem,
        [source, fit],
        _fields(line, FIT_FIELDS, {"source_sha256", "record_sha256", "record_size"}),
        caption=caption,
        scored=ok,
    )


def _source_path(folder: Path, source: str) -> Path:
    """A manifest's source: its path as written (md fit writes it absolute), else, for a
    relative one that does not exist from here, beside the dataset."""
    path = Path(source)
    if not path.is_absolute() and not path.exists() and (folder / path).exists():
        return folder / path
    return path


def _fit_mesh(record: Path, extractor: ExtractorFactory):
    """The surface of a fitted record, as md fit's preview extracts it (no clean-up)."""
    from mdcore.records.record import load_record, record_to_mesh

    return record_to_mesh(load_record(record), extractor())


def run(path: Path) -> Gallery:
    """A training run: its loss curve and the newest sample set inside its folder."""
    config = read_run_config(path)
    rows = read_metrics(path)
    loss = {"step": [r.step for r in rows], "loss": [r.loss for r in rows]} if rows else None
    trained = f"{rows[-1].step} steps" if rows else "no metrics.csv"
    families = f" · families {', '.join(config.families)}" if config.families else ""
    about = (
        f"{config.denoiser} ({config.preset}) on {config.grid}-{config.resolution}, "
        f"{trained}{families}"
    )
    logs = sorted(path.glob(f"*/{SAMPLE_LOG}"), key=lambda log: log.stat().st_mtime)
    if logs:
        entries = sample_set(logs[-1].parent).entries
        note = f"samples: {logs[-1].parent}, the newest sample set in the run folder"
    else:
        entries = []
        note = (
            f"This run has no samples yet: md sample {path} --n 16 -o {path / 'samples'} "
            f"makes some, and md view {path} then shows them here."
        )
    return Gallery("run", f"run: {path.name}", about, entries, loss, note)


def mesh_folder(path: Path) -> Gallery:
    """Every mesh file under ``path`` (hidden folders skipped), with what md shapes's
    params.jsonl says of it.

    :raises MdError: there is none."""
    files = sorted(
        p
        for p in path.rglob("*")
        if p.suffix.lower() in READ_FORMATS
        and p.is_file()
        and not any(part.startswith(".") for part in p.relative_to(path).parts)
    )
    if not files:
        raise MdError(
            f"{path} holds no {SAMPLE_LOG}, {MANIFEST}, {CONFIG} or mesh file "
            f"({' '.join(READ_FORMATS)}); give a sample set, a dataset, a run or a folder "
            "of meshes"
        )
    logs: dict[Path, dict[str, dict]] = {}
    entries = []
    for file in files:
        if file.parent not in logs:
            logs[file.parent] = _shape_lines(file.parent / SHAPE_LOG)
        line = logs[file.parent].get(file.name, {})
        name = file.relative_to(path).as_posix()
        fields = {"file": name, **_fields(line, ("family", "index", "seed", "split"), {"file"})}
        pane = Pane("mesh", partial(load_mesh, file, normalize=False))
        entries.append(Entry(name, [pane], fields, caption=str(line.get("family", ""))))
    return Gallery("meshes", f"meshes: {path.name}", f"{len(files)} meshes in {path}", entries)


def _shape_lines(log: Path) -> dict[str, dict[str, Any]]:
    """md shapes's lines in ``log`` by file name (none if there is no log)."""
    if not log.is_file():
        return {}
    return {line["file"]: line for line in _log_lines(log) if isinstance(line.get("file"), str)}
