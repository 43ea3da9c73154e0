"""Property tests of the record loader: whatever the file holds, the only error is RecordError."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save

from mdcore import get
from mdcore.geometry.hull import close_at_hull
from mdcore.records.record import GridRecord, RecordError, load_record, record_to_mesh, save_record

hypothesis = pytest.importorskip("hypothesis")
st = hypothesis.strategies

SETTINGS = hypothesis.settings(
    max_examples=150, deadline=None, suppress_health_check=[hypothesis.HealthCheck.too_slow]
)
KEYS = ("format_version", "grid", "resolution", "deform_scale", "metadata")
DTYPES = (torch.int8, torch.int32, torch.float16, torch.float32, torch.float64, torch.bool)


def load_bytes(data: bytes) -> GridRecord:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "r.safetensors"
        path.write_bytes(data)
        return load_record(path)


def loads_or_record_error(data: bytes) -> None:
    try:
        record = load_bytes(data)
    except RecordError as exc:
        assert "\n" not in str(exc)
        return
    # whatever loads is usable: finite, shaped as its grid needs
    assert record.deform.shape == (record.sdf.shape[0], 3)
    assert bool(torch.isfinite(record.sdf).all()) and bool(torch.isfinite(record.deform).all())


@SETTINGS
@hypothesis.given(st.binary(max_size=2048))
def test_random_bytes_only_raise_record_error(data):
    loads_or_record_error(data)


@SETTINGS
@hypothesis.given(st.binary(max_size=512), st.integers(0, 2**64 - 1))
def test_a_random_header_length_only_raises_record_error(body, length):
    loads_or_record_error(length.to_bytes(8, "little") + body)


METADATA_VALUES = st.one_of(
    st.text(max_size=30),
    st.sampled_from(["1", "0", "8", "16", "9", "100000", "bcc", "nan", "inf", "-1", "{}", "[]"]),
    st.integers(-5, 300).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.recursive(
        st.none() | st.booleans() | st.floats() | st.text(max_size=5),
        lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner),
        max_leaves=8,
    ).map(json.dumps),
)


@st.composite
def tensors(draw):
    n = draw(st.sampled_from([0, 1, 3, 125, 126, 127]))
    result = {}
    for name in draw(st.sets(st.sampled_from(["sdf", "deform", "extra"]), max_size=3)):
        shape = draw(st.sampled_from([(n,), (n, 3), (n, 2), (3, n), (n, 3, 1), ()]))
        dtype = draw(st.sampled_from(DTYPES))
        fill = draw(st.sampled_from([1.0, -1.0, 0.0, 0.5, float("nan"), float("inf"), 300.0]))
        result[name] = torch.full(shape, fill).to(dtype)
    return result


@SETTINGS
@hypothesis.given(
    tensors(),
    st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=8), METADATA_VALUES, max_size=6),
)
def test_random_tensors_and_metadata_only_raise_record_error(tensor_dict, metadata):
    loads_or_record_error(save(tensor_dict, metadata=metadata or None))


@SETTINGS
@hypothesis.given(tensors(), st.sampled_from(KEYS), METADATA_VALUES)
def test_one_bad_field_of_a_good_record_only_raises_record_error(tensor_dict, key, value):
    metadata = {"format_version": "1", "grid": "bcc", "resolution": "8", "deform_scale": "1.0"}
    metadata[key] = value
    good = {"sdf": torch.ones(126, dtype=torch.int8), "deform": torch.zeros(126, 3).half()}
    loads_or_record_error(save({**good, **tensor_dict}, metadata=metadata))


JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**53), 2**53)
    | st.text(max_size=8)
    | st.floats(allow_nan=False, allow_infinity=False),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner),
    max_leaves=10,
)


@st.composite
def grid_records(draw):
    """A record of a random state on a small bcc grid: sdf ±1 (as fitted) or real valued,
    offsets anywhere in [-1, 1] (some exactly 0 or ±1), any scale and JSON metadata."""
    resolution = draw(st.sampled_from([4, 6, 8]))
    n = get("grid", "bcc").num_verts(resolution)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if draw(st.booleans()):
        sdf = np.where(rng.random(n) < draw(st.floats(0, 1)), -1.0, 1.0)
    else:
        sdf = rng.uniform(-1, 1, n)
    deform = rng.uniform(-1, 1, (n, 3))
    deform[rng.random((n, 3)) < 0.2] = draw(st.sampled_from([0.0, 1.0, -1.0]))
    return GridRecord(
        torch.from_numpy(sdf).float(),
        torch.from_numpy(deform).float(),
        "bcc",
        resolution,
        draw(st.floats(1e-3, 100.0)),
        draw(st.dictionaries(st.text(max_size=8), JSON, max_size=4)),
    )


@hypothesis.settings(SETTINGS, max_examples=50)
@hypothesis.given(grid_records())
def test_random_records_round_trip(record):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "r.safetensors"
        save_record(path, record)
        back = load_record(path)
    binary = bool((record.sdf.abs() == 1).all())
    assert torch.equal(back.sdf, record.sdf if binary else record.sdf.half().float())
    assert torch.equal(back.deform, record.deform.half().float())  # float16, nothing else lost
    assert (back.grid, back.resolution) == (record.grid, record.resolution)
    assert back.deform_scale == record.deform_scale  # exactly: written as repr
    assert back.metadata == record.metadata
    # and the loaded record extracts the surface of the state it was given, closed at the hull
    grid = get("grid", "bcc")(resolution=record.resolution)
    positions = grid.positions(record.deform.half().float()[None], record.deform_scale)
    sdf = close_at_hull(grid, back.sdf[None])
    (expected,) = get("extractor", "marching-tets")().extract(grid, sdf, positions)
    mesh = record_to_mesh(back, get("extractor", "marching-tets")())
    assert torch.equal(mesh.faces, expected.faces)
    torch.testing.assert_close(mesh.verts, expected.verts)
