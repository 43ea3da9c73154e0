"""``md fit``, ``md extract``, ``md bench fit`` and ``md demo`` as a user runs them."""

from __future__ import annotations

import errno
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
import trimesh
from click.testing import CliRunner

from md_cli.main import build_cli
from mdcore.geometry.mesh_io import load_trimesh, save_mesh
from mdcore.records.record import load_record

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
    lines = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    ok = [line for line in lines if line["status"] == "ok"]
    assert len(ok) == 2 and all(line["chamfer"] < 0.9 * line["chamfer_unfitted"] for line in ok)

    again = invoke(cli, "fit", str(shapes), "--out", str(out), *FAST)
    assert "0 fitted, 2 already done, 1 failed" in again.output

    mesh_path = tmp_path / "box0.obj"
    extracted = invoke(cli, "extract", str(out / "box0.safetensors"), "-o", str(mesh_path))
    assert extracted.exit_code == 0
    mesh = load_trimesh(mesh_path)
    assert len(mesh.faces) > 0 and mesh.bounds[1].max() < 0.5

    before = (out / "manifest.jsonl").read_bytes()
    (shapes / "box2.obj").write_bytes((shapes / "box1.obj").read_bytes())
    for option, value, fix in [
        ("--res", "12", "holds bcc-8 records (box0.safetensors), this fit is on bcc-12"),
        ("--set", "deform_scale=0.3", "this fit's is 0.3; refit with the deform scale"),
    ]:
        other = invoke(cli, "fit", str(shapes), "--out", str(out), *FAST, option, value)
        assert other.exit_code == 1
        assert other.output.splitlines()[-1].startswith(f"Error: {out} holds ")
        assert fix in other.output and other.output.endswith("or write to another folder\n")
    assert (out / "manifest.jsonl").read_bytes() == before  # nothing fitted into the folder


def test_fit_then_extract_gives_the_sphere_it_was_given(cli, tmp_path):
    """Fails if md fit stops optimising: each bound sits between a fitted and an unfitted
    grid. R=24 is the coarsest bcc grid whose tets cover the normalised box [-0.45, 0.45]^3
    (its boundary zigzags one lattice step in from [-0.5, 0.5]^3)."""
    from scipy.spatial import cKDTree

    shapes, out = tmp_path / "shapes", tmp_path / "grids"
    ball = trimesh.creation.icosphere(4, radius=1.0)
    save_mesh(ball, shapes / "ball.obj")
    args = ["--res", "24", "--preset", "fast", "--iters", "20", "--device", "cpu", "--no-preview"]
    assert invoke(cli, "fit", str(shapes), "--out", str(out), *args).exit_code == 0
    (line,) = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    # measured 0.25: the chamfer md reports is the fitted surface's, not the unfitted one's
    assert line["status"] == "ok" and line["chamfer"] < 0.5 * line["chamfer_unfitted"], line

    mesh_path = tmp_path / "ball.ply"
    assert (
        invoke(cli, "extract", str(out / "ball.safetensors"), "-o", str(mesh_path)).exit_code == 0
    )
    mesh = load_trimesh(mesh_path)
    radius = 0.45 / np.abs(ball.vertices).max()  # md fit scales the longest side to 0.9
    step = 1 / 23  # bcc-24
    ours = trimesh.sample.sample_surface(mesh, 30000, seed=1)[0]
    theirs = np.random.default_rng(2).standard_normal((10000, 3))
    theirs *= radius / np.linalg.norm(theirs, axis=1, keepdims=True)
    to_sphere = (np.linalg.norm(ours, axis=1) - radius) ** 2
    cd = to_sphere.mean() + (cKDTree(ours).query(theirs)[0] ** 2).mean()
    # measured: chamfer 0.022 steps^2 and every vertex of the raw surface (md extract's
    # default) within 0.61 steps of the sphere when fitted (0.23 after the paper's Laplacian
    # smoothing), 0.19 and over 1.0 with the offsets left at zero
    assert cd < 0.06 * step**2, cd / step**2
    assert np.abs(np.linalg.norm(mesh.vertices, axis=1) - radius).max() < 0.8 * step
    assert mesh.is_watertight and mesh.volume == pytest.approx(4 / 3 * np.pi * radius**3, rel=0.03)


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
    assert result.output == "Error: --shard 2/2: expected i/n with 0 <= i < n, e.g. 0/4\n"
    result = CliRunner().invoke(cli, ["extract", str(tmp_path / "x.safetensors"), "-o", "m.obj"])
    assert result.output == f"Error: {tmp_path / 'x.safetensors'}: no such grid record\n"


