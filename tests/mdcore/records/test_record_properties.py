"""Property tests of the record loader: whatever the file holds, the only error is RecordError."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import pytest
import torch
from safetensors.torch import save

from mdcore.records.record import GridRecord, RecordError, load_record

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
