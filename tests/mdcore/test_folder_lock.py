"""One writer per folder: a second holder is refused in one line naming the first's pid, and
the lock dies with its process, however it ends."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from mdcore.folder_lock import LOCK_NAME, FolderBusy, hold

HOLD_THEN_WAIT = """
import sys, time
from mdcore.folder_lock import hold
with hold(sys.argv[1], "md sample"):
    print("held", flush=True)
    time.sleep(60)
"""


def holder(folder):
    """A process that holds ``folder``'s lock until it is killed."""
    process = subprocess.Popen(
        [sys.executable, "-c", HOLD_THEN_WAIT, str(folder)], stdout=subprocess.PIPE, text=True
    )
    assert process.stdout.readline().strip() == "held"
    return process


def test_a_second_writer_is_refused_naming_the_first_ones_pid(tmp_path):
    process = holder(tmp_path / "out")
    try:
        with pytest.raises(FolderBusy) as caught, hold(tmp_path / "out", "md train"):
            pass
        assert str(caught.value) == (
            f"{tmp_path / 'out'} is being written by another md (pid {process.pid}, md sample); "
            "wait for it to end, or give another folder"
        )
    finally:
        process.kill()
        process.wait()


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM])
def test_the_lock_dies_with_its_process(tmp_path, how):
    process = holder(tmp_path)
    process.send_signal(how)
    process.wait()
    with hold(tmp_path, "md sample"):  # no stale lock
        text = (tmp_path / LOCK_NAME).read_text()
    assert text == f"pid {os.getpid()}, md sample\n"


def test_a_holder_releases_it_at_the_end_of_its_block(tmp_path):
    with hold(tmp_path / "new" / "folder", "md sample") as folder:
        assert folder.is_dir()
        with pytest.raises(FolderBusy), hold(folder, "md sample"):  # one process, two opens
            pass
    began = time.perf_counter()
    with hold(tmp_path / "new" / "folder", "md interpolate"):
        pass
    assert time.perf_counter() - began < 5
