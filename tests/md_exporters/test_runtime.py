"""The torch-free runtime: meshes without torch, the same shapes as md sample, clear errors."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from md_cli.main import build_cli
from md_exporters.model_json import FORMAT_VERSION, ModelFileError
from md_exporters.runtime import InputError, OnnxModel
from tests.conftest import modules_after

NO_TORCH = Path(__file__).with_name("no_torch.py")

#: what both sides sample in the comparison: deterministic DDIM, two samples in one batch
SAMPLING = ("--n", "2", "--batch", "2", "--steps", "6", "--seed", "3", "--sampler", "ddim")


def run_without_torch(*runtime_args: str, first: str | None = None):
    """``python -m md_exporters.runtime ARGS`` in a process where importing torch fails."""
    options = ["--import", first] if first else []
    return subprocess.run(
        [sys.executable, str(NO_TORCH), *options, "--", *runtime_args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def run_runtime(*args: str):
    """The runtime's command line as a user runs it."""
    return subprocess.run(
        [sys.executable, "-m", "md_exporters.runtime", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def load_obj(path: Path) -> trimesh.Trimesh:
    mesh = trimesh.load(path, force="mesh", process=False)
    assert isinstance(mesh, trimesh.Trimesh)
    return mesh


@pytest.fixture(scope="module")
def torch_free_samples(exported, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp(f"runtime-{exported.denoiser}")
    result = run_without_torch(str(exported.onnx), "--out", str(out), *SAMPLING)
    assert result.returncode == 0, result.stderr
    assert re.fullmatch(
        rf"2 meshes \(0 empty\) in [\d.]+ s -> {re.escape(str(out))}\n", result.stdout
    )
    return out


def test_runtime_makes_meshes_without_torch(torch_free_samples):
    files = sorted(torch_free_samples.iterdir())
    assert [f.name for f in files] == ["sample_0000.obj", "sample_0001.obj"]
    for path in files:
        mesh = load_obj(path)
        assert len(mesh.faces) > 0 and len(mesh.vertices) > 0
        assert np.isfinite(mesh.vertices).all() and np.abs(mesh.vertices).max() <= 0.6
        assert mesh.faces.max() < len(mesh.vertices)


def test_the_blocker_stops_a_torch_import(exported, tmp_path):
    # the same process, asked to import a torch module first, fails on torch
    result = run_without_torch(
        str(exported.onnx), "--out", str(tmp_path), *SAMPLING, first="mdcore.train.checkpoint"
    )
    assert result.returncode != 0
    assert "ModuleNotFoundError: torch is blocked in this process (torch)" in result.stderr
    assert list(tmp_path.iterdir()) == []


def test_the_runtime_imports_its_heavy_libraries_when_it_samples():
    """An app that imports the runtime, or asks for its --help, waits for numpy alone: trimesh
    (the mesh clean-up) took its --help from 0.2 s to 0.85 s on the 2-core machine."""
    start = "import contextlib, io, md_exporters.runtime as r\n"
    start += "with contextlib.suppress(SystemExit), contextlib.redirect_stdout(io.StringIO()):\n"
    start += "    r.main(['--help'])"
    assert modules_after(start, ("torch", "trimesh", "onnxruntime", "scipy")) == []


def test_runtime_meshes_match_md_sample(exported, torch_free_samples, tmp_path):
    # a sample depends on its seed alone: md sample at batch 1 gives the runtime's batch of 2
    one_by_one = [*SAMPLING[:2], "--batch", "1", *SAMPLING[4:]]
    args = ["sample", str(exported.run), "--out", str(tmp_path), *one_by_one]
    result = CliRunner().invoke(build_cli(), [*args, "--eta", "0", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in (tmp_path / "samples.jsonl").read_text().splitlines()]
    assert [line["seed"] for line in lines] == [3, 4]
    for i, line in enumerate(lines):
        ours = load_obj(torch_free_samples / f"sample_{i:04d}.obj")
        theirs = load_obj(tmp_path / line["mesh"])
        assert len(ours.faces) == len(theirs.faces) == line["faces"] > 0
        assert np.array_equal(ours.faces, theirs.faces)
        np.testing.assert_allclose(ours.vertices, theirs.vertices, rtol=0, atol=1e-3)


# bad input --------------------------------------------------------------------------------


def without_json(exported, folder: Path) -> Path:
    shutil.copy(exported.onnx, folder / "model.onnx")
    return folder / "model.onnx"


def other_version(exported, folder: Path) -> Path:
    path = without_json(exported, folder)
    meta = {**exported.meta, "format_version": FORMAT_VERSION + 98}
    path.with_suffix(".json").write_text(json.dumps(meta))
    return path


def changed_byte(exported, folder: Path) -> Path:
    path = without_json(exported, folder)
    shutil.copy(exported.onnx.with_suffix(".json"), path.with_suffix(".json"))
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    return path


BAD_FILES = [
    (without_json, "has no model.json beside it; md export writes both, copy them together"),
    (other_version, f"format version 99, but this runtime reads version {FORMAT_VERSION}"),
    (changed_byte, "does not match model.json"),
]


@pytest.mark.parametrize(("make", "message"), BAD_FILES, ids=lambda v: getattr(v, "__name__", ""))
def test_bad_model_file_is_one_error_line(exported, tmp_path, make, message):
    path = make(exported, tmp_path)
    result = run_runtime(str(path), "--out", str(tmp_path / "out"), "--n", "1", "--steps", "1")
    assert result.returncode == 1
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("Error: ") and message in line
    assert not (tmp_path / "out").exists()
    with pytest.raises(ModelFileError, match=re.escape(message)):
        OnnxModel.load(path)


def test_bad_out_or_sampler_is_one_line_before_any_sampling(exported, tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(OnnxModel, "__call__", lambda self, x, t, label=None: calls.append(t))
    (tmp_path / "file").write_text("")
    cases = [
        (["--out", str(tmp_path / "file")], f"Error: --out {tmp_path / 'file'} is a file"),
        (["--out", str(tmp_path / "o"), "--sampler", "foo"], "Error: unknown sampler 'foo'"),
    ]
    for args, message in cases:
        code, err = _main_stderr([str(exported.onnx), *args, "--n", "1", "--steps", "2"])
        assert code == 1 and err.startswith(message) and len(err.splitlines()) == 1, err
    assert calls == [] and not (tmp_path / "o").exists()


@pytest.mark.parametrize("seed", ["-1", "4294967296"])
def test_a_seed_out_of_range_is_a_usage_error(exported, tmp_path, seed, capsys):
    from md_exporters.runtime import main

    with pytest.raises(SystemExit) as stop:  # argparse's usage error
        main([str(exported.onnx), "-o", str(tmp_path / "o"), "--seed", seed])
    assert stop.value.code == 2
    assert f"{seed}: must be in 0..4294967295" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_the_progress_bar_counts_every_denoiser_step(exported, tmp_path):
    args = [str(exported.onnx), "-o", str(tmp_path / "o"), "--n", "3", "--batch", "2"]
    code, err = _main_stderr([*args, "--steps", "2", "--refine"])
    # two batches x 2 steps x 2 passes (the refinement is the second)
    assert code == 0 and "8/8" in err.splitlines()[-1], err
    code, err = _main_stderr([*args, "--steps", "3", "--no-refine"])
    assert code == 1 and err == (
        f"Error: --out {tmp_path / 'o'} already holds sample_* meshes; give another --out, or "
        "--overwrite to write over them"
    )
    code, err = _main_stderr([*args, "--steps", "3", "--no-refine", "--overwrite"])
    assert code == 0 and "6/6" in err.splitlines()[-1], err


def _main_stderr(argv: list[str]) -> tuple[int, str]:
    import contextlib
    import io

    from md_exporters.runtime import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(argv)
    return code, err.getvalue().replace("\r", "\n").strip()


def test_wrong_input_shape_names_the_shapes(exported):
    model = OnnxModel.load(exported.onnx, threads=1)
    num_verts = model.grid.num_verts
    x = np.zeros((2, num_verts, 4), np.float32)
    eps = model(x, np.array([10, 900]))
    assert eps.shape == (2, num_verts, 4) and eps.dtype == np.float32
    expected = rf"the model takes x \[B, {num_verts}, 4\] and t \[B\]"
    with pytest.raises(InputError, match=rf"{expected}; got x \[2, {num_verts + 1}, 4\]"):
        model(np.zeros((2, num_verts + 1, 4), np.float32), np.array([1, 2]))
    with pytest.raises(InputError, match=rf"{expected}; got x \[2, {num_verts}, 4\] and t \[3\]"):
        model(x, np.array([1, 2, 3]))
