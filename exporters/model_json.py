"""``model.json``, what an export's .onnx needs beside it: the grid, the noise schedule, the
offsets' scale, the families and provenance, as md export writes them, read strictly
(docs/deploy.md)."""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from mdcore.config import StrictConfig
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.errors import FieldError, MdError
from mdcore.records.manifest import sha256_of

#: the model.json format this runtime reads
FORMAT_VERSION = 1
#: model.json's fields that the runtime computes with; its ``fields_sha256`` covers them
RUNTIME_FIELDS = ("format_version", "grid", "deform_scale", "schedule", "sha256")
#: those of them that md export writes only where they apply (``families``: a model of
#: families), covered where present, so that an unconditional export's digest is as it was
OPTIONAL_RUNTIME_FIELDS = ("families",)


class ModelFileError(MdError):
    """A model file the runtime cannot use, named with the fix."""


@dataclass(frozen=True)
class ExportedGrid(StrictConfig):
    """model.json's ``grid``: the registered grid and its resolution."""

    KIND: ClassVar[str] = "grid"

    name: str
    resolution: int

    @property
    def key(self) -> str:
        return f"{self.name}-{self.resolution}"


@dataclass(frozen=True)
class ExportedDenoiser(StrictConfig):
    """model.json's ``denoiser``: the network's registered name, preset and config."""

    KIND: ClassVar[str] = "denoiser"

    name: str
    preset: str
    config: dict[str, Any]


@dataclass(frozen=True)
class ParityFigure(StrictConfig):
    """One of model.json's ``parity`` figures: onnxruntime against torch at one batch."""

    KIND: ClassVar[str] = "parity figure"

    batch: int
    max_rel_error: float


@dataclass(frozen=True)
class ModelJson(StrictConfig):
    """``model.json`` beside an export's .onnx, as md export writes it (docs/deploy.md):
    what the runtime needs besides the network. ``fields_sha256`` is absent from exports
    written before it was added; they load without that check. ``families`` (label i is
    ``families[i]``, the graph's ``label`` input) is absent from an unconditional export."""

    KIND: ClassVar[str] = "model.json"
    DOCS: ClassVar[str] = "docs/deploy.md"

    format_version: int
    md_version: str
    grid: ExportedGrid
    deform_scale: float
    schedule: NoiseSchedule
    denoiser: ExportedDenoiser
    weights: str
    step: int
    dtype: str
    opset: int
    sha256: str
    parity: tuple[ParityFigure, ...]
    fields_sha256: str | None = None
    families: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.deform_scale) and self.deform_scale > 0):
            raise FieldError("deform_scale", self.deform_scale, "must be a number above 0")
        # a repeated name would leave one of its labels unreachable
        if "" in self.families or len(set(self.families)) != len(self.families):
            raise FieldError("families", list(self.families), "must be distinct, non-empty names")


def fields_sha256(values: Mapping[str, Any]) -> str:
    """sha256 of the :data:`RUNTIME_FIELDS` (and the :data:`OPTIONAL_RUNTIME_FIELDS` it holds)
    of model.json's ``values`` (as JSON gives them) in canonical JSON (sorted keys, no spaces):
    what md export stores as ``fields_sha256``, so that an edited grid, deform scale,
    schedule, sha256 or list of families is noticed."""
    picked = {key: values[key] for key in (*RUNTIME_FIELDS, *_optional_fields(values))}
    text = json.dumps(picked, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def read_model_json(onnx_path: Path) -> ModelJson:
    """model.json beside ``onnx_path``, checked: present, this format, every field of its
    type, ``fields_sha256`` (where written) and the .onnx's sha256 matching.

    :raises ModelFileError: naming the file, the field and the fix."""
    meta_path = onnx_path.with_suffix(".json")
    if not onnx_path.is_file():
        raise ModelFileError(f"{onnx_path}: no such model file")
    if not meta_path.is_file():
        raise ModelFileError(
            f"{onnx_path} has no {meta_path.name} beside it; md export writes both, copy them "
            "together"
        )
    try:
        values = json.loads(meta_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelFileError(f"{meta_path}: not JSON ({exc})") from None
    except OSError as exc:
        raise ModelFileError(f"{meta_path}: cannot read it ({exc.strerror or exc})") from None
    if not isinstance(values, dict) or values.get("format_version") != FORMAT_VERSION:
        found = values.get("format_version") if isinstance(values, dict) else None
        raise ModelFileError(
            f"{meta_path}: format version {found!r}, but this runtime reads version "
            f"{FORMAT_VERSION}; re-export with this md (md export RUN -o {onnx_path.name})"
        )
    try:
        meta = ModelJson.from_dict(values)
    except MdError as exc:  # a key, a type, a value (the schedule's own checks included)
        raise ModelFileError(f"{meta_path}: {exc}; re-export the model with md export") from None
    if meta.fields_sha256 is not None and meta.fields_sha256 != fields_sha256(values):
        *named, last = [*RUNTIME_FIELDS[1:], *_optional_fields(values)]
        raise ModelFileError(
            f"{meta_path}: its {', '.join(named)} or {last} are not what md export "
            "wrote (fields_sha256 does not match them); restore the file, or re-export the model"
        )
    actual = sha256_of(onnx_path)
    if actual != meta.sha256:
        raise ModelFileError(
            f"{onnx_path}: sha256 {actual[:12]}... does not match {meta_path.name} "
            f"({meta.sha256[:12]}...); the model file was changed or belongs to another export"
        )
    return meta


def _optional_fields(values: Mapping[str, Any]) -> list[str]:
    """The :data:`OPTIONAL_RUNTIME_FIELDS` that model.json's ``values`` hold."""
    return [key for key in OPTIONAL_RUNTIME_FIELDS if key in values]
