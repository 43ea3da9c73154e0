"""One writer per output folder: an exclusive OS lock that dies with its process.

``md train``, ``md sample``, ``md complete`` and ``md interpolate`` hold the lock of the
folder they write for as long as they write it, so a second one started into the same
folder is refused in one line naming the first one's pid, instead of interleaving its files
with the first's. The lock is ``flock`` on :data:`LOCK_NAME` in the folder: the kernel drops
it when its holder exits, however it exits (kill -9 included), so no stale lock outlives a
run; the file itself stays, holding the last holder's pid.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from mdcore.atomic import ensure_folder, write_error
from mdcore.errors import MdError

#: the lock file in a folder being written
LOCK_NAME = ".md-writer.lock"


class FolderBusy(MdError):
    """Another process holds the folder's writer lock."""


def _holder(fd: int) -> str:
    """What the lock file says of its holder ("pid 123, md train"), or that it says nothing."""
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, 200).decode("utf-8", "replace").strip()
    except OSError:
        text = ""
    return text or "a process that gave no pid"


@contextmanager
def hold(folder: str | os.PathLike, what: str) -> Iterator[Path]:
    """Hold ``folder``'s writer lock for the block (the folder is made if missing).

    :param what: who holds it, for the message another writer gets (``md sample``).
    :raises FolderBusy: another process holds it; the message names its pid.
    """
    folder = ensure_folder(folder)
    path = folder / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise write_error(path, exc) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderBusy(
                f"{folder} is being written by another md ({_holder(fd)}); wait for it to "
                "end, or give another folder"
            ) from None
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, f"pid {os.getpid()}, {what}\n".encode())
        yield folder
    finally:
        os.close(fd)  # closing the descriptor releases the lock
