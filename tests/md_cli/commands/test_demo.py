"""``md demo``: chairs fitted in seconds, and the whole pipeline from scratch."""

from __future__ import annotations

import json
import struct

from click.testing import CliRunner

from md_cli.main import build_cli
from mdcore.geometry.mesh_io import load_trimesh


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def invoke(*args):
    return CliRunner().invoke(build_cli(), [str(a) for a in args], catch_exceptions=False)


def test_demo_fits_chairs_and_extracts_their_grids(tmp_path):
    out = tmp_path / "demo"
    result = invoke("demo", "--n", 2, "--device", "cpu", "--out", out)
    assert result.exit_code == 0, result.output
    manifest = [json.loads(x) for x in (out / "grids" / "manifest.jsonl").read_text().splitlines()]
    assert [m["status"] for m in manifest] == ["ok", "ok"]
    for entry in manifest:
        # fitted, not just initialised: far closer than the zero-offset grid, and close to
        # the source (chairs at R=32 fit to about 8e-5)
        assert entry["chamfer"] < 0.5 * entry["chamfer_unfitted"] and entry["chamfer"] < 5e-4
    for name in ("chair_0000", "chair_0001"):
        assert len(load_trimesh(out / "meshes" / f"{name}.obj").faces) > 500
    width, height = png_size(out / "grids" / "preview.png")
    assert width > 100 and height > 100


def test_demo_from_scratch_runs_every_stage_and_prints_the_eval_table(tmp_path):
    out = tmp_path / "scratch"
    args = ("--from-scratch", "--family", "mug", "--shapes", 8, "--res", 12, "--train-steps", 2,
            "--n", 2, "--steps", 2, "--device", "cpu")  # fmt: skip
    result = invoke("demo", *args, "--out", out)
    assert result.exit_code == 0, result.output
    trained = json.loads((out / "run" / "config.json").read_text())
    assert trained["step"] == 2 and trained["preset"] == "tiny"
    manifest = [json.loads(x) for x in (out / "grids" / "manifest.jsonl").read_text().splitlines()]
    train_files = {p.name for p in (out / "shapes").glob("*.obj")}
    assert {m["source"].rsplit("/", 1)[-1] for m in manifest} == train_files
    assert not train_files & {p.name for p in (out / "test").glob("*.obj")}
    assert len(list((out / "samples").glob("sample_*.obj"))) == 2
    table = result.output[result.output.index("2 generated vs") :].splitlines()[2:]
    metrics = {row.split()[0]: float(row.split()[1]) for row in table[:7]}
    assert set(metrics) == {"mmd_cd", "mmd_emd", "cov_cd", "cov_emd", "nna_cd", "nna_emd", "jsd"}
    assert 0 <= metrics["nna_cd"] <= 100 and metrics["mmd_cd"] > 0
