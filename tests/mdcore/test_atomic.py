"""Atomic writes: whole or absent, durable in order, umask modes, temp files cleaned."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
import trimesh

from mdcore import atomic
from mdcore.atomic import (
    TEMP_PATTERN,
    WriteError,
    atomic_write,
    atomic_write_bytes,
    atomic_write_text,
    check_writable,
    clean_stale_temps,
    ensure_folder,
)
from mdcore.geometry.mesh_io import save_mesh
from mdcore.records.record import GridRecord, save_record


def temps(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if TEMP_PATTERN.fullmatch(p.name)]


@pytest.fixture
def umask():
    """Set the process umask for one test, restoring it after."""
    old = os.umask(0o022)
    yield os.umask
    os.umask(old)


@pytest.mark.parametrize(("mask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_new_files_get_the_mode_the_umask_allows(tmp_path, umask, mask, mode):
    umask(mask)
    atomic_write_text(tmp_path / "a.txt", "a")
    save_mesh(trimesh.creation.box(), tmp_path / "box.obj")
    save_record(
        tmp_path / "r.safetensors", GridRecord(torch.ones(126), torch.zeros(126, 3), "bcc", 8, 1.0)
    )
    for name in ("a.txt", "box.obj", "r.safetensors"):
        assert (tmp_path / name).stat().st_mode & 0o777 == mode, name


def test_a_replaced_file_keeps_its_mode(tmp_path, umask):
    umask(0o077)
    path = tmp_path / "shared.txt"
    path.write_text("old")
    path.chmod(0o664)
    atomic_write_text(path, "new")
    assert path.read_text() == "new" and path.stat().st_mode & 0o777 == 0o664


def test_the_temp_file_is_fsynced_before_the_rename_and_the_folder_after(tmp_path, monkeypatch):
    if not Path("/proc/self/fd").is_dir():
        pytest.skip("needs /proc to name file descriptors")
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", str(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "fsync", fsync)
    monkeypatch.setattr(atomic.os, "replace", replace)
    target = tmp_path / "data.bin"
    atomic_write_bytes(target, b"payload")
    kinds = [(kind, Path(name).name) for kind, name in events]
    rename = kinds.index(("replace", "data.bin"))
    assert any(kind == "fsync" and TEMP_PATTERN.fullmatch(name) for kind, name in kinds[:rename])
    assert ("fsync", tmp_path.name) in kinds[rename + 1 :]


def failing(stage: str, monkeypatch):
    """Make one stage of a write fail as a full disk does."""

    def fail(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    if stage == "write":
        return lambda tmp: (tmp.write_bytes(b"half"), fail())
    monkeypatch.setattr(atomic.os, {"fsync": "fsync", "rename": "replace"}[stage], fail)
    return lambda tmp: tmp.write_bytes(b"new content")


@pytest.mark.parametrize("stage", ["write", "fsync", "rename"])
def test_a_failed_write_leaves_the_old_file_and_no_temp(tmp_path, monkeypatch, stage):
    target = tmp_path / "record.safetensors"
    target.write_bytes(b"old content")
    write = failing(stage, monkeypatch)
    with pytest.raises(WriteError) as error:
        atomic_write(target, write)
    assert str(error.value) == f"cannot write {target}: the disk is full; free some space and rerun"
    assert isinstance(error.value, OSError) and error.value.errno == errno.ENOSPC
    assert target.read_bytes() == b"old content"
    assert temps(tmp_path) == []


KILLED_WRITER = """
import os, sys
from mdcore.atomic import atomic_write

def write(tmp):
    tmp.write_bytes(b"half of the new")
    os._exit(9)  # killed: no except clause, no clean-up runs

atomic_write(sys.argv[1], write)
"""


def test_a_killed_write_leaves_no_partial_file_and_the_next_run_cleans_up(tmp_path):
    target = tmp_path / "record.safetensors"
    target.write_bytes(b"old content")
    done = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(target)], timeout=60)
    assert done.returncode == 9
    assert target.read_bytes() == b"old content"
    (left,) = temps(tmp_path)
    assert left.startswith(".record.safetensors.") and left.endswith(".tmp")
    # a young temp file may be a live writer's: kept; an hour-old one is a dead writer's
    assert clean_stale_temps(tmp_path) == 0 and temps(tmp_path) == [left]
    hour_ago = time.time() - 3601
    os.utime(tmp_path / left, (hour_ago, hour_ago))
    (tmp_path / ".notes.tmp").write_text("not ours: no token")
    os.utime(tmp_path / ".notes.tmp", (hour_ago, hour_ago))
    assert clean_stale_temps(tmp_path) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [".notes.tmp", "record.safetensors"]
    assert clean_stale_temps(tmp_path / "missing") == 0


def test_concurrent_writers_of_one_file_never_tear_it(tmp_path):
    target = tmp_path / "preview.png"
    payloads = [bytes([i]) * 300_000 for i in range(4)]
    atomic_write_bytes(target, payloads[0])
    torn, stop = [], threading.Event()

    def writer(data):
        for _ in range(15):
            atomic_write_bytes(target, data)

    def reader():
        while not stop.is_set():
            data = target.read_bytes()
            if data not in payloads:
                torn.append(len(data))

    threads = [threading.Thread(target=writer, args=(p,)) for p in payloads]
    watcher = threading.Thread(target=reader)
    watcher.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    watcher.join()
    assert torn == [] and temps(tmp_path) == []


def test_unwritable_targets_are_one_line_naming_the_path_and_fix(tmp_path):
    (tmp_path / "folder.obj").mkdir()
    with pytest.raises(WriteError, match=r"folder.obj: it is a folder; name a file"):
        check_writable(tmp_path / "folder.obj")
    with pytest.raises(WriteError, match=r"folder.obj: it is a folder; name a file"):
        atomic_write_text(tmp_path / "folder.obj", "x")
    (tmp_path / "file").write_text("")
    with pytest.raises(WriteError, match=r"file is a file, not a folder; choose another folder"):
        ensure_folder(tmp_path / "file")
    with pytest.raises(WriteError, match=r"a parent of it is a file"):
        atomic_write_text(tmp_path / "file" / "sub" / "x.txt", "x")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_refused_before_any_work(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir(mode=0o555)
    with pytest.raises(WriteError, match="permission denied; make the folder writable"):
        ensure_folder(folder)


def test_ensure_folder_creates_missing_parents_and_leaves_no_probe(tmp_path):
    folder = ensure_folder(tmp_path / "a" / "b")
    assert folder.is_dir() and list(folder.iterdir()) == []
