"""A dataset's ``manifest.jsonl``: one JSON line per attempt, the latest line per source wins.

The rules every writer of a dataset folder follows (docs/reliability.md):

* a source is identified by its resolved path (:func:`source_key`); its line stores the
  mesh's sha256, and an ``ok`` line the record's size and sha256 (:class:`FileDigest`), so a
  resume skips a shape only while both still match (:meth:`ManifestIndex.why_refit`);
* a record name belongs to the source that first used it and is never given to another
  (:meth:`ManifestIndex.claim`);
* a line is appended with one ``write`` and fsynced, after the record it names was renamed
  into place and fsynced: a manifest line never points at a file that is not whole.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mdcore.atomic import WriteError, fsync_dir, make_dirs, write_error

MANIFEST = "manifest.jsonl"

#: how many bad line numbers a warning lists before "..."
_SHOWN_LINES = 5


class ManifestWarning(UserWarning):
    """Lines of a manifest that are not entries were skipped."""


def sha256_of(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def source_key(path: str | os.PathLike) -> str:
    """The canonical name of a source mesh: its resolved absolute path, so the same file
    named relatively, absolutely or through a symlink is one source."""
    return str(Path(path).resolve())


@dataclass(frozen=True)
class FileDigest:
    size: int
    sha256: str

    @classmethod
    def of_bytes(cls, data: bytes) -> FileDigest:
        return cls(len(data), hashlib.sha256(data).hexdigest())


def is_record_name(name: Any) -> bool:
    """A plain file name inside the dataset folder: never a path out of it."""
    return (
        isinstance(name, str)
        and name not in ("", ".", "..")
        and "\x00" not in name  # no file name holds one: opening it would raise
        and Path(name).name == name
    )


def json_object(text: str) -> dict[str, Any] | None:
    """``text`` parsed as JSON if it is an object, else None: not JSON, another value, or
    nested past Python's stack (for which ``json`` raises RecursionError, not ValueError)."""
    try:
        value = json.loads(text)
    except (ValueError, RecursionError):
        return None
    return value if isinstance(value, dict) else None


def _is_entry(value: Any) -> bool:
    return (
        isinstance(value, dict)
        and isinstance(value.get("source"), str)
        and "\x00" not in value["source"]  # no path holds one: source_key would raise
        and is_record_name(value.get("record"))
        and isinstance(value.get("status"), str)
    )


def ok_entry(source: str, source_sha256: str, record: str, digest: FileDigest, **fields) -> dict:
    """The line of a record just written: what a resume checks before trusting it."""
    return {
        "source": source,
        "source_sha256": source_sha256,
        "record": record,
        "record_size": digest.size,
        "record_sha256": digest.sha256,
        "status": "ok",
        "error": None,
        **fields,
    }


def failed_entry(source: str, source_sha256: str | None, record: str, error: str, **fields):
    """The line of a failed attempt; it keeps the record name reserved for its source."""
    return {
        "source": source,
        "source_sha256": source_sha256,
        "record": record,
        "status": "failed",
        "error": error,
        **fields,
    }


