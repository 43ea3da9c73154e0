"""One ONNX export of each tiny run per session: the exports take seconds each."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest


@dataclass(frozen=True)
class Exported:
    """A tiny run and its export (model.onnx and model.json, alone in their folder)."""

    run: Path
    onnx: Path
    denoiser: str

    @property
    def meta(self) -> dict:
        return json.loads(self.onnx.with_suffix(".json").read_text())


@pytest.fixture(scope="session")
def exported(tiny_run, tmp_path_factory) -> Exported:
    from md_exporters.export import export_onnx

    denoiser = json.loads((tiny_run / "config.json").read_text())["denoiser"]
    onnx = tmp_path_factory.mktemp(f"export-{denoiser}") / "model.onnx"
    export_onnx(tiny_run, onnx)
    return Exported(tiny_run, onnx, denoiser)


#: the families of :func:`family_run` (tests/runs.py's family_datasets), in label order
FAMILIES = ("ball", "blob")


@pytest.fixture(scope="session", params=["unet3d", "gnn"])
def family_run(request, tmp_path_factory) -> Path:
    """A trained tiny run of :data:`FAMILIES` of each denoiser: the suite's
    ``tiny_family_run`` (the U-Net), and the GNN trained the same way."""
    from mdcore.train.run_folder import read_config
    from tests.runs import family_datasets, train_tiny

    if request.param == "unet3d":
        run = request.getfixturevalue("tiny_family_run")
    else:
        folders = family_datasets(tmp_path_factory.mktemp(f"family-data-{request.param}"))
        run = tmp_path_factory.mktemp(f"family-run-{request.param}")
        train_tiny(folders, run, denoiser=request.param)
    assert read_config(run).families == FAMILIES
    return run


@pytest.fixture(scope="session")
def exported_families(family_run, tmp_path_factory) -> Exported:
    """The export of :func:`family_run`."""
    from md_exporters.export import export_onnx

    denoiser = json.loads((family_run / "config.json").read_text())["denoiser"]
    onnx = tmp_path_factory.mktemp(f"export-families-{denoiser}") / "model.onnx"
    export_onnx(family_run, onnx)
    return Exported(family_run, onnx, denoiser)
