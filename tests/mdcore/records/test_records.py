"""Grid records: round trips, and strict loading: every malformed file is one RecordError."""

from __future__ import annotations

import json
import tracemalloc

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save

from md_plugins.grids import bcc
from mdcore import get
from mdcore.records.manifest import FileDigest, sha256_of
from mdcore.records.record import (
    GridRecord,
    RecordError,
    grid_of,
    load_record,
    record_to_mesh,
    save_record,
)

V8 = 126  # vertices of bcc-8


def record(sdf: torch.Tensor, deform: torch.Tensor, **changes) -> GridRecord:
    fields = {"grid": "bcc", "resolution": 8, "deform_scale": 1.0}
    fields.update(changes)
    return GridRecord(sdf, deform, metadata={"source": "a.obj", "chamfer": 1e-4}, **fields)


def ball() -> GridRecord:
    verts = torch.from_numpy(get("grid", "bcc")(resolution=8).verts)
    return record(torch.where(verts.norm(dim=1) < 0.3, -1.0, 1.0), torch.zeros(V8, 3))


def write_raw(path, tensors: dict, **metadata) -> None:
    """A file written around the checks of save_record, as a buggy or hostile writer would."""
    meta = {"format_version": "1", "grid": "bcc", "resolution": "8", "deform_scale": "1.0"}
    meta.update(metadata)
    path.write_bytes(save(tensors, metadata={k: v for k, v in meta.items() if v is not None}))


def good_tensors() -> dict:
    return {"sdf": torch.ones(V8, dtype=torch.int8), "deform": torch.zeros(V8, 3).half()}


def test_the_same_record_is_the_same_bytes_every_time(tmp_path):
    # safetensors writes its header's metadata in hash-map order, new for each call
    paths = [tmp_path / f"r{i}.safetensors" for i in range(6)]
    digests = {save_record(path, ball()) for path in paths}
    assert len(digests) == 1
    assert len({path.read_bytes() for path in paths}) == 1
    loaded = load_record(paths[0])
    assert loaded.metadata == {"source": "a.obj", "chamfer": 1e-4}
    assert torch.equal(loaded.sdf, ball().sdf)


def test_binary_sdf_stored_as_int8_and_round_trips(tmp_path):
    sdf = torch.where(torch.rand(V8) > 0.5, 1.0, -1.0)
    deform = torch.rand(V8, 3) * 2 - 1
    written = save_record(tmp_path / "r.safetensors", record(sdf, deform))
    assert written == FileDigest(
        (tmp_path / "r.safetensors").stat().st_size, sha256_of(tmp_path / "r.safetensors")
    )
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


def test_the_largest_deform_scale_is_accepted(tmp_path):
    from mdcore.records.record import MAX_DEFORM_SCALE

    rec = record(torch.ones(V8), torch.zeros(V8, 3), deform_scale=MAX_DEFORM_SCALE)
    save_record(tmp_path / "r.safetensors", rec)
    assert load_record(tmp_path / "r.safetensors").deform_scale == MAX_DEFORM_SCALE == 100.0
    with pytest.raises(RecordError, match="deform_scale is 100.5"):
        save_record(tmp_path / "r.safetensors", record(rec.sdf, rec.deform, deform_scale=100.5))


def test_real_valued_sdf_kept_as_float16(tmp_path):
    sdf = torch.linspace(-1, 1, V8)
    save_record(tmp_path / "r.safetensors", record(sdf, torch.zeros(V8, 3)))
    assert torch.allclose(load_record(tmp_path / "r.safetensors").sdf, sdf, atol=1e-3)


def test_unreadable_records_give_one_clear_error(tmp_path):
    with pytest.raises(RecordError, match="no such grid record"):
        load_record(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"\x00" * 40)
    # the reader's own reason comes along, on the same line
    with pytest.raises(
        RecordError, match=r"not a readable grid record \(SafetensorError: .*header"
    ):
        load_record(tmp_path / "junk.safetensors")


def test_record_of_another_grid_is_refused_with_the_fix():
    grid = get("grid", "bcc")(resolution=8)
    rec = GridRecord(torch.ones(grid.num_verts), torch.zeros(grid.num_verts, 3), "bcc", 8, 1.0)
    rec.check_grid(grid)
    other = get("grid", "bcc")(resolution=16)
    with pytest.raises(
        RecordError, match=r"fitted on bcc-8 .* but bcc-16 .*grid bcc at resolution 8"
    ):
        rec.check_grid(other)


NAN = float("nan")


