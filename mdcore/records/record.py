"""Grid records: one fitted shape per ``.safetensors`` file, and back to a mesh."""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save

from mdcore import components
from mdcore.atomic import atomic_write_bytes
from mdcore.errors import MdError, one_line
from mdcore.records.manifest import FileDigest, json_object

if TYPE_CHECKING:
    from mdcore.geometry.cleanup import CleanupConfig
    from mdcore.geometry.mesh import Mesh
    from mdcore.geometry.tetgrid import TetGrid
    from mdcore.protocols import Extractor

FORMAT_VERSION = 1

#: lattice steps an offset of 1 may move a vertex; far more leaves the grid's box entirely,
#: and an unbounded scale would turn finite offsets into infinite positions
MAX_DEFORM_SCALE = 100.0

_SDF_DTYPES = ("I8", "F16", "F32")
_DEFORM_DTYPES = ("F16", "F32")
_SMALL_INT = re.compile(r"[0-9]{1,9}")
_GRID_NAME = re.compile(r"[a-z0-9][a-z0-9-]{0,63}")  # registry names are kebab-case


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
                f"{grid.key} ({grid.num_verts} vertices) was asked for; use the grid "
                f"{self.grid} at resolution {self.resolution}, or refit"
            )


def save_record(path: str | Path, record: GridRecord) -> FileDigest:
    """Write ``record`` atomically (see :mod:`mdcore.atomic`).

    :returns: size and sha256 of the bytes written, for the manifest line that points here.
    :raises RecordError: the grid state is malformed or does not fit its grid (it would not
        load back).
    :raises WriteError: the file cannot be written.
    """
    sdf = record.sdf.detach().cpu()
    binary = bool(torch.all(sdf.abs() == 1))
    tensors = {
        "sdf": sdf.to(torch.int8) if binary else sdf.to(torch.float16),
        "deform": record.deform.detach().cpu().to(torch.float16).contiguous(),
    }
    # checked as stored: a value beyond float16's range would load back as infinity
    problem = _state_problem(tensors["sdf"].float(), tensors["deform"].float(), record.deform_scale)
    if problem:
        raise RecordError(f"{path}: refusing to write a grid record: {problem}")
    _check_vertex_count(path, record.grid, record.resolution, sdf.shape[0])
    metadata = {
        "format_version": str(FORMAT_VERSION),
        "grid": record.grid,
        "resolution": str(record.resolution),
        "deform_scale": repr(float(record.deform_scale)),
        "metadata": json.dumps(record.metadata, sort_keys=True),
    }
    data = canonical_header(save(tensors, metadata=metadata))
    atomic_write_bytes(path, data)
    return FileDigest.of_bytes(data)


def canonical_header(data: bytes) -> bytes:
    """A safetensors file's bytes with its JSON header's keys sorted: safetensors writes the
    metadata in hash-map order, which changes from run to run, so the same record would not
    be the same bytes (or digest) twice. The header stays padded to 8 bytes, as the format
    requires of the data offset."""
    (length,) = struct.unpack("<Q", data[:8])
    header = json.dumps(json.loads(data[8 : 8 + length]), sort_keys=True, separators=(",", ":"))
    encoded = header.encode() + b" " * (-len(header.encode()) % 8)
    return struct.pack("<Q", len(encoded)) + encoded + data[8 + length :]


def _state_problem(sdf: torch.Tensor, deform: torch.Tensor, deform_scale: float) -> str | None:
    """What is wrong with a grid state, or ``None``: shapes, finiteness, the scale."""
    if sdf.dim() != 1 or sdf.shape[0] == 0:
        return f"sdf has shape {list(sdf.shape)}, expected [V] with V > 0"
    if tuple(deform.shape) != (sdf.shape[0], 3):
        return f"deform has shape {list(deform.shape)}, expected [{sdf.shape[0]}, 3]"
    if not bool(torch.isfinite(sdf).all()):
        return "sdf holds NaN or infinite values"
    if not bool(torch.isfinite(deform).all()):
        return "deform holds NaN or infinite values"
    if not 0 < deform_scale <= MAX_DEFORM_SCALE:  # also false for NaN
        return f"deform_scale is {deform_scale}, expected a number in (0, {MAX_DEFORM_SCALE}]"
    return None