@dataclass
class ManifestIndex:
    """What a run needs from the manifest, read once.

    :ivar by_source: source key -> its latest entry.
    :ivar owners: record name -> key of the source whose entry named it last.
    """

    folder: Path
    by_source: dict[str, dict[str, Any]]
    owners: dict[str, str]

    def claim(self, key: str, proposed: str, taken: set[str]) -> str:
        """The record name for source ``key``: the one it already owns, else ``proposed``
        unless another source owns it or this run ``taken`` it, else ``stem-2``, ``-3``...
        The name returned is added to ``taken``."""
        entry = self.by_source.get(key)
        if entry and self.owners.get(entry["record"]) == key and entry["record"] not in taken:
            name = entry["record"]
        else:
            stem, suffix = os.path.splitext(proposed)
            name, n = proposed, 1
            while name in taken or self.owners.get(name, key) != key:
                n += 1
                name = f"{stem}-{n}{suffix}"
        taken.add(name)
        return name

    def why_refit(self, key: str, source_sha256: str) -> str | None:
        """Why the latest ``ok`` record of ``key`` cannot be trusted, or ``None`` if it can
        (its size and sha256 match its line, the mesh is unchanged, no other source has
        written over it). Call only for sources whose latest entry is ``ok``."""
        entry = self.by_source[key]
        name = entry["record"]
        path = self.folder / name
        if self.owners.get(name) != key:
            return f"its record {name} was taken over by {self.owners[name]}"
        if not isinstance(entry.get("record_sha256"), str) or not isinstance(
            entry.get("record_size"), int
        ):
            return f"the manifest line of {name} has no checksum (written by an older md)"
        if entry.get("source_sha256") != source_sha256:
            return "the mesh changed since it was fitted"
        try:
            size = path.stat().st_size
            if size != entry["record_size"]:
                return f"{name} has {size} bytes, the manifest says {entry['record_size']}"
            if sha256_of(path) != entry["record_sha256"]:
                return f"{name} does not match its sha256 in the manifest (corrupted or replaced)"
        except FileNotFoundError:
            return f"its record {name} is missing"
        except OSError as exc:
            return f"its record {name} cannot be read ({exc.strerror or exc})"
        return None


class Manifest:
    """``manifest.jsonl`` of a dataset folder: one JSON line per attempt, the last one wins.

    Lines are appended with a single ``write`` and flushed to disk, so several processes
    (``--shard``) can share one manifest and an interrupted run keeps every finished line.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.path = self.folder / MANIFEST

    def entries(self) -> Iterator[dict[str, Any]]:
        """Every entry in order. Lines that are not entries (cut by a crash, edited by hand:
        not JSON, not an object, no ``source``/``record``/``status``, a record name that is
        a path) are skipped with one :class:`ManifestWarning` per read."""
        if not self.path.exists():
            return
        bad = []
        with open(self.path, encoding="utf-8", errors="replace") as f:
            for number, line in enumerate(f, 1):
                if not line.strip():
                    continue
                value = json_object(line)
                if _is_entry(value):
                    yield value
                else:
                    bad.append(number)
        if bad:
            shown = ", ".join(map(str, bad[:_SHOWN_LINES]))
            shown += ", ..." if len(bad) > _SHOWN_LINES else ""
            warnings.warn(
                f"{self.path}: skipped {len(bad)} line(s) that are not manifest entries "
                f"(line {shown}); their shapes count as not fitted",
                ManifestWarning,
                stacklevel=2,
            )

    def latest(self) -> dict[str, dict[str, Any]]:
        """The last entry for each ``source`` as written."""
        return {entry["source"]: entry for entry in self.entries()}

    def index(self) -> ManifestIndex:
        """Entries by canonical source and record owners (see :class:`ManifestIndex`)."""
        by_source: dict[str, dict[str, Any]] = {}
        owners: dict[str, str] = {}
        for entry in self.entries():
            key = source_key(entry["source"])  # lines of older md may be relative
            by_source[key] = entry
            owners[entry["record"]] = key
        return ManifestIndex(self.folder, by_source, owners)

    def append(self, entry: dict[str, Any]) -> None:
        """Append one line; a last line cut without its newline is ended first, so it does
        not swallow this one. :raises WriteError: naming the manifest and the fix."""
        line = (json.dumps(entry, sort_keys=True) + "\n").encode()
        make_dirs(self.folder)
        created = not self.path.exists()
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_APPEND, 0o666)
            try:
                size = os.fstat(fd).st_size
                if size and os.pread(fd, 1, size - 1) != b"\n":
                    line = b"\n" + line
                if os.write(fd, line) != len(line):  # a short write: the disk filled up
                    raise WriteError(f"cannot write {self.path}: the disk is full")
                os.fsync(fd)
            finally:
                os.close(fd)
            if created:
                fsync_dir(self.folder)
        except OSError as exc:
            raise write_error(self.path, exc) from None
