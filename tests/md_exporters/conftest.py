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
