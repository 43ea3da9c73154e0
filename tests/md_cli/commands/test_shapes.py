"""``md shapes``: files, params.jsonl, stable splits and prefixes, clean errors."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from md_cli.main import build_cli
from md_plugins.shapes.mug import mug
from md_plugins.shapes.table import table
from mdcore.geometry.mesh_io import load_trimesh
from mdcore.geometry.procedural import instance_rng, split_for


@pytest.fixture(scope="module")
def md():
    app = build_cli()
    runner = CliRunner()

    def invoke(*args: str):
        return runner.invoke(app, list(args), catch_exceptions=False)

    return invoke


def _records(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "params.jsonl").read_text().splitlines()]


def test_writes_n_meshes_and_their_params(md, tmp_path: Path) -> None:
    out = tmp_path / "tables"
    args = ["--family", "table", "--n", "200", "--seed", "3", "--test-fraction", "0.25"]
    result = md("shapes", *args, "--out", str(out))
    assert result.exit_code == 0, result.output
    files = sorted(p.name for p in out.iterdir())
    assert files == sorted([f"table_{i:04d}.obj" for i in range(200)] + ["params.jsonl"])

    records = _records(out)
    assert [r["index"] for r in records] == list(range(200))
    for r in records:
        assert r["file"] == f"table_{r['index']:04d}.obj"
        assert (r["family"], r["seed"]) == ("table", 3)
        assert r["split"] == split_for(3, r["index"], 0.25)
    tests = sum(r["split"] == "test" for r in records)
    assert 30 <= tests <= 70  # 50 expected; binomial sd ~6
    assert f"({200 - tests} train, {tests} test)" in result.output

    # each line's params are those of the instance's own generator
    for index in (0, 117):
        mesh, params = table(instance_rng(3, "table", index))
        assert records[index]["params"] == params
        loaded = load_trimesh(out / records[index]["file"])
        assert len(loaded.faces) == len(mesh.faces)
        assert abs(loaded.bounds).max() == pytest.approx(0.45, abs=1e-6)


def test_a_longer_run_keeps_the_shorter_runs_meshes(md, tmp_path: Path) -> None:
    short, long, other = tmp_path / "short", tmp_path / "long", tmp_path / "other"
    assert md("shapes", "--family", "chair", "--n", "4", "--out", str(short)).exit_code == 0
    assert md("shapes", "--family", "chair", "--n", "7", "--out", str(long)).exit_code == 0
    assert (
        md("shapes", "--family", "chair", "--n", "1", "--seed", "1", "--out", str(other)).exit_code
        == 0
    )
    for i in range(4):
        name = f"chair_{i:04d}.obj"
        assert (short / name).read_bytes() == (long / name).read_bytes()
    assert _records(short) == _records(long)[:4]
    assert (other / "chair_0000.obj").read_bytes() != (short / "chair_0000.obj").read_bytes()


def test_split_folders_partition_the_whole_set(md, tmp_path: Path) -> None:
    args = ["--family", "mug", "--n", "30", "--test-fraction", "0.3"]
    for split in ("all", "train", "test"):
        assert md("shapes", *args, "--split", split, "--out", str(tmp_path / split)).exit_code == 0
    whole = {r["file"]: r for r in _records(tmp_path / "all")}
    parts = {split: _records(tmp_path / split) for split in ("train", "test")}
    assert {r["split"] for r in parts["train"]} == {"train"}
    assert {r["split"] for r in parts["test"]} == {"test"}
    assert sorted(r["file"] for rs in parts.values() for r in rs) == sorted(whole)
    for split, records in parts.items():
        for record in records:
            assert record == whole[record["file"]]
            name = record["file"]
            assert (tmp_path / split / name).read_bytes() == (tmp_path / "all" / name).read_bytes()


def test_a_split_with_no_instances_is_one_error_line(md, tmp_path: Path) -> None:
    args = ["--family", "mug", "--n", "3", "--test-fraction", "0", "--split", "test"]
    result = md("shapes", *args, "--out", str(tmp_path / "none"))
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1] == (
        "Error: none of the 3 instances is in split 'test'; raise --n"
    )
    assert "Traceback" not in result.output


def test_splits_are_a_fixed_rule_of_seed_and_index() -> None:
    assert [split_for(0, i, 0.0) for i in range(50)] == ["train"] * 50
    assert [split_for(0, i, 1.0) for i in range(50)] == ["test"] * 50
    seed0 = [split_for(0, i, 0.5) for i in range(64)]
    assert seed0 == [split_for(0, i, 0.5) for i in range(64)]
    assert seed0 != [split_for(1, i, 0.5) for i in range(64)]


def test_instances_differ_by_family_seed_and_index() -> None:
    first = instance_rng(0, "chair", 0).random()
    assert first == instance_rng(0, "chair", 0).random()
    assert first != instance_rng(0, "table", 0).random()
    assert first != instance_rng(1, "chair", 0).random()
    assert first != instance_rng(0, "chair", 1).random()


@pytest.mark.parametrize("fmt", ["ply", "glb"])
def test_other_formats(md, tmp_path: Path, fmt: str) -> None:
    result = md("shapes", "--family", "mug", "--n", "2", "--format", fmt, "--out", str(tmp_path))
    assert result.exit_code == 0, result.output
    mesh, _ = mug(instance_rng(0, "mug", 1))
    loaded = load_trimesh(tmp_path / f"mug_0001.{fmt}")
    assert len(loaded.faces) == len(mesh.faces)
    assert [r["file"] for r in _records(tmp_path)] == [f"mug_0000.{fmt}", f"mug_0001.{fmt}"]


def test_unknown_family_is_one_error_line(md, tmp_path: Path) -> None:
    result = md("shapes", "--family", "sofa", "--out", str(tmp_path / "x"))
    assert result.exit_code == 1
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1
    assert lines[0].startswith("Error: unknown shape family 'sofa'; known families: ")
    assert all(name in lines[0] for name in ("chair", "table", "lamp", "mug"))
    assert not (tmp_path / "x").exists()


def test_bad_options_are_usage_errors(md, tmp_path: Path) -> None:
    result = md("shapes", "--family", "mug", "--test-fraction", "1.5", "--out", str(tmp_path))
    assert result.exit_code == 2 and "test-fraction" in result.output
    assert md("shapes", "--family", "mug", "--n", "0", "--out", str(tmp_path)).exit_code == 2


def test_help_has_an_example(md) -> None:
    result = md("shapes", "--help")
    assert result.exit_code == 0
    assert "Example:" in result.output and "md shapes --family chair" in result.output


def test_files_follow_the_umask_so_a_dataset_can_be_shared(md, tmp_path: Path) -> None:
    old = os.umask(0o002)  # a group-writable setup
    try:
        assert md("shapes", "--family", "mug", "--n", "2", "--out", str(tmp_path)).exit_code == 0
    finally:
        os.umask(old)
    modes = {p.name: p.stat().st_mode & 0o777 for p in tmp_path.iterdir()}
    assert modes == {"mug_0000.obj": 0o664, "mug_0001.obj": 0o664, "params.jsonl": 0o664}


def test_out_that_is_a_file_is_one_line(md, tmp_path: Path) -> None:
    (tmp_path / "f").write_text("")
    result = md("shapes", "--family", "mug", "--n", "1", "--out", str(tmp_path / "f"))
    assert result.exit_code == 2 and "is a file" in result.output


def test_families_share_a_folder_and_a_rerun_replaces_its_own_lines(md, tmp_path: Path) -> None:
    out, alone = tmp_path / "mixed", tmp_path / "mugs"
    assert md("shapes", "--family", "chair", "--n", "3", "--out", str(out)).exit_code == 0
    chairs = _records(out)
    for _ in range(2):  # the second run rewrites the mug lines, not adds to them
        assert md("shapes", "--family", "mug", "--n", "2", "--out", str(out)).exit_code == 0
    assert md("shapes", "--family", "mug", "--n", "2", "--out", str(alone)).exit_code == 0
    assert _records(out) == chairs + _records(alone)
    assert sorted(p.name for p in out.glob("*.obj")) == sorted(r["file"] for r in _records(out))


def test_a_params_file_that_is_not_json_lines_is_left_alone(md, tmp_path: Path) -> None:
    out = tmp_path / "odd"
    out.mkdir()
    (out / "params.jsonl").write_text('{"file": "a.obj"}\nnot json\n')
    result = md("shapes", "--family", "mug", "--n", "2", "--out", str(out))
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1] == (
        f"Error: {out / 'params.jsonl'} line 2 is not a params.jsonl entry; move the file away "
        "or give another --out"
    )
    assert (out / "params.jsonl").read_text() == '{"file": "a.obj"}\nnot json\n'
    assert not list(out.glob("*.obj"))
