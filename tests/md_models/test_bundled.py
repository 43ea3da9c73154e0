"""The bundled model: the files the model card lists, and both paths sampling it alike."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from md_models import NAME, ONNX_FILES, RUN_FILES, bundled_onnx, bundled_run
from mdcore.train.checkpoint import load_checkpoint
from tests.conftest import run_md

CARD = Path(__file__).resolve().parents[2] / "docs" / "model-card.md"
#: the issue's limits on what the repository carries
MAX_TOTAL, MAX_FILE = 20 * 10**6, 16 * 2**20


def card_rows() -> dict[str, tuple[int, str]]:
    """``| `name` | bytes | `sha256` |`` rows of the model card."""
    rows = re.findall(r"^\| `([\w.]+)` \| (\d+) \| `([0-9a-f]{64})` \|$", CARD.read_text(), re.M)
    return {name: (int(size), digest) for name, size, digest in rows}


def test_the_bundled_files_are_the_ones_the_model_card_lists():
    folder = bundled_run()
    shipped = {p.name for p in folder.iterdir() if p.is_file()}
    rows = card_rows()
    assert shipped == set(RUN_FILES) | set(ONNX_FILES) == set(rows)
    for name, (size, digest) in rows.items():
        data = (folder / name).read_bytes()
        assert len(data) == size and hashlib.sha256(data).hexdigest() == digest, name
        assert size <= MAX_FILE
    assert sum(size for size, _ in rows.values()) <= MAX_TOTAL
    assert bundled_onnx().parent == folder and folder.name == NAME


def test_the_export_is_the_checkpoint_it_came_from():
    config = json.loads((bundled_run() / "config.json").read_text())
    meta = json.loads((bundled_onnx().parent / "model.json").read_text())
    assert meta["step"] == config["step"] > 0
    assert meta["grid"]["resolution"] == config["resolution"]
    checkpoint = load_checkpoint(bundled_run())
    import onnxruntime as ort

    session = ort.InferenceSession(str(bundled_onnx()), providers=["CPUExecutionProvider"])
    grid = checkpoint.grid
    x = torch.randn(2, grid.num_verts, 4, generator=torch.Generator().manual_seed(3))
    t = torch.tensor([10, 700])
    with torch.no_grad():
        expected = checkpoint.model(x, t).numpy()
    names = [i.name for i in session.get_inputs()]
    (got,) = session.run(None, {names[0]: x.numpy(), names[1]: t.numpy()})
    assert np.linalg.norm(got - expected) <= 1e-4 * np.linalg.norm(expected)


@pytest.mark.parametrize(
    "verb",
    [
        ["sample", "--n", "1", "--out"],
        ["export", "-o"],
        ["interpolate", "--out"],
        ["complete", "--mesh", "{mesh}", "--out"],
    ],
)
def test_the_raw_weights_of_the_bundled_model_are_refused_in_one_line(verb, tmp_path):
    import trimesh

    mesh = tmp_path / "box.obj"
    trimesh.creation.box((0.5, 0.6, 0.4)).export(mesh)
    verb = [word.format(mesh=mesh) for word in verb]
    result = run_md(*verb, str(tmp_path / "out"), "--no-ema")
    assert result.returncode == 1
    assert result.stderr.strip().splitlines()[-1] == (
        "Error: the bundled model ships its EMA weights only; drop --no-ema or give a RUN"
    )
    assert "Traceback" not in result.stderr


def test_interpolate_without_a_run_interpolates_the_bundled_model(tmp_path):
    args = ["--frames", "2", "--steps", "2", "--no-refine", "--device", "cpu"]
    assert run_md("interpolate", *args, "--out", str(tmp_path / "a")).returncode == 0
    assert (
        run_md("interpolate", str(bundled_run()), *args, "--out", str(tmp_path / "b")).returncode
        == 0
    )
    for frame in ("frame_0000.obj", "frame_0001.obj"):
        assert (tmp_path / "a" / frame).read_bytes() == (tmp_path / "b" / frame).read_bytes()
