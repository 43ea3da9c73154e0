"""``md fit``, ``md extract``, ``md bench fit`` and ``md demo`` as a user runs them."""

from __future__ import annotations

import json

import pytest
import trimesh
from click.testing import CliRunner

from md_cli.main import build_cli
from mdcore.geometry.mesh_io import load_trimesh, save_mesh

FAST = ["--res", "8", "--preset", "fast", "--iters", "6", "--device", "cpu", "--no-preview"]


@pytest.fixture(scope="module")
def cli():
    return build_cli()


def invoke(cli, *args):
    return CliRunner().invoke(cli, list(args), catch_exceptions=False)


def test_fit_records_failures_and_resumes(cli, tmp_path):
    shapes, out = tmp_path / "shapes", tmp_path / "grids"
    for i in range(2):
        save_mesh(trimesh.creation.box([0.3, 0.4 + 0.1 * i, 0.3]), shapes / f"box{i}.obj")
    (shapes / "zero.ply").write_bytes(b"")
    result = invoke(cli, "fit", str(shapes), "--out", str(out), *FAST)
    assert result.exit_code == 1
    assert "2 fitted, 0 already done, 1 failed" in result.output
    assert "zero.ply" in result.output and "empty" in result.output
    records = sorted(p.name for p in out.glob("*.safetensors"))
    assert records == ["box0.safetensors", "box1.safetensors"]

    again = invoke(cli, "fit", str(shapes), "--out", str(out), *FAST)
    assert "0 fitted, 2 already done, 1 failed" in again.output

    mesh_path = tmp_path / "box0.obj"
    extracted = invoke(cli, "extract", str(out / "box0.safetensors"), "-o", str(mesh_path))
    assert extracted.exit_code == 0
    mesh = load_trimesh(mesh_path)
    assert len(mesh.faces) > 0 and mesh.bounds[1].max() < 0.5


def test_fit_shard_takes_its_share(cli, tmp_path):
    shapes = tmp_path / "shapes"
    for i in range(3):
        save_mesh(trimesh.creation.box([0.3, 0.3, 0.2 + 0.1 * i]), shapes / f"b{i}.obj")
    outs = []
    for shard in ("0/2", "1/2"):
        out = tmp_path / "grids"
        assert (
            invoke(cli, "fit", str(shapes), "--out", str(out), "--shard", shard, *FAST).exit_code
            == 0
        )
        outs.append(out)
    lines = [
        json.loads(x) for x in (tmp_path / "grids" / "manifest.jsonl").read_text().splitlines()
    ]
    assert sorted(line["record"] for line in lines) == [
        "b0.safetensors",
        "b1.safetensors",
        "b2.safetensors",
    ]


def test_bad_input_is_one_error_line(cli, tmp_path):
    result = CliRunner().invoke(cli, ["fit", str(tmp_path / "nope"), "--out", str(tmp_path)])
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [
        f"Error: {tmp_path / 'nope'}: no such file or folder"
    ]
    result = CliRunner().invoke(
        cli, ["fit", str(tmp_path), "--out", str(tmp_path / "o"), "--shard", "2/2"]
    )
    assert result.output.startswith("Error: --shard '2/2'")
    result = CliRunner().invoke(cli, ["extract", str(tmp_path / "x.safetensors"), "-o", "m.obj"])
    assert result.output == f"Error: {tmp_path / 'x.safetensors'}: no such grid record\n"


def test_bench_fit_prints_a_row_per_setting(cli):
    result = invoke(
        cli, "bench", "fit", "--res", "12", "16", "--n", "1", "--preset", "fast", "--device", "cpu"
    )
    assert result.exit_code == 0
    header, *rows = result.stdout.strip().splitlines()
    assert header.split()[:3] == ["grid", "batch", "device"]
    assert [r.split()[0] for r in rows] == ["bcc-12", "bcc-16"]
    for row in rows:
        seconds, rate, cd, cd0, ratio = map(float, row.split()[3:])
        assert seconds > 0 and rate == pytest.approx(1 / seconds, rel=0.01, abs=0.002)
        assert cd > 0 and ratio == pytest.approx(cd / cd0, rel=0.02)


def test_demo_writes_every_stage(cli, tmp_path):
    out = tmp_path / "demo"
    result = invoke(cli, "demo", "--out", str(out), "--n", "1", "--res", "16", "--device", "cpu")
    assert result.exit_code == 0, result.output
    assert (out / "shapes" / "chair_0000.obj").is_file()
    assert (out / "grids" / "chair_0000.safetensors").is_file()
    assert len(load_trimesh(out / "meshes" / "chair_0000.obj").faces) > 100
    assert (out / "preview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
