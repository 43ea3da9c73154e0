"""The manifest: garbage lines survived, cut lines healed, names owned, records verified."""

from __future__ import annotations

import json
import os

import pytest

from mdcore.atomic import WriteError
from mdcore.records.manifest import (
    FileDigest,
    Manifest,
    ManifestWarning,
    failed_entry,
    ok_entry,
    source_key,
)


def write_record(folder, name: str, data: bytes = b"record bytes") -> FileDigest:
    (folder / name).write_bytes(data)
    return FileDigest.of_bytes(data)


def test_last_entry_wins(tmp_path):
    manifest = Manifest(tmp_path)
    manifest.append({"source": "a.obj", "record": "a.safetensors", "status": "failed"})
    manifest.append({"source": "a.obj", "record": "a.safetensors", "status": "ok"})
    assert manifest.latest()["a.obj"]["status"] == "ok"
    assert json.loads(manifest.path.read_text().splitlines()[0])["status"] == "failed"


@pytest.mark.parametrize(
    "garbage",
    [
        "1",
        "null",
        '"text"',
        "[1, 2]",
        '{"source": "x.obj", "status": "ok"}',  # no record
        '{"source": 3, "record": "x.safetensors", "status": "ok"}',
        '{"source": "x.obj", "record": "../../etc/passwd", "status": "ok"}',  # out of the folder
        '{"source": "x.obj", "record": "x.safetensors"}',  # no status
        "not json at all",
        "[" * 100_000,  # nesting deep enough to overflow the JSON parser's recursion
        "\udcff\x00",
    ],
)
def test_a_line_that_is_not_an_entry_is_skipped_with_one_warning(tmp_path, garbage):
    manifest = Manifest(tmp_path)
    manifest.append({"source": "a.obj", "record": "a.safetensors", "status": "ok"})
    with open(manifest.path, "a", encoding="utf-8", errors="surrogateescape") as f:
        f.write(garbage + "\n" + garbage + "\n")
    manifest.append({"source": "b.obj", "record": "b.safetensors", "status": "ok"})
    with pytest.warns(ManifestWarning, match=r"skipped 2 line\(s\) .*\(line 2, 3\)") as caught:
        assert sorted(manifest.latest()) == ["a.obj", "b.obj"]
    assert len(caught) == 1


def test_a_cut_last_line_does_not_swallow_the_next_entry(tmp_path):
    manifest = Manifest(tmp_path)
    manifest.append({"source": "a.obj", "record": "a.safetensors", "status": "ok"})
    with open(manifest.path, "a") as f:
        f.write('{"source": "c.obj", "rec')  # a crash mid-line
    manifest.append({"source": "b.obj", "record": "b.safetensors", "status": "ok"})
    with pytest.warns(ManifestWarning, match="skipped 1 line"):
        assert sorted(manifest.latest()) == ["a.obj", "b.obj"]
    assert manifest.path.read_bytes().endswith(b"}\n")


def test_sources_are_identified_by_their_resolved_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "shapes").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "shapes")
    key = source_key(tmp_path / "shapes" / "a.obj")
    assert source_key("shapes/a.obj") == source_key("./shapes/../shapes/a.obj") == key
    assert source_key(tmp_path / "link" / "a.obj") == key
    # a line of an older md with a relative source is the same source
    Manifest(tmp_path).append({"source": "shapes/a.obj", "record": "a.safetensors", "status": "ok"})
    assert list(Manifest(tmp_path).index().by_source) == [key]


def test_record_names_are_stable_and_never_given_to_another_source(tmp_path):
    manifest = Manifest(tmp_path)
    a, b, c = (str(tmp_path / f"{x}" / "chair.obj") for x in "ABC")
    manifest.append(failed_entry(a, None, "chair.safetensors", "bad mesh"))
    manifest.append(ok_entry(b, "0" * 64, "chair-2.safetensors", FileDigest(1, "f" * 64)))
    index = manifest.index()
    taken: set[str] = set()
    # A keeps its name though it failed; B keeps its bumped one; C, new, gets the next free
    assert index.claim(c, "chair.safetensors", taken) == "chair-3.safetensors"
    assert index.claim(b, "chair.safetensors", taken) == "chair-2.safetensors"
    assert index.claim(a, "chair.safetensors", taken) == "chair.safetensors"
    assert taken == {"chair.safetensors", "chair-2.safetensors", "chair-3.safetensors"}
    assert index.claim(str(tmp_path / "new.obj"), "new.safetensors", set()) == "new.safetensors"


def test_a_name_overwritten_by_another_source_goes_back_to_neither(tmp_path):
    """What md before this rule did: B's line claims A's record; A must not trust it."""
    manifest = Manifest(tmp_path)
    a, b = str(tmp_path / "A" / "chair.obj"), str(tmp_path / "B" / "chair.obj")
    digest = write_record(tmp_path, "chair.safetensors")
    manifest.append(ok_entry(a, "1" * 64, "chair.safetensors", digest))
    manifest.append(ok_entry(b, "2" * 64, "chair.safetensors", digest))
    index = manifest.index()
    assert index.why_refit(a, "1" * 64) == f"its record chair.safetensors was taken over by {b}"
    assert index.why_refit(b, "2" * 64) is None
    assert index.claim(a, "chair.safetensors", set()) == "chair-2.safetensors"


def test_an_ok_record_is_trusted_only_while_it_matches_its_line(tmp_path):
    manifest = Manifest(tmp_path)
    src = str(tmp_path / "a.obj")
    digest = write_record(tmp_path, "a.safetensors", b"x" * 100)
    manifest.append(ok_entry(src, "5" * 64, "a.safetensors", digest))

    def why():
        return manifest.index().why_refit(src, "5" * 64)

    assert why() is None
    assert manifest.index().why_refit(src, "6" * 64) == "the mesh changed since it was fitted"
    (tmp_path / "a.safetensors").write_bytes(b"x" * 50)
    assert why() == "a.safetensors has 50 bytes, the manifest says 100"
    (tmp_path / "a.safetensors").write_bytes(b"y" * 100)
    assert "does not match its sha256" in why()
    (tmp_path / "a.safetensors").unlink()
    assert why() == "its record a.safetensors is missing"
    manifest.append({"source": src, "record": "a.safetensors", "status": "ok"})
    assert "no checksum" in why()


def test_append_creates_the_file_with_the_umask_and_names_the_path_on_failure(tmp_path):
    old = os.umask(0o027)
    try:
        Manifest(tmp_path / "ds").append({"source": "a", "record": "a.st", "status": "ok"})
    finally:
        os.umask(old)
    assert (tmp_path / "ds" / "manifest.jsonl").stat().st_mode & 0o777 == 0o640
    (tmp_path / "file").write_text("")
    with pytest.raises(WriteError, match=f"{tmp_path / 'file'} is a file, not a folder"):
        Manifest(tmp_path / "file").append({"source": "a", "record": "a.st", "status": "ok"})
