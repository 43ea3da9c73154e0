"""Property tests of the manifest: whatever manifest.jsonl holds, reading it only warns, and
appended entries read back as written, the last per source winning."""

from __future__ import annotations

import json
import tempfile
import warnings
from pathlib import Path

import pytest

from mdcore.records.manifest import Manifest, ManifestWarning, failed_entry, source_key

hypothesis = pytest.importorskip("hypothesis")
st = hypothesis.strategies

SETTINGS = hypothesis.settings(
    max_examples=80,
    deadline=None,
    database=None,
    suppress_health_check=[hypothesis.HealthCheck.too_slow],
)


def read(data: bytes):
    """``(latest, index)`` of a manifest holding ``data``; any warning must be ours."""
    with tempfile.TemporaryDirectory() as folder:
        (Path(folder) / "manifest.jsonl").write_bytes(data)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            latest, index = Manifest(folder).latest(), Manifest(folder).index()
    assert all(issubclass(w.category, ManifestWarning) for w in caught)
    return latest, index


@SETTINGS
@hypothesis.given(st.binary(max_size=400))
def test_random_bytes_only_warn(data):
    latest, index = read(data)
    for entry in latest.values():
        assert isinstance(entry["source"], str) and isinstance(entry["status"], str)


TEXT = st.text(max_size=12) | st.sampled_from(
    ["", ".", "..", "a/b", "/etc/passwd", "r.st", "a\x00b"]
)
VALUES = st.none() | st.booleans() | st.integers() | TEXT | st.lists(TEXT, max_size=2)


ENTRY = st.fixed_dictionaries(
    {"source": TEXT, "record": TEXT, "status": st.sampled_from(["ok", "failed"]) | TEXT},
    optional={"record_size": st.integers(-1, 10), "record_sha256": TEXT, "source_sha256": TEXT},
)


@SETTINGS
@hypothesis.given(
    st.lists(
        ENTRY
        | st.dictionaries(st.sampled_from(["source", "record", "status", "error"]), VALUES)
        | VALUES,
        max_size=8,
    )
)
@hypothesis.example([{"source": "a\x00.obj", "record": "r.st", "status": "ok"}])
@hypothesis.example(
    [
        {
            "source": "a.obj",
            "record": "r\x00",
            "status": "ok",
            "record_size": 1,
            "record_sha256": "",
            "source_sha256": "0" * 64,
        }
    ]
)
def test_random_json_lines_only_warn_and_keep_the_entries(values):
    data = "\n".join(json.dumps(v) for v in values).encode()
    latest, index = read(data)
    for entry in latest.values():
        assert isinstance(entry["record"], str) and Path(entry["record"]).name == entry["record"]
        assert entry["record"] not in ("", ".", "..")
    assert set(index.owners.values()) <= set(index.by_source)
    # a resume asks each ok line whether its record can be trusted: an answer, never a raise
    for key, entry in index.by_source.items():
        if entry["status"] == "ok":
            reason = index.why_refit(key, "0" * 64)
            assert reason is None or isinstance(reason, str)


@SETTINGS
@hypothesis.given(
    st.lists(
        st.tuples(st.sampled_from(["a.obj", "b.obj", "sub/c.obj"]), st.text(max_size=20)),
        min_size=1,
        max_size=10,
    )
)
def test_appended_entries_read_back_the_last_per_source(attempts):
    with tempfile.TemporaryDirectory() as folder:
        manifest = Manifest(folder)
        expected = {}
        for i, (source, error) in enumerate(attempts):
            entry = failed_entry(source, None, f"r{i}.safetensors", error, seconds=float(i))
            manifest.append(entry)
            expected[source] = entry
        assert manifest.latest() == expected
        index = manifest.index()
        assert {k: v["record"] for k, v in index.by_source.items()} == {
            source_key(s): e["record"] for s, e in expected.items()
        }
