"""One writer per output folder: md sample, md complete and md interpolate into a folder another
md is writing are refused in one line naming its pid, and write nothing there."""

from __future__ import annotations

import os

import pytest
import trimesh
from click.testing import CliRunner

from md_cli.main import build_cli
from mdcore.folder_lock import LOCK_NAME, hold

VERBS = {
    "sample": ["--n", "1", "--steps", "2"],
    "interpolate": ["--frames", "2", "--steps", "2"],
    "complete": ["--mesh", "{mesh}", "--n", "1", "--steps", "2", "--fit-preset", "fast"],
}


@pytest.mark.parametrize("verb", VERBS)
def test_a_second_writer_is_refused_in_one_line(verb, tiny_unet_run, tmp_path):
    mesh = tmp_path / "box.obj"
    trimesh.creation.box((0.5, 0.6, 0.4)).export(mesh)
    out = tmp_path / "out"
    args = [verb, str(tiny_unet_run), "-o", str(out), "--device", "cpu"]
    args += [word.format(mesh=mesh) for word in VERBS[verb]]
    with hold(out, "md train"):
        result = CliRunner().invoke(build_cli(), args)
    assert (result.exit_code, result.output) == (
        1,
        f"Error: {out} is being written by another md (pid {os.getpid()}, md train); wait "
        "for it to end, or give another folder\n",
    )
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]
    # once the first writer is done, the verb writes there
    assert CliRunner().invoke(build_cli(), args).exit_code == 0
