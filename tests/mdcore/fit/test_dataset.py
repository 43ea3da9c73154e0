"""fit_dataset as a hostile user drives it: name collisions, corrupted and stale records,
garbage manifests, full disks, Ctrl-C, killed runs. The fitter is a stand-in (the optimiser
is tested in test_fit.py), so each test takes milliseconds."""

from __future__ import annotations

import errno
import json
import os
import time

import pytest
import torch
import trimesh

from mdcore import atomic, get
from mdcore.fit.config import fit_config
from mdcore.fit.dataset import (
    FitInterrupted,
    FitStopped,
    Shard,
    find_sources,
    fit_dataset,
)
from mdcore.fit.fitter import FitResult
from mdcore.geometry.mesh_io import save_mesh
from mdcore.records.manifest import Manifest, ManifestWarning, sha256_of, source_key
from mdcore.records.record import load_record

CONFIG = fit_config("fast", iters_sdf=2, iters_offsets=2, image_size=32, eval_points=500)


class FakeFitter:
    """A ball for every target; counts the shapes it fits and can fail on a given one."""

    def __init__(self, fail_at: int | None = None, error: BaseException | None = None):
        self.grid = get("grid", "bcc")(resolution=8)
        self.config = CONFIG
        self.device = torch.device("cpu")
        self.fitted = 0
        self.fail_at, self.error = fail_at, error

    def fit(self, targets, on_step=None):
        results = []
        for _ in targets:
            if self.fitted == self.fail_at:
                raise self.error
            self.fitted += 1
            verts = torch.from_numpy(self.grid.verts)
            sdf = torch.where(verts.norm(dim=1) < 0.3, -1.0, 1.0)
            results.append(FitResult(sdf, torch.zeros(self.grid.num_verts, 3), 1e-4, 1e-3))
        return results


def box(path, size=0.3):
    save_mesh(trimesh.creation.box([size, 0.4, 0.35]), path)
    return path


def lines(out) -> list[dict]:
    return [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]


def run(inputs, out, fitter=None, **options):
    notes = []
    summary = fit_dataset(
        find_sources(inputs), out, fitter or FakeFitter(), on_note=notes.append, **options
    )
    return summary, notes


def test_same_named_shapes_of_two_runs_keep_both_records(tmp_path):
    a = box(tmp_path / "A" / "chair.obj", 0.3)
    b = box(tmp_path / "B" / "chair.obj", 0.2)
    out = tmp_path / "ds"
    run([tmp_path / "A"], out)
    summary, notes = run([tmp_path / "B"], out)
    assert summary.done == 1
    assert notes == [f"{b}: chair.safetensors belongs to {a}; writing chair-2.safetensors instead"]
    assert load_record(out / "chair.safetensors").metadata["source"] == str(a)
    assert load_record(out / "chair-2.safetensors").metadata["source"] == str(b)
    ok = {line["source"]: line["record"] for line in lines(out) if line["status"] == "ok"}
    assert ok == {str(a): "chair.safetensors", str(b): "chair-2.safetensors"}
    # the names stay with their sources whatever the order of the inputs
    again, notes = run([tmp_path / "B", tmp_path / "A"], out)
    assert (again.done, again.skipped, notes) == (0, 2, [])


