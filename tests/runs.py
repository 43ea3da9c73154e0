"""Small datasets and trained runs for the tests of sampling, export and the runtime."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from mdcore import get
from mdcore.records.manifest import Manifest
from mdcore.records.record import GridRecord, load_record, save_record


def synthetic_dataset(folder: Path, *, resolution: int = 8, n: int = 4, seed: int = 0) -> Path:
    """``n`` records of balls of random centre and radius (sdf ±1, small random offsets),
    listed ok in the manifest: what training reads, without fitting."""
    grid = get("grid", "bcc")(resolution=resolution)
    rng = np.random.default_rng(seed)
    manifest = Manifest(folder)
    for i in range(n):
        centre = rng.uniform(-0.1, 0.1, 3)
        radius = rng.uniform(0.2, 0.35)
        inside = np.linalg.norm(grid.verts - centre, axis=1) < radius
        record = GridRecord(
            sdf=torch.from_numpy(np.where(inside, -1.0, 1.0).astype(np.float32)),
            deform=torch.from_numpy(rng.uniform(-0.3, 0.3, (grid.num_verts, 3)).astype(np.float32)),
            grid=grid.name,
            resolution=resolution,
            deform_scale=1.0,
            metadata={"source": f"ball_{i}.obj"},
        )
        name = f"ball_{i:04d}.safetensors"
        save_record(folder / name, record)
        manifest.append({"source": f"ball_{i}.obj", "record": name, "status": "ok"})
    return folder


def family_datasets(folder: Path, *, resolution: int = 8, n: int = 4) -> list[Path]:
    """Two families of ``n`` synthetic records each, in the folders ``ball`` and ``blob``
    (balls of other random centres and radii), as md train takes several families."""
    return [
        synthetic_dataset(folder / name, resolution=resolution, n=n, seed=seed)
        for seed, name in enumerate(("ball", "blob"))
    ]


def train_tiny(
    data: Path | list[Path], run: Path, *, denoiser: str = "unet3d", steps: int = 8
) -> Path:
    """A few steps of the ``tiny`` preset: weights that are not the zero-initialised ones;
    a list of folders trains a model of those families."""
    from mdcore.train.data import GridDataset
    from mdcore.train.run_folder import read_config
    from mdcore.train.session import train

    options = {"steps": steps, "batch": 2, "checkpoint_every": steps, "lr": 1e-3}
    folders = data if isinstance(data, list) else [data]
    dataset = GridDataset.load_families(folders)
    train(dataset, run, denoiser=denoiser, preset="tiny", options=options)
    assert read_config(run).step == steps
    return run


def record_state(path: Path) -> torch.Tensor:
    """[V, 4] (sdf, offsets) of the grid record at ``path``."""
    record = load_record(path)
    return torch.cat([record.sdf[:, None], record.deform], 1)


def run_pipeline(run: Path, **config):
    """The run's generation pipeline on the CPU (its EMA network), with a SampleConfig of
    ``config``."""
    from mdcore.diffusion.config import SampleConfig
    from mdcore.diffusion.torch_pipeline import from_run

    return from_run(run, SampleConfig(**config), device="cpu")
