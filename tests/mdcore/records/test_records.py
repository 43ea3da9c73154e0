"""Grid records and the manifest: round trips, strict loading, resumable appends."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors import safe_open

from mdcore import get
from mdcore.records.manifest import Manifest
from mdcore.records.record import GridRecord, RecordError, load_record, save_record


def record(sdf: torch.Tensor, deform: torch.Tensor) -> GridRecord:
    return GridRecord(sdf, deform, "bcc", 8, 1.0, {"source": "a.obj", "chamfer": 1e-4})


def test_binary_sdf_stored_as_int8_and_round_trips(tmp_path):
    sdf = torch.where(torch.rand(100) > 0.5, 1.0, -1.0)
    deform = torch.rand(100, 3) * 2 - 1
    save_record(tmp_path / "r.safetensors", record(sdf, deform))
    with safe_open(str(tmp_path / "r.safetensors"), framework="pt") as f:
        assert f.get_tensor("sdf").dtype == torch.int8
        assert f.get_tensor("deform").dtype == torch.float16
        assert f.metadata()["grid"] == "bcc"
    back = load_record(tmp_path / "r.safetensors")
    assert torch.equal(back.sdf, sdf)
    assert torch.allclose(back.deform, deform, atol=1e-3)  # float16
    assert (back.grid_key, back.deform_scale) == ("bcc-8", 1.0)
    assert back.metadata == {"source": "a.obj", "chamfer": 1e-4}
    assert [p.name for p in tmp_path.iterdir()] == ["r.safetensors"]  # no temp file left


def test_real_valued_sdf_kept_as_float16(tmp_path):
    sdf = torch.linspace(-1, 1, 10)
    save_record(tmp_path / "r.safetensors", record(sdf, torch.zeros(10, 3)))
    assert torch.allclose(load_record(tmp_path / "r.safetensors").sdf, sdf, atol=1e-3)


def test_unreadable_records_give_one_clear_error(tmp_path):
    with pytest.raises(RecordError, match="no such grid record"):
        load_record(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"\x00" * 40)
    with pytest.raises(RecordError, match="not a readable grid record"):
        load_record(tmp_path / "junk.safetensors")


def test_record_of_another_grid_is_refused_with_the_fix():
    grid = get("grid", "bcc")(resolution=8)
    rec = GridRecord(torch.ones(grid.num_verts), torch.zeros(grid.num_verts, 3), "bcc", 8, 1.0)
    rec.check_grid(grid)
    other = get("grid", "bcc")(resolution=16)
    with pytest.raises(RecordError, match=r"fitted on bcc-8 .* but bcc-16 .*--res 8"):
        rec.check_grid(other)


def test_manifest_last_entry_wins_and_cut_lines_are_ignored(tmp_path):
    manifest = Manifest(tmp_path)
    (tmp_path / "a.safetensors").write_bytes(b"x")
    manifest.append({"source": "a.obj", "record": "a.safetensors", "status": "failed"})
    manifest.append({"source": "a.obj", "record": "a.safetensors", "status": "ok"})
    manifest.append({"source": "b.obj", "record": "b.safetensors", "status": "ok"})  # file gone
    with open(manifest.path, "a") as f:
        f.write('{"source": "c.obj", "rec')  # a crash mid-line
    assert manifest.done() == {"a.obj"}
    assert manifest.latest()["a.obj"]["status"] == "ok"
    lines = manifest.path.read_text().splitlines()
    assert json.loads(lines[0])["status"] == "failed"
