"""md sample MODEL.onnx: the runtime behind md sample's files (meshes, records, log, preview)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from md_cli.main import build_cli
from md_exporters.runtime import OnnxModel
from mdcore.diffusion.config import SampleConfig
from mdcore.records.record import load_record


def md_sample(*args: str):
    return CliRunner().invoke(build_cli(), ["sample", *args])


def test_sample_from_an_export_writes_what_a_run_would(exported, tmp_path):
    args = ["--n", "3", "--batch", "2", "--steps", "4", "--sampler", "ddim", "--device", "cpu"]
    result = md_sample(str(exported.onnx), "--out", str(tmp_path), *args)
    assert result.exit_code == 0, result.output
    assert "3 meshes, 0 empty" in result.stdout
    lines = [json.loads(line) for line in (tmp_path / "samples.jsonl").read_text().splitlines()]
    assert [(line["index"], line["seed"]) for line in lines] == [(0, 0), (1, 1), (2, 2)]
    assert all(line["sampler"] == "ddim" and line["steps"] == 4 for line in lines)
    assert all(line["seconds"] > 0 for line in lines)
    assert (tmp_path / "preview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the records hold the runtime's grid states: batches of 2, sample i from seed i
    pipeline = OnnxModel.load(exported.onnx).pipeline(SampleConfig(sampler="ddim", steps=4))
    states = pipeline.states([0, 1, 2])
    for line, state in zip(lines, states, strict=True):
        record = load_record(tmp_path / line["record"])
        assert (record.grid, record.resolution) == ("bcc", 8)
        assert record.deform_scale == exported.meta["deform_scale"]
        assert record.metadata["step"] == 8 and record.metadata["run"] == str(exported.onnx)
        np.testing.assert_array_equal(record.sdf.numpy(), state[:, 0])
        np.testing.assert_allclose(record.deform.float().numpy(), state[:, 1:], atol=1e-3)
        mesh = trimesh.load(tmp_path / line["mesh"], process=False)
        assert len(mesh.faces) == line["faces"] > 0


@pytest.mark.parametrize("family_run", ["unet3d"], indirect=True)
def test_sample_from_an_export_of_families_records_the_family(exported_families, tmp_path):
    args = ["--n", "2", "--steps", "3", "--sampler", "ddim", "--device", "cpu"]
    args += ["--family", "blob", "--guidance", "2"]
    result = md_sample(str(exported_families.onnx), "--out", str(tmp_path), *args)
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in (tmp_path / "samples.jsonl").read_text().splitlines()]
    assert [(line["family"], line["guidance"]) for line in lines] == [("blob", 2.0)] * 2
    config = SampleConfig(sampler="ddim", steps=3, guidance=2.0)
    states = OnnxModel.load(exported_families.onnx).pipeline(config).states([0, 1], family="blob")
    unconditional = SampleConfig(sampler="ddim", steps=3)
    unguided = OnnxModel.load(exported_families.onnx).pipeline(unconditional).states([0, 1])
    for line, state in zip(lines, states, strict=True):
        record = load_record(tmp_path / line["record"])
        np.testing.assert_array_equal(record.sdf.numpy(), state[:, 0])
        np.testing.assert_allclose(record.deform.float().numpy(), state[:, 1:], atol=1e-3)
    assert np.abs(states - unguided)[..., 1:].max() > 2e-3  # the family counted, past atol


@pytest.mark.parametrize("option", [["--precision", "bf16"], ["--no-ema"], ["--compile"]])
def test_options_an_export_fixed_are_refused(exported, tmp_path, option):
    result = md_sample(str(exported.onnx), "--out", str(tmp_path), "--n", "1", *option)
    assert result.exit_code == 1
    assert "is an ONNX export, whose weights and precision md export fixed" in result.output
    assert list(tmp_path.iterdir()) == []
