"""What the runtime checks: model.json's schema and fields_sha256, the graph's declared inputs
against model.json's grid at load, and every network output (shape, NaN, inf) at each call.

The graphs here are a few ONNX nodes written with onnx.helper (no torch, no training): they
follow md's contract (x [B, V, 4] float32, t [B] int64 -> eps) as far as each test needs.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from md_exporters.model_json import ModelFileError, ModelJson, fields_sha256
from md_exporters.runtime import ModelOutputError, OnnxModel, main
from md_models import bundled_onnx
from mdcore.diffusion.config import SampleConfig
from mdcore.diffusion.schedule import NoiseSchedule
from mdcore.records.manifest import sha256_of

#: the grid of the graphs here, and its vertex count (R^3/4 - 2)
RESOLUTION, NUM_VERTS = 8, 126
#: bcc-16's vertex count: a graph "of another grid"
OTHER_VERTS = 1022
#: the DDIM labels of 100 steps over T = 1000 run 990, 980, ...: step 37's is 630
STEPS, STEP, LABEL = 100, 37, 630


def constant(name: str, value: float) -> onnx.TensorProto:
    return helper.make_tensor(name, TensorProto.FLOAT, [], [value])


def denoiser(nodes, initializers=(), *, num_verts: int = NUM_VERTS, names=("x", "t")):
    """A graph taking x [batch, num_verts, 4] and t [batch] and returning eps (the output of
    the last node, its shape left undeclared)."""
    inputs = [
        helper.make_tensor_value_info(names[0], TensorProto.FLOAT, ["batch", num_verts, 4]),
        helper.make_tensor_value_info(names[1], TensorProto.INT64, ["batch"]),
    ]
    output = helper.make_tensor_value_info("eps", TensorProto.FLOAT, None)
    graph = helper.make_graph(nodes, "denoiser", inputs, [output], list(initializers))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    return model


def zeros(**kwargs) -> onnx.ModelProto:
    """eps = 0 * x: a network that predicts no noise."""
    return denoiser([helper.make_node("Mul", ["x", "zero"], ["eps"])], [constant("zero", 0.0)])


def with_value_at(label: int, value: float) -> onnx.ModelProto:
    """eps = 0, but ``value`` (NaN, inf) everywhere in the rows whose label is ``label``."""
    nodes = [
        helper.make_node("Equal", ["t", "label"], ["hit"]),
        helper.make_node("Unsqueeze", ["hit", "axes"], ["hit3"]),
        helper.make_node("Mul", ["x", "zero"], ["none"]),
        helper.make_node("Where", ["hit3", "value", "none"], ["eps"]),
    ]
    initializers = [
        helper.make_tensor("label", TensorProto.INT64, [], [label]),
        helper.make_tensor("axes", TensorProto.INT64, [2], [1, 2]),
        constant("zero", 0.0),
        constant("value", value),
    ]
    return denoiser(nodes, initializers)


def three_channels() -> onnx.ModelProto:
    """eps = x[:, :, :3]: one channel short."""
    nodes = [helper.make_node("Slice", ["x", "starts", "ends", "axes"], ["eps"])]
    initializers = [
        helper.make_tensor(name, TensorProto.INT64, [1], [value])
        for name, value in (("starts", 0), ("ends", 3), ("axes", 2))
    ]
    return denoiser(nodes, initializers)


def model_json(onnx_path: Path, **changes) -> dict:
    """What md export writes beside ``onnx_path`` for a bcc-8 network, with ``changes``."""
    meta = {
        "format_version": 1,
        "md_version": "0.1.0",
        "grid": {"name": "bcc", "resolution": RESOLUTION},
        "deform_scale": 1.0,
        "schedule": NoiseSchedule().to_dict(),
        "denoiser": {"name": "unet3d", "preset": "tiny", "config": {"width": 8}},
        "weights": "ema",
        "step": 8,
        "dtype": "fp32",
        "opset": 18,
        "sha256": sha256_of(onnx_path),
        "parity": [{"batch": 1, "max_rel_error": 1e-7}, {"batch": 3, "max_rel_error": 2e-7}],
    }
    meta.update(changes)
    return {**meta, "fields_sha256": fields_sha256(meta)}


def write_export(folder: Path, graph: onnx.ModelProto, **changes) -> Path:
    """model.onnx and its model.json in ``folder``; returns the .onnx."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "model.onnx"
    onnx.save(graph, str(path))
    path.with_suffix(".json").write_text(json.dumps(model_json(path, **changes), indent=2))
    return path


