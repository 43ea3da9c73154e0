"""md export: parity with torch, model.json, one self-contained file, fp16, bad input."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from md_exporters import export as export_module
from md_exporters.export import ExportError, Parity, export_onnx
from md_exporters.model_json import FORMAT_VERSION
from mdcore.records.manifest import sha256_of
from mdcore.train.checkpoint import load_checkpoint, read_config
from tests.conftest import run_md


def torch_and_ort(exported, batch: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """eps of the run's EMA network in torch and of its export in onnxruntime, same input."""
    checkpoint = load_checkpoint(exported.run, "cpu")
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, checkpoint.grid.num_verts, 4, generator=g)
    t = torch.randint(0, 1000, (batch,), generator=g)
    with torch.no_grad():
        expected = checkpoint.model(x, t).numpy()
    session = ort.InferenceSession(str(exported.onnx), providers=["CPUExecutionProvider"])
    return expected, session.run(["eps"], {"x": x.numpy(), "t": t.numpy()})[0]


def test_export_agrees_with_torch(exported):
    figures = exported.meta["parity"]
    assert [f["batch"] for f in figures] == [1, 3]
    assert all(0 <= f["max_rel_error"] <= 1e-4 for f in figures)
    # measured again here, on inputs the export never saw, at a batch it never ran
    expected, got = torch_and_ort(exported, batch=2, seed=1234)
    assert np.abs(expected).max() > 1e-6  # trained weights: eps is not the zero init
    assert np.abs(got - expected).max() <= 1e-4 * np.abs(expected).max()


def test_model_json_describes_the_run(exported):
    meta = exported.meta
    config = read_config(exported.run)
    assert meta["format_version"] == FORMAT_VERSION
    assert meta["grid"] == {"name": config.grid, "resolution": config.resolution}
    assert meta["deform_scale"] == config.deform_scale
    assert meta["schedule"] == config.schedule
    assert meta["denoiser"] == {
        "name": exported.denoiser,
        "preset": "tiny",
        "config": config.model,
    }
    assert (meta["weights"], meta["dtype"], meta["opset"]) == ("ema", "fp32", 18)
    assert meta["step"] == config.step == 8
    assert meta["sha256"] == sha256_of(exported.onnx)


def test_weights_are_inside_the_one_file(exported):
    assert sorted(p.name for p in exported.onnx.parent.iterdir()) == ["model.json", "model.onnx"]
    model = onnx.load(str(exported.onnx), load_external_data=False)
    external = [
        i.name for i in model.graph.initializer if i.data_location == onnx.TensorProto.EXTERNAL
    ]
    assert external == []
    stored = sum(int(np.prod(i.dims)) for i in model.graph.initializer)
    network = load_checkpoint(exported.run, "cpu").model
    assert stored >= sum(p.numel() for p in network.parameters())


def test_graph_contract_has_a_symbolic_batch(exported):
    session = ort.InferenceSession(str(exported.onnx), providers=["CPUExecutionProvider"])
    x, t = session.get_inputs()
    (eps,) = session.get_outputs()
    num_verts = load_checkpoint(exported.run, "cpu").grid.num_verts
    assert (x.name, x.type, x.shape[1:]) == ("x", "tensor(float)", [num_verts, 4])
    assert (t.name, t.type) == ("t", "tensor(int64)")
    assert isinstance(x.shape[0], str) and t.shape == [x.shape[0]]
    assert (eps.name, eps.shape[1:]) == ("eps", [num_verts, 4])


@pytest.mark.parametrize("tiny_run", ["gnn"], indirect=True)
def test_failed_parity_writes_nothing(tiny_run, tmp_path, monkeypatch):
    out = tmp_path / "model.onnx"
    out.write_bytes(b"an earlier export")
    monkeypatch.setattr(export_module, "check_parity", lambda *a, **k: [Parity(1, 0.5)])
    stages = []
    with pytest.raises(ExportError, match=r"disagrees with torch \(batch 1: 5.00e-01"):
        export_onnx(tiny_run, out, on_stage=stages.append)
    assert stages == ["tracing", "parity check"]  # what md export's bar shows
    assert out.read_bytes() == b"an earlier export"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]