def test_bench_fit_prints_a_row_per_setting(cli):
    result = invoke(
        cli,
        "bench",
        "fit",
        "--res",
        "12",
        "16",
        "--n",
        "1",
        "--preset",
        "fast",
        "--device",
        "cpu",
        "--iters",
        "6",
        "20",
        "--points",
        "3000",
    )
    assert result.exit_code == 0, result.output
    header, *rows = result.stdout.strip().splitlines()
    assert header.split()[:4] == ["grid", "batch", "iters", "device"]
    assert header.split()[-3:] == ["ratio", "NC", "F@1%"]
    assert [(r.split()[0], r.split()[2]) for r in rows] == [
        ("bcc-12", "3+3=6"),
        ("bcc-12", "9+11=20"),
        ("bcc-16", "3+3=6"),
        ("bcc-16", "9+11=20"),
    ]
    for row in rows:
        seconds, rate, cd, cd0, ratio, nc, f = map(float, row.split()[4:])
        assert seconds > 0 and rate == pytest.approx(1 / seconds, rel=0.01, abs=0.002)
        assert cd > 0 and ratio == pytest.approx(cd / cd0, rel=0.02)
        assert 0.3 < nc <= 1 and 0 < f <= 1
    # fitting longer on the finer grid gets closer to the source, its normals and F-score too
    short, long = (list(map(float, row.split()[4:])) for row in rows[2:])
    assert long[2] < short[2] and long[5] > short[5] and long[6] > short[6]


def test_bench_fit_takes_set_and_refuses_a_bad_one_before_fitting(cli):
    args = ["bench", "fit", "--res", "8", "--n", "1", "--preset", "fast", "--device", "cpu"]
    lengths = ["--set", "iters_sdf=2", "--set", "iters_offsets=3", "--points", "500"]
    result = invoke(cli, *args, *lengths)
    assert result.exit_code == 0, result.output
    (row,) = result.stdout.strip().splitlines()[1:]
    assert row.split()[2] == "2+3=5"
    bad = invoke(cli, *args, "--set", "image_size=0")
    assert bad.exit_code == 1
    assert bad.output == "Error: image_size=0: must be above 0\n"


# hostile input: each is one line naming the path and the fix, never a traceback ----------


def boxes(folder, count):
    for i in range(count):
        save_mesh(trimesh.creation.box([0.3, 0.3, 0.2 + 0.1 * i]), folder / f"b{i}.obj")
    return folder


def test_out_that_is_a_file_is_refused_before_any_work(cli, tmp_path):
    (tmp_path / "grids").write_text("not a folder")
    result = invoke(cli, "fit", str(boxes(tmp_path / "s", 1)), "--out", str(tmp_path / "grids"))
    assert result.exit_code == 1
    assert (
        result.output
        == f"Error: {tmp_path / 'grids'} is a file, not a folder; choose another folder\n"
    )