def edit_json(path: Path, *, keep_digest: bool = False, **changes) -> None:
    """Change model.json's fields by hand, as a user would, dropping ``fields_sha256`` (an
    export md wrote before it existed) unless ``keep_digest``."""
    meta_path = path.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    if not keep_digest:
        meta.pop("fields_sha256", None)
    meta.update(changes)
    meta_path.write_text(json.dumps(meta))


def run_main(*args: str) -> tuple[int, list[str]]:
    """The runtime's command line in this process: exit code and stderr's lines without the
    progress bar's."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    lines = err.getvalue().replace("\r", "\n").splitlines()
    return code, [line for line in lines if line.startswith("Error")]


# load --------------------------------------------------------------------------------------


def test_files_md_export_writes_load_strictly(exported, tmp_path):
    """The bundled model, a fresh export and one without fields_sha256 (as md export wrote
    before it existed) all load; fields_sha256 covers the fields the runtime uses."""
    bundled = OnnxModel.load(bundled_onnx(), threads=1)
    assert (bundled.meta.grid.key, bundled.grid.num_verts) == ("bcc-24", 3454)
    bundled_meta = json.loads(bundled_onnx().with_suffix(".json").read_text())
    assert bundled.meta.fields_sha256 == fields_sha256(bundled_meta)
    meta = exported.meta
    assert ModelJson.from_dict(meta).fields_sha256 == meta["fields_sha256"] == fields_sha256(meta)
    model = OnnxModel.load(exported.onnx, threads=1)
    assert model.meta.deform_scale == meta["deform_scale"] and model.meta.step == meta["step"]
    older = tmp_path / "model.onnx"
    shutil.copy(exported.onnx, older)
    shutil.copy(exported.onnx.with_suffix(".json"), older.with_suffix(".json"))
    edit_json(older)
    assert OnnxModel.load(older, threads=1).meta.fields_sha256 is None


def test_an_onnx_of_another_grid_is_refused_at_load_naming_both_files_and_counts(tmp_path):
    path = write_export(tmp_path, zeros())
    assert OnnxModel.load(path, threads=1).grid.num_verts == NUM_VERTS
    graph = denoiser(
        [helper.make_node("Mul", ["x", "zero"], ["eps"])],
        [constant("zero", 0.0)],
        num_verts=OTHER_VERTS,
    )
    onnx.save(graph, str(path))
    edit_json(path, keep_digest=False, sha256=sha256_of(path))  # a sha256 that matches
    expected = (
        f"{path} takes x [B, 1022, 4], a grid of 1,022 vertices, but {path.with_suffix('.json')} "
        "says grid bcc-8, which has 126; the two files come from different exports"
    )
    with pytest.raises(ModelFileError, match=re.escape(expected)):
        OnnxModel.load(path)
    code, errors = run_main(path, "--out", tmp_path / "out", "--n", "1", "--steps", "1")
    assert code == 1 and len(errors) == 1 and errors[0].startswith(f"Error: {expected}")
    assert not (tmp_path / "out").exists()


def test_a_model_json_of_another_resolution_is_refused_at_load(tmp_path):
    """The sha256 covers the .onnx alone: an edited resolution is caught by the graph's
    declared V (the bundled model is an export from before fields_sha256) or, where md
    export wrote it, by fields_sha256."""
    path = tmp_path / "model.onnx"
    shutil.copy(bundled_onnx(), path)
    shutil.copy(bundled_onnx().with_suffix(".json"), path.with_suffix(".json"))
    edit_json(path, grid={"name": "bcc", "resolution": 16})
    with pytest.raises(ModelFileError) as caught:
        OnnxModel.load(path)
    assert str(caught.value).startswith(
        f"{path} takes x [B, 3454, 4], a grid of 3,454 vertices, but {path.with_suffix('.json')} "
        "says grid bcc-16, which has 1,022; "
    )
    path = write_export(tmp_path / "new", zeros())
    edit_json(path, keep_digest=True, deform_scale=2.0)
    with pytest.raises(ModelFileError) as caught:
        OnnxModel.load(path)
    assert str(caught.value) == (
        f"{path.with_suffix('.json')}: its grid, deform_scale, schedule or sha256 are not what "
        "md export wrote (fields_sha256 does not match them); restore the file, or re-export "
        "the model"
    )


#: model.json edits the runtime refuses at load: field -> (value, what the line says)
BAD_FIELDS = {
    "deform_scale": ("abc", 'deform_scale is "abc", expected a number'),
    "grid": ({"name": "bcc"}, "missing resolution; the grid holds name, resolution"),
    "schedule": ({"kind": "cosine", "num_timesteps": 0}, "num_timesteps must be at least 1"),
    "step": ("8", 'step is "8", expected an integer'),
    "parity": ([{"batch": 1}], "missing max_rel_error"),
    "extra": (1, "unknown model.json key(s) extra"),
    "families": (["chair", "chair"], "families=['chair', 'chair']: must be distinct, non-empty"),
}


@pytest.mark.parametrize("key", BAD_FIELDS)
def test_a_bad_model_json_field_is_one_line_at_load(tmp_path, key):
    value, message = BAD_FIELDS[key]
    path = write_export(tmp_path, zeros())
    edit_json(path, **{key: value})
    with pytest.raises(ModelFileError) as caught:
        OnnxModel.load(path)
    line = str(caught.value)
    assert line.startswith(f"{path.with_suffix('.json')}: ") and message in line, line
    assert line.endswith("; re-export the model with md export") and "\n" not in line
    code, errors = run_main(path, "--out", tmp_path / "out", "--n", "1", "--steps", "2")
    assert code == 1 and errors == [f"Error: {line}"]


def test_a_graph_that_is_not_an_md_denoiser_is_refused_at_load(tmp_path):
    graph = denoiser(
        [helper.make_node("Mul", ["a", "zero"], ["eps"])], [constant("zero", 0.0)], names="ab"
    )
    path = write_export(tmp_path, graph)
    with pytest.raises(ModelFileError, match=r"not an md denoiser: it takes a, b and returns eps"):
        OnnxModel.load(path)


# every call ---------------------------------------------------------------------------------


def test_nan_from_the_network_names_the_step_and_timestep(tmp_path):
    path = write_export(tmp_path, with_value_at(LABEL, float("nan")))
    config = SampleConfig(sampler="ddim", steps=STEPS, refine=False, batch=2)
    pipeline = OnnxModel.load(path, threads=1).pipeline(config)
    with pytest.raises(ModelOutputError) as caught:
        list(pipeline.generate([0, 1]))
    assert str(caught.value) == (
        f"{path}: the network returned NaN (1,008 of 1,008 values of eps) at step {STEP} of "
        f"{STEPS} (timestep {LABEL}); its weights or the export are broken: check that md "
        "sample samples the run, and export it again with md export"
    )
    assert caught.value.step == (STEP, STEPS) and caught.value.timestep == LABEL
    code, errors = run_main(path, "--out", tmp_path / "out", "--steps", STEPS, "--sampler", "ddim")
    assert code == 1 and len(errors) == 1
    assert f"NaN (2,016 of 2,016 values of eps) at step {STEP} of {STEPS}" in errors[0]
    assert list((tmp_path / "out").glob("sample_*")) == []


def test_the_bare_network_names_the_timestep_of_the_refused_row(tmp_path):
    model = OnnxModel.load(write_export(tmp_path, with_value_at(LABEL, float("inf"))), threads=1)
    x = np.zeros((3, NUM_VERTS, 4), np.float32)
    assert np.array_equal(model(x, np.array([1, 2, 3])), x)
    with pytest.raises(ModelOutputError) as caught:
        model(x, np.array([5, LABEL, 7]))  # one row refused, not the first
    assert "returned infinite values (504 of 1,512 values of eps) at timestep 630;" in str(
        caught.value
    )
    assert caught.value.step is None


def test_an_output_of_the_wrong_shape_is_refused_at_the_first_step(tmp_path):
    path = write_export(tmp_path, three_channels())
    code, errors = run_main(path, "--out", tmp_path / "out", "--n", "1", "--steps", "4")
    assert code == 1 and len(errors) == 1
    assert (
        f"Error: {path}: the network returned eps [1, 126, 3] for x [1, 126, 4] at step 1 of 4 "
        "(timestep 750)"
    ) in errors[0]


def test_a_finite_network_still_samples(tmp_path):
    """The checks pass what they should: a network predicting no noise gives meshes or
    empty samples, exit 0."""
    path = write_export(tmp_path, zeros())
    code, errors = run_main(path, "--out", tmp_path / "out", "--n", "2", "--steps", "3")
    assert (code, errors) == (0, [])