def test_a_corrupted_or_replaced_ok_record_is_fitted_again_saying_why(tmp_path):
    box(tmp_path / "shapes" / "a.obj")
    box(tmp_path / "shapes" / "b.obj", 0.2)
    out = tmp_path / "ds"
    run([tmp_path / "shapes"], out)
    record_a, record_b = out / "a.safetensors", out / "b.safetensors"
    size = record_a.stat().st_size
    record_a.write_bytes(record_a.read_bytes()[: size // 2])  # truncated
    record_b.write_bytes(os.urandom(record_b.stat().st_size))  # same size, other bytes
    summary, notes = run([tmp_path / "shapes"], out)
    assert (summary.done, summary.skipped) == (2, 0)
    assert notes == [
        f"{tmp_path / 'shapes' / 'a.obj'}: fitting again: a.safetensors has {size // 2} bytes, "
        f"the manifest says {size}",
        f"{tmp_path / 'shapes' / 'b.obj'}: fitting again: b.safetensors does not match its "
        "sha256 in the manifest (corrupted or replaced)",
    ]
    assert load_record(record_a).sdf.shape == (126,)
    assert run([tmp_path / "shapes"], out)[0].skipped == 2


def test_a_changed_mesh_is_fitted_again(tmp_path):
    mesh = box(tmp_path / "a.obj")
    out = tmp_path / "ds"
    run([mesh], out)
    box(mesh, 0.25)
    summary, notes = run([mesh], out)
    assert summary.done == 1 and notes == [
        f"{mesh}: fitting again: the mesh changed since it was fitted"
    ]
    assert lines(out)[-1]["source_sha256"] == sha256_of(mesh)


def test_the_same_files_by_absolute_or_relative_path_are_one_source(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for i in range(2):
        box(tmp_path / "shapes" / f"s{i}.obj", 0.2 + 0.05 * i)
    run(["shapes"], "ds")
    summary, notes = run([tmp_path / "shapes"], tmp_path / "ds")
    assert (summary.done, summary.skipped, notes) == (0, 2, [])
    assert all(line["source"] == source_key(line["source"]) for line in lines(tmp_path / "ds"))


def test_garbage_manifest_lines_and_a_cut_last_line_are_survived(tmp_path):
    box(tmp_path / "shapes" / "a.obj")
    box(tmp_path / "shapes" / "b.obj", 0.2)
    out = tmp_path / "ds"
    run([tmp_path / "shapes" / "a.obj"], out)
    with open(out / "manifest.jsonl", "a") as f:
        f.write('1\nnull\n{"source": "x"}\n{"source": "b.obj", "rec')  # cut: no newline
    with pytest.warns(ManifestWarning, match=r"skipped 4 line\(s\)"):
        summary, _ = run([tmp_path / "shapes"], out)
    assert (summary.done, summary.skipped) == (1, 1)
    with pytest.warns(ManifestWarning, match=r"skipped 4 line\(s\)"):
        latest = Manifest(out).latest()
    assert latest[str(tmp_path / "shapes" / "b.obj")]["status"] == "ok"


@pytest.mark.parametrize(
    ("code", "fix"),
    [
        (errno.ENOSPC, "the disk is full; free some space and rerun"),
        (errno.EACCES, "permission denied; make the folder writable or choose another"),
    ],
)
def test_a_write_failing_after_the_first_shape_stops_with_the_records_intact(
    tmp_path, monkeypatch, code, fix
):
    for i in range(3):
        box(tmp_path / "shapes" / f"s{i}.obj", 0.2 + 0.05 * i)
    out = tmp_path / "ds"
    real_replace = os.replace

    def replace_once(src, dst):
        if os.path.exists(out / "s0.safetensors"):  # the disk fills after the first record
            raise OSError(code, os.strerror(code))
        real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "replace", replace_once)
    with pytest.raises(FitStopped) as stopped:
        run([tmp_path / "shapes"], out)
    assert str(stopped.value) == (
        f"cannot write {out / 's1.safetensors'}: {fix}; md fit stopped there, keeping the 1 "
        "record(s) it had fitted (a rerun resumes)"
    )
    assert stopped.value.summary.done == 1
    assert sorted(p.name for p in out.iterdir()) == ["manifest.jsonl", "s0.safetensors"]
    assert [line["record"] for line in lines(out)] == ["s0.safetensors"]
    monkeypatch.setattr(atomic.os, "replace", real_replace)
    summary, notes = run([tmp_path / "shapes"], out)
    assert (summary.done, summary.skipped, notes) == (2, 1, [])


def test_ctrl_c_mid_fit_keeps_the_manifest_consistent(tmp_path):
    for i in range(3):
        box(tmp_path / "shapes" / f"s{i}.obj", 0.2 + 0.05 * i)
    out = tmp_path / "ds"
    with pytest.raises(FitInterrupted) as interrupted:
        run([tmp_path / "shapes"], out, FakeFitter(fail_at=1, error=KeyboardInterrupt()))
    assert isinstance(interrupted.value, KeyboardInterrupt)
    assert interrupted.value.summary.done == 1
    assert [(line["record"], line["status"]) for line in lines(out)] == [("s0.safetensors", "ok")]
    summary, _ = run([tmp_path / "shapes"], out)
    assert (summary.done, summary.skipped) == (2, 1)


def test_temp_files_of_killed_runs_are_cleaned_on_the_next_run(tmp_path):
    box(tmp_path / "a.obj")
    out = tmp_path / "ds"
    out.mkdir()
    stale = out / ".a.safetensors.0123456789abcdef.tmp"
    live = out / ".b.safetensors.fedcba9876543210.tmp"
    stale.write_bytes(b"half a record")
    live.write_bytes(b"a concurrent writer's")
    hour_ago = time.time() - 3601
    os.utime(stale, (hour_ago, hour_ago))
    _, notes = run([tmp_path / "a.obj"], out)
    assert notes == [f"removed 1 temp file(s) that killed runs left in {out}"]
    assert not stale.exists() and live.exists()


def test_shards_agree_on_names_when_they_collide_with_older_records(tmp_path):
    for folder in ("A", "B", "C"):
        box(tmp_path / folder / "chair.obj")
    out = tmp_path / "ds"
    run([tmp_path / "A"], out)
    # two processes of one run (shards 0/2 and 1/2) over B and C share the folder
    sources = find_sources([tmp_path / "B", tmp_path / "C"])
    for i in range(2):
        fit_dataset(sources, out, FakeFitter(), shard=Shard(i, 2))
    ok = {line["source"]: line["record"] for line in lines(out) if line["status"] == "ok"}
    assert len(ok) == len(set(ok.values())) == 3
    assert ok[str(tmp_path / "A" / "chair.obj")] == "chair.safetensors"
    for source, name in ok.items():
        assert load_record(out / name).metadata["source"] == source


def test_a_file_reached_twice_is_one_source(tmp_path):
    mesh = box(tmp_path / "shapes" / "a.obj")
    (tmp_path / "link.obj").symlink_to(mesh)
    sources = find_sources([tmp_path / "shapes", mesh, tmp_path / "link.obj"])
    assert [s.record for s in sources] == ["a.safetensors"]
    assert find_sources([tmp_path / "shapes" / "a.obj"])[0].key == str(mesh.resolve())


def test_hidden_mesh_files_do_not_get_temp_like_record_names(tmp_path):
    box(tmp_path / ".hidden.obj")
    (source,) = find_sources([tmp_path / ".hidden.obj"])
    assert source.record == "hidden.safetensors"
