"""``md demo``: the bundled model's chairs, a run's samples (a row per family of a run of
several), and the whole pipeline from scratch."""

from __future__ import annotations

import json
import struct

import numpy as np
from click.testing import CliRunner
from PIL import Image

from md_cli.main import build_cli
from mdcore.geometry.mesh_io import load_trimesh
from mdcore.train.run_folder import checkpoint_folder, step_folders


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def invoke(*args):
    return CliRunner().invoke(build_cli(), [str(a) for a in args], catch_exceptions=False)


def test_demo_samples_the_bundled_model_as_md_sample_does(tmp_path):
    demo = invoke("demo", "--n", 2, "--steps", 3, "--device", "cpu", "--out", tmp_path / "demo")
    assert demo.exit_code == 0, demo.output
    assert f"2 chairs from the bundled model in {tmp_path / 'demo'}" in demo.output
    same = invoke("sample", "--n", 2, "--steps", 3, "--batch", 2, "--device", "cpu",
                  "--out", tmp_path / "sample")  # fmt: skip
    assert same.exit_code == 0, same.output
    lines = [json.loads(x) for x in (tmp_path / "demo" / "samples.jsonl").read_text().splitlines()]
    assert [line["seed"] for line in lines] == [0, 1]
    for line in lines:
        name = f"sample_{line['index']:04d}.obj"
        demo_mesh = (tmp_path / "demo" / name).read_bytes()
        assert demo_mesh == (tmp_path / "sample" / name).read_bytes()
        assert len(load_trimesh(tmp_path / "demo" / name).faces) == line["faces"] > 0
    width, height = png_size(tmp_path / "demo" / "preview.png")
    assert width >= 4 * 160 and height >= 160  # four views of each shown sample


def test_demo_of_a_run_of_families_samples_a_row_of_each(tiny_family_run, tmp_path):
    out = tmp_path / "demo"
    args = ("--run", tiny_family_run, "--n", 3, "--steps", 2, "--seed", 5, "--device", "cpu")
    demo = invoke("demo", *args, "--out", out)
    assert demo.exit_code == 0, demo.output
    assert f"demo: 3 of each family (ball, blob) in {out}/FAMILY, a row per family" in demo.output
    for family in ("ball", "blob"):
        lines = [json.loads(x) for x in (out / family / "samples.jsonl").read_text().splitlines()]
        assert [(x["seed"], x["family"]) for x in lines] == [(5, family), (6, family), (7, family)]
    same = invoke("sample", tiny_family_run, "--family", "blob", *args[2:], "--batch", 3,
                  "--out", tmp_path / "blob")  # fmt: skip
    assert same.exit_code == 0, same.output
    for line in lines:  # blob's, as md sample --family blob makes them
        name = line["record"]
        assert (out / "blob" / name).read_bytes() == (tmp_path / "blob" / name).read_bytes()
    # a row per family of 4 tiles of 160 px (the name, then the 3 samples), 4 px apart
    sheet = np.asarray(Image.open(out / "preview.png").convert("L"), dtype=np.float32) / 255
    assert sheet.shape == (2 * 160 + 3 * 4, 4 * 160 + 5 * 4)
    labels = [sheet[4 + r * 164 : 164 + r * 164, 4:164] for r in range(2)]
    assert all((label < 0.5).sum() > 50 for label in labels)  # a name is written in each
    assert not np.array_equal(labels[0], labels[1])  # and the names differ
    tiles = [sheet[4:164, 4 + c * 164 : 164 + c * 164] for c in range(1, 4)]
    assert all((tile < 0.9).any() for tile in tiles)  # a sample is drawn in each
    # md eval --family reads the families' sample sets under OUT
    quick = ("--points", 64, "--draws", 1, "--bootstrap", 20, "--device", "cpu", "--json")
    picked = invoke("eval", out, out / "blob", "--family", "ball", *quick)
    alone = invoke("eval", out / "ball", out / "blob", *quick)
    assert json.loads(picked.stdout)["metrics"] == json.loads(alone.stdout)["metrics"]
    assert json.loads(picked.stdout)["shapes"]["gen"] == 3


def test_demo_of_an_unconditional_run_samples_it_as_before(tiny_unet_run, tmp_path):
    out = tmp_path / "demo"
    demo = invoke("demo", "--run", tiny_unet_run, "--n", 2, "--steps", 2, "--device", "cpu",
                  "--out", out)  # fmt: skip
    assert demo.exit_code == 0, demo.output
    assert f"demo: 2 samples of {tiny_unet_run} in {out}, preview {out}/preview.png" in demo.output
    lines = [json.loads(x) for x in (out / "samples.jsonl").read_text().splitlines()]
    assert [line["seed"] for line in lines] == [0, 1]
    assert not any("family" in line for line in lines)
    width, height = png_size(out / "preview.png")
    assert width == 4 * 160 + 5 * 4  # md sample's preview: four views of each sample


def test_demo_refuses_a_run_with_from_scratch(tiny_unet_run, tmp_path):
    result = CliRunner().invoke(
        build_cli(),
        ["demo", "--from-scratch", "--run", str(tiny_unet_run), "--out", str(tmp_path / "d")],
    )
    assert result.exit_code == 1
    assert result.output.splitlines() == [
        "Error: --from-scratch trains its own run; drop --run or --from-scratch"
    ]
    assert not (tmp_path / "d").exists()


def test_demo_from_scratch_runs_every_stage_and_prints_the_eval_table(tmp_path):
    out = tmp_path / "scratch"
    args = ("--from-scratch", "--family", "mug", "--shapes", 8, "--res", 12, "--train-steps", 2,
            "--n", 2, "--steps", 2, "--device", "cpu")  # fmt: skip
    result = invoke("demo", *args, "--out", out)
    assert result.exit_code == 0, result.output
    trained = json.loads((out / "run" / "config.json").read_text())
    assert trained["preset"] == "tiny"
    assert step_folders(out / "run") == [(2, checkpoint_folder(out / "run", 2))]
    manifest = [json.loads(x) for x in (out / "grids" / "manifest.jsonl").read_text().splitlines()]
    train_files = {p.name for p in (out / "shapes").glob("*.obj")}
    assert {m["source"].rsplit("/", 1)[-1] for m in manifest} == train_files
    assert not train_files & {p.name for p in (out / "test").glob("*.obj")}
    assert len(list((out / "samples").glob("sample_*.obj"))) == 2
    table = result.output[result.output.index("2 generated vs") :].splitlines()[2:]
    metrics = {row.split()[0]: float(row.split()[1]) for row in table[:7]}
    assert set(metrics) == {"mmd_cd", "mmd_emd", "cov_cd", "cov_emd", "nna_cd", "nna_emd", "jsd"}
    assert 0 <= metrics["nna_cd"] <= 100 and metrics["mmd_cd"] > 0


def test_from_scratch_checks_res_before_making_any_shape(tmp_path):
    result = CliRunner().invoke(
        build_cli(), ["demo", "--from-scratch", "--res", "7", "--out", str(tmp_path / "d")]
    )
    assert result.exit_code == 1
    assert result.output.splitlines() == [
        "Error: bcc resolution must be an even integer >= 4, got 7; try 32 or 64"
    ]
    assert not (tmp_path / "d").exists()
