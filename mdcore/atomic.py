"""Atomic, durable file writes: a reader (or a resumed run) sees the old file or the new,
never half, and a file that was renamed into place survives a power cut.

Every md writer goes through :func:`atomic_write`. The rules (docs/reliability.md):

* the data goes to a temp file ``.NAME.TOKEN.tmp`` beside ``NAME`` (TOKEN: 16 random hex
  digits, so concurrent writers of one file never share a temp file), is fsynced, renamed
  onto ``NAME``, and then the folder is fsynced, so the new name is durable too;
* a new file gets the mode the umask allows (``0o666 & ~umask``), a replaced file keeps its
  mode: datasets are shareable the way the user set up the folder;
* a write that fails removes its temp file; one killed outright leaves it, and
  :func:`clean_stale_temps` removes it on a later run into that folder;
* an ``OSError`` becomes :class:`WriteError`: one line naming the path and the fix.
"""

from __future__ import annotations

import errno
import os
import re
import secrets
import stat
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mdcore.errors import MdError

#: a temp file older than this (by mtime) belongs to a killed run: no live writer is that slow
STALE_AFTER_S = 3600.0

#: ``.NAME.TOKEN.tmp``; TOKEN is 16 hex digits (ours) or 8 of ``mkstemp``'s (md before 0.2)
TEMP_PATTERN = re.compile(r"\..+\.([0-9a-f]{16}|[a-z0-9_]{8})\.tmp")

# a temp name must stay under NAME_MAX (255) with the dot, token and suffix added
_MAX_STEM = 200

_FIXES = {
    errno.ENOSPC: "the disk is full; free some space and rerun",
    errno.EDQUOT: "the disk quota is used up; free some space and rerun",
    errno.EACCES: "permission denied; make the folder writable or choose another",
    errno.EPERM: "permission denied; make the folder writable or choose another",
    errno.EROFS: "the file system is read-only; choose another folder",
    errno.EISDIR: "it is a folder; name a file",
    errno.ENOTDIR: "a parent of it is a file, not a folder; choose another path",
    errno.ENAMETOOLONG: "the name is too long; choose a shorter path",
}


class WriteError(MdError, OSError):
    """A file md could not write. Also an ``OSError``, so callers that tolerate unwritable
    caches (``except OSError``) keep doing so."""


def write_error(path: str | os.PathLike, exc: OSError) -> WriteError:
    """One line for ``exc`` that names ``path`` and, where the cause is known, the fix."""
    if isinstance(exc, WriteError):
        return exc
    fix = _FIXES.get(exc.errno, exc.strerror or str(exc))
    error = WriteError(f"cannot write {path}: {fix}")
    error.errno = exc.errno
    return error


def make_dirs(folder: str | os.PathLike) -> Path:
    """Create ``folder`` and missing parents, fsyncing each new folder's parent so the new
    folders survive a crash as the files written into them do."""
    folder = Path(folder)
    missing = [p for p in (folder, *folder.parents) if not p.exists()][::-1]
    for path in missing:
        try:
            path.mkdir(exist_ok=True)
        except FileExistsError:  # a file, not a folder, of that name
            raise WriteError(f"{path} is a file, not a folder; choose another folder") from None
        except OSError as exc:
            raise write_error(path, exc) from None
        fsync_dir(path.parent)
    if not folder.is_dir():
        raise WriteError(f"{folder} is a file, not a folder; choose another folder")
    return folder


def ensure_folder(folder: str | os.PathLike) -> Path:
    """``folder``, created if missing and proven writable, before any expensive work."""
    folder = make_dirs(folder)
    probe = _create_temp(folder / "write-probe")
    probe.unlink()
    return folder


def check_writable(path: str | os.PathLike) -> None:
    """Raise :class:`WriteError` now where :func:`atomic_write` of ``path`` would fail for
    its name or folder (checked before the work that produces the data)."""
    path = Path(path)
    if path.is_dir():
        raise WriteError(f"cannot write {path}: it is a folder; name a file")
    ensure_folder(path.parent)


def fsync_dir(folder: str | os.PathLike) -> None:
    """Make the folder's entries (a rename, a new file) durable."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as exc:  # some file systems cannot sync a folder; the rename still holds
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP):
            raise
    finally:
        os.close(fd)


def temp_name(path: Path) -> Path:
    """``.NAME.TOKEN.tmp`` beside ``path``: a name :data:`TEMP_PATTERN` matches."""
    return path.parent / f".{path.name[:_MAX_STEM]}.{secrets.token_hex(8)}.tmp"


def _create_temp(path: Path) -> Path:
    """A new, empty temp file beside ``path``; the OS applies the umask to mode 0o666."""
    tmp = temp_name(path)
    try:
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    except OSError as exc:
        raise write_error(path, exc) from None
    return tmp


def fsync_file(path: Path) -> None:
    """Make a file's contents durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a temp file beside ``path``, then rename it onto ``path``.

    Missing parent folders are created; the temp file is removed if ``write`` fails; an
    ``OSError`` is raised as :class:`WriteError`. See the module docstring for the rules.
    """
    path = Path(path)
    make_dirs(path.parent)
    tmp = _create_temp(path)
    try:
        mode = stat.S_IMODE((path if path.is_file() else tmp).stat().st_mode)
        write(tmp)
        os.chmod(tmp, mode)  # also for writers that recreate the file instead of opening it
        fsync_file(tmp)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise write_error(path, exc) from None
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_bytes(data))


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def atomic_write_npy(path: str | os.PathLike, array: Any) -> Path:
    """A numpy array as a ``.npy`` file (no pickles)."""
    import numpy as np

    def write(tmp: Path) -> None:
        with tmp.open("wb") as file:
            np.save(file, array, allow_pickle=False)

    return atomic_write(path, write)


def clean_stale_temps(folder: str | os.PathLike, older_than_s: float = STALE_AFTER_S) -> int:
    """Remove the temp files (``.NAME.TOKEN.tmp``) that killed writers left in ``folder``.

    Only files not modified for ``older_than_s`` seconds go: a live writer keeps touching
    its temp file, and a pid would not say whether a writer on another machine sharing the
    folder is alive. :returns: how many files were removed.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    cutoff = time.time() - older_than_s
    removed = 0
    for entry in os.scandir(folder):
        if not TEMP_PATTERN.fullmatch(entry.name):
            continue
        try:
            if entry.is_file(follow_symlinks=False) and entry.stat().st_mtime < cutoff:
                os.unlink(entry.path)
                removed += 1
        except OSError:  # removed by another cleaner meanwhile, or not ours to remove
            continue
    return removed