def load_record(path: str | Path) -> GridRecord:
    """Read a record, trusting nothing in the file: every problem is one :class:`RecordError`.

    The header (metadata, tensor names, shapes, dtypes) is checked before any tensor is read,
    and the vertex count against the grid it declares (for grid factories that can count
    without building, ``factory.num_verts(resolution)``), so a corrupt or hostile file never
    makes md allocate more than its own size.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordError(f"{path}: no such grid record")
    try:
        with safe_open(str(path), framework="pt") as f:
            header = _read_metadata(path, f.metadata() or {})
            num_verts = _check_layout(path, f)
            _check_vertex_count(path, header["grid"], header["resolution"], num_verts)
            sdf, deform = f.get_tensor("sdf"), f.get_tensor("deform")
    except (SafetensorError, OSError, ValueError) as exc:
        raise RecordError(f"{path}: not a readable grid record ({one_line(exc)})") from None
    if sdf.dtype == torch.int8 and not bool((sdf.abs() == 1).all()):
        raise RecordError(f"{path}: corrupt grid record: an int8 sdf holds values other than ±1")
    sdf, deform = sdf.float(), deform.float()
    problem = _state_problem(sdf, deform, header["deform_scale"])
    if problem:
        raise RecordError(f"{path}: corrupt grid record: {problem}")
    return GridRecord(sdf=sdf, deform=deform, **header)


def read_record_header(path: str | Path) -> dict[str, Any]:
    """grid, resolution, deform_scale and metadata of a record, without reading its tensors.

    :raises RecordError: the file is not a readable grid record.
    """
    path = Path(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            return _read_metadata(path, f.metadata() or {})
    except (SafetensorError, OSError, ValueError) as exc:
        raise RecordError(f"{path}: not a readable grid record ({one_line(exc)})") from None


def _read_metadata(path: Path, meta: dict[str, str]) -> dict[str, Any]:
    """grid, resolution, deform_scale and metadata of a record's header, each checked."""
    missing = {"format_version", "grid", "resolution"} - set(meta)
    if missing:
        raise RecordError(f"{path}: not a grid record (missing {', '.join(sorted(missing))})")
    version = _small_int(path, meta, "format_version")
    if version > FORMAT_VERSION:
        raise RecordError(
            f"{path}: record format {version} is newer than this md "
            f"(reads up to {FORMAT_VERSION}); upgrade meshdiffusion"
        )
    grid = meta["grid"]
    if not _GRID_NAME.fullmatch(grid):
        raise RecordError(f"{path}: corrupt grid record: grid name {grid[:40]!r} is not a name")
    try:
        deform_scale = float(meta.get("deform_scale", "1.0"))
    except ValueError:
        raise RecordError(
            f"{path}: corrupt grid record: deform_scale {meta['deform_scale'][:40]!r} is not "
            "a number"
        ) from None
    extra = json_object(meta.get("metadata", "{}"))
    if extra is None:
        raise RecordError(f"{path}: corrupt grid record: its metadata is not a JSON object")
    return {
        "grid": grid,
        "resolution": _small_int(path, meta, "resolution"),
        "deform_scale": deform_scale,
        "metadata": extra,
    }


def _small_int(path: Path, meta: dict[str, str], key: str) -> int:
    # a plain digit string: int() would also take "٣", " 8" or "1_0", and 5000 digits
    text = meta[key]
    if not _SMALL_INT.fullmatch(text) or int(text) == 0:
        raise RecordError(
            f"{path}: corrupt grid record: {key} {text[:40]!r} is not a positive integer"
        )
    return int(text)


