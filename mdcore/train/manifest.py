"""A checkpoint's ``manifest.json``: the run's id, the step, and the size and sha256 of every
other file of the checkpoint folder. Written last, so a folder whose files all match it is a
whole checkpoint. Torch-free."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Any, ClassVar

from mdcore.config import StrictConfig
from mdcore.errors import FieldError
from mdcore.records.manifest import is_record_name, sha256_of

MANIFEST = "manifest.json"

_SHA256 = re.compile(r"[0-9a-f]{64}")


def _sha256(path: Path) -> str | None:
    try:
        return sha256_of(path)
    except OSError:  # a folder or an unreadable file in its place
        return None


def file_digest(path: Path) -> dict[str, Any]:
    """A manifest entry: ``{"size": bytes, "sha256": hex digest}`` of the file at ``path``."""
    return {"size": path.stat().st_size, "sha256": sha256_of(path)}


@dataclasses.dataclass(frozen=True)
class CheckpointManifest(StrictConfig):
    """``manifest.json``, read back strictly.

    :ivar run_id: the id of the run that wrote the checkpoint.
    :ivar step: the checkpoint's step.
    :ivar files: each other file of the folder by name: ``{"size": int, "sha256": str}``.
    """

    KIND: ClassVar[str] = "checkpoint manifest"

    run_id: str
    step: int
    files: dict[str, Any]

    def __post_init__(self) -> None:
        if self.step < 1:
            raise FieldError("step", self.step, "must be at least 1")
        for name, entry in self.files.items():
            fits = (
                is_record_name(name)
                and isinstance(entry, dict)
                and set(entry) == {"size", "sha256"}
                and type(entry["size"]) is int
                and entry["size"] >= 0
                and isinstance(entry["sha256"], str)
                and _SHA256.fullmatch(entry["sha256"]) is not None
            )
            if not fits:
                raise FieldError(
                    f"files.{name}", entry, 'must be {"size": bytes, "sha256": 64 hex digits}'
                )

    def mismatch(self, folder: Path, *, digests: bool) -> tuple[str, str] | None:
        """The first file of ``folder`` that is not as listed, and how: ``(name, why)``;
        ``None`` when every file is. Sizes are always compared, sha256 with ``digests``
        (every byte read: on resume, not on every load)."""
        for name, entry in self.files.items():
            path = folder / name
            try:
                size = path.stat().st_size
            except OSError:
                return name, f"{name} is missing"
            if size != entry["size"]:
                return name, f"{name} has {size} bytes, its manifest says {entry['size']}"
            if digests and _sha256(path) != entry["sha256"]:
                return name, f"{name} is not the file its manifest lists (another sha256)"
        return None
