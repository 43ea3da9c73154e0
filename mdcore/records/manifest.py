"""A dataset's ``manifest.jsonl``: one JSON line per attempt, the latest line per record wins."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

MANIFEST = "manifest.jsonl"


def sha256_of(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class Manifest:
    """``manifest.jsonl`` of a dataset folder: one JSON line per attempt, the last one wins.

    Lines are appended with a single ``write`` and flushed to disk, so several processes
    (``--shard``) can share one manifest and an interrupted run keeps every finished line.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.path = self.folder / MANIFEST

    def entries(self) -> Iterator[dict[str, Any]]:
        if not self.path.exists():
            return
        with open(self.path) as f:
            for line in f:
                line = line.strip()
                if not line:
                    continue
                try:
                    yield json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut by a crash; its shape is simply redone

    def latest(self) -> dict[str, dict[str, Any]]:
        """The last entry for each ``source``."""
        return {entry["source"]: entry for entry in self.entries() if "source" in entry}

    def done(self) -> set[str]:
        """Sources whose last entry is ``ok`` and whose record file still exists."""
        return {
            source
            for source, entry in self.latest().items()
            if entry.get("status") == "ok" and (self.folder / entry["record"]).is_file()
        }

    def append(self, entry: dict[str, Any]) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        line = (json.dumps(entry, sort_keys=True) + "\n").encode()
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            os.write(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)