def _check_layout(path: Path, f) -> int:
    """Tensor names, dtypes and shapes from the header; :returns: the vertex count V."""
    names = set(f.keys())
    if names != {"sdf", "deform"}:
        missing, extra = {"sdf", "deform"} - names, names - {"sdf", "deform"}
        what = f"missing {', '.join(sorted(missing))}" if missing else ""
        what += ("; " if missing and extra else "") + (
            f"unexpected {', '.join(sorted(extra))[:80]}" if extra else ""
        )
        raise RecordError(f"{path}: not a grid record ({what})")
    sdf, deform = f.get_slice("sdf"), f.get_slice("deform")
    for name, part, allowed in (("sdf", sdf, _SDF_DTYPES), ("deform", deform, _DEFORM_DTYPES)):
        if part.get_dtype() not in allowed:
            raise RecordError(
                f"{path}: corrupt grid record: {name} is {part.get_dtype()}, "
                f"expected one of {', '.join(allowed)}"
            )
    sdf_shape, deform_shape = list(sdf.get_shape()), list(deform.get_shape())
    if len(sdf_shape) != 1 or sdf_shape[0] == 0 or deform_shape != [sdf_shape[0], 3]:
        raise RecordError(
            f"{path}: corrupt grid record: sdf {sdf_shape} and deform {deform_shape} "
            "should be [V] and [V, 3]"
        )
    return sdf_shape[0]


def _expected_num_verts(grid: str, resolution: int) -> int | None:
    """The vertex count of grid ``grid`` at ``resolution`` without building it, where the
    factory can tell (an optional ``num_verts(resolution)`` attribute); ``None`` otherwise,
    and for a grid whose plugin is not installed (:func:`grid_of` says so when it is used).
    :raises MdError: the factory refuses the resolution (e.g. beyond its memory bound)."""
    try:
        factory = components.named("grid", grid, where="the grid record")
    except MdError:
        return None
    count = getattr(factory, "num_verts", None)
    return None if count is None else int(count(resolution))


def _check_vertex_count(path: Path | None, grid: str, resolution: int, num_verts: int) -> None:
    where = f"{path}: " if path is not None else ""
    try:
        expected = _expected_num_verts(grid, resolution)
    except MdError as exc:
        raise RecordError(f"{where}grid record declares {grid}-{resolution}: {exc}") from None
    if expected is not None and expected != num_verts:
        raise RecordError(
            f"{where}grid record holds {num_verts} vertices but {grid}-{resolution} has "
            f"{expected}; the file is corrupt, or was written for another grid: refit it"
        )


def grid_of(record: GridRecord, where: str | Path = "the grid record") -> TetGrid:
    """The tet grid a record was fitted on (its vertex count is checked before building).

    :param where: the record's file, for the error when its grid's plugin is missing."""
    _check_vertex_count(None, record.grid, record.resolution, record.sdf.shape[0])
    grid = components.named("grid", record.grid, where=where)(resolution=record.resolution)
    record.check_grid(grid)
    return grid


def record_to_mesh(
    record: GridRecord,
    extractor: Extractor,
    *,
    cleanup: CleanupConfig | None = None,
    device: torch.device | str = "cpu",
) -> Mesh:
    """Extract the record's surface with ``extractor`` on ``device``, closed at the grid's
    hull (:mod:`mdcore.geometry.hull`; records made before md closed them are too);
    ``cleanup`` (if given) removes small parts and smooths."""
    from mdcore.geometry.cleanup import postprocess
    from mdcore.geometry.hull import close_at_hull

    grid = grid_of(record)
    sdf = close_at_hull(grid, record.sdf.to(device)[None])
    positions = grid.positions(record.deform.to(device)[None], record.deform_scale)
    with torch.no_grad():
        (mesh,) = extractor.extract(grid, sdf, positions)
    mesh = mesh.detach().to("cpu")
    return postprocess(mesh, cleanup) if cleanup is not None else mesh
