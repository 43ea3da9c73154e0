"""Small datasets of grid records for the training tests, written as md fit writes them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

import mdcore
from mdcore.records.manifest import Manifest
from mdcore.records.record import GridRecord, save_record
from mdcore.train.manifest import MANIFEST, file_digest
from mdcore.train.run_folder import CHECKPOINTS, step_folders


def write_dataset(
    folder: Path, count: int = 4, resolution: int = 8, seed: int = 0, failed: int = 0
) -> Path:
    """``count`` records of spheres of different radii with random offsets, plus ``failed``
    manifest entries that failed; returns ``folder``."""
    grid = mdcore.get("grid", "bcc")(resolution=resolution)
    verts = torch.from_numpy(grid.verts)
    g = torch.Generator().manual_seed(seed)
    manifest = Manifest(folder)
    for i in range(count):
        radius = 0.15 + 0.25 * i / max(1, count - 1)
        sdf = torch.where(verts.norm(dim=1) > radius, 1.0, -1.0)
        deform = (torch.rand(grid.num_verts, 3, generator=g) * 2 - 1) * 0.5
        name = f"shape{i}.safetensors"
        save_record(folder / name, GridRecord(sdf, deform, "bcc", resolution, 1.0))
        manifest.append({"source": f"meshes/shape{i}.obj", "record": name, "status": "ok"})
    for i in range(failed):
        manifest.append(
            {"source": f"meshes/bad{i}.obj", "record": f"bad{i}.safetensors", "status": "failed"}
        )
    return folder


def tiny_unet(resolution: int = 8):
    """The bcc grid of ``resolution`` and a tiny U-Net for it, initialised from seed 0."""
    grid = mdcore.get("grid", "bcc")(resolution=resolution)
    factory = mdcore.get("denoiser", "unet3d")
    torch.manual_seed(0)
    return grid, factory(grid, factory.config_class.preset("tiny"))


def tensors(path: Path) -> dict[str, torch.Tensor]:
    return load_file(str(path))


def newest(run: Path) -> Path:
    """The folder of ``run``'s newest checkpoint."""
    return step_folders(run)[0][1]


def assert_same_files(a: Path, b: Path, names=("model", "ema", "train_state")) -> None:
    """The checkpoint folders ``a`` and ``b`` hold bit-identical tensors."""
    for name in names:
        first, second = tensors(a / f"{name}.safetensors"), tensors(b / f"{name}.safetensors")
        assert first.keys() == second.keys()
        for key in first:
            assert torch.equal(first[key], second[key]), f"{name}: {key}"


def rewrite(folder: Path, name: str, data: bytes) -> None:
    """``folder/name`` replaced by ``data``, and the checkpoint's manifest made to list it:
    a file changed as a checksum cannot tell."""
    (folder / name).write_bytes(data)
    manifest = json.loads((folder / MANIFEST).read_text())
    manifest["files"][name] = file_digest(folder / name)
    (folder / MANIFEST).write_text(json.dumps(manifest))


def flatten(run: Path, to: Path) -> Path:
    """``to``: ``run``'s newest checkpoint in the flat layout, as md wrote runs before
    checkpoints/ and run ids: config.json with the step, the files beside it, each file's
    metadata the step alone."""
    folder = newest(run)
    to.mkdir()
    config = json.loads((folder / "config.json").read_text())
    del config["run_id"]
    (to / "config.json").write_text(json.dumps(config, indent=2))
    state = json.loads((folder / "train_state.json").read_text())
    del state["run_id"]
    (to / "train_state.json").write_text(json.dumps(state, indent=2, sort_keys=True))
    for name in ("model", "ema", "train_state"):
        path = f"{name}.safetensors"
        save_file(tensors(folder / path), str(to / path), metadata={"step": str(config["step"])})
    shutil.copy(run / "metrics.csv", to / "metrics.csv")
    assert not (to / CHECKPOINTS).exists()
    return to
