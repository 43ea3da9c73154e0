"""A checkpoint folder written as a unit: whole under its final name, or absent.

    RUN/checkpoints/.step-00000020.TOKEN.tmp/   each file written and fsynced, then the
                                                manifest (:mod:`mdcore.train.manifest`)
    RUN/checkpoints/step-00000020/              one rename makes it visible; the parent
                                                folder is fsynced after it

A reader therefore never sees a checkpoint folder that is not whole under a final name, and
after a power cut the name points at the whole folder or at nothing. A write that fails
removes its temp folder and raises :class:`~mdcore.atomic.WriteError`; a writer killed
outright leaves it, and the next ``md train`` into the run removes it
(:func:`mdcore.train.run_folder.clean`). Removing a checkpoint is the same rename the other
way: it leaves its final name at once, then its files go.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

from mdcore.atomic import fsync_dir, fsync_file, make_dirs, temp_name, write_error
from mdcore.train.manifest import MANIFEST, CheckpointManifest, file_digest

#: writes a new file at the path it is given (the commit fsyncs it)
FileWriter = Callable[[Path], None]


def _write_new(path: Path, data: bytes) -> None:
    """``data`` as the new file ``path``, fsynced (the kernel applies the umask to 0o666)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
    finally:
        os.close(fd)


def commit_folder(
    final: Path, run_id: str, step: int, files: Sequence[tuple[str, bytes | FileWriter]]
) -> Path:
    """Write ``files`` (name, bytes or a :data:`FileWriter`) and their manifest into a temp
    folder beside ``final``, then rename it to ``final`` (which must not exist).

    :raises WriteError: a file, the folder or the rename failed (``OSError``), naming the
        path under its final name; the temp folder is gone.
    """
    parent = make_dirs(final.parent)
    tmp = temp_name(final)
    try:
        os.mkdir(tmp)
    except OSError as exc:
        raise write_error(final, exc) from None
    failing = final
    try:
        digests = {}
        for name, content in files:
            failing = final / name
            if isinstance(content, bytes):
                _write_new(tmp / name, content)
            else:
                content(tmp / name)
                fsync_file(tmp / name)
            digests[name] = file_digest(tmp / name)
        failing = final / MANIFEST
        manifest = CheckpointManifest(run_id=run_id, step=step, files=digests)
        _write_new(tmp / MANIFEST, manifest.to_json().encode())
        fsync_dir(tmp)
        failing = final
        os.rename(tmp, final)
        fsync_dir(parent)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):
            raise write_error(failing, exc) from None
        raise
    return final


def remove_folder(folder: Path) -> None:
    """Take ``folder`` from its name in one rename, then delete what it held.

    :raises WriteError: it cannot be renamed (a folder md may not write).
    """
    tmp = temp_name(folder)
    try:
        os.rename(folder, tmp)
    except OSError as exc:
        raise write_error(folder, exc) from None
    shutil.rmtree(tmp, ignore_errors=True)