@pytest.mark.parametrize(
    ("tensors", "metadata", "problem"),
    [
        ({"deform": torch.zeros(V8, 3)}, {}, "missing sdf"),
        ({**good_tensors(), "extra": torch.zeros(1)}, {}, "unexpected extra"),
        ({**good_tensors(), "deform": torch.zeros(V8, 2)}, {}, r"\[126, 2\] should be"),
        ({**good_tensors(), "deform": torch.zeros(V8 - 1, 3)}, {}, r"\[125, 3\] should be"),
        ({**good_tensors(), "sdf": torch.ones(V8, 1)}, {}, r"sdf \[126, 1\]"),
        ({"sdf": torch.ones(100), "deform": torch.zeros(100, 3)}, {}, "100 vertices but bcc-8"),
        ({**good_tensors(), "sdf": torch.ones(V8, dtype=torch.int32)}, {}, "sdf is I32"),
        ({**good_tensors(), "deform": torch.zeros(V8, 3).double()}, {}, "deform is F64"),
        ({**good_tensors(), "sdf": torch.full((V8,), 3, dtype=torch.int8)}, {}, "other than ±1"),
        ({**good_tensors(), "sdf": torch.full((V8,), NAN)}, {}, "sdf holds NaN"),
        ({**good_tensors(), "deform": torch.full((V8, 3), NAN)}, {}, "deform holds NaN"),
        ({**good_tensors(), "deform": torch.full((V8, 3), torch.inf)}, {}, "deform holds NaN"),
        (good_tensors(), {"deform_scale": "nan"}, "deform_scale is nan"),
        (good_tensors(), {"deform_scale": "inf"}, "deform_scale is inf"),
        (good_tensors(), {"deform_scale": "-1"}, "deform_scale is -1"),
        (good_tensors(), {"deform_scale": "big"}, "deform_scale 'big' is not a number"),
        (good_tensors(), {"resolution": "abc"}, "resolution 'abc' is not a positive integer"),
        (good_tensors(), {"resolution": "٨"}, "not a positive integer"),  # int() takes it
        (good_tensors(), {"resolution": "9" * 5000}, "not a positive integer"),
        (good_tensors(), {"resolution": "0"}, "not a positive integer"),
        (good_tensors(), {"resolution": "9"}, "bcc resolution must be an even integer"),
        (good_tensors(), {"resolution": None}, "missing resolution"),
        (good_tensors(), {"format_version": "x"}, "format_version 'x'"),
        (good_tensors(), {"format_version": "7"}, "newer than this md"),
        (good_tensors(), {"grid": "../etc"}, "is not a name"),
        (good_tensors(), {"metadata": "{bad json"}, "metadata is not a JSON object"),
        (good_tensors(), {"metadata": "[1, 2]"}, "metadata is not a JSON object"),
        (good_tensors(), {"metadata": "[" * 100_000}, "metadata is not a JSON object"),
    ],
)
def test_each_malformed_record_is_one_record_error(tmp_path, tensors, metadata, problem):
    path = tmp_path / "r.safetensors"
    write_raw(path, tensors, **metadata)
    with pytest.raises(RecordError, match=problem) as error:
        load_record(path)
    assert str(error.value).startswith(f"{path}: ")
    assert "\n" not in str(error.value)


def test_a_huge_declared_resolution_is_refused_without_building_or_allocating(
    tmp_path, monkeypatch
):
    def no_build(r):
        raise AssertionError(f"the grid of R={r} was built")

    monkeypatch.setattr(bcc, "_load_or_build", no_build)
    monkeypatch.setattr(bcc, "_memo", {})
    path = tmp_path / "huge.safetensors"
    write_raw(path, good_tensors(), resolution="100000")
    tracemalloc.start()
    try:
        with pytest.raises(RecordError, match="above the limit of 256"):
            load_record(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 10 * 2**20
    # a record made in memory is checked the same way before its grid is built
    with pytest.raises(RecordError, match="above the limit"):
        grid_of(record(torch.ones(V8), torch.zeros(V8, 3), resolution=100_000))
    with pytest.raises(RecordError, match="100 vertices but bcc-8 has 126"):
        grid_of(record(torch.ones(100), torch.zeros(100, 3)))


def test_save_refuses_what_would_not_load_back(tmp_path):
    path = tmp_path / "r.safetensors"
    bad = [
        (record(torch.ones(V8), torch.full((V8, 3), NAN)), "deform holds NaN"),
        (record(torch.ones(V8), torch.full((V8, 3), 1e6)), "deform holds NaN"),  # > float16
        (record(torch.ones(V8), torch.zeros(V8, 2)), r"deform has shape \[126, 2\]"),
        (record(torch.ones(V8), torch.zeros(V8, 3), deform_scale=NAN), "deform_scale is nan"),
        (record(torch.ones(100), torch.zeros(100, 3)), "100 vertices"),
        (record(torch.ones(V8, 1), torch.zeros(V8, 3)), r"sdf has shape \[126, 1\], expected"),
        (record(torch.ones(0), torch.zeros(0, 3)), r"sdf has shape \[0\], expected \[V\]"),
        (record(torch.ones(V8), torch.zeros(V8, 3), deform_scale=0.0), "deform_scale is 0.0"),
    ]
    for rec, problem in bad:
        with pytest.raises(RecordError, match=problem) as error:
            save_record(path, rec)
        assert str(error.value).startswith(f"{path}: ")
    assert list(tmp_path.iterdir()) == []


def test_a_valid_record_extracts_a_finite_mesh(tmp_path):
    save_record(tmp_path / "r.safetensors", ball())
    mesh = record_to_mesh(
        load_record(tmp_path / "r.safetensors"), get("extractor", "marching-tets")()
    )
    assert mesh.num_faces > 0 and bool(torch.isfinite(mesh.verts).all())


def test_metadata_round_trips_as_json(tmp_path):
    rec = ball()
    rec.metadata = {"nested": {"a": [1, 2.5, None]}, "text": "é"}
    save_record(tmp_path / "r.safetensors", rec)
    with safe_open(str(tmp_path / "r.safetensors"), framework="pt") as f:
        assert json.loads(f.metadata()["metadata"]) == rec.metadata
    assert load_record(tmp_path / "r.safetensors").metadata == rec.metadata