@pytest.mark.parametrize(
    ("args", "error"),
    [
        (["--device", "meta"], "Error: --device meta: md runs on cpu or cuda; use auto, cpu"),
        (["--res", "100000"], "Error: bcc resolution 100000 is above the limit of 256: its "),
        (["--res", "abc"], "Error: unknown bcc resolution 'abc'"),
        (["--set", "w_normal"], "Error: --set w_normal: write FIELD=VALUE, e.g. w_normal=2"),
        (["--set", "w_nrmal=2"], "Error: --set w_nrmal=2: no fit setting w_nrmal; known: camera_"),
        (["--set", "w_normal=abc"], "Error: --set w_normal=abc: expected a number"),
        (["--set", "views=2.5"], "Error: --set views=2.5: expected a whole number"),
        (["--set", "sdf_reg=0.1"], "Error: --set sdf_reg=0.1: expected 2 comma-separated"),
        (["--set", "offsets_in_pass1=yes"], "Error: --set offsets_in_pass1=yes: expected true"),
        (["--set", "lr_sdf=-1"], "Error: lr_sdf=-1.0: must be 0 or more"),
        (["--set", "views=0"], "Error: views=0: must be above 0"),
        (["--set", "deform_scale=0"], "Error: deform_scale=0.0: must be above 0"),
        (["--set", "w_depth=nan"], "Error: w_depth=nan: must be a finite number"),
        (["--set", "sdf_reg=0.1,-1"], "Error: sdf_reg=(0.1, -1.0): must be 0 or more"),
        (["--set", "image_size=100000"], "Error: image_size=100000: a view of 100,000 x 100,000"),
    ],
)
def test_bad_options_are_one_line(cli, tmp_path, args, error):
    result = invoke(cli, "fit", str(boxes(tmp_path / "s", 1)), "--out", str(tmp_path / "o"), *args)
    assert result.exit_code != 0
    assert result.output.startswith(error) and len(result.output.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_set_reaches_the_fit_and_its_record(cli, tmp_path):
    settings = ["--set", "sdf_reg=0.2,0.01", "--set", "offsets_in_pass1=true", "--set", "views=3"]
    out = tmp_path / "o"
    result = invoke(cli, "fit", str(boxes(tmp_path / "s", 1)), "--out", str(out), *FAST, *settings)
    assert result.exit_code == 0, result.output
    (line,) = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    config = load_record(out / line["record"]).metadata["fit_config"]
    assert config["sdf_reg"] == [0.2, 0.01] and config["offsets_in_pass1"] is True
    assert config["views"] == 3 and config["iters_sdf"] + config["iters_offsets"] == 6


def test_a_full_disk_mid_run_keeps_the_records_and_prints_the_summary(cli, tmp_path, monkeypatch):
    from mdcore import atomic

    out = tmp_path / "grids"
    real_replace = atomic.os.replace

    def full_after_one(src, dst):
        if (out / "b0.safetensors").exists():
            raise OSError(errno.ENOSPC, "No space left on device")
        real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "replace", full_after_one)
    result = invoke(cli, "fit", str(boxes(tmp_path / "s", 2)), "--out", str(out), *FAST)
    assert result.exit_code == 1
    assert "1 fitted, 0 already done, 0 failed" in result.output
    assert result.output.splitlines()[-1] == (
        f"Error: cannot write {out / 'b1.safetensors'}: the disk is full; free some space and "
        "rerun; md fit stopped there, keeping the 1 record(s) it had fitted (a rerun resumes)"
    )
    assert sorted(p.name for p in out.iterdir()) == ["b0.safetensors", "manifest.jsonl"]


def test_a_full_disk_at_the_preview_is_one_line_after_the_summary(cli, tmp_path, monkeypatch):
    from mdcore.atomic import WriteError
    from mdcore.render import png

    def full(path, data):
        raise WriteError(f"cannot write {path}: the disk is full; free some space and rerun")

    monkeypatch.setattr(png, "atomic_write_bytes", full)
    out = tmp_path / "grids"
    args = [a for a in FAST if a != "--no-preview"]
    result = invoke(cli, "fit", str(boxes(tmp_path / "s", 1)), "--out", str(out), *args)
    assert result.exit_code == 1
    *_, summary, error = [line for line in result.output.splitlines() if line]
    assert summary.endswith(f"s per shape -> {out}") and "1 fitted, 0 already done" in summary
    assert (
        error
        == f"Error: cannot write {out / 'preview.png'}: the disk is full; free some space and rerun"
    )


def test_ctrl_c_exits_130_with_the_summary_and_a_consistent_manifest(cli, tmp_path, monkeypatch):
    from mdcore.fit.fitter import Fitter

    real_fit, calls = Fitter.fit, []

    def fit_then_interrupt(self, targets, on_step=None):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_fit(self, targets, on_step)

    monkeypatch.setattr(Fitter, "fit", fit_then_interrupt)
    out = tmp_path / "grids"
    result = invoke(cli, "fit", str(boxes(tmp_path / "s", 3)), "--out", str(out), *FAST)
    assert result.exit_code == 130
    assert "1 fitted, 0 already done, 0 failed" in result.output
    assert "md fit: interrupted; the records listed ok in manifest.jsonl are whole" in result.output
    lines = [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]
    assert [(x["record"], x["status"]) for x in lines] == [("b0.safetensors", "ok")]


# md as a shell starts it: Ctrl-C raises KeyboardInterrupt even where the test runner was
# started in the background (which makes children inherit SIGINT ignored)
MD_WITH_CTRL_C = (
    "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
    "sys.argv[0] = 'md'; from md_cli.main import main; main()"
)