@pytest.mark.parametrize("tiny_run", ["unet3d", "unet3d-bcc"], indirect=True)
def test_fp16_unet_runs_in_onnxruntime(tiny_run, tmp_path):
    meta_path, parity = export_onnx(tiny_run, tmp_path / "half.onnx", dtype="fp16")
    meta = json.loads(meta_path.read_text())
    assert meta["dtype"] == "fp16"
    # measured against the float32 network: what half precision costs, not fp16 vs fp16
    assert all(0 < p.max_rel_error <= 2e-2 for p in parity)
    model = onnx.load(str(tmp_path / "half.onnx"))
    kinds = {i.data_type for i in model.graph.initializer if len(i.dims) == 5}  # conv weights
    assert kinds == {onnx.TensorProto.FLOAT16}


@pytest.mark.parametrize("tiny_run", ["gnn"], indirect=True)
def test_fp16_gnn_is_refused_in_one_line(tiny_run, tmp_path):
    # onnxruntime's CPU ScatterND has no float16 kernel for reduction='add' (the GNN's mean)
    result = run_md("export", str(tiny_run), "-o", str(tmp_path / "half.onnx"), "--dtype", "fp16")
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert lines[0].startswith("Error: onnxruntime (CPU) cannot run the fp16 export")
    assert "ScatterND" in lines[0] and lines[0].endswith("export fp32 (the default)")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("tiny_run", ["gnn"], indirect=True)
def test_md_export_writes_both_files(tiny_run, tmp_path):
    out = tmp_path / "deep" / "chairs.onnx"
    result = run_md("export", str(tiny_run), "-o", str(out))
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"wrote {out} and chairs.json; onnxruntime vs torch")
    assert json.loads(out.with_suffix(".json").read_text())["sha256"] == sha256_of(out)


@pytest.mark.parametrize(
    ("target", "message"),
    [
        ("model.onx", "the file name must end in .onnx"),
        ("model", "the file name must end in .onnx"),
    ],
)
def test_md_export_needs_an_onnx_name(tiny_unet_run, tmp_path, target, message):
    result = run_md("export", str(tiny_unet_run), "-o", str(tmp_path / target))
    assert result.returncode == 1
    assert result.stderr.strip() == f"Error: -o {tmp_path / target}: {message}"
    assert list(tmp_path.iterdir()) == []


def test_md_export_of_a_folder_that_is_no_run(tiny_dataset, tmp_path):
    result = run_md("export", str(tiny_dataset), "-o", str(tmp_path / "model.onnx"))
    assert result.returncode == 1
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith(f"Error: {tiny_dataset / 'config.json'} is missing")
    assert "is not a training run folder" in line


@pytest.mark.parametrize("tiny_run", ["unet3d", "unet3d-bcc"], indirect=True)
def test_upsampling_by_two_is_exported_as_copies_of_at_most_six_dimensions(exported):
    # onnxruntime's CPU Resize is slower than copies; OpenVINO computed an 8-D Expand as NaN
    model = onnx.shape_inference.infer_shapes(onnx.load(str(exported.onnx)))
    ranks = {v.name: len(v.type.tensor_type.shape.dim) for v in model.graph.value_info}
    ops = [node.op_type for node in model.graph.node]
    expands = [node.output[0] for node in model.graph.node if node.op_type == "Expand"]
    assert "Resize" not in ops
    # one upsampling at R=8 (levels 8, 4; the BCC U-Net's 4, 2): three axes, an Expand each
    assert len(expands) >= 3 and max(ranks[name] for name in expands) <= 6


def test_a_parity_figure_of_an_output_with_nan_is_infinite():
    from md_exporters.providers import max_relative_error

    expected = np.array([[1.0, -2.0], [0.5, 4.0]])
    assert max_relative_error(expected + 0.04, expected) == pytest.approx(0.01)
    got = expected.copy()
    got[0, 0] = np.nan
    assert max_relative_error(got, expected) == float("inf")  # refused, not 'nan > 1e-4'
    assert max_relative_error(expected[:1], expected) == float("inf")