def test_sigint_in_a_real_run_exits_130_without_a_traceback(tmp_path):
    shapes, out, log = boxes(tmp_path / "s", 2), tmp_path / "grids", tmp_path / "stderr"
    args = ["fit", str(shapes), "--out", str(out), "--res", "8", "--iters", "100000"]
    with open(log, "w") as stderr:
        process = subprocess.Popen(
            [sys.executable, "-c", MD_WITH_CTRL_C, *args, "--device", "cpu", "--no-preview"],
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
        )
        deadline = time.time() + 120
        while "fit:" not in log.read_text() and time.time() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)  # inside the optimisation loop (KD-tree queries every step)
        process.send_signal(signal.SIGINT)
        stdout, _ = process.communicate(timeout=120)
    errors = log.read_text()
    assert process.returncode == 130, errors
    assert "Traceback" not in errors and "md fit: interrupted" in errors
    assert stdout.startswith("0 fitted, 0 already done, 0 failed")
    assert not (out / "manifest.jsonl").exists() and list(out.iterdir()) == []


def test_extract_refuses_a_folder_as_output_before_extracting(cli, tmp_path):
    (tmp_path / "mesh.obj").mkdir()
    result = invoke(
        cli, "extract", str(tmp_path / "r.safetensors"), "-o", str(tmp_path / "mesh.obj")
    )
    assert result.exit_code == 1
    assert (
        result.output
        == f"Error: cannot write {tmp_path / 'mesh.obj'}: it is a folder; name a file\n"
    )


def test_extract_refuses_a_record_of_nan_offsets_and_writes_no_mesh(cli, tmp_path):
    from safetensors.torch import save_file

    record = tmp_path / "nan.safetensors"
    meta = {"format_version": "1", "grid": "bcc", "resolution": "8", "deform_scale": "nan"}
    save_file({"sdf": torch.ones(126), "deform": torch.zeros(126, 3)}, str(record), metadata=meta)
    result = invoke(cli, "extract", str(record), "-o", str(tmp_path / "m.obj"))
    assert result.exit_code == 1
    assert result.output == (
        f"Error: {record}: corrupt grid record: deform_scale is nan, expected a number in "
        "(0, 100.0]\n"
    )
    assert not (tmp_path / "m.obj").exists()


@pytest.mark.parametrize("family", ["chair", "table", "lamp", "mug"])
def test_md_extracts_default_keeps_a_fitted_records_chamfer(cli, family, tmp_path):
    """md extract's default may not raise the chamfer to the source by more than 5% over
    --raw (issue #50); the paper's clean-up does (docs/generation.md: +35-130% on fitted
    records), so the bound can fail."""
    from mdcore import get
    from mdcore.fit.config import fit_config
    from mdcore.fit.fitter import Fitter
    from mdcore.fit.targets import make_target
    from mdcore.geometry.mesh import Mesh
    from mdcore.geometry.procedural import make_instance
    from mdcore.geometry.surface_points import chamfer, sample_surface
    from mdcore.records.record import GridRecord, save_record

    source = Mesh.from_trimesh(make_instance(family, get("shape", family), 0, 1)[0])
    config = fit_config("fast", iters_sdf=16, iters_offsets=16, image_size=48)
    fitter = Fitter(
        get("grid", "bcc")(resolution=24),
        get("extractor", "marching-tets")(),
        get("renderer", "torch")(device="cpu"),
        config,
        torch.device("cpu"),
    )
    result = fitter.fit([make_target(source, config, torch.device("cpu"))])[0]
    record = tmp_path / "shape.safetensors"
    save_record(record, GridRecord(result.sdf, result.deform, "bcc", 24, config.deform_scale))
    truth = sample_surface(source.verts, source.faces, 20000, torch.Generator().manual_seed(0))

    def chamfer_of(*options: str) -> float:
        path = tmp_path / f"mesh{len(list(tmp_path.glob('*.ply')))}.ply"
        assert invoke(cli, "extract", str(record), "-o", str(path), *options).exit_code == 0
        mesh = Mesh.from_trimesh(load_trimesh(path))
        points = sample_surface(mesh.verts, mesh.faces, 20000, torch.Generator().manual_seed(1))
        return float(chamfer(points, truth))

    raw = chamfer_of("--raw")
    assert chamfer_of() <= 1.05 * raw
    assert chamfer_of("--postprocess", "--smooth", "laplacian") > 1.05 * raw
